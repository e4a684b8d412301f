"""Peak memory of the per-frame stage on a 1-minute and a 5-minute video (issue 5: the same within 20 %).

Run: ``/work/venv/bin/python benchmarks/bench_memory.py [--frames N] [--long-frames M] [--chunk-frames C] [--keep]``

In a temporary folder, one session is simulated (``tremor.simulate``, seed 0,
``--frames`` frames, default 1800: a minute at 30 fps) and its colour models
are fitted once by ``workflow/scripts/colour_models.py``. Rendering costs
about 12 s per 150 frames, so the 5-minute pair is not rendered: the rendered
frames are re-encoded (MJPG, the simulator's fps, size and JPEG quality) in
order, then in reverse, and so on (0..N-1, N-2..0, 1..N-1, ...) up to
``--long-frames`` frames (default 9000), so the motion stays continuous and
every frame is as busy as a rendered one. The 1-minute pair is the first N
frames of the same re-encoding, so both lengths carry the same JPEG
generation and the 1-minute video is bit for bit the 5-minute one's first
chunk: the only difference between them is their length.

For each length the per-frame stage runs as the workflow runs it: one
``detection_chunk`` job per ``chunk_frames`` frames (config/config.yaml,
default 1800; the frame ranges of ``detection.chunk_ranges``, as the workflow),
then the ``detections`` job that merges them, with config.yaml's
``detection`` parameters. For comparison, one ``detection_chunk`` job also
covers the whole 5-minute video in one range (what ``chunk_frames`` >= its
length would do). Every job is the workflow's own script, run in a fresh
``OMP_NUM_THREADS=1`` subprocess that imports what Snakemake's script
preamble imports and is handed a stand-in ``snakemake`` object (input,
output, params, wildcards, log). Its peak resident memory is the child's
``ru_maxrss`` from ``os.wait4``. Linux counts the parent's own resident
memory into a child's ``ru_maxrss`` (fork/exec keeps the high-water mark), so
this process imports only the standard library and does the simulation in a
child of its own; a child that only imports (the same preamble plus
``tremor``) gives the fixed floor.

Prints one line per job (video length, job, frames, peak RSS MB, wall s),
the ratio of the largest 5-minute job to the largest 1-minute job against
the goal (<= 1.20), and the unchunked job's peak. Wall times move with the
machine's other work; memory does not.
"""
from __future__ import annotations

import argparse
import json
import os
import runpy
import shutil
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = REPO / "workflow" / "scripts"
CONFIG = REPO / "config" / "config.yaml"
SESSION = "bench"
GOAL = 1.20
# Frames held in memory at once while writing the reversed runs of the long video.
BLOCK = 300


class _Files(list):
    """A list whose items are also attributes, as Snakemake's input/output/log."""

    def __init__(self, named: dict):
        super().__init__()
        for name, value in named.items():
            self.extend(value if isinstance(value, list) else [value])
            setattr(self, name, value)


def _run_job(spec_path: str) -> None:
    """Child: run one workflow script as Snakemake's script directive does."""
    # The imports of Snakemake's script preamble, so that the job's floor is the workflow's.
    import snakemake.iocontainers  # noqa: F401
    import snakemake.logging  # noqa: F401

    spec = json.loads(Path(spec_path).read_text())
    if spec["script"] is None:
        import tremor.colour  # noqa: F401
        import tremor.detection  # noqa: F401
        return
    snakemake = types.SimpleNamespace(
        input=_Files(spec["input"]), output=_Files({"out": spec["output"]}),
        params=types.SimpleNamespace(**spec["params"]), wildcards=types.SimpleNamespace(session=SESSION),
        log=_Files({"log": spec["log"]}), threads=1, config={}, rule=spec["rule"],
    )
    runpy.run_path(spec["script"], init_globals={"snakemake": snakemake}, run_name="__main__")


def _frame_order(n_rendered: int, n_long: int) -> list[int]:
    """Rendered frame shown at each frame of the long video: forward, backward, forward, ..."""
    period = 2 * (n_rendered - 1)
    return [k % period if k % period < n_rendered else period - k % period for k in range(n_long)]


def _runs(order: list[int]) -> list[tuple[int, int, int]]:
    """``order`` as runs ``(first, last, step)`` of consecutive rendered frames, ``step`` +1 or -1."""
    runs, first, previous, step = [], order[0], order[0], 0
    for index in order[1:]:
        if abs(index - previous) == 1 and step in (0, index - previous):
            step = index - previous
        else:
            runs.append((first, previous, step or 1))
            first, step = index, 0
        previous = index
    runs.append((first, previous, step or 1))
    return runs


