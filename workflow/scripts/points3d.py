from pathlib import Path

from tremor import background, io, validate
from tremor.calibration import StereoRig

io.log_to(snakemake.log[0])
folder = Path(snakemake.params.session_dir)
meta = validate.load_session(folder, snakemake.params.session_defaults)
rig = StereoRig.from_h5(snakemake.input.calibration)
detections, _ = io.read_h5(snakemake.input.detections)
params = {**snakemake.params.stereo, **snakemake.params.background}
templates_px, template_files = background.session_template_markers(folder)
points = background.locate_markers(rig, detections, meta["background"]["marker_count"], template_images_px=templates_px,
                                   template_source=template_files, **params)
background.write_points3d(snakemake.output[0], points, session=snakemake.wildcards.session, params=params)
