"""Synthetic stereo-microscope sessions with ground truth.

A session folder (CONTRACT.md section 1) is rendered from a physical scene: a
converging stereo pair with distortion looking down at tissue, a rigid,
non-coplanar U-shaped holder with blue markers, and an instrument with green
painted dots that moves (intentional motion plus tremor) while the microscope
drifts and gets bumped. With an ``exposure`` the moving instruments, and the
whole view while the microscope is bumped or moved, smear over it (motion
blur; session.yaml then gives ``exposure_ms``, as a lab's camera settings
would), the truth being the poses at the frame's time. The
truth file ``<session>.truth.h5`` is written beside the folder
(docs/architecture.md, "The simulator writes...").

The scene is :mod:`tremor.scene`, its drawing :mod:`tremor.render`; this module
writes the session folder, its annotations and its truth.

Besides the datasets of docs/architecture.md the truth file holds:
``P_left``, ``P_right``; ``background_blob_px_*``, ``tool_blob_px_*``
(centroid of the visible part of each blob, image px, NaN where unseen: what a
perfect detector finds, averaged over the exposure for a moving blob; a dot
wrapped round the thin shaft and seen obliquely has its blob centre up to
~1.5 px off the projection of its point);
``tool_facing_*`` (cosine between a dot's normal and the direction to the
camera, about the shaft axis); ``tool_markers_body`` (the rigid dot model, mm,
x along the shaft from the tip); ``tool_rotation_first``, ``tool_tip_first``;
``background_normal``; ``known_move_mm``, ``move_direction``;
``flicker_gain``; ``calibration_board_T``, ``calibration_object_points``,
``calibration_corners_in_view_*``; ``annotated_*_frames`` ((frame, camera)
rows, camera 0 left, 1 right); with a second instrument ``second_tool_*``.
A tool dot's 3D point is the centroid of its painted patch (slightly inside
the shaft surface), on the line of sight of its blob centre when it faces the
camera. No point of a curved dot is followed by its blob centres in both
cameras: facing them, they triangulate ~0.08 mm deeper on the default 1.4 mm
shaft (tests/test_markers_e2e.py).
"""
from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
import yaml

from tremor import io
from tremor.render import SIDES, Renderer, render_calibration_views
from tremor.scene import Scene, scene_for


# ----------------------------------------------------------------------------- the session


def _video_writer(path: Path, scene: Scene) -> cv2.VideoWriter:
    size = tuple(int(v) for v in scene.image_size)
    if scene.codec.upper() == "MJPG":
        writer = cv2.VideoWriter(str(path), cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter_fourcc(*"MJPG"), float(scene.fps),
                                 size)
        # The constructor's parameter list does not reach OpenCV's own MJPEG encoder; the property does.
        writer.set(cv2.VIDEOWRITER_PROP_QUALITY, int(scene.jpeg_quality))
    else:
        fourcc = cv2.VideoWriter_fourcc(*scene.codec.ljust(4)[:4])
        writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, fourcc, float(scene.fps), size)
    if not writer.isOpened():
        raise io.InputError(f"{path}: OpenCV cannot write a video with codec {scene.codec!r} (try MJPG or FFV1)")
    return writer


def _annotation_frames(visible: dict, n_pick: int, n_frames: int) -> list[tuple[int, str]]:
    """Frames (and camera) where a person would annotate: many markers well visible, spread in time."""
    picks = []
    windows = np.array_split(np.arange(n_frames), max(min(n_pick, n_frames), 1))
    for k, window in enumerate(windows):
        side = SIDES[k % 2]
        score = (visible[side][window] > 0.8).sum(1) + 0.01 * visible[side][window].sum(1)
        picks.append((int(window[np.argmax(score)]), side))
    return picks


def _draw_mask(coverages: list[np.ndarray], visible: np.ndarray, rng) -> np.ndarray:
    """A mask as a person draws it: rough outlines, off by a pixel, over- or under-drawn."""
    height, width = coverages[0].shape if coverages else (0, 0)
    mask = np.zeros((height, width), np.uint8)
    for cov, fraction in zip(coverages, visible):
        if fraction < 0.25:
            continue
        blob = (cov > rng.uniform(0.3, 0.7)).astype(np.uint8)
        change = rng.choice([-1, 0, 0, 1])
        if change:
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
            blob = cv2.dilate(blob, kernel) if change > 0 else cv2.erode(blob, kernel)
        blob = np.roll(blob, tuple(int(v) for v in rng.integers(-1, 2, 2)), axis=(0, 1))
        contours, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        outlines = [cv2.approxPolyDP(c, 0.9, True) for c in contours if len(c) >= 3]
        cv2.fillPoly(mask, outlines, 255)
    return mask


