"""Epipolar matching and triangulation on a synthetic stereo microscope."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from tremor import io, stereo
from tremor.calibration import StereoRig


def microscope_rig(converging: bool = True) -> StereoRig:
    """f ~2950 px, 640x480, 22 mm baseline, axes converging at ~185 mm, small k1."""
    K_left = np.array([[2950.0, 0, 322], [0, 2950.0, 238], [0, 0, 1]])
    K_right = np.array([[2962.0, 0, 317], [0, 2962.0, 243], [0, 0, 1]])
    centre_right = np.array([22.0, 0.3, 0.0])
    toe_in = np.arctan2(22.0, 185.0) if converging else 0.0
    R = cv2.Rodrigues(np.array([0.002, toe_in, 0.001]))[0]
    return StereoRig(K_left, np.array([-0.25, 0.0, 0.0, 0.0, 0.0]), K_right,
                     np.array([-0.2, 0.0, 0.0, 0.0, 0.0]), R, -R @ centre_right, (640, 480))


def scene_points(rng, n, depth=(175.0, 195.0)) -> np.ndarray:
    """Points spread over the common field of view, mm."""
    z = rng.uniform(*depth, n)
    return np.column_stack([rng.uniform(-12, 12, n) * z / 185, rng.uniform(-9, 9, n) * z / 185, z])


def test_working_distance_is_the_convergence_depth():
    assert stereo.working_distance(microscope_rig()) == pytest.approx(185.0, abs=0.5)
    with pytest.raises(io.InputError, match="working_distance_mm"):
        stereo.working_distance(microscope_rig(converging=False))


def test_triangulation_recovers_points():
    rig = microscope_rig()
    rng = np.random.default_rng(1)
    xyz = scene_points(rng, 2000)
    left, right = rig.project(xyz, "left"), rig.project(xyz, "right")
    exact = stereo.triangulate(rig, left, right)
    assert np.abs(exact - xyz).max() < 1e-4
    noisy_left = left + rng.normal(0, 0.1, left.shape)
    noisy_right = right + rng.normal(0, 0.1, right.shape)
    linear = stereo.triangulate(rig, noisy_left, noisy_right)
    refined = stereo.triangulate(rig, noisy_left, noisy_right, refine=True)
    error_linear = np.linalg.norm(linear - xyz, axis=1)
    error_refined = np.linalg.norm(refined - xyz, axis=1)
    # Depth resolution at 185 mm with 22 mm baseline: ~0.07 mm per 0.1 px of noise.
    assert np.median(error_linear) < 0.06
    # Refinement minimises the reprojection error, but on this geometry gains nothing in 3D.
    reproj_linear = stereo.reprojection_error(rig, linear, noisy_left, noisy_right)
    reproj_refined = stereo.reprojection_error(rig, refined, noisy_left, noisy_right)
    assert np.mean(reproj_refined) <= np.mean(reproj_linear) + 1e-6
    assert abs(np.median(error_refined) - np.median(error_linear)) < 0.002
    print(f"median 3D error: linear {np.median(error_linear):.4f} mm, refined {np.median(error_refined):.4f} mm")


def test_triangulate_and_reprojection_handle_nan_and_empty():
    rig = microscope_rig()
    assert stereo.triangulate(rig, np.zeros((0, 2)), np.zeros((0, 2))).shape == (0, 3)
    assert stereo.match_epipolar(rig, np.zeros((0, 2)), np.zeros((3, 2))).shape == (0, 2)
    xyz = np.array([[0.0, 0.0, 185.0], [1.0, 1.0, 180.0]])
    left, right = rig.project(xyz, "left"), rig.project(xyz, "right")
    left[1] = np.nan
    points = stereo.triangulate(rig, left, right)
    assert np.isnan(points[1]).all() and np.allclose(points[0], xyz[0], atol=1e-4)
    error = stereo.reprojection_error(rig, points, left, right)
    assert error[0] < 1e-3 and np.isnan(error[1])


def test_matching_is_one_to_one_and_rejects_spurious():
    rig = microscope_rig()
    rng = np.random.default_rng(2)
    n_frames, per_frame = 300, 5
    truth = scene_points(rng, n_frames * per_frame)
    frame = np.repeat(np.arange(n_frames), per_frame)
    sides = {}
    for side in ("left", "right"):
        px = rig.project(truth, side) + rng.normal(0, 0.1, (len(truth), 2))
        keep = rng.random(len(truth)) > 0.1
        spurious_frame = rng.integers(0, n_frames, 2 * n_frames)
        spurious = rng.uniform([0, 0], [640, 480], (len(spurious_frame), 2))
        xy = np.concatenate([px[keep], spurious])
        f = np.concatenate([frame[keep], spurious_frame])
        identity = np.concatenate([np.flatnonzero(keep), np.full(len(spurious_frame), -1)])
        order = rng.permutation(len(xy))
        sides[side] = (xy[order], f[order], identity[order])
    (lxy, lf, lid), (rxy, rf, rid) = sides["left"], sides["right"]
    pairs = stereo.match_epipolar(rig, lxy, rxy, left_frame=lf, right_frame=rf)
    assert len(np.unique(pairs[:, 0])) == len(pairs) and len(np.unique(pairs[:, 1])) == len(pairs)
    assert (lf[pairs[:, 0]] == rf[pairs[:, 1]]).all()
    correct = (lid[pairs[:, 0]] == rid[pairs[:, 1]]) & (lid[pairs[:, 0]] >= 0)
    possible = len(np.intersect1d(lid[lid >= 0], rid[rid >= 0]))
    assert correct.sum() / possible > 0.97  # recall
    assert correct.mean() > 0.97  # precision: spurious blobs rarely pass both gates
    # Without the epipolar gate the same spurious blobs would pair freely.
    loose = stereo.match_epipolar(rig, lxy, rxy, left_frame=lf, right_frame=rf, max_epipolar_px=200.0)
    assert (lid[loose[:, 0]] != rid[loose[:, 1]]).sum() > 10 * (~correct).sum()


def test_disparity_gate_rejects_implausible_depth():
    rig = microscope_rig()
    low, high = stereo.disparity_range(rig)
    near, far = np.array([[0.0, 0.0, 60.0]]), np.array([[0.0, 0.0, 185.0]])
    for xyz, expected in ((near, 0), (far, 1)):
        left, right = rig.project(xyz, "left"), rig.project(xyz, "right")
        assert len(stereo.match_epipolar(rig, left, right)) == expected
    # A rig without convergence needs the working distance given.
    parallel = microscope_rig(converging=False)
    xyz = np.array([[0.0, 0.0, 185.0]])
    pairs = stereo.match_epipolar(parallel, parallel.project(xyz, "left"), parallel.project(xyz, "right"),
                                  working_distance_mm=185.0)
    assert len(pairs) == 1
    assert low < 0 < high
