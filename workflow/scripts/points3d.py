from pathlib import Path

from tremor import background, io, validate
from tremor.calibration import StereoRig

io.log_to(snakemake.log[0])
meta = validate.load_session(Path(snakemake.input.session_yaml).parent, snakemake.params.session_defaults)
rig = StereoRig.from_h5(snakemake.input.calibration)
detections, _ = io.read_h5(snakemake.input.detections)
params = {**snakemake.params.stereo, **snakemake.params.background}
points = background.locate_markers(rig, detections, meta["background"]["marker_count"], **params)
background.write_points3d(snakemake.output[0], points, session=snakemake.wildcards.session, params=params)
