from tremor import colour, io, plots

io.log_to(snakemake.log[0])
models = colour.read_markers(snakemake.input.markers)
images, masks, _ = colour.load_annotations(snakemake.params.color_markers, "tool")
blob_params = {key: value for key, value in snakemake.params.detection.items() if key != "progress_every"}
plots.colour_model_figure(
    snakemake.output[0], images[0], models, masks={"tool": masks[0]}, title=snakemake.wildcards.session, **blob_params
)
