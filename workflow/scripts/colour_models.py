from tremor import colour, io

io.log_to(snakemake.log[0])
models = colour.fit_marker_models(snakemake.params.color_markers, **snakemake.params.colour)
colour.write_markers(snakemake.output[0], models, session=snakemake.wildcards.session, params=snakemake.params.colour)
