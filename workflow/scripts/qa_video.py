from tremor import background, io, plots
from tremor.calibration import StereoRig

io.log_to(snakemake.log[0])
rig = StereoRig.from_h5(snakemake.input.calibration)
detections, _ = io.read_h5(snakemake.input.detections)
points, _ = io.read_h5(snakemake.input.points3d)
trajectory, _ = io.read_h5(snakemake.input.trajectory)
plots.qa_video(
    snakemake.output[0], snakemake.input.left_video,
    tool_blobs=background.blobs(detections, "left", "tool"),
    background_blobs=background.blobs(detections, "left", "background"),
    background_px=points["background_px_left"],
    instrument_px=plots.project_path(rig, trajectory["xyz_raw"], "left"),
    trail=snakemake.params.figures["qa_trail"],
)
