"""Stereo matching by the epipolar constraint, and triangulation.

Pixel inputs are the detector's distorted pixels unless ``undistorted=True``;
3D points are mm in the left camera's coordinates (``x_right = R x_left + T``).
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from tremor import io
from tremor.calibration import StereoRig


def working_distance(rig: StereoRig) -> float:
    """Depth of the rig's convergence point, mm.

    The point where the two optical axes pass closest to each other, as its
    depth along the left camera's axis.

    Raises
    ------
    io.InputError
        When the axes are (nearly) parallel or meet behind the cameras: the
        working distance must then be given explicitly.
    """
    centre_right = -rig.R.T @ rig.T
    axis_right = rig.R.T @ np.array([0.0, 0.0, 1.0])
    axis_left = np.array([0.0, 0.0, 1.0])
    # Closest points of the lines s * axis_left and centre_right + u * axis_right.
    b = axis_left @ axis_right
    d, e = axis_left @ -centre_right, axis_right @ -centre_right
    denominator = 1.0 - b * b
    depth = (b * e - d) / denominator if denominator > 1e-8 else np.nan
    if not np.isfinite(depth) or depth <= 0:
        raise io.InputError(
            "the calibration's optical axes do not converge in front of the cameras; "
            "give working_distance_mm explicitly"
        )
    return float(depth)


def fundamental_matrix(rig: StereoRig) -> np.ndarray:
    """(3, 3) fundamental matrix for undistorted pixels: ``x_r^T F x_l = 0``."""
    tx = np.array([[0, -rig.T[2], rig.T[1]], [rig.T[2], 0, -rig.T[0]], [-rig.T[1], rig.T[0], 0]])
    return np.linalg.inv(rig.K_right).T @ tx @ rig.R @ np.linalg.inv(rig.K_left)


def disparity_range(rig: StereoRig, *, working_distance_mm: float | None = None,
                    depth_factors: tuple[float, float] = (0.5, 2.0)) -> tuple[float, float]:
    """Plausible horizontal disparity ``x_left - x_right`` (undistorted px).

    The extremes over a 3 x 3 grid of image positions of points at depths
    ``depth_factors`` times the working distance.

    Returns
    -------
    (min_disparity_px, max_disparity_px) : tuple of float
    """
    depth = working_distance(rig) if working_distance_mm is None else float(working_distance_mm)
    width, height = rig.image_size
    grid = np.array([(x, y) for x in (0, width / 2, width) for y in (0, height / 2, height)], dtype=float)
    rays = np.linalg.solve(rig.K_left, np.column_stack([grid, np.ones(len(grid))]).T).T
    disparities = []
    for factor in depth_factors:
        points = rays * (factor * depth / rays[:, 2:3])
        right = _pinhole(rig.K_right @ rig.R, rig.K_right @ rig.T, points)
        disparities.append(grid[:, 0] - right[:, 0])
    disparities = np.concatenate(disparities)
    return float(disparities.min()), float(disparities.max())


def _pinhole(M: np.ndarray, p: np.ndarray, points: np.ndarray) -> np.ndarray:
    h = points @ M.T + p
    return h[:, :2] / h[:, 2:3]


def _undistort_pair(rig, left_xy, right_xy, undistorted):
    left_xy = np.asarray(left_xy, dtype=float).reshape(-1, 2)
    right_xy = np.asarray(right_xy, dtype=float).reshape(-1, 2)
    if undistorted:
        return left_xy, right_xy
    return rig.undistort(left_xy, "left"), rig.undistort(right_xy, "right")


def epipolar_distance(rig: StereoRig, left_und: np.ndarray, right_und: np.ndarray) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance of pairs of undistorted pixels.

    Parameters
    ----------
    left_und, right_und : (n, 2) ndarray
        Corresponding undistorted pixels.

    Returns
    -------
    (n,) ndarray
        Mean of the right point's distance to the left point's line and vice
        versa, px.
    """
    F = fundamental_matrix(rig)
    hl = np.column_stack([left_und, np.ones(len(left_und))])
    hr = np.column_stack([right_und, np.ones(len(right_und))])
    line_right = hl @ F.T
    line_left = hr @ F
    algebraic = np.abs(np.einsum("ij,ij->i", hr, line_right))
    return 0.5 * algebraic * (1 / np.hypot(line_right[:, 0], line_right[:, 1])
                              + 1 / np.hypot(line_left[:, 0], line_left[:, 1]))


