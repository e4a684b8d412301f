"""Bundle adjustment time for 300, 900 and 2700 frames (target: 2700/900 <= 3.5).

Run: /work/venv/bin/python benchmarks/bench_bundle.py
"""
from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_bundle import background_scene  # noqa: E402
from tremor import bundle  # noqa: E402


def main() -> None:
    times = {}
    for n_frames in (300, 900, 2700):
        data = background_scene(n_frames, seed=1)
        T_initial, _ = bundle.initial_transforms(data["background"])
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            bundle.bundle_adjust(data["rig"], data["background"], data["px_left"], data["px_right"],
                                 data["observed_left"], data["observed_right"], T_initial)
        times[n_frames] = time.perf_counter() - start
        print(f"{n_frames:5d} frames: {times[n_frames]:.2f} s")
    print(f"2700/900 ratio: {times[2700] / times[900]:.2f} (target <= 3.5)")


if __name__ == "__main__":
    main()
