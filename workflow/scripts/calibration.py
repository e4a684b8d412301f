from pathlib import Path

from tremor import calibration, io, validate

io.log_to(snakemake.log[0])
session_dir = Path(snakemake.input.session_yaml).parent
meta = validate.load_session(session_dir, snakemake.params.session_defaults)
board = meta["checkerboard"]
params = {**snakemake.params.calibration, "inner_corners": board["inner_corners"], "square_mm": board["square_mm"]}
rig, report = calibration.calibrate_folder(session_dir, **params)
calibration.write_calibration(snakemake.output[0], rig, report, session=session_dir.name, params=params)