def match_epipolar(
    rig: StereoRig,
    left_xy: np.ndarray,
    right_xy: np.ndarray,
    *,
    left_frame: np.ndarray | None = None,
    right_frame: np.ndarray | None = None,
    max_epipolar_px: float = 2.0,
    min_disparity_px: float | None = None,
    max_disparity_px: float | None = None,
    working_distance_mm: float | None = None,
    undistorted: bool = False,
    one_to_one: bool = True,
    depth_mm: float | np.ndarray | None = None,
    depth_gate_mm: float = 12.0,
) -> np.ndarray:
    """One-to-one left/right blob pairs that satisfy the epipolar constraint.

    Candidate pairs (same frame) are gated by their epipolar distance and
    their disparity; where a blob has several candidates, the frame's
    candidates are assigned by minimal total epipolar distance
    (``linear_sum_assignment``).

    Parameters
    ----------
    rig : StereoRig
    left_xy, right_xy : (nl, 2), (nr, 2) ndarray
        Blob centres, px (distorted unless ``undistorted``).
    left_frame, right_frame : (nl,), (nr,) int ndarray, optional
        Frame index of every blob; blobs pair only within a frame. Omitted:
        all blobs belong to one frame.
    max_epipolar_px : float
        Largest symmetric epipolar distance of a pair, px.
    min_disparity_px, max_disparity_px : float, optional
        Range of ``x_left - x_right`` (undistorted px); default from
        :func:`disparity_range` (depths 0.5x..2x the working distance).
    working_distance_mm : float, optional
        Overrides the rig's convergence depth for the default disparity range.
    undistorted : bool
        The inputs are already undistorted pixels.
    one_to_one : bool
        False: every gated candidate pair, for callers that resolve the
        ambiguity of markers lying on one epipolar line themselves.
    depth_mm : float or (n_frames,) ndarray, optional
        Depth (left-camera z, mm) of the object the blobs lie on, one value or
        one per frame index (NaN: no depth gate in that frame). Candidates
        triangulating more than ``depth_gate_mm`` from it are dropped before
        the assignment: markers in a row along an epipolar line otherwise
        pair with their neighbours' blobs, tens of mm off in depth. See
        :func:`modal_depth`.
    depth_gate_mm : float
        Half-width of the depth gate, mm (covers the object's depth extent).

    Returns
    -------
    (n_pairs, 2) int ndarray
        Rows ``(i_left, j_right)``, sorted by frame then left index.
    """
    left_und, right_und = _undistort_pair(rig, left_xy, right_xy, undistorted)
    nl, nr = len(left_und), len(right_und)
    left_frame = np.zeros(nl, int) if left_frame is None else np.asarray(left_frame, dtype=int)
    right_frame = np.zeros(nr, int) if right_frame is None else np.asarray(right_frame, dtype=int)
    if nl == 0 or nr == 0:
        return np.zeros((0, 2), int)
    if min_disparity_px is None or max_disparity_px is None:
        low, high = disparity_range(rig, working_distance_mm=working_distance_mm)
        min_disparity_px = low if min_disparity_px is None else min_disparity_px
        max_disparity_px = high if max_disparity_px is None else max_disparity_px

    # Every same-frame (left, right) candidate, built without a per-frame loop.
    order_right = np.argsort(right_frame, kind="stable")
    sorted_frames = right_frame[order_right]
    lo = np.searchsorted(sorted_frames, left_frame, "left")
    counts = np.searchsorted(sorted_frames, left_frame, "right") - lo
    li = np.repeat(np.arange(nl), counts)
    within = np.arange(len(li)) - np.repeat(np.cumsum(counts) - counts, counts)
    rj = order_right[np.repeat(lo, counts) + within]

    cost = epipolar_distance(rig, left_und[li], right_und[rj])
    disparity = left_und[li, 0] - right_und[rj, 0]
    keep = (cost <= max_epipolar_px) & (disparity >= min_disparity_px) & (disparity <= max_disparity_px)
    li, rj, cost = li[keep], rj[keep], cost[keep]
    if depth_mm is not None:
        depth = np.asarray(depth_mm, dtype=float)
        centre = depth[left_frame[li]] if depth.ndim else np.full(len(li), float(depth))
        z = triangulate(rig, left_und[li], right_und[rj], undistorted=True)[:, 2]
        near = ~(np.abs(z - centre) > depth_gate_mm)
        li, rj, cost = li[near], rj[near], cost[near]
    if not one_to_one:
        return np.column_stack([li, rj])

    shared = (np.bincount(li, minlength=nl)[li] > 1) | (np.bincount(rj, minlength=nr)[rj] > 1)
    pairs = [np.column_stack([li[~shared], rj[~shared]])]
    conflict_frames = np.unique(left_frame[li[shared]])
    for frame in conflict_frames:
        in_frame = shared & (left_frame[li] == frame)
        rows, row_of = np.unique(li[in_frame], return_inverse=True)
        cols, col_of = np.unique(rj[in_frame], return_inverse=True)
        matrix = np.full((len(rows), len(cols)), 1e6)
        matrix[row_of, col_of] = cost[in_frame]
        r, c = linear_sum_assignment(matrix)
        ok = matrix[r, c] < 1e6
        pairs.append(np.column_stack([rows[r[ok]], cols[c[ok]]]))
    pairs = np.concatenate(pairs).astype(int)
    return pairs[np.lexsort((pairs[:, 0], left_frame[pairs[:, 0]]))]


