from pathlib import Path

from tremor import colour, io, tool, validate
from tremor.calibration import StereoRig

io.log_to(snakemake.log[0])
session = snakemake.wildcards.session
meta = validate.load_session(Path(snakemake.input.left_video).parent, snakemake.params.session_defaults)
fps = meta.get("fps") or io.video_info(snakemake.input.left_video)["fps"]
rig = StereoRig.from_h5(snakemake.input.calibration)
points, _ = io.read_h5(snakemake.input.points3d)
transforms, _ = io.read_h5(snakemake.input.transforms)
T_to_first = transforms["T"]
params = snakemake.params.trajectory
observations = {"rig": rig, "tool_px_left": points["tool_px_left"], "tool_px_right": points["tool_px_right"]}
model = tool.learn_tool_model(
    points["tool_xyz"], points["tool_frame"], len(T_to_first),
    marker_count=meta.get("tool", {}).get("marker_count"), T_to_first=T_to_first,
    annotated=colour.annotated_masks(snakemake.params.color_markers, "tool"),
    turn_smoothness_deg=params["turn_smoothness_deg"], **observations,
)
track = tool.track_tool(
    model, points["tool_xyz"], points["tool_frame"], len(T_to_first),
    T_to_first=T_to_first, gate_mm=params["gate_mm"], max_gap=params["max_gap"],
    turn_smoothness_deg=params["turn_smoothness_deg"], **observations,
)
path = tool.trajectory(track, T_to_first, fps, method=params["method"], tool_xyz=points["tool_xyz"], tool_frame=points["tool_frame"])
tool.write_trajectory(snakemake.output[0], path, session=session, params=params, fps=fps,
                      model=model if params["method"] == "rigid_model" else None,
                      exposure_ms=meta.get("exposure_ms", 0.0))
