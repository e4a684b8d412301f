from tremor import bundle, io
from tremor.calibration import StereoRig

io.log_to(snakemake.log[0])
session = snakemake.wildcards.session
rig = StereoRig.from_h5(snakemake.input.calibration)
points, _ = io.read_h5(snakemake.input.points3d)
params = snakemake.params.bundle
result = bundle.compensate(
    rig, points["background"], points["background_px_left"], points["background_px_right"],
    points["background_observed_left"], points["background_observed_right"], session=session, **params,
)
bundle.write_transforms(snakemake.output[0], result, session=session, params=params)