def modal_depth(
    rig: StereoRig,
    left_xy: np.ndarray,
    right_xy: np.ndarray,
    *,
    left_frame: np.ndarray | None = None,
    right_frame: np.ndarray | None = None,
    depth_gate_mm: float = 12.0,
    bin_mm: float = 0.25,
    max_epipolar_px: float = 2.0,
    working_distance_mm: float | None = None,
    undistorted: bool = False,
) -> float:
    """Most common depth of the epipolar candidate pairs: the depth of a marker holder.

    Every candidate pair (:func:`match_epipolar` with ``one_to_one=False``)
    is triangulated; the depth histogram, summed over a window of
    ``+-depth_gate_mm``, peaks where the true pairs of markers on one object
    lie, while a marker paired with a neighbour on its epipolar line lands
    tens of mm away, at a depth that differs from neighbour to neighbour.
    The result is the median depth of the candidates in the peak window.

    Parameters
    ----------
    left_xy, right_xy, left_frame, right_frame, max_epipolar_px, working_distance_mm, undistorted
        As :func:`match_epipolar`; pass many frames' blobs for a robust mode.
    depth_gate_mm : float
        Half-width of the window, mm (the object's depth extent).
    bin_mm : float
        Histogram bin, mm.

    Returns
    -------
    float
        mm (left-camera z); NaN when there is no candidate pair.
    """
    left_und, right_und = _undistort_pair(rig, left_xy, right_xy, undistorted)
    pairs = match_epipolar(rig, left_und, right_und, left_frame=left_frame, right_frame=right_frame,
                           max_epipolar_px=max_epipolar_px, working_distance_mm=working_distance_mm,
                           undistorted=True, one_to_one=False)
    z = triangulate(rig, left_und[pairs[:, 0]], right_und[pairs[:, 1]], undistorted=True)[:, 2]
    z = z[np.isfinite(z)]
    if len(z) == 0:
        return float("nan")
    edges = np.arange(z.min(), z.max() + 2 * bin_mm, bin_mm)
    counts, _ = np.histogram(z, edges)
    half = max(int(round(depth_gate_mm / bin_mm)), 0)
    cumulative = np.concatenate([[0], np.cumsum(counts)])
    index = np.arange(len(counts))
    window = cumulative[np.minimum(index + half + 1, len(counts))] - cumulative[np.maximum(index - half, 0)]
    peak = 0.5 * (edges[np.argmax(window)] + edges[np.argmax(window) + 1])
    return float(np.median(z[np.abs(z - peak) <= depth_gate_mm]))