def _reencode(source: Path, target: Path, order: list[int], quality: int) -> None:
    """Write ``source``'s frames in ``order`` to ``target`` (MJPG, same fps and size)."""
    import cv2

    from tremor import io

    info = io.video_info(source)
    writer = cv2.VideoWriter(str(target), cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter_fourcc(*"MJPG"), info["fps"],
                             (info["width"], info["height"]), [cv2.VIDEOWRITER_PROP_QUALITY, quality])
    if not writer.isOpened():
        raise io.InputError(f"{target}: OpenCV cannot write an MJPG video")
    try:
        for first, last, step in _runs(order):
            low, high = min(first, last), max(first, last)
            starts = range(low, high + 1, BLOCK)
            for block_start in (starts if step > 0 else reversed(starts)):
                block_stop = min(block_start + BLOCK, high + 1)
                frames = []
                for index, frame in io.iter_video(source, block_start, block_stop):
                    if frame is None:
                        raise io.InputError(f"{source}: frame {index} failed to decode")
                    frames.append(frame)
                for frame in (frames if step > 0 else reversed(frames)):
                    writer.write(frame)
    finally:
        writer.release()
    written = io.video_info(target)["n_frames"]
    if written != len(order):
        raise io.InputError(f"{target}: {written} frames written, expected {len(order)}")


def _prepare(folder: str, n_rendered: int, n_long: int, chunk_frames: int) -> None:
    """Child: simulate the session, write both pairs of videos and the config and chunks the jobs need."""
    from tremor import detection, io, simulate

    root = Path(folder)
    session_dir, _ = simulate.simulate_session(root / "experiments", SESSION, condition="manual", seed=0,
                                               n_frames=n_rendered)
    quality = simulate.scene_for("manual", 0).jpeg_quality
    videos = {}
    for name, n in (("short", n_rendered), ("long", n_long)):
        videos[name] = {}
        for side in ("left", "right"):
            target = root / "videos" / name / f"{side}_video.avi"
            target.parent.mkdir(parents=True, exist_ok=True)
            _reencode(session_dir / f"{side}_video.avi", target, _frame_order(n_rendered, n), quality)
            videos[name][side] = str(target)
    config = io.load_yaml(CONFIG)
    chunk_frames = chunk_frames or config["chunk_frames"]
    meta = {"session_dir": str(session_dir), "videos": videos, "n_frames": {"short": n_rendered, "long": n_long},
            "fps": io.video_info(videos["short"]["left"])["fps"], "chunk_frames": chunk_frames,
            "chunks": {name: detection.chunk_ranges(n, chunk_frames) for name, n in (("short", n_rendered),
                                                                                     ("long", n_long))},
            "detection": config["detection"], "colour": config["colour"]}
    (root / "prepared.json").write_text(json.dumps(meta))


