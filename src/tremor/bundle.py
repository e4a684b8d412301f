"""Microscope motion compensation from the stationary background markers.

The background markers sit on one rigid object, so each frame's apparent
marker motion is the microscope's. ``T_to_first[i]`` takes frame i's
left-camera coordinates into frame 0's (see docs/architecture.md).

Two stages:

1. :func:`initial_transforms` - per frame, a robust Kabsch fit of the frame's
   triangulated markers onto frame 0's.
2. :func:`bundle_adjust` - the markers' shared 3D structure in frame 0's
   coordinates is estimated once (a joint bundle adjustment over frame 0 and
   a bounded, evenly spread set of frames), then every
   frame's transform by minimising the robust reprojection error, in pixels,
   of the observed markers in both cameras with that structure held fixed.
   With the structure fixed the frames are independent (no temporal prior,
   which would bias the tremor band), so every frame is anchored to frame
   0's coordinates through the shared structure and the cost grows linearly
   with the number of frames.
"""
from __future__ import annotations

import os
import warnings
from typing import Any, Mapping

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.spatial.transform import Rotation, Slerp

from tremor import io
from tremor.calibration import StereoRig
from tremor.rigid import fit_rigid_robust


def _session_prefix(session: str) -> str:
    return f"session {session}: " if session else ""


def _nanmedian(points: np.ndarray) -> np.ndarray:
    """Median over axis 0, NaN (without numpy's warning) where a marker is never seen."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(points, axis=0)


def apply_per_frame(transforms: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply each frame's (4, 4) transform to that frame's points.

    Parameters
    ----------
    transforms : (n, 4, 4) ndarray
    points : (n, m, 3) or (n, 3) ndarray

    Returns
    -------
    ndarray, same shape as ``points``
    """
    points = np.asarray(points, dtype=float)
    rotated = np.einsum("nij,n...j->n...i", transforms[:, :3, :3], points)
    return rotated + transforms[:, :3, 3].reshape((len(transforms),) + (1,) * (points.ndim - 2) + (3,))


