"""Calibration time for 20 simulated pairs at 640x480 and 1200x900.

Views come from :func:`tremor.render.render_calibration_views` (the same
scene at both sizes, 20 board views), so the two sizes see the same boards.
Run: python benchmarks/bench_calibration.py
"""
import tempfile
import time
from pathlib import Path

import numpy as np

from tremor import board, calibration, render
from tremor.scene import scene_for


def main() -> None:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in ((640, 480), (1200, 900)):
            scene = scene_for("manual", 0, image_size=size, n_calibration_views=20)
            folder = Path(tmp) / f"{size[0]}x{size[1]}"
            truth = render.render_calibration_views(folder, scene)["rig"]
            start = time.perf_counter()
            detections = board.detect_pairs(board.pairs_in_folder(folder), scene.inner_corners)
            detected = time.perf_counter()
            rig, report = calibration.calibrate_detections(detections, scene.square_mm, source=str(folder))
            done = time.perf_counter()
            f_error = np.abs(np.diag(rig.K_left)[:2] / np.diag(truth.K_left)[:2] - 1).max() * 100
            rows.append((size, detected - start, done - detected, done - start, len(report["pairs_used"]),
                         report["rms_px"], f_error))
    print(f"{'size':>10} {'detect_s':>9} {'calib_s':>8} {'total_s':>8} {'pairs':>6} {'rms_px':>7} {'f_err_%':>8}")
    for size, t_detect, t_calib, total, pairs, rms, f_error in rows:
        print(f"{size[0]}x{size[1]:<6} {t_detect:9.2f} {t_calib:8.2f} {total:8.2f} {pairs:6d} {rms:7.3f} {f_error:8.3f}")
    print(f"ratio 1200x900 / 640x480 total time: {rows[1][3] / rows[0][3]:.2f}")


if __name__ == "__main__":
    main()
