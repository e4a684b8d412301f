"""Throughput of per-frame detection against plain decoding, one core, 640x480.

Run: ``/work/venv/bin/python benchmarks/bench_detection.py [--frames N] [--session-dir DIR]``

Decodes both videos of a stereo pair once plainly and once with the whole
detection (HSV, both lookup tables, blobs in both cameras), and prints pairs/s
and their ratio. Also times the alternative detectors on the same frames
(MSER on the full-resolution posterior, connected components at full
resolution) and their centre error, which is why detection.py uses coarse
connected components with full-resolution refinement.

With ``--session-dir`` (a simulated or real session folder) its videos and
colour annotations are used; otherwise, or when ``tremor.simulate`` is
available, a session is simulated, or else a synthetic MJPG pair is written.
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

from tremor import colour, detection, io  # noqa: E402

cv2.setNumThreads(1)


def synthetic_pair(folder: Path, n_frames: int, seed: int = 0) -> tuple[Path, Path, dict, dict]:
    """An MJPG stereo pair with blue and green discs moving slightly; models fit on frame 0."""
    rng = np.random.default_rng(seed)
    height, width = 480, 640
    grid = np.stack(np.meshgrid(np.linspace(120, 520, 5), np.linspace(80, 400, 3)), -1).reshape(-1, 2)
    tool = np.array([[250.0, 240.0], [290.0, 250.0], [330.0, 260.0], [370.0, 270.0]])

    def render(shift: np.ndarray, camera_shift: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        scale = 4
        big = np.empty((height * scale, width * scale, 3), np.uint8)
        big[:] = (140, 150, 200)
        cv2.rectangle(big, (200 * scale, 220 * scale), (420 * scale, 290 * scale), (25, 25, 25), -1)
        masks = {k: np.zeros(big.shape[:2], np.uint8) for k in ("background", "tool")}
        for kind, centres, colour_bgr, radius in (
            ("background", grid + camera_shift, (200, 80, 20), 9),
            ("tool", tool + shift + camera_shift, (90, 110, 20), 7),
        ):
            for x, y in centres:
                centre = (int(round(x * scale)), int(round(y * scale)))
                cv2.circle(big, centre, radius * scale, colour_bgr, -1)
                cv2.circle(masks[kind], centre, radius * scale, 255, -1)
        image = cv2.resize(big, (width, height), interpolation=cv2.INTER_AREA)
        image = np.clip(image + rng.normal(0, 3, image.shape), 0, 255).astype(np.uint8)
        small = {k: cv2.resize(m, (width, height), interpolation=cv2.INTER_AREA) > 127 for k, m in masks.items()}
        return image, small["background"], small["tool"]

    paths = [folder / "left_video.avi", folder / "right_video.avi"]
    writers = [cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 30, (width, height)) for p in paths]
    first = None
    for index in range(n_frames):
        shift = rng.normal(0, 2, 2)
        for camera, writer in enumerate(writers):
            image, bg_mask, tool_mask = render(shift, 6.0 * camera + 0.3 * np.sin(index / 5))
            writer.write(image)
            if first is None:
                first = (image, bg_mask, tool_mask)
    for writer in writers:
        writer.release()
    image, bg_mask, tool_mask = first
    return paths[0], paths[1], {"background": [image], "tool": [image]}, {"background": [bg_mask], "tool": [tool_mask]}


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
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.session_dir:
            left, right, images, masks = session_inputs(args.session_dir)
            source = str(args.session_dir)
        else:
            try:
                from tremor.simulate import simulate_session
            except ImportError:
                left, right, images, masks = synthetic_pair(Path(tmp), args.frames)
                source = "synthetic MJPG pair (tremor.simulate not available)"
            else:
                session_dir, _ = simulate_session(Path(tmp), "bench", condition="manual", seed=0, n_frames=args.frames)
                left, right, images, masks = session_inputs(Path(session_dir))
                source = f"simulated session {session_dir}"
        models = {kind: colour.fit_colour_model(images[kind], masks[kind]) for kind in images}
        n_frames = min(args.frames, io.video_info(left)["n_frames"])
        info = io.video_info(left)
        print(f"source: {source}; {n_frames} frames of {info['width']}x{info['height']}, one thread")
        decode_rate = plain_decode(left, right, n_frames)
        began = time.perf_counter()
        result = detection.detect_video(left, right, models, stop=n_frames)
        detect_rate = n_frames / (time.perf_counter() - began)
        print(f"plain decoding:           {decode_rate:7.1f} pairs/s")
        print(f"decoding + detection:     {detect_rate:7.1f} pairs/s")
        print(f"ratio:                    {detect_rate / decode_rate:7.2f} (detection alone {1000 / detect_rate - 1000 / decode_rate:.2f} ms/pair)")
        for camera in detection.CAMERAS:
            for kind in models:
                print(f"  {camera}/{kind}: {len(result[camera][kind]['x']) / n_frames:.2f} blobs/frame")
        frames = [frame for _, frame in io.iter_video(left, 0, min(n_frames, 60)) if frame is not None]
        print("single steps, left camera, background model:")
        alternatives(frames, models["background"])


if __name__ == "__main__":
    main()
