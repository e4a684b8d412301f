"""Microscope motion compensation against a synthetic microscope with known motion."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tremor import bundle, io
from tremor.calibration import StereoRig

WORKING_POINT = np.array([5.0, 0.0, 185.0])


def microscope_rig() -> StereoRig:
    """f 2950 px at 640x480, baseline 22 mm, converging on the working point, small k1."""
    K = np.array([[2950.0, 0.0, 320.0], [0.0, 2950.0, 240.0], [0.0, 0.0, 1.0]])
    centre = np.array([22.0, 0.0, 0.0])
    toward = WORKING_POINT - centre
    R = Rotation.from_rotvec([0.0, np.arctan2(-toward[0], toward[2]), 0.0]).as_matrix()
    return StereoRig(K, np.array([0.05, 0.0, 0.0, 0.0, 0.0]), K.copy(), np.array([0.04, 0.0, 0.0, 0.0, 0.0]),
                     R, -R @ centre, (640, 480))


def holder_markers() -> np.ndarray:
    """15 non-coplanar background markers shaped like the lab's holder, frame 0 coordinates, mm.

    Two long sides of six markers 5.51 mm apart (one side on a 2 mm wall),
    one marker in the middle of each 7.9 mm short side, one on a raised post.
    """
    u = (np.arange(6) - 2.5) * 5.51
    ring = np.concatenate([
        np.stack([u, np.full(6, -3.955), np.zeros(6)], 1),
        np.stack([u, np.full(6, 3.955), np.full(6, 2.0)], 1),
        [[-13.775, 0.0, 1.0], [13.775, 0.0, 1.0], [2.0, 0.0, 3.0]],
    ])
    tilt = Rotation.from_euler("xy", [20.0, -10.0], degrees=True).as_matrix()
    return ring @ tilt.T + WORKING_POINT + [0.0, 0.0, 5.0]


def microscope_motion(n_frames: int, seed: int) -> np.ndarray:
    """True ``T_to_first`` (n, 4, 4): slow drift plus a few damped bumps."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / 30.0
    rotvec = np.outer(t / t[-1] if n_frames > 1 else t, rng.normal(0, 0.004, 3))
    translation = np.outer(t / max(t[-1], 1e-9), rng.normal(0, 0.6, 3))
    for start in rng.choice(n_frames, size=3, replace=False):
        age = np.clip(t - t[start], 0, None) * (t >= t[start])
        ring = np.exp(-age * 3.0) * np.sin(2 * np.pi * 6.0 * age)
        rotvec += np.outer(ring, rng.normal(0, 0.002, 3))
        translation += np.outer(ring, rng.normal(0, 0.15, 3))
    rotvec -= rotvec[0]
    translation -= translation[0]
    T = np.tile(np.eye(4), (n_frames, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    # Rotate about the working area so that the scene stays in view.
    T[:, :3, 3] = translation + WORKING_POINT - np.einsum("kij,j->ki", T[:, :3, :3], WORKING_POINT)
    return T


def triangulate(rig: StereoRig, px_left: np.ndarray, px_right: np.ndarray) -> np.ndarray:
    """(k, 2) distorted pixel pairs -> (k, 3) left-camera points, mm."""
    left = rig.undistort(px_left, "left").T
    right = rig.undistort(px_right, "right").T
    homogeneous = cv2.triangulatePoints(rig.P_left, rig.P_right, left, right)
    return (homogeneous[:3] / homogeneous[3]).T


def background_scene(n_frames: int = 300, *, seed: int = 1, T_true: np.ndarray | None = None,
                     markers_first: np.ndarray | None = None, noise_px: float = 0.1) -> dict:
    """Observed background: ``noise_px`` noise, occlusions, wrong blobs, frames with only two markers."""
    rng = np.random.default_rng(seed)
    rig = microscope_rig()
    T_true = microscope_motion(n_frames, seed) if T_true is None else T_true
    markers_first = holder_markers() if markers_first is None else markers_first
    n_markers = len(markers_first)
    inverse = np.linalg.inv(T_true)
    camera = bundle.apply_per_frame(inverse, np.broadcast_to(markers_first, (n_frames,) + markers_first.shape))
    px_true = {side: rig.project(camera.reshape(-1, 3), side).reshape(n_frames, n_markers, 2) for side in ("left", "right")}
    px, observed = {}, {}
    for side in ("left", "right"):
        observed[side] = rng.random((n_frames, n_markers)) > 0.1
        noise = np.where(observed[side][..., None], noise_px, 4 * noise_px)  # template predictions are coarser
        px[side] = px_true[side] + rng.normal(size=px_true[side].shape) * noise
        wrong = observed[side] & (rng.random((n_frames, n_markers)) < 0.01)
        px[side][wrong] += rng.uniform(5, 20, (wrong.sum(), 2)) * rng.choice([-1, 1], (wrong.sum(), 2))
    for side in ("left", "right"):
        width, height = rig.image_size
        inside = (px_true[side] >= 0).all(2) & (px_true[side] < [width, height]).all(2)
        observed[side] &= inside
    in_view = (px_true["left"] >= 0).all(2) & (px_true["left"] < rig.image_size).all(2) \
        & (px_true["right"] >= 0).all(2) & (px_true["right"] < rig.image_size).all(2)
    sparse = np.arange(150, 153) if n_frames > 200 else np.arange(0)
    for side in ("left", "right"):
        observed[side][sparse] = False
        observed[side][sparse, :2] = True
    background = triangulate(rig, px["left"].reshape(-1, 2), px["right"].reshape(-1, 2)).reshape(n_frames, n_markers, 3)
    background[sparse, 2:] = np.nan
    background[rng.random((n_frames, n_markers)) < 0.03] = np.nan
    background[~in_view] = np.nan
    return dict(rig=rig, T_true=T_true, markers_first=markers_first, camera=camera, background=background,
                px_left=px["left"], px_right=px["right"], observed_left=observed["left"],
                observed_right=observed["right"], sparse_frames=sparse)


def transform_errors(T_est: np.ndarray, T_true: np.ndarray, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame error at ``point`` (mm, in frame i's coordinates mapped to frame 0) and rotation error (deg)."""
    points = np.tile(point, (len(T_est), 1))
    position = np.linalg.norm(bundle.apply_per_frame(T_est, points) - bundle.apply_per_frame(T_true, points), axis=-1)
    relative = np.einsum("kji,kjl->kil", T_true[:, :3, :3], T_est[:, :3, :3])
    angle = np.degrees(Rotation.from_matrix(relative).magnitude())
    return position, angle


@pytest.fixture(scope="module")
def scene():
    data = background_scene(300)
    with pytest.warns(UserWarning, match="fewer than 3 background markers"):
        data["result"] = bundle.compensate(data["rig"], data["background"], data["px_left"], data["px_right"],
                                           data["observed_left"], data["observed_right"], session="synthetic")
    return data


def _working_area_errors(scene, T):
    return bundle.transform_error(T, scene["T_true"], scene["markers_first"].mean(0))


def _without_frame0_noise(scene, T, good):
    """``T`` with the constant rigid offset common to all frames removed.

    Frame 0's own measurement noise places the whole session's coordinates
    slightly off the true camera 0 by one rigid transform; no method can
    remove it and it does not change the tremor, so frame-to-frame accuracy
    is judged without it.
    """
    offset = np.einsum("kij,kjl->kil", T[good], np.linalg.inv(scene["T_true"][good]))
    common = np.eye(4)
    common[:3, :3] = Rotation.from_matrix(offset[:, :3, :3]).mean().as_matrix()
    common[:3, 3] = offset[:, :3, 3].mean(0)
    return np.linalg.inv(common) @ T


def _stabilised_residual(scene, T):
    stabilised = bundle.apply_per_frame(T, scene["camera"])
    return np.sqrt(np.mean(np.sum((stabilised - scene["markers_first"]) ** 2, axis=2), axis=1))


def test_bundle_adjustment_recovers_the_microscope_motion(scene):
    result = scene["result"]
    good = ~result["interpolated"]
    position, angle = _working_area_errors(scene, result["T_to_first"])
    position0, angle0 = _working_area_errors(scene, result["T_initial"])
    residual = _stabilised_residual(scene, result["T_to_first"])
    residual0 = _stabilised_residual(scene, result["T_initial"])
    print(f"\nworking-area error median: bundle {np.median(position[good]):.4f} mm, initial {np.median(position0[good]):.4f} mm")
    print(f"rotation error median: bundle {np.median(angle[good]):.4f} deg, initial {np.median(angle0[good]):.4f} deg")
    print(f"stabilised residual median: bundle {np.median(residual[good]):.4f} mm, initial {np.median(residual0[good]):.4f} mm")
    print(f"reprojection rms median {np.nanmedian(result['reprojection_rms_px']):.3f} px")
    aligned_position, aligned_angle = _working_area_errors(scene, _without_frame0_noise(scene, result["T_to_first"], good))
    aligned_position0, aligned_angle0 = _working_area_errors(scene, _without_frame0_noise(scene, result["T_initial"], good))
    print(f"without frame 0's own noise: working-area error median bundle {np.median(aligned_position[good]):.4f} mm "
          f"(initial {np.median(aligned_position0[good]):.4f}), rotation error median bundle "
          f"{np.median(aligned_angle[good]):.4f} deg (initial {np.median(aligned_angle0[good]):.4f})")
    assert np.allclose(result["T_to_first"][0], np.eye(4))
    assert np.median(position[good]) <= 0.03
    assert np.median(aligned_angle[good]) <= 0.05
    assert np.median(angle[good]) < np.median(angle0[good])
    assert np.median(residual[good]) <= 0.03
    assert np.median(position[good]) < np.median(position0[good])
    assert np.median(residual[good]) < np.median(residual0[good])
    structure_error = np.linalg.norm(result["structure"] - scene["markers_first"], axis=1)
    assert np.median(structure_error) <= 0.03


def test_a_coarser_rig_keeps_its_observations():
    # A pixel of scatter, as on the lab's worn calibration prints: the loss scale and the outlier limit follow it.
    data = background_scene(120, seed=3, noise_px=1.0)
    result = bundle.compensate(data["rig"], data["background"], data["px_left"], data["px_right"],
                               data["observed_left"], data["observed_right"])
    position, _ = _working_area_errors(data, result["T_to_first"])
    position0, _ = _working_area_errors(data, result["T_initial"])
    print(f"\n1 px noise: working-area error median bundle {np.median(position):.4f} mm, initial "
          f"{np.median(position0):.4f} mm, reprojection rms median {np.nanmedian(result['reprojection_rms_px']):.2f} px")
    assert not result["interpolated"].any()
    assert np.median(position) < np.median(position0)


def test_sparse_frames_are_flagged_and_interpolated(scene):
    result = scene["result"]
    assert result["interpolated"][scene["sparse_frames"]].all()
    assert result["interpolated"].sum() == len(scene["sparse_frames"])
    assert not scene["result"]["initial_ok"][scene["sparse_frames"]].any()
    position, _ = _working_area_errors(scene, result["T_to_first"])
    assert position[scene["sparse_frames"]].max() < 0.2
    assert np.isfinite(result["residual_mm"]).all()


def test_result_does_not_depend_on_the_batch_size(scene):
    frames = slice(0, 140)
    args = [scene[k][frames] for k in ("background", "px_left", "px_right", "observed_left", "observed_right")]
    T_initial = scene["result"]["T_initial"][frames]
    results = [bundle.bundle_adjust(scene["rig"], *args, T_initial, window=window, structure_frames=40)
               for window in (140, 33)]
    centre = np.tile(scene["markers_first"].mean(0), (140, 1))
    shift = np.linalg.norm(bundle.apply_per_frame(results[0]["T_to_first"], centre)
                           - bundle.apply_per_frame(results[1]["T_to_first"], centre), axis=1)
    print(f"\nbatch-size difference max {shift.max():.2e} mm")
    assert shift.max() < 1e-6


def test_known_background_displacements_are_measured():
    """The original's check: the holder moved along a grid by known distances, microscope still."""
    steps = np.array([0.0, 6.3, 12.6, 18.9, 25.2])
    per_step = 12
    n_frames = per_step * len(steps)
    direction = np.array([0.3, 1.0, 0.0]) / np.linalg.norm([0.3, 1.0, 0.0])
    markers_first = holder_markers() - direction * 12.6
    # Moving the object by d is, for the cameras, the microscope moving by -d.
    T_true = np.tile(np.eye(4), (n_frames, 1, 1))
    T_true[:, :3, 3] = -np.repeat(steps, per_step)[:, None] * direction
    data = background_scene(n_frames, seed=5, T_true=T_true, markers_first=markers_first)
    keep = np.ones(n_frames, dtype=bool)
    keep[data["sparse_frames"][data["sparse_frames"] < n_frames]] = False
    result = bundle.compensate(data["rig"], data["background"], data["px_left"], data["px_right"],
                               data["observed_left"], data["observed_right"])
    stabilised = bundle.apply_per_frame(result["T_to_first"], data["background"])
    movement = np.linalg.norm(np.nanmean(stabilised - data["background"], axis=1), axis=1)
    for k, true in enumerate(steps[1:], start=1):
        frames = slice(k * per_step, (k + 1) * per_step)
        tracked = np.median(movement[frames])
        print(f"true {true:.1f} mm tracked {tracked:.4f} mm error {abs(tracked - true):.4f} mm")
        assert abs(tracked - true) <= 0.05


def test_initial_transforms_are_direct_rigid_fits():
    rng = np.random.default_rng(3)
    markers = holder_markers()
    T_true = microscope_motion(20, 3)
    background = bundle.apply_per_frame(np.linalg.inv(T_true), np.tile(markers, (20, 1, 1)))
    background[5, 3] += 2.0  # an outlier marker
    background[7, :] = np.nan
    background[7, :2] = markers[:2]
    T, ok = bundle.initial_transforms(background + rng.normal(0, 1e-4, background.shape))
    assert ok.sum() == 19 and not ok[7]
    position, angle = transform_errors(T[ok], T_true[ok], markers.mean(0))
    assert position.max() < 1e-3 and angle.max() < 1e-3


def test_background_failing_everywhere_names_the_session():
    background = np.full((5, 15, 3), np.nan)
    background[0] = holder_markers()
    background[1:, :2] = holder_markers()[:2]
    with pytest.raises(io.InputError, match="session S7.*failed in every frame"):
        bundle.initial_transforms(background, session="S7")
    with pytest.raises(io.InputError, match="frame 0"):
        bundle.initial_transforms(np.full((5, 15, 3), np.nan), session="S7")


def test_write_transforms(tmp_path, scene):
    path = bundle.write_transforms(tmp_path / "transforms.h5", scene["result"], session="synthetic",
                                   params={"window": 80})
    data, attrs = io.read_h5(path)
    assert data["T"].shape == (300, 4, 4) and data["residual_mm"].shape == (300,)
    assert data["interpolated"].dtype == bool and attrs["session"] == "synthetic"
    assert attrs["params"] == {"window": 80}