def simulate_session(out_dir, session: str, *, condition: str = "manual", subject: str | None = None, seed: int = 0,
                     n_frames: int = 300, fps: float = 30.0, image_size: tuple[int, int] = (640, 480),
                     **overrides) -> tuple[Path, Path]:
    """Render a synthetic session folder and write its truth beside it.

    Parameters
    ----------
    out_dir : path-like
        Parent folder; receives ``<session>/`` and ``<session>.truth.h5``.
    session : str
        Session id (folder name).
    condition, subject, seed, n_frames, fps, image_size
        As the :class:`Scene` fields of the same names.
    **overrides
        Further :class:`Scene` fields.

    Returns
    -------
    session_dir, truth_path : Path

    Raises
    ------
    io.InputError
        For an impossible scene, or a session folder that exists and is not empty.
    """
    scene = scene_for(condition, seed, subject=subject, n_frames=int(n_frames), fps=float(fps),
                      image_size=tuple(int(v) for v in image_size), **overrides)
    if (scene.n_frames < 1 or scene.fps <= 0 or min(scene.image_size) < 64 or scene.n_background_markers < 3
            or scene.n_tool_markers < 1 or scene.n_calibration_views < 1):
        raise io.InputError(
            f"session {session!r}: needs n_frames >= 1, fps > 0, image_size >= 64 px, n_background_markers >= 3, "
            f"n_tool_markers >= 1 and n_calibration_views >= 1 (got {scene.n_frames}, {scene.fps}, "
            f"{scene.image_size}, {scene.n_background_markers}, {scene.n_tool_markers}, {scene.n_calibration_views})")
    if not 0 <= scene.exposure <= 1:
        raise io.InputError(f"session {session!r}: exposure is the fraction of the frame interval the shutter is open, "
                            f"0 to 1 (got {scene.exposure})")
    if session in ("", ".", "..") or Path(session).name != session or "\\" in session:
        raise io.InputError(f"session {session!r}: expected a folder name (no path separators), the session's id")
    out_dir = Path(out_dir)
    session_dir = out_dir / session
    if session_dir.is_dir() and any(session_dir.iterdir()):
        # Rendering over an earlier session would leave its annotated frames beside the new ones.
        raise io.InputError(f"{session_dir} exists and is not empty; remove it or choose another session name")
    session_dir.mkdir(parents=True, exist_ok=True)
    renderer = Renderer(scene)
    rig = renderer.rig
    calibration = render_calibration_views(session_dir / "Calibration", scene, rig)
    n = scene.n_frames
    visible = {f"{kind}_{side}": [] for kind in ("background", "tool") for side in SIDES}
    facing = {side: [] for side in SIDES}
    blobs = {f"{kind}_{side}": [] for kind in ("background", "tool") for side in SIDES}
    extra_visible = {side: [] for side in SIDES}
    writers = {side: _video_writer(session_dir / f"{side}_video.avi", scene) for side in SIDES}
    noise_rng = renderer.noise_rng()
    try:
        for i in range(n):
            for side in SIDES:
                result = renderer.render(i, side, rng=noise_rng)
                writers[side].write(result["image"])
                visible[f"background_{side}"].append(result["background_visible"])
                visible[f"tool_{side}"].append(result["tool_visible"][0])
                facing[side].append(result["tool_facing"][0])
                blobs[f"background_{side}"].append(result["background_blob"])
                blobs[f"tool_{side}"].append(result["tool_blob"][0])
                extra_visible[side].append(result["tool_visible"][1:])
    finally:
        for writer in writers.values():
            writer.release()
    visible = {key: np.array(value) for key, value in visible.items()}
    annotated = _write_annotations(session_dir, renderer, visible, scene)

    truth = _truth(renderer, visible, facing, extra_visible, calibration, annotated)
    truth.update({f"{key.split('_')[0]}_blob_px_{key.split('_')[1]}": np.array(value) for key, value in blobs.items()})
    (session_dir / "session.yaml").write_text(yaml.safe_dump(_session_yaml(scene), sort_keys=False))
    truth_path = out_dir / f"{session}.truth.h5"
    params = {key: value for key, value in asdict(scene).items()}
    io.write_h5(truth_path, truth, session=session, params=params, attrs={
        "condition": scene.condition, "subject": scene.subject or "", "seed": int(scene.seed), "fps": float(scene.fps),
        "tremor_freq_hz": float(scene.tremor_freq_hz), "tremor_amplitude_mm": float(scene.tremor_amplitude_mm),
        "image_size": np.array(scene.image_size, int), "n_frames": int(n),
        "calibration_kinds": calibration["kind"],
    })
    return session_dir, truth_path


def _session_yaml(scene: Scene) -> dict:
    content = {"condition": scene.condition}
    if scene.subject:
        content["subject"] = scene.subject
    content.update({
        "fps": float(scene.fps),
        **({"exposure_ms": round(1000.0 * scene.exposure / scene.fps, 6)} if scene.exposure > 0 else {}),
        "checkerboard": {"inner_corners": [int(v) for v in scene.inner_corners], "square_mm": float(scene.square_mm)},
        "background": {"marker_count": int(scene.n_background_markers)},
        "tool": {"marker_count": int(scene.n_tool_markers)},
    })
    return content


