from pathlib import Path

from tremor import colour, io

io.log_to(snakemake.log[0])
# The folder comes from the input files, not a param, so that sessions with the
# same annotations share one cache entry.
first = Path(snakemake.input.marker_annotations[0])
if first.name.endswith(".truth.h5"):  # a simulated session: its truth file stands for its annotations
    color_markers = first.parent / first.name.removesuffix(".truth.h5") / "Color_Markers"
else:
    color_markers = next(folder for folder in first.parents if folder.name == "Color_Markers")
models = colour.fit_marker_models(color_markers, **snakemake.params.colour)
colour.write_markers(snakemake.output[0], models, session=snakemake.wildcards.session, params=snakemake.params.colour)
