"""Rigid transforms between point sets (Kabsch/Umeyama, no scale)."""
from __future__ import annotations

import numpy as np


def fit_rigid(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid transform taking ``source`` onto ``target``.

    Hand-written because scipy's ``Rotation.align_vectors`` fits a rotation
    only; the translation must follow the *rotated* centroid, which the
    original prototype got wrong.

    Parameters
    ----------
    source, target : (n, 3) ndarray
        Corresponding points, mm. Rows with a NaN in either are ignored.
    weights : (n,) ndarray, optional
        Non-negative weight per correspondence.

    Returns
    -------
    (4, 4) ndarray
        ``T`` with ``target ~ (T @ [source, 1])[:3]``; all NaN when fewer than
        three valid correspondences remain.
    """
    source = np.asarray(source, dtype=float)
    target = np.asarray(target, dtype=float)
    w = np.ones(len(source)) if weights is None else np.asarray(weights, dtype=float)
    valid = np.isfinite(source).all(1) & np.isfinite(target).all(1) & (w > 0)
    if valid.sum() < 3:
        return np.full((4, 4), np.nan)
    src, dst, w = source[valid], target[valid], w[valid] / w[valid].sum()
    src_mean = w @ src
    dst_mean = w @ dst
    covariance = ((dst - dst_mean) * w[:, None]).T @ (src - src_mean)
    u, _, vt = np.linalg.svd(covariance)
    reflection = np.sign(np.linalg.det(u @ vt)) or 1.0
    rotation = u @ np.diag([1.0, 1.0, reflection]) @ vt
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = dst_mean - rotation @ src_mean
    return transform


def fit_rigid_batch(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rigid transforms of many small point sets at once (unweighted Kabsch).

    One batched SVD instead of a Python loop, for the thousands of RANSAC
    hypotheses of a correspondence search.

    Parameters
    ----------
    source, target : (h, k, 3) ndarray
        ``h`` sets of ``k >= 3`` corresponding points, mm (no NaN).

    Returns
    -------
    (h, 4, 4) ndarray
        ``T[i]`` takes ``source[i]`` onto ``target[i]``, as :func:`fit_rigid`.
    """
    source = np.asarray(source, dtype=float)
    target = np.asarray(target, dtype=float)
    src_mean = source.mean(1, keepdims=True)
    dst_mean = target.mean(1, keepdims=True)
    covariance = (target - dst_mean).transpose(0, 2, 1) @ (source - src_mean)
    u, _, vt = np.linalg.svd(covariance)
    reflection = np.sign(np.linalg.det(u @ vt))
    u[:, :, 2] *= np.where(reflection == 0, 1.0, reflection)[:, None]
    rotation = u @ vt
    transform = np.zeros((len(source), 4, 4))
    transform[:, :3, :3] = rotation
    transform[:, :3, 3] = dst_mean[:, 0] - np.einsum("hij,hj->hi", rotation, src_mean[:, 0])
    transform[:, 3, 3] = 1.0
    return transform


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (..., 3) points."""
    points = np.asarray(points, dtype=float)
    return points @ transform[:3, :3].T + transform[:3, 3]


def fit_rigid_robust(
    source: np.ndarray,
    target: np.ndarray,
    *,
    inlier_mm: float = 0.3,
    iterations: int = 5,
) -> tuple[np.ndarray, np.ndarray]:
    """Rigid fit that rejects outlier correspondences.

    Starts from all valid pairs, then repeatedly refits on the pairs whose
    residual is below ``max(inlier_mm, 3 * median residual)``.

    Parameters
    ----------
    source, target : (n, 3) ndarray
        Corresponding points, mm (NaN rows ignored).
    inlier_mm : float
        Residual below which a pair is always an inlier, mm.
    iterations : int
        Refits at most.

    Returns
    -------
    transform : (4, 4) ndarray
        As :func:`fit_rigid` (all NaN when fewer than 3 inliers).
    inliers : (n,) bool ndarray
        Pairs used by the final fit.
    """
    source = np.asarray(source, dtype=float)
    target = np.asarray(target, dtype=float)
    inliers = np.isfinite(source).all(1) & np.isfinite(target).all(1)
    transform = fit_rigid(source, target, inliers.astype(float))
    for _ in range(iterations):
        if not np.isfinite(transform).all():
            break
        residual = np.linalg.norm(apply(transform, source) - target, axis=1)
        valid = np.isfinite(residual)
        bound = max(inlier_mm, 3.0 * float(np.median(residual[inliers]))) if inliers.any() else inlier_mm
        updated = valid & (residual <= bound)
        if updated.sum() < 3 or np.array_equal(updated, inliers):
            break
        inliers = updated
        transform = fit_rigid(source, target, inliers.astype(float))
    return transform, inliers