def _write_annotations(session_dir: Path, renderer: Renderer, visible: dict, scene: Scene) -> dict:
    """Annotated colour-marker frames, decoded from the videos, and their hand-drawn-like masks."""
    picks = {
        kind: _annotation_frames({s: visible[f"{kind.lower()}_{s}"] for s in SIDES}, scene.n_annotated_frames,
                                 scene.n_frames)
        for kind in ("Background", "Tool")
    }
    wanted = {side: sorted({f for kind in picks.values() for f, s in kind if s == side}) for side in SIDES}
    decoded = {}
    for side in SIDES:
        stop = max(wanted[side]) + 1 if wanted[side] else 0
        for index, frame in io.iter_video(session_dir / f"{side}_video.avi", 0, stop):
            if index in wanted[side] and frame is not None:
                decoded[(index, side)] = frame
    rng = np.random.default_rng([scene.seed, 12])
    out = {}
    for kind, chosen in picks.items():
        images = session_dir / "Color_Markers" / kind / "images"
        masks = session_dir / "Color_Markers" / kind / "binary_masks"
        images.mkdir(parents=True, exist_ok=True)
        masks.mkdir(parents=True, exist_ok=True)
        for frame, side in chosen:
            result = renderer.render(frame, side, coverage=True)
            if kind == "Background":
                mask = _draw_mask(result["background_coverage"], result["background_visible"], rng)
            else:
                mask = _draw_mask(result["tool_coverage"][0], result["tool_visible"][0], rng)
            cv2.imwrite(str(images / f"{frame}.png"), decoded.get((frame, side), result["image"]))
            cv2.imwrite(str(masks / f"{frame}.png"), mask)
        out[kind] = np.array([(f, SIDES.index(s)) for f, s in chosen], int).reshape(-1, 2)
    return out


def _truth(renderer: Renderer, visible: dict, facing: dict, extra_visible: dict, calibration: dict,
           annotated: dict) -> dict:
    scene, rig = renderer.scene, renderer.rig
    T = renderer.T_to_first
    inverse = np.linalg.inv(T)
    n = scene.n_frames

    def to_camera(points_first):
        return np.einsum("nij,nkj->nki", inverse[:, :3, :3], points_first) + inverse[:, None, :3, 3]

    def project(points_camera, side):
        flat = rig.project(points_camera.reshape(-1, 3), side)
        return flat.reshape(points_camera.shape[:-1] + (2,))

    background = renderer.holder["markers"]
    background_camera = to_camera(np.broadcast_to(background, (n,) + background.shape))
    tool = renderer.instruments[0]
    tool_first = renderer.instrument_markers[0]
    tool_camera = to_camera(tool_first)
    truth = {
        "K_left": rig.K_left, "K_right": rig.K_right, "dist_left": rig.dist_left, "dist_right": rig.dist_right,
        "R": rig.R, "T": rig.T, "P_left": rig.P_left, "P_right": rig.P_right,
        "T_to_first": T,
        "background_markers": background,
        "background_camera": background_camera,
        "background_px_left": project(background_camera, "left"),
        "background_px_right": project(background_camera, "right"),
        "background_visible_left": visible["background_left"],
        "background_visible_right": visible["background_right"],
        "background_normal": renderer.holder["normal"],
        "tool_markers_camera": tool_camera,
        "tool_markers_first": tool_first,
        "tool_px_left": project(tool_camera, "left"),
        "tool_px_right": project(tool_camera, "right"),
        "tool_visible_left": visible["tool_left"],
        "tool_visible_right": visible["tool_right"],
        "tool_facing_left": np.array(facing["left"]),
        "tool_facing_right": np.array(facing["right"]),
        "tool_centroid": tool_first.mean(axis=1),
        "tool_tremor": tool.tremor,
        "tool_markers_body": tool.body,
        "tool_rotation_first": tool.rotation,
        "tool_tip_first": tool.tip,
        "known_move_mm": renderer.known_move_mm,
        "move_direction": renderer.move_direction,
        "flicker_gain": renderer.gain,
        "calibration_board_T": calibration["board_T"],
        "calibration_object_points": calibration["object_points"],
        "calibration_corners_in_view_left": calibration["corners_in_view_left"],
        "calibration_corners_in_view_right": calibration["corners_in_view_right"],
        "annotated_background_frames": annotated["Background"],
        "annotated_tool_frames": annotated["Tool"],
    }
    for j, (inst, markers) in enumerate(zip(renderer.instruments[1:], renderer.instrument_markers[1:])):
        camera = to_camera(markers)
        truth.update({
            "second_tool_markers_first": markers, "second_tool_markers_camera": camera,
            "second_tool_px_left": project(camera, "left"), "second_tool_px_right": project(camera, "right"),
            "second_tool_visible_left": np.array([v[j] for v in extra_visible["left"]]),
            "second_tool_visible_right": np.array([v[j] for v in extra_visible["right"]]),
            "second_tool_centroid": markers.mean(axis=1), "second_tool_tremor": inst.tremor,
        })
    return truth