def triangulate(
    rig: StereoRig,
    left_xy: np.ndarray,
    right_xy: np.ndarray,
    *,
    refine: bool = False,
    undistorted: bool = False,
) -> np.ndarray:
    """3D points from corresponding pixels of the two cameras.

    Linear triangulation (``cv2.triangulatePoints``) of undistorted pixels,
    optionally followed by Gauss-Newton steps on the reprojection error.

    Parameters
    ----------
    left_xy, right_xy : (n, 2) ndarray
        Corresponding pixels (distorted unless ``undistorted``); NaN rows
        give NaN points.
    refine : bool
        Minimise the reprojection error in both cameras after the linear
        solution. Off by default: on the microscope geometry it changes the
        points by far less than their noise (see tests/test_stereo.py).

    Returns
    -------
    (n, 3) ndarray
        mm, left-camera coordinates.
    """
    left_und, right_und = _undistort_pair(rig, left_xy, right_xy, undistorted)
    points = np.full((len(left_und), 3), np.nan)
    valid = np.isfinite(left_und).all(1) & np.isfinite(right_und).all(1)
    if not valid.any():
        return points
    homogeneous = cv2.triangulatePoints(rig.P_left, rig.P_right, left_und[valid].T, right_und[valid].T)
    xyz = (homogeneous[:3] / homogeneous[3]).T
    if refine:
        xyz = _refine_points(rig, xyz, left_und[valid], right_und[valid])
    points[valid] = xyz
    return points


def _refine_points(rig, xyz, left_und, right_und, iterations=2):
    # Hand-written, vectorised over points: one least_squares call per point costs ~1 ms.
    cameras = [(rig.K_left, np.zeros(3), left_und), (rig.K_right @ rig.R, rig.K_right @ rig.T, right_und)]
    for _ in range(iterations):
        jac, res = [], []
        for M, p, observed in cameras:
            h = xyz @ M.T + p
            uv = h[:, :2] / h[:, 2:3]
            jac.append((M[None, :2, :] - uv[:, :, None] * M[None, 2:3, :]) / h[:, 2, None, None])
            res.append(observed - uv)
        J = np.concatenate(jac, axis=1)
        r = np.concatenate(res, axis=1)
        JT = J.transpose(0, 2, 1)
        xyz = xyz + np.linalg.solve(JT @ J, (JT @ r[:, :, None]))[:, :, 0]
    return xyz


def reprojection_error(rig: StereoRig, xyz: np.ndarray, left_xy: np.ndarray, right_xy: np.ndarray) -> np.ndarray:
    """RMS over the two cameras of the distance between projection and pixel.

    Parameters
    ----------
    xyz : (n, 3) ndarray
        mm, left-camera coordinates.
    left_xy, right_xy : (n, 2) ndarray
        Distorted pixels.

    Returns
    -------
    (n,) ndarray
        px; NaN where a point or pixel is NaN.
    """
    xyz = np.asarray(xyz, dtype=float).reshape(-1, 3)
    error = np.full(len(xyz), np.nan)
    valid = np.isfinite(xyz).all(1)
    if valid.any():
        d_left = np.linalg.norm(rig.project(xyz[valid], "left") - np.asarray(left_xy, float)[valid], axis=1)
        d_right = np.linalg.norm(rig.project(xyz[valid], "right") - np.asarray(right_xy, float)[valid], axis=1)
        error[valid] = np.sqrt(0.5 * (d_left ** 2 + d_right ** 2))
    return error
