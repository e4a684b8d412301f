from pathlib import Path

from tremor import calibration, io, validate

io.log_to(snakemake.log[0])
# The folder comes from the input files, not a param, so that sessions sharing
# one calibration day share one cache entry.
first = Path(snakemake.input.calibration_images[0])
board = snakemake.params.board
if board is None:  # a simulated session: its truth file stands for its images; its session.yaml names the board
    folder = first.parent / first.name.removesuffix(".truth.h5")
    board = validate.load_session(folder)["checkerboard"]
else:
    folder = first.parent.parent
params = {**snakemake.params.calibration, "inner_corners": board["inner_corners"], "square_mm": board["square_mm"]}
rig, report = calibration.calibrate_folder(folder, **params)
calibration.write_calibration(snakemake.output[0], rig, report, session=snakemake.wildcards.session, params=params)