def interpolate_transforms(transforms: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Fill the transforms of flagged frames from their neighbours.

    Rotations are interpolated by Slerp and translations linearly between the
    nearest good frames; before the first and after the last good frame the
    nearest good transform is held.

    Parameters
    ----------
    transforms : (n, 4, 4) ndarray
        Transforms; the values of frames with ``ok`` False are ignored.
    ok : (n,) bool ndarray
        Frames whose transform is trusted (at least one).

    Returns
    -------
    (n, 4, 4) ndarray
    """
    transforms = np.array(transforms, dtype=float)
    ok = np.asarray(ok, dtype=bool)
    good = np.flatnonzero(ok)
    if good.size == 0:
        raise ValueError("no trusted transform to interpolate from")
    frames = np.arange(len(transforms))
    clipped = np.clip(frames, good[0], good[-1])
    if good.size == 1:
        rotations = np.repeat(transforms[good[0]][None, :3, :3], len(frames), axis=0)
    else:
        rotations = Slerp(good, Rotation.from_matrix(transforms[good, :3, :3]))(clipped).as_matrix()
    out = np.tile(np.eye(4), (len(frames), 1, 1))
    out[:, :3, :3] = rotations
    for axis in range(3):
        out[:, axis, 3] = np.interp(clipped, good, transforms[good, axis, 3])
    out[ok] = transforms[ok]
    return out


def initial_transforms(
    background: np.ndarray,
    *,
    inlier_mm: float = 0.3,
    min_markers: int = 3,
    session: str = "",
) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame rigid transforms of the background markers onto frame 0's.

    Each frame is fitted directly to the reference (never composed with
    another frame's transform), with outlier markers rejected. Markers
    missing in frame 0 are added to the reference from a first pass (their
    median position over the fitted frames), so that frames sharing few
    markers with frame 0 still fit.

    Parameters
    ----------
    background : (n_frames, m, 3) ndarray
        Background markers per frame, mm, left-camera coordinates; NaN where
        not recovered.
    inlier_mm : float
        Residual below which a marker is always an inlier, mm.
    min_markers : int
        Inlier markers a frame needs for its own fit.
    session : str
        Session id, for messages.

    Returns
    -------
    T_to_first : (n_frames, 4, 4) ndarray
        ``T_to_first[0]`` is the identity; frames that could not be fitted are
        interpolated from their neighbours.
    ok : (n_frames,) bool ndarray
        True where the frame had its own fit.

    Raises
    ------
    io.InputError
        When the array has the wrong shape, frame 0 has fewer than
        ``min_markers`` markers, or no other frame can be fitted.
    """
    background = np.asarray(background, dtype=float)
    prefix = _session_prefix(session)
    if background.ndim != 3 or background.shape[2] != 3 or len(background) == 0:
        raise io.InputError(f"{prefix}background must have shape (n_frames, m, 3), got {background.shape}")
    n_frames = len(background)
    reference = background[0].copy()
    if np.isfinite(reference).all(1).sum() < min_markers:
        raise io.InputError(
            f"{prefix}frame 0 has {np.isfinite(reference).all(1).sum()} background markers; at least "
            f"{min_markers} are needed because frame 0 defines the session's coordinates"
        )
    transforms = np.full((n_frames, 4, 4), np.nan)
    ok = np.zeros(n_frames, dtype=bool)
    for _ in range(2):
        for i in range(n_frames):
            transform, inliers = fit_rigid_robust(background[i], reference, inlier_mm=inlier_mm)
            transforms[i] = transform
            ok[i] = np.isfinite(transform).all() and inliers.sum() >= min_markers
        missing = ~np.isfinite(reference).all(1)
        if not missing.any() or not ok.any():
            break
        stabilised = _nanmedian(apply_per_frame(transforms[ok], background[ok]))
        refill = missing & np.isfinite(stabilised).all(1)
        if not refill.any():
            break
        reference[refill] = stabilised[refill]
    transforms[0] = np.eye(4)
    ok[0] = True
    if n_frames > 1 and ok[1:].sum() == 0:
        raise io.InputError(
            f"{prefix}the background fit failed in every frame: no frame shares {min_markers} consistent "
            "background markers with frame 0 (check the background detection and template fit)"
        )
    return interpolate_transforms(transforms, ok), ok


def _poses_to_camera(params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k, 6) [rotvec, t] world-to-camera poses -> rotations (k,3,3), translations (k,3)."""
    params = params.reshape(-1, 6)
    return Rotation.from_rotvec(params[:, :3]).as_matrix(), params[:, 3:]


def _camera_params(T_to_first: np.ndarray) -> np.ndarray:
    """(k, 4, 4) camera-to-world transforms -> (k, 6) world-to-camera [rotvec, t]."""
    rotation_t = np.transpose(T_to_first[:, :3, :3], (0, 2, 1))
    translation = -np.einsum("kij,kj->ki", rotation_t, T_to_first[:, :3, 3])
    return np.hstack([Rotation.from_matrix(rotation_t).as_rotvec(), translation])


def _to_first(params: np.ndarray) -> np.ndarray:
    """(k, 6) world-to-camera poses -> (k, 4, 4) ``T_to_first``."""
    rotation, translation = _poses_to_camera(params)
    out = np.tile(np.eye(4), (len(rotation), 1, 1))
    out[:, :3, :3] = np.transpose(rotation, (0, 2, 1))
    out[:, :3, 3] = -np.einsum("kji,kj->ki", rotation, translation)
    return out


class _Observations:
    """Observed background pixels, flattened: one row per (frame, marker, camera).

    The pixels are undistorted once, so that the projection is a pinhole
    ``M @ x + p`` with an analytic Jacobian; the distortion is small, so the
    pixel noise stays isotropic.
    """

    def __init__(self, rig, px_left, px_right, observed_left, observed_right, usable_markers):
        parts = []
        for camera, (side, px, observed) in enumerate(
                (("left", px_left, observed_left), ("right", px_right, observed_right))):
            valid = observed & np.isfinite(px).all(2) & usable_markers[None, :]
            frame, marker = np.nonzero(valid)
            parts.append((frame, marker, np.full(len(frame), camera), rig.undistort(px[frame, marker], side)))
        self.frame, self.marker, self.camera, self.px = (np.concatenate(a) for a in zip(*parts))
        (M_left, p_left), (M_right, p_right) = (rig.K_left, np.zeros(3)), (rig.K_right @ rig.R, rig.K_right @ rig.T)
        self.M = np.stack([M_left, M_right])
        self.p = np.stack([p_left, p_right])

    def subset(self, keep: np.ndarray, frame: np.ndarray | None = None) -> "_Observations":
        """The rows ``keep``, optionally with their frames renumbered to ``frame``."""
        out = object.__new__(_Observations)
        out.frame = self.frame[keep] if frame is None else frame
        out.marker, out.camera, out.px = self.marker[keep], self.camera[keep], self.px[keep]
        out.M, out.p = self.M, self.p
        return out

    def project(self, rotation: np.ndarray, translation: np.ndarray, structure: np.ndarray):
        """Residuals (k, 2) observed - projected, and the camera points (k, 3) and homogeneous pixels (k, 3)."""
        camera_points = np.einsum("kij,kj->ki", rotation[self.frame], structure[self.marker]) + translation[self.frame]
        h = np.einsum("kij,kj->ki", self.M[self.camera], camera_points) + self.p[self.camera]
        return self.px - h[:, :2] / h[:, 2:3], camera_points, h


# The loss scale and the outlier limit follow the observations' own scatter (robust sigma of the residuals'
# components) where it exceeds the configured ones: the scale at the noise, the limit far outside it.
NOISE_TO_SCALE = 1.0
NOISE_TO_OUTLIER = 6.0


def _robust_weights(residuals: np.ndarray, loss: str, f_scale_px: float) -> np.ndarray:
    """IRLS weights rho'(z), z = (|r| / f_scale)^2, of least_squares' named losses."""
    z = np.sum(residuals ** 2, axis=1) / f_scale_px ** 2
    if loss == "linear":
        return np.ones_like(z)
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z)
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    raise ValueError(f"loss must be one of linear, soft_l1, huber, cauchy, not {loss!r}")


def _resect(observations, params0, structure, *, loss, f_scale_px, outlier_px, iterations=15, fixed=()):
    """Every frame's pose with the structure fixed: batched robust Gauss-Newton.

    With the structure fixed the frames are independent, so all of them are
    solved at once: one (6, 6) normal-equation system per frame, built with
    ``bincount`` and solved by one batched ``np.linalg.solve``. Hand-written
    because ``least_squares`` over thousands of decoupled 6-parameter blocks
    costs far more than the blocks themselves. Two passes: the second without
    the observations the first left beyond ``outlier_px`` (wrong blobs).

    Returns the (n, 6) poses and the (k,) bool observations kept.
    """
    n = len(params0)
    rotation, translation = _poses_to_camera(params0)
    keep = np.ones(len(observations.frame), dtype=bool)
    free = np.ones(n, dtype=bool)
    free[list(fixed)] = False
    for _ in range(2):
        obs = observations.subset(keep)
        # Three markers (in either camera) fix a pose; fewer leave it to interpolation.
        pairs = np.unique(obs.frame * (int(obs.marker.max(initial=0)) + 1) + obs.marker)
        solvable = free & (np.bincount(pairs // (int(obs.marker.max(initial=0)) + 1), minlength=n) >= 3)
        for _ in range(iterations):
            residual, y, h = obs.project(rotation, translation, structure)
            M = obs.M[obs.camera]
            d_uv = (M[:, :2, :] - (h[:, :2] / h[:, 2:3])[:, :, None] * M[:, 2:3, :]) / h[:, 2, None, None]
            # Left-multiplied update exp(w) (R x + t) + dt: d(y)/dw = -[y]x.
            J = np.concatenate([np.cross(y[:, None, :], d_uv), d_uv], axis=2)
            w = _robust_weights(residual, loss, f_scale_px)
            H_obs = np.einsum("kai,kaj->kij", J * w[:, None, None], J).reshape(len(w), 36)
            g_obs = np.einsum("kai,ka->ki", J * w[:, None, None], residual)
            H = np.stack([np.bincount(obs.frame, H_obs[:, c], minlength=n) for c in range(36)], 1).reshape(n, 6, 6)
            g = np.stack([np.bincount(obs.frame, g_obs[:, c], minlength=n) for c in range(6)], 1)
            step = np.zeros((n, 6))
            if not solvable.any():
                break
            # Jacobi scaling: rotations and translations differ by ~f in the Jacobian.
            scale = 1.0 / np.sqrt(np.maximum(np.einsum("kii->ki", H[solvable]), 1e-300))
            scaled = H[solvable] * scale[:, :, None] * scale[:, None, :] + 1e-12 * np.eye(6)
            step[solvable] = scale * np.linalg.solve(scaled, (g[solvable] * scale)[:, :, None])[:, :, 0]
            turn = Rotation.from_rotvec(step[:, :3]).as_matrix()
            rotation = turn @ rotation
            translation = np.einsum("kij,kj->ki", turn, translation) + step[:, 3:]
            # Gauss-Newton converges quadratically: steps this small are far below the noise.
            if np.abs(step[:, :3]).max() < 1e-9 and np.abs(step[:, 3:]).max() < 1e-7:
                break
        residual, _, _ = observations.project(rotation, translation, structure)
        keep = np.linalg.norm(residual, axis=1) <= outlier_px
    params = np.hstack([Rotation.from_matrix(rotation).as_rotvec(), translation])
    params[~free] = params0[~free]
    return params, keep


def _sparsity(frame_free_index: np.ndarray, frame: np.ndarray, marker: np.ndarray, n_frames_free: int,
              n_structure: int) -> coo_matrix:
    """Jacobian sparsity: each residual depends on its frame's 6 pose and its marker's 3 structure columns."""
    rows = np.arange(2 * len(frame)).reshape(-1, 2)
    free = frame_free_index[frame]
    has_pose = free >= 0
    pose_cols = 6 * free[has_pose, None] + np.arange(6)
    structure_cols = 6 * n_frames_free + 3 * marker[:, None] + np.arange(3)
    r = np.concatenate([np.repeat(rows[has_pose], 6, axis=1).ravel(), np.repeat(rows, 3, axis=1).ravel()])
    c = np.concatenate([np.tile(pose_cols, 2).ravel(), np.tile(structure_cols, 2).ravel()])
    return coo_matrix((np.ones(len(r), dtype=int), (r, c)), shape=(2 * len(frame), 6 * n_frames_free + 3 * n_structure))


def _estimate_structure(observations, frames, initial_params, structure0, *, loss, f_scale_px, max_nfev,
                        outlier_px):
    """Joint bundle adjustment of the structure and the poses of ``frames`` (frame 0 held at identity).

    Solved twice: the second time without the observations the first left
    beyond the outlier limit (wrong blobs), whose pull the robust loss only
    bounds. The loss scale and the outlier limit are ``f_scale_px`` and
    ``outlier_px``, or more where the first solve's residuals scatter more
    (:data:`NOISE_TO_SCALE`, :data:`NOISE_TO_OUTLIER`): a rig calibrated to a
    pixel, as on worn real prints, must not lose its observations to limits
    set for a sharper one.

    Returns the (m, 3) structure and the (f_scale, outlier) limits, px, that
    the second solve used.
    """
    lookup = np.full(int(observations.frame.max()) + 1, -1)
    frames = frames[frames < len(lookup)]
    lookup[frames] = np.arange(len(frames))
    keep = lookup[observations.frame] >= 0
    selected = observations.subset(keep, lookup[observations.frame[keep]])
    free = frames != 0
    free_index = np.where(free, np.cumsum(free) - 1, -1)
    n_free = int(free.sum())
    fixed_params = initial_params[: len(frames)].copy()

    def residuals(x, obs):
        params = fixed_params.copy()
        params[free] = x[: 6 * n_free].reshape(-1, 6)
        rotation, translation = _poses_to_camera(params)
        return obs.project(rotation, translation, x[6 * n_free:].reshape(-1, 3))[0].ravel()

    x = np.concatenate([fixed_params[free].ravel(), structure0.ravel()])
    for _ in range(2):
        solution = least_squares(
            residuals, x, args=(selected,), loss=loss, f_scale=f_scale_px, x_scale="jac", method="trf",
            tr_solver="lsmr", max_nfev=max_nfev,
            jac_sparsity=_sparsity(free_index, selected.frame, selected.marker, n_free, len(structure0)),
        )
        x = solution.x
        noise_px = 1.4826 * float(np.median(np.abs(solution.fun))) if len(solution.fun) else 0.0
        f_scale_px = max(f_scale_px, NOISE_TO_SCALE * noise_px)
        outlier_px = max(outlier_px, NOISE_TO_OUTLIER * noise_px)
        inlier = np.linalg.norm(solution.fun.reshape(-1, 2), axis=1) <= outlier_px
        selected = selected.subset(inlier)
    return x[6 * n_free:].reshape(-1, 3), (f_scale_px, outlier_px)


def bundle_adjust(
    rig: StereoRig,
    background: np.ndarray,
    px_left: np.ndarray,
    px_right: np.ndarray,
    observed_left: np.ndarray,
    observed_right: np.ndarray,
    T_initial: np.ndarray,
    *,
    window: int = 500,
    overlap: int = 0,
    loss: str = "soft_l1",
    f_scale_px: float = 0.1,
    structure_frames: int = 150,
    min_markers: int = 3,
    outlier_px: float = 0.5,
    max_nfev: int = 100,
    session: str = "",
) -> dict[str, np.ndarray]:
    """Bundle adjustment of the microscope motion.

    Minimises the reprojection error, in pixels, of the observed background
    markers in both cameras over each frame's rigid transform, with one
    shared structure of the markers in frame 0's coordinates: the structure
    from a joint adjustment over frame 0 and a bounded, evenly spread set of
    frames, then every frame's transform with the structure fixed (the frames
    are then independent, so the cost grows linearly with their number).

    Parameters
    ----------
    rig : StereoRig
        The calibrated cameras.
    background : (n_frames, m, 3) ndarray
        Triangulated background markers, mm, each frame's left-camera
        coordinates (NaN where not recovered); used for the initial structure
        and ``residual_mm``.
    px_left, px_right : (n_frames, m, 2) ndarray
        Distorted pixel positions of the markers.
    observed_left, observed_right : (n_frames, m) bool ndarray
        True where the pixel position is a measured blob (only these enter
        the adjustment), False where a template fit predicted it.
    T_initial : (n_frames, 4, 4) ndarray
        Initial transforms (:func:`initial_transforms`).
    window : int
        Frames solved together in the per-frame stage; bounds its memory
        only (the frames are independent there, so the result does not
        depend on it).
    overlap : int
        Accepted for configurations of the former sliding-window version;
        without effect.
    loss : str
        Robust loss, as named by ``scipy.optimize.least_squares``.
    f_scale_px : float
        Residual scale of the robust loss, px (at least; more where the
        residuals scatter more, see :func:`_estimate_structure`).
    structure_frames : int
        Frames (besides frame 0) used to estimate the structure, evenly
        spread over the session; bounds that step's cost.
    min_markers : int
        Inlier markers a frame needs for its own transform; frames with fewer
        are interpolated from their neighbours and flagged.
    outlier_px : float
        Reprojection error above which an observation is dropped, px (at
        least, as ``f_scale_px``).
    max_nfev : int
        Function evaluations of the structure's least-squares solve, at most.
    session : str
        Session id, for messages.

    Returns
    -------
    dict
        ``T_to_first`` (n_frames, 4, 4); ``residual_mm`` (n_frames,) RMS
        distance of the transformed triangulated markers to the structure,
        mm; ``reprojection_rms_px`` (n_frames,) RMS reprojection error of the
        frame's inlier observations, px; ``interpolated`` (n_frames,) bool;
        ``n_markers`` (n_frames,) inlier markers per frame; ``structure``
        (m, 3) markers in frame 0's coordinates, mm (NaN for markers never
        observed).
    """
    prefix = _session_prefix(session)
    background = np.asarray(background, dtype=float)
    px_left, px_right = np.asarray(px_left, dtype=float), np.asarray(px_right, dtype=float)
    observed_left, observed_right = np.asarray(observed_left, bool), np.asarray(observed_right, bool)
    T_initial = np.asarray(T_initial, dtype=float)
    n_frames, n_markers = background.shape[:2]
    for name, array, shape in (
        ("background_px_left", px_left, (n_frames, n_markers, 2)),
        ("background_px_right", px_right, (n_frames, n_markers, 2)),
        ("background_observed_left", observed_left, (n_frames, n_markers)),
        ("background_observed_right", observed_right, (n_frames, n_markers)),
        ("T_initial", T_initial, (n_frames, 4, 4)),
    ):
        if array.shape != shape:
            raise io.InputError(f"{prefix}{name} must have shape {shape}, got {array.shape}")
    if window < 1:
        raise ValueError(f"window must be at least 1, got {window}")

    finite_initial = np.isfinite(T_initial).all((1, 2))
    T_initial = interpolate_transforms(np.where(finite_initial[:, None, None], T_initial, np.eye(4)),
                                       finite_initial | (np.arange(n_frames) == 0))
    structure0 = _nanmedian(apply_per_frame(T_initial, background))
    usable = np.isfinite(structure0).all(1)
    observations = _Observations(rig, px_left, px_right, observed_left, observed_right, usable)
    structure0 = np.where(usable[:, None], structure0, 0.0)
    params0 = _camera_params(T_initial)

    per_frame = np.bincount(observations.frame, minlength=n_frames)
    candidates = np.flatnonzero(per_frame >= 2 * min_markers)
    candidates = candidates[candidates != 0]
    take = np.unique(np.linspace(0, len(candidates) - 1, min(structure_frames, len(candidates))).round().astype(int))
    structure_set = np.concatenate([[0], candidates[take]]) if len(candidates) else np.array([0])
    structure = structure0
    if len(observations.frame):
        structure, (f_scale_px, outlier_px) = _estimate_structure(
            observations, structure_set, params0[structure_set], structure0,
            loss=loss, f_scale_px=f_scale_px, max_nfev=max_nfev, outlier_px=outlier_px,
        )

    params = params0.copy()
    kept = np.zeros(len(observations.frame), dtype=bool)
    for start in range(0, n_frames, window):
        frames = np.arange(start, min(start + window, n_frames))
        rows = (observations.frame >= start) & (observations.frame < frames[-1] + 1)
        if not rows.any():
            continue
        chunk = observations.subset(rows, observations.frame[rows] - start)
        params[frames], kept[rows] = _resect(chunk, params0[frames], structure, loss=loss, f_scale_px=f_scale_px,
                                             outlier_px=outlier_px, fixed=(0,) if start == 0 else ())
    params[0] = 0.0

    rotation, translation = _poses_to_camera(params)
    residual, _, _ = observations.project(rotation, translation, structure)
    error_sq = np.sum(residual ** 2, axis=1)
    inlier = kept & (error_sq <= outlier_px ** 2)
    counts = np.bincount(observations.frame[inlier], minlength=n_frames)
    squared = np.bincount(observations.frame[inlier], error_sq[inlier], minlength=n_frames)
    rms_px = np.where(counts > 0, np.sqrt(squared / np.maximum(counts, 1)), np.nan)
    pairs = np.unique(observations.frame[inlier] * n_markers + observations.marker[inlier])
    inlier_markers = np.bincount(pairs // n_markers, minlength=n_frames)

    ok = inlier_markers >= min_markers
    ok[0] = True
    if n_frames > 1 and not ok[1:].any():
        raise io.InputError(
            f"{prefix}the bundle adjustment found no frame with {min_markers} background markers observed "
            "in the images (check background_observed_left/right and the detection)"
        )
    if (~ok).any():
        warnings.warn(
            f"{prefix}{int((~ok).sum())} frame(s) have fewer than {min_markers} background markers observed "
            f"(first: {', '.join(map(str, np.flatnonzero(~ok)[:10]))}); their transforms are interpolated "
            "from the neighbouring frames and flagged 'interpolated'",
            stacklevel=2,
        )
    T_to_first = interpolate_transforms(_to_first(params), ok)
    T_to_first[0] = np.eye(4)
    structure = structure.copy()
    structure[~usable] = np.nan
    return {
        "T_to_first": T_to_first,
        "residual_mm": stabilisation_residual(T_to_first, background, structure),
        "reprojection_rms_px": rms_px,
        "interpolated": ~ok,
        "n_markers": inlier_markers,
        "structure": structure,
    }


def transform_error(T_to_first: np.ndarray, T_true: np.ndarray, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Error of estimated transforms against true ones where it matters: at a point, and in rotation.

    The translation of T alone is no fair figure: it carries the rotation
    error times the lever arm to the camera centre. The point (the
    background markers' centre, say) is carried into each frame by the true
    transform and back by the estimate.

    Parameters
    ----------
    T_to_first, T_true : (n_frames, 4, 4) ndarray
        Estimated and true frame -> frame 0 transforms.
    point : (3,) ndarray
        Frame 0's coordinates, mm.

    Returns
    -------
    position_mm : (n_frames,) ndarray
        Distance of the point carried there and back from itself, mm.
    rotation_deg : (n_frames,) ndarray
        Angle of the rotation between estimate and truth, degrees.
    """
    point = np.asarray(point, dtype=float)
    in_frame = apply_per_frame(np.linalg.inv(T_true), np.tile(point, (len(T_to_first), 1)))
    position = np.linalg.norm(apply_per_frame(T_to_first, in_frame) - point, axis=1)
    relative = np.einsum("kji,kjl->kil", T_true[:, :3, :3], T_to_first[:, :3, :3])
    return position, np.degrees(Rotation.from_matrix(relative).magnitude())


