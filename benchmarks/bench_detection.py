"""Throughput of the whole per-frame stage against plain decoding, one core, 640x480.

Run: ``/work/venv/bin/python benchmarks/bench_detection.py [--frames N] [--session-dir DIR] [--rounds R]``

In one run, decodes both videos of a stereo pair plainly and through the
whole per-frame stage, in turn for ``--rounds`` rounds (the fastest of each
kept): decoding, both colour models' lookup, blob detection in both cameras
(:func:`detection.detect_video`), then matching, template fit and
triangulation (:func:`background.locate_markers` with the truth rig).
Prints both as stereo pairs per second and their ratio
(issue 3 asks for >= 0.40). Also times single detector steps on the same
frames (HSV and lookup at full resolution, MSER on the full-resolution
posterior, connected components at full resolution), which is why
detection.py uses coarse connected components with full-resolution refinement.

By default a session is simulated (``tremor.simulate``, seed 0); with
``--session-dir`` a simulated session folder is used, its truth file
``<session>.truth.h5`` beside it giving the rig.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from tremor import background, colour, detection, io  # noqa: E402
from tremor.calibration import StereoRig  # noqa: E402

cv2.setNumThreads(1)


def session_inputs(session_dir: Path) -> tuple[Path, Path, dict, dict]:
    images, masks = {}, {}
    for kind in colour.KIND_FOLDERS:
        images[kind], masks[kind], _ = colour.load_annotations(session_dir / "Color_Markers", kind)
    return session_dir / "left_video.avi", session_dir / "right_video.avi", images, masks


def plain_decode(left: Path, right: Path, n_frames: int) -> float:
    began = time.perf_counter()
    for _ in zip(io.iter_video(left, 0, n_frames), io.iter_video(right, 0, n_frames)):
        pass
    return n_frames / (time.perf_counter() - began)


def alternatives(frames: list[np.ndarray], model: colour.ColourModel) -> None:
    """Per-frame cost of single detector steps on one camera's frames, ms."""
    mser = cv2.MSER_create()
    mser.setMinArea(int(model.area_min))
    mser.setMaxArea(int(model.area_max))
    timings = {"hsv full": 0.0, "lut full": 0.0, "mser full": 0.0, "components full": 0.0, "ours (one kind)": 0.0}
    for frame in frames:
        t0 = time.perf_counter()
        hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
        t1 = time.perf_counter()
        prob = colour.lut_lookup(model, colour.hsv_index(hsv), hsv[..., 2])
        t2 = time.perf_counter()
        mser.detectRegions((prob * 255).astype(np.uint8))
        t3 = time.perf_counter()
        detection.detect_blobs(model, prob)
        t4 = time.perf_counter()
        detection.detect_blobs(model, frame)
        t5 = time.perf_counter()
        for name, value in zip(timings, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
            timings[name] += value
    for name, value in timings.items():
        print(f"  {name:>18}: {1000 * value / len(frames):6.2f} ms/frame")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--session-dir", type=Path)
    parser.add_argument("--rounds", type=int, default=3,
                        help="rounds of both measurements; the fastest of each is kept")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.session_dir:
            session_dir = args.session_dir
        else:
            from tremor.simulate import simulate_session

            session_dir, _ = simulate_session(Path(tmp), "bench", condition="manual", seed=0, n_frames=args.frames)
        truth_path = session_dir.parent / f"{session_dir.name}.truth.h5"
        rig = StereoRig.from_h5(truth_path)
        marker_count = int(io.load_yaml(session_dir / "session.yaml")["background"]["marker_count"])
        left, right, images, masks = session_inputs(session_dir)
        began = time.perf_counter()
        models = {kind: colour.fit_colour_model(images[kind], masks[kind]) for kind in images}
        fit_seconds = time.perf_counter() - began
        n_frames = min(args.frames, io.video_info(left)["n_frames"])
        info = io.video_info(left)
        print(f"source: {session_dir}; {n_frames} frames of {info['width']}x{info['height']}, one thread, "
              f"fastest of {args.rounds} rounds")
        print(f"colour models fit once: {fit_seconds:.1f} s (not per frame)")
        # Each measured in every round, the fastest kept: on a shared machine
        # the others' load only ever adds time, and it comes and goes.
        decode_rate, stage_seconds, detect_seconds, template_seconds, locate_seconds = 0.0, np.inf, np.inf, np.inf, np.inf
        for _ in range(args.rounds):
            decode_rate = max(decode_rate, plain_decode(left, right, n_frames))
            began = time.perf_counter()
            result = detection.detect_video(left, right, models, stop=n_frames)
            detected = time.perf_counter()
            points = background.locate_markers(rig, result, marker_count)
            located = time.perf_counter()
            # The one-off part of locate_markers alone: the rest is per frame
            # (template fit, matching, triangulation).
            background.build_template(rig, result, marker_count)
            templated = time.perf_counter()
            stage_seconds = min(stage_seconds, located - began)
            detect_seconds = min(detect_seconds, detected - began)
            locate_seconds = min(locate_seconds, located - detected)
            template_seconds = min(template_seconds, templated - located)
        stage_rate = n_frames / stage_seconds
        steady_rate = n_frames / (stage_seconds - template_seconds)
        print(f"plain decoding:                  {decode_rate:7.1f} pairs/s")
        print(f"whole per-frame stage:           {stage_rate:7.1f} pairs/s")
        print(f"ratio:                           {stage_rate / decode_rate:7.2f}")
        print(f"  decoding + detection:          {1000 * detect_seconds / n_frames:6.2f} ms/pair "
              f"(detection alone {1000 * detect_seconds / n_frames - 1000 / decode_rate:.2f})")
        print(f"  matching, template, triangulation: {1000 * locate_seconds / n_frames:6.2f} ms/pair, of which "
              f"building the template {template_seconds:.2f} s once")
        print(f"ratio without the one-off template build: {steady_rate / decode_rate:.2f} "
              f"(what a long session tends to)")
        for camera in detection.CAMERAS:
            for kind in models:
                print(f"  {camera}/{kind}: {len(result[camera][kind]['x']) / n_frames:.2f} blobs/frame")
        print(f"  tool points triangulated: {len(points['tool_xyz']) / n_frames:.2f} per frame")
        frames = [frame for _, frame in io.iter_video(left, 0, min(n_frames, 60)) if frame is not None]
        print("single steps, left camera, background model:")
        alternatives(frames, models["background"])


if __name__ == "__main__":
    main()