def _child(mode: str, *args: str) -> tuple[float, float, str]:
    """Run this file in ``mode`` in a fresh subprocess; its peak RSS (MB), wall time (s) and stderr."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with tempfile.TemporaryFile("w+") as stderr:
        began = time.perf_counter()
        process = subprocess.Popen([sys.executable, __file__, "--child", mode, *args], env=env,
                                   stdout=subprocess.DEVNULL, stderr=stderr)
        _, status, usage = os.wait4(process.pid, 0)
        wall = time.perf_counter() - began
        process.returncode = os.waitstatus_to_exitcode(status)
        stderr.seek(0)
        log = stderr.read()
    if process.returncode != 0:
        sys.exit(f"{mode} {' '.join(args)} failed (exit {process.returncode}):\n" + "\n".join(log.splitlines()[-30:]))
    return usage.ru_maxrss / 1024, wall, log


def _job(root: Path, name: str, rule: str, script: str | None, inputs: dict, output: str, params: dict) -> tuple:
    spec = {"rule": rule, "script": None if script is None else str(SCRIPTS / script), "input": inputs,
            "output": output, "params": params, "log": str(root / "logs" / f"{name}.log")}
    spec_path = root / "jobs" / f"{name}.json"
    spec_path.parent.mkdir(parents=True, exist_ok=True)
    spec_path.write_text(json.dumps(spec))
    peak, wall, _ = _child("job", str(spec_path))
    return peak, wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1800, help="frames rendered: the short video (30 fps)")
    parser.add_argument("--long-frames", type=int, default=9000, help="frames of the long video")
    parser.add_argument("--chunk-frames", type=int, help="frames per detection_chunk job (default: config.yaml's)")
    parser.add_argument("--keep", action="store_true", help="keep the temporary folder")
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.frames < 2 or args.long_frames < 1:
        parser.error("--frames must be at least 2 and --long-frames at least 1")
    if args.child:
        mode, *rest = args.child
        if mode == "job":
            _run_job(*rest)
        else:
            _prepare(rest[0], int(rest[1]), int(rest[2]), int(rest[3]))
        return
    began = time.perf_counter()
    root = Path(tempfile.mkdtemp(prefix="bench_memory_"))
    rows = []
    try:
        print(f"scratch: {root}; {os.cpu_count()} cores, load {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
        _, wall, _ = _child("prepare", str(root), str(args.frames), str(args.long_frames), str(args.chunk_frames or 0))
        meta = json.loads((root / "prepared.json").read_text())
        print(f"simulated {args.frames} frames and wrote the {args.frames}- and {args.long_frames}-frame pairs: "
              f"{wall:.0f} s")
        markers = str(root / "results" / "markers.h5")
        peak, wall = _job(root, "colour_models", "colour_models", "colour_models.py",
                          {"marker_annotations": [str(Path(meta["session_dir"]) / "session.yaml")]}, markers,
                          {"colour": meta["colour"]})
        rows.append(("", "colour_models (once)", "-", peak, wall))
        peak, wall = _job(root, "floor", "floor", None, {}, "", {})
        rows.append(("", "imports only (floor)", "-", peak, wall))
        peaks, labels = {}, {}
        for length in ("short", "long"):
            videos, n_frames = meta["videos"][length], meta["n_frames"][length]
            labels[length] = label = f"{n_frames / meta['fps'] / 60:.3g} min"
            chunk_paths, peaks[length] = [], []
            for index, frames in enumerate(meta["chunks"][length]):
                path = str(root / "results" / length / SESSION / "chunks" / f"detections_{index:04d}.h5")
                peak, wall = _job(root, f"{length}_chunk{index:04d}", "detection_chunk", "detection_chunk.py",
                                  {"markers": markers, "left_video": videos["left"], "right_video": videos["right"]},
                                  path, {"frames": frames, "detection": meta["detection"]})
                stop = n_frames if frames["stop"] is None else frames["stop"]
                rows.append((label, f"detection_chunk {index:04d}", f"{frames['start']}-{stop}", peak, wall))
                peaks[length].append(peak)
                chunk_paths.append(path)
            peak, wall = _job(root, f"{length}_merge", "detections", "detections.py",
                              {"chunks": chunk_paths, "left_video": videos["left"], "right_video": videos["right"]},
                              str(root / "results" / length / SESSION / "detections.h5"),
                              {"detection": meta["detection"]})
            rows.append((label, f"detections (merge {len(chunk_paths)})", str(n_frames), peak, wall))
            peaks[length].append(peak)
        videos, n_frames = meta["videos"]["long"], meta["n_frames"]["long"]
        unchunked, wall = _job(root, "long_unchunked", "detection_chunk", "detection_chunk.py",
                               {"markers": markers, "left_video": videos["left"], "right_video": videos["right"]},
                               str(root / "results" / "unchunked" / "detections.h5"),
                               {"frames": {"start": 0, "stop": None}, "detection": meta["detection"]})
        rows.append((labels["long"], "detection_chunk, unchunked", f"0-{n_frames}", unchunked, wall))
        print(f"chunk_frames={meta['chunk_frames']}; detection params from {CONFIG.relative_to(REPO)}; each job a fresh "
              f"OMP_NUM_THREADS=1 process")
        print(f"{'video':>8} {'job':<28} {'frames':>11} {'peak RSS MB':>12} {'wall s':>8}")
        for length, job, frames, peak, wall in rows:
            print(f"{length:>8} {job:<28} {frames:>11} {peak:12.1f} {wall:8.1f}")
        short, long = max(peaks["short"]), max(peaks["long"])
        verdict = "met" if long / short <= GOAL else "NOT met"
        print(f"max peak {labels['long']} / {labels['short']}: {long:.1f} / {short:.1f} MB = {long / short:.3f} "
              f"(goal <= {GOAL:.2f}: {verdict})")
        print(f"unchunked {labels['long']}: {unchunked:.1f} MB = {unchunked / short:.3f} x the {labels['short']} peak")
        print(f"total: {time.perf_counter() - began:.0f} s")
    finally:
        if args.keep:
            print(f"kept: {root}")
        else:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
