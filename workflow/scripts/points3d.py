from pathlib import Path

from tremor import background, io, validate
from tremor.calibration import StereoRig

io.log_to(snakemake.log[0])
folder = Path(snakemake.params.session_dir)
meta = validate.load_session(folder, snakemake.params.session_defaults)
rig = StereoRig.from_h5(snakemake.input.calibration)
detections, _ = io.read_h5(snakemake.input.detections)
params = {**snakemake.params.stereo, **snakemake.params.background}
templates = validate.background_templates(folder)
templates_px = None if templates is None else [background.template_markers(io.read_image(path)) for path in templates]
points = background.locate_markers(rig, detections, meta["background"]["marker_count"], template_images_px=templates_px,
                                   template_source=", ".join(sorted({path.name for path in templates or ()})), **params)
background.write_points3d(snakemake.output[0], points, session=snakemake.wildcards.session, params=params)