def stabilisation_residual(T_to_first: np.ndarray, background: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """RMS distance per frame of the transformed background markers to ``reference``.

    Parameters
    ----------
    T_to_first : (n_frames, 4, 4) ndarray
    background : (n_frames, m, 3) ndarray
        Markers in each frame's left-camera coordinates, mm (NaN ignored).
    reference : (m, 3) ndarray
        The markers in frame 0's coordinates, mm.

    Returns
    -------
    (n_frames,) ndarray
        mm; NaN for a frame without any marker.
    """
    distance_sq = np.sum((apply_per_frame(T_to_first, background) - reference[None]) ** 2, axis=2)
    valid = np.isfinite(distance_sq)
    counts = valid.sum(1)
    total = np.where(valid, distance_sq, 0.0).sum(1)
    return np.where(counts > 0, np.sqrt(total / np.maximum(counts, 1)), np.nan)


def compensate(
    rig: StereoRig,
    background: np.ndarray,
    px_left: np.ndarray,
    px_right: np.ndarray,
    observed_left: np.ndarray,
    observed_right: np.ndarray,
    *,
    inlier_mm: float = 0.3,
    session: str = "",
    **bundle_params: Any,
) -> dict[str, np.ndarray]:
    """:func:`initial_transforms` followed by :func:`bundle_adjust`.

    Returns the :func:`bundle_adjust` dict plus ``T_initial`` (n_frames, 4, 4)
    and ``initial_ok`` (n_frames,) bool.
    """
    min_markers = bundle_params.get("min_markers", 3)
    T_initial, initial_ok = initial_transforms(background, inlier_mm=inlier_mm, min_markers=min_markers, session=session)
    result = bundle_adjust(
        rig, background, px_left, px_right, observed_left, observed_right, T_initial,
        session=session, **bundle_params,
    )
    result["T_initial"] = T_initial
    result["initial_ok"] = initial_ok
    return result


def write_transforms(
    path: str | os.PathLike,
    result: Mapping[str, np.ndarray],
    *,
    session: str,
    params: Mapping[str, Any],
) -> os.PathLike:
    """Write transforms.h5: ``T``, ``residual_mm`` and the per-frame flags."""
    datasets = {
        "T": np.asarray(result["T_to_first"], dtype=float),
        "residual_mm": np.asarray(result["residual_mm"], dtype=float),
        "interpolated": np.asarray(result["interpolated"], dtype=bool),
    }
    for key in ("reprojection_rms_px", "n_markers", "structure", "T_initial", "initial_ok"):
        if key in result:
            datasets[key] = np.asarray(result[key])
    return io.write_h5(path, datasets, session=session, params=params)
