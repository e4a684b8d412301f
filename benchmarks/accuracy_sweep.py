"""Accuracy against truth over many simulator seeds: what a pipeline tuned on a few sessions gets wrong.

Run: ``/work/venv/bin/python benchmarks/accuracy_sweep.py --seeds 7-12 [--frames 90] [--exposure 0.5] [--jobs 2]
[--scene KEY=VALUE ...] [--out DIR]`` (``--exposure``: the cameras' shutter open for that fraction of each frame
interval, so that moving dots smear; 0, the default, renders them sharp; ``--scene``: any other field of
``tremor.scene.Scene``, the value read as YAML, e.g. ``--scene n_bumps=3 --scene "bump_mm=[0.5, 1.5]"``)

The tests and the demo use a handful of seeds. This renders a session per
seed, condition (manual, robot) and scene variant (``plain``; ``second``: a
second hand-held instrument in view; ``static``: a motionless instrument),
runs the package chain on it with the true cameras (colour models,
detection, background template, bundle adjustment, instrument model and
track), and prints one row per session against its truth:

- ``bg_unseen``: background markers never placed (NaN in every frame);
- ``T_mm``: median error of the motion compensation at the working area;
- ``model``: instrument markers modelled / true;
- ``model_mm``: the modelled markers' largest distance from the true ones
  after one rigid alignment (each modelled marker taken as the true one
  most of its matched points lie nearest; NaN for fewer than three);
- ``tracked``: fraction of the frames with >= 2 instrument markers at least
  half visible in both cameras that are tracked (issue 6 asks >= 0.95);
- ``rmse_mm``: trajectory against the true centroid after one rigid alignment;
- ``band_x/y/z``: 4-12 Hz band RMS measured (the cameras' exposure divided
  out, as the workflow's spectrum does) / true, mm.

A session that stops with an error is a row too. Nothing here is timed.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import yaml  # noqa: E402
from scipy import signal  # noqa: E402

from tremor import background, bundle, colour, detection, io, rigid, simulate, spectrum, tool, validate  # noqa: E402
from tremor.calibration import StereoRig  # noqa: E402

VARIANTS = {"plain": {}, "second": {"second_instrument": True}, "static": {"static_tool": True}}


def band_rms(xyz: np.ndarray, tracked: np.ndarray, fps: float, band_hz=(4.0, 12.0), exposure_s=0.0) -> np.ndarray:
    """Per-axis RMS of the band over the tracked frames, (3,) mm.

    Untracked frames are bridged by straight lines between their tracked neighbours. Held at the mean instead, a
    gap's two steps read as tremor: with 1 of its 90 frames untracked, robot14_plain of the README's harsher
    sweep read 0.045 mm in x, its truth so treated 0.041; bridged, 0.007 and 0.005.
    """
    sos = signal.butter(4, np.asarray(band_hz) / (fps / 2), "band", output="sos")
    frames, known = np.arange(len(xyz)), np.flatnonzero(tracked)
    filled = np.column_stack([np.interp(frames, known, xyz[known, axis]) for axis in range(3)])
    filled = spectrum.undo_exposure(filled - filled.mean(0), fps, exposure_s)
    return np.sqrt(np.mean(signal.sosfiltfilt(sos, filled, axis=0)[tracked] ** 2, axis=0))


def model_error(model: np.ndarray, marker_index: np.ndarray, points: dict, truth: dict) -> float:
    """Largest distance, mm, of the modelled markers from the true ones after one rigid alignment."""
    # The points the track numbers: the finite ones.
    xyz, frame = tool._check_points(points["tool_xyz"], points["tool_frame"], len(truth["tool_centroid"]))
    nearest = np.linalg.norm(truth["tool_markers_camera"][frame] - xyz[:, None], axis=2).argmin(1)
    rows = [m for m in range(len(model)) if (marker_index == m).any()]
    if len(rows) < 3:
        return float("nan")
    true_rows = [np.bincount(nearest[marker_index == m]).argmax() for m in rows]
    body = truth["tool_markers_body"][true_rows]
    aligned = rigid.apply(rigid.fit_rigid(model[rows], body), model[rows])
    return float(np.linalg.norm(aligned - body, axis=1).max())


def run_session(job: tuple[int, str, str, int, dict, str]) -> dict:
    """One rendered session through the chain, scored against its truth."""
    seed, condition, variant, n_frames, scene, out = job
    row = {"session": f"{condition}{seed}_{variant}"}
    try:
        session_dir, truth_path = simulate.simulate_session(Path(out) / row["session"], "s", seed=seed,
                                                            condition=condition, n_frames=n_frames,
                                                            **{**scene, **VARIANTS[variant]})
        truth, truth_attrs = io.read_h5(truth_path)
        fps = float(truth_attrs["fps"])
        rig = StereoRig.from_h5(truth_path)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            models = colour.fit_marker_models(session_dir / "Color_Markers")
            detections = detection.detect_video(session_dir / "left_video.avi", session_dir / "right_video.avi",
                                                models)
            points = background.locate_markers(rig, detections, truth["background_markers"].shape[0])
            motion = bundle.compensate(rig, points["background"], points["background_px_left"],
                                       points["background_px_right"], points["background_observed_left"],
                                       points["background_observed_right"], session=row["session"])
            T = motion["T_to_first"]
            pixels = dict(rig=rig, tool_px_left=points["tool_px_left"], tool_px_right=points["tool_px_right"])
            n_true = truth["tool_markers_body"].shape[0]
            model = tool.learn_tool_model(points["tool_xyz"], points["tool_frame"], n_frames, marker_count=n_true,
                                          T_to_first=T, annotated=colour.annotated_masks(
                                              session_dir / "Color_Markers", "tool"), **pixels)
            track = tool.track_tool(model, points["tool_xyz"], points["tool_frame"], n_frames, T_to_first=T,
                                    **pixels)
            path = tool.trajectory(track, T, fps)
            row["model_mm"] = model_error(model, track["marker_index"], points, truth)
    except Exception as error:  # a row per session, whatever stops it
        return {**row, "error": f"{type(error).__name__}: {str(error)[:160]}"}
    seen = ((truth["tool_visible_left"] >= 0.5) & (truth["tool_visible_right"] >= 0.5)).sum(1) >= 2
    tracked = path["tracked"]
    working_area, _ = bundle.transform_error(T, truth["T_to_first"], truth["background_markers"].mean(0))
    row.update(bg_unseen=int(np.isnan(points["background_template"]).any(1).sum()),
               T_mm=float(np.nanmedian(working_area)), model=f"{len(model)}/{n_true}",
               tracked=float(tracked[seen].mean()) if seen.any() else float("nan"))
    if tracked.sum() >= 10:
        xyz, true = path["xyz"][tracked], truth["tool_centroid"][tracked]
        aligned = rigid.apply(rigid.fit_rigid(xyz, true), xyz)
        row["rmse_mm"] = float(np.sqrt(np.mean(np.sum((aligned - true) ** 2, axis=1))))
        exposure_s = validate.load_session(session_dir).get("exposure_ms", 0.0) / 1000.0
        measured = band_rms(path["xyz"], tracked, fps, exposure_s=exposure_s)
        expected = band_rms(truth["tool_centroid"], tracked, fps)
        for axis, m, t in zip("xyz", measured, expected):
            row[f"band_{axis}"] = f"{m:.4f}/{t:.4f}"
    return row


def scene_setting(text: str) -> tuple[str, object]:
    """'n_bumps=3' -> ('n_bumps', 3): a Scene field and its value, read as YAML."""
    key, equals, value = text.partition("=")
    if not equals or not key.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=VALUE, a field of tremor.scene.Scene")
    return key.strip(), yaml.safe_load(value)


def seed_list(text: str) -> list[int]:
    """'7-12' or '1,3,5' -> seeds."""
    if "-" in text:
        first, last = (int(v) for v in text.split("-"))
        return list(range(first, last + 1))
    return [int(v) for v in text.split(",")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=seed_list, default=seed_list("7-12"))
    parser.add_argument("--conditions", nargs="+", default=["manual", "robot"])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--frames", type=int, default=90)
    parser.add_argument("--exposure", type=float, default=0.0,
                        help="fraction of the frame interval the shutter is open")
    parser.add_argument("--scene", type=scene_setting, action="append", default=[], metavar="KEY=VALUE",
                        help="a tremor.scene.Scene field for every session (repeatable), e.g. n_bumps=3")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, help="keep the rendered sessions here (default: a temporary folder)")
    args = parser.parse_args()
    scene = {"exposure": args.exposure, **dict(args.scene)}
    simulate.scene_for("manual", 0, **scene)  # an unknown field stops here, not in every job
    columns = ["session", "bg_unseen", "T_mm", "model", "model_mm", "tracked", "rmse_mm", "band_x", "band_y", "band_z",
               "error"]
    with tempfile.TemporaryDirectory() as scratch:
        out = str(args.out or scratch)
        jobs = [(s, c, v, args.frames, scene, out)
                for s in args.seeds for c in args.conditions for v in args.variants]
        print("\t".join(columns), flush=True)
        with ProcessPoolExecutor(args.jobs) as pool:
            for row in pool.map(run_session, jobs):
                print("\t".join(f"{row[k]:.4f}" if isinstance(row.get(k), float) else str(row.get(k, ""))
                                for k in columns), flush=True)


if __name__ == "__main__":
    main()
