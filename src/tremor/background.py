"""The rigid background template: built from the video, fitted in every frame.

The template is the 3D layout of the ``marker_count`` background markers,
(m, 3) mm in the left-camera coordinates of a reference frame; marker ``i``
keeps index ``i`` for the whole session. In every frame its pose is tracked
from the previous frame (association of predicted projections to blobs in
each camera, Kabsch, Gauss-Newton on the reprojection error), or found afresh
from rigid distance invariants when there is no usable previous pose.
"""
from __future__ import annotations

import os
from pathlib import Path
import warnings
from typing import Any, Mapping

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from sklearn.cluster import DBSCAN

from tremor import io, rigid, stereo, validate
from tremor.calibration import StereoRig

_FAR = 1e9


# ----------------------------------------------------------------- detections

def blobs(detections: Mapping[str, Any], side: str, kind: str) -> dict[str, np.ndarray]:
    """One camera's blobs of one kind from a detections mapping.

    Accepts the nested groups read from detections.h5 (``d[side][kind]``) or
    flat ``"side/kind"`` keys.

    Returns
    -------
    dict
        ``frame`` (n,) int and ``xy`` (n, 2) distorted px, sorted by frame.

    Raises
    ------
    io.InputError
        When the group or its ``frame``, ``x``, ``y`` arrays are missing.
    """
    group = detections.get(f"{side}/{kind}")
    if group is None:
        group = detections.get(side, {}).get(kind) if isinstance(detections.get(side), Mapping) else None
    if group is None or not all(key in group for key in ("frame", "x", "y")):
        raise io.InputError(f"detections: group {side}/{kind} with datasets frame, x, y is missing")
    frame = np.asarray(group["frame"], dtype=int).ravel()
    xy = np.column_stack([np.asarray(group["x"], float).ravel(), np.asarray(group["y"], float).ravel()])
    order = np.argsort(frame, kind="stable")
    return {"frame": frame[order], "xy": xy[order], "index": order}


def frame_count(detections: Mapping[str, Any]) -> int:
    """``n_frames`` of a detections mapping (else one past the last blob's frame)."""
    if "n_frames" in detections:
        return int(np.asarray(detections["n_frames"]).ravel()[0])
    last = [blobs(detections, side, kind)["frame"].max(initial=-1)
            for side in ("left", "right") for kind in ("background", "tool")]
    return int(max(last)) + 1


class _FrameBlobs:
    """Undistorted and distorted blob centres of one camera, sliced per frame."""

    def __init__(self, rig: StereoRig, detections, side: str, kind: str, n_frames: int):
        found = blobs(detections, side, kind)
        self.xy = found["xy"]
        self.und = rig.undistort(self.xy, side) if len(self.xy) else np.zeros((0, 2))
        self.start = np.searchsorted(found["frame"], np.arange(n_frames + 1))

    def __call__(self, frame: int) -> slice:
        return slice(self.start[frame], self.start[frame + 1])


# ----------------------------------------------------------------- geometry

def _pinholes(rig: StereoRig) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """(M, p) per camera: undistorted pixel ~ M @ x_left + p (homogeneous)."""
    return (rig.K_left, np.zeros(3)), (rig.K_right @ rig.R, rig.K_right @ rig.T)


def _pose_projections(cameras, template: np.ndarray, pose: np.ndarray):
    """Undistorted projections (m, 2) of the posed template in each camera."""
    points = rigid.apply(pose, template)
    out = []
    for M, p in cameras:
        h = points @ M.T + p
        out.append(h[:, :2] / h[:, 2:3])
    return out


def _associate(predicted: np.ndarray, observed: np.ndarray, gate_px: float) -> np.ndarray:
    """(m,) index of the blob assigned to each predicted marker, -1 for none."""
    assigned = np.full(len(predicted), -1)
    if len(observed) == 0:
        return assigned
    distance = np.linalg.norm(predicted[:, None, :] - observed[None, :, :], axis=2)
    cost = np.where(distance <= gate_px, distance, _FAR)
    rows, cols = linear_sum_assignment(cost)
    ok = cost[rows, cols] < _FAR
    assigned[rows[ok]] = cols[ok]
    return assigned


def _refine_pose(cameras, template, pose, obs_left, obs_right, iterations):
    """Gauss-Newton on the reprojection error in both cameras.

    Hand-written because ``least_squares`` costs ~1 ms per call, more than the
    whole per-frame budget; the 6x6 normal equations are tiny. The pose is
    updated as ``exp(w) @ pose + t``.

    obs_left, obs_right : (m, 2) undistorted px, NaN where unobserved.
    """
    seen = [np.flatnonzero(np.isfinite(obs[:, 0])) for obs in (obs_left, obs_right)]
    marker = np.concatenate(seen)
    M = np.concatenate([np.broadcast_to(Mc, (len(s), 3, 3)) for (Mc, _), s in zip(cameras, seen)])
    p = np.concatenate([np.broadcast_to(pc, (len(s), 3)) for (_, pc), s in zip(cameras, seen)])
    observed = np.concatenate([obs_left[seen[0]], obs_right[seen[1]]])
    source = template[marker]
    for _ in range(iterations):
        y = source @ pose[:3, :3].T + pose[:3, 3]
        h = np.einsum("nij,nj->ni", M, y) + p
        uv = h[:, :2] / h[:, 2:3]
        d_uv = (M[:, :2, :] - uv[:, :, None] * M[:, 2:3, :]) / h[:, 2, None, None]
        J = np.concatenate([_cross(y[:, None, :], d_uv), d_uv], axis=2).reshape(-1, 6)
        try:
            step = np.linalg.solve(J.T @ J, J.T @ (observed - uv).ravel())
        except np.linalg.LinAlgError:
            break
        update = np.eye(4)
        update[:3, :3] = cv2.Rodrigues(step[:3])[0]
        update[:3, 3] = step[3:]
        pose = update @ pose
        # GN converges quadratically: after a step this small the next is far below the noise.
        if np.abs(step[:3]).max() < 1e-3 and np.abs(step[3:]).max() < 0.05:
            break
    return pose


def _cross(y: np.ndarray, a: np.ndarray) -> np.ndarray:
    """``y x a`` (broadcast, last axis): the rotation columns of a pose Jacobian.

    ``d(exp(w) y)/dw = -[y]x``, so a row ``a`` of d(pixel)/dy gives ``y x a``;
    written out because ``np.cross`` costs more than the rest of a GN step.
    """
    return np.stack([y[..., 1] * a[..., 2] - y[..., 2] * a[..., 1],
                     y[..., 2] * a[..., 0] - y[..., 0] * a[..., 2],
                     y[..., 0] * a[..., 1] - y[..., 1] * a[..., 0]], axis=-1)


def correspond_rigid(
    template: np.ndarray,
    points: np.ndarray,
    *,
    tolerance_mm: float = 0.5,
    n_triplets: int = 300,
    max_hypotheses: int = 4000,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Pose and correspondence of a rigid template among unlabelled 3D points.

    RANSAC over triplets: every triplet of points is compared, by its three
    side lengths, with every triplet of template markers; each consistent
    pair of triplets gives a pose (Kabsch), scored by how many template
    markers it brings within ``tolerance_mm`` of a point.

    Parameters
    ----------
    template : (m, 3) ndarray
        mm.
    points : (k, 3) ndarray
        Triangulated blobs of one frame, mm; spurious points and missing
        markers allowed.
    tolerance_mm : float
        Side-length and inlier tolerance, mm.
    n_triplets : int
        Point triplets tried at most.
    max_hypotheses : int
        Triplet correspondences scored at most (a random subset beyond).

    Returns
    -------
    pose : (4, 4) ndarray
        Template -> points (all NaN when no consistent triplet exists).
    assigned : (m,) int ndarray
        Index of the point matched to each marker, -1 for none.
    """
    m, k = len(template), len(points)
    failed = np.full((4, 4), np.nan), np.full(m, -1)
    if k < 3 or m < 3:
        return failed
    rng = np.random.default_rng(seed)
    point_triplets = np.array([(a, b, c) for a in range(k) for b in range(a + 1, k) for c in range(b + 1, k)])
    if len(point_triplets) > n_triplets:
        point_triplets = point_triplets[rng.choice(len(point_triplets), n_triplets, replace=False)]
    template_triplets = np.array([(a, b, c) for a in range(m) for b in range(m) for c in range(m)
                                  if a != b and b != c and a != c])

    def sides(xyz, triplets):
        a, b, c = xyz[triplets[:, 0]], xyz[triplets[:, 1]], xyz[triplets[:, 2]]
        return np.column_stack([np.linalg.norm(a - b, axis=1), np.linalg.norm(a - c, axis=1),
                                np.linalg.norm(b - c, axis=1)])

    consistent = (np.abs(sides(points, point_triplets)[:, None, :]
                         - sides(template, template_triplets)[None, :, :]) <= tolerance_mm).all(2)
    i_point, i_template = np.nonzero(consistent)
    if len(i_point) == 0:
        return failed
    if len(i_point) > max_hypotheses:
        keep = rng.choice(len(i_point), max_hypotheses, replace=False)
        i_point, i_template = i_point[keep], i_template[keep]
    poses = rigid.fit_rigid_batch(template[template_triplets[i_template]], points[point_triplets[i_point]])
    posed = np.einsum("hij,mj->hmi", poses[:, :3, :3], template) + poses[:, None, :3, 3]
    nearest = np.linalg.norm(posed[:, :, None, :] - points[None, None, :, :], axis=3).min(2)
    inlier = nearest <= tolerance_mm
    # MSAC score: a near-symmetric layout's mirrored pose brings as many markers within tolerance, less closely.
    score = np.where(inlier, 1.0 - (nearest / tolerance_mm) ** 2, 0.0).sum(1)
    best = poses[np.argmax(score)]
    distance = np.linalg.norm(rigid.apply(best, template)[:, None] - points[None], axis=2)
    cost = np.where(distance <= tolerance_mm, distance, _FAR)
    rows, cols = linear_sum_assignment(cost)
    assigned = np.full(m, -1)
    ok = cost[rows, cols] < _FAR
    assigned[rows[ok]] = cols[ok]
    matched = assigned >= 0
    if matched.sum() < 3:
        return failed
    pose, inliers = rigid.fit_rigid_robust(template[matched], points[assigned[matched]], inlier_mm=tolerance_mm)
    assigned[np.flatnonzero(matched)[~inliers]] = -1
    return pose, assigned


# ----------------------------------------------------------------- template

def background_depth(rig: StereoRig, left: _FrameBlobs, right: _FrameBlobs, *, depth_gate_mm: float = 12.0,
                     max_epipolar_px: float = 2.0, max_frames: int = 100) -> float:
    """Depth of the background holder, mm: :func:`stereo.modal_depth` over frames spread through the video.

    The markers all lie on one holder within a few mm of one depth, so the
    mode of the candidate pairs' depths over many frames is the holder's.
    """
    n_frames = len(left.start) - 1
    frames = np.unique(np.linspace(0, n_frames - 1, min(max_frames, n_frames)).round().astype(int))
    parts = [(left(f), right(f), f) for f in frames]
    frame_left = np.concatenate([np.full(sl.stop - sl.start, f) for sl, _, f in parts])
    frame_right = np.concatenate([np.full(sr.stop - sr.start, f) for _, sr, f in parts])
    return stereo.modal_depth(rig, np.concatenate([left.und[sl] for sl, _, _ in parts]),
                              np.concatenate([right.und[sr] for _, sr, _ in parts]), left_frame=frame_left,
                              right_frame=frame_right, depth_gate_mm=depth_gate_mm, max_epipolar_px=max_epipolar_px,
                              undistorted=True)


def _stereo_points(rig, left: _FrameBlobs, right: _FrameBlobs, frame: int, max_epipolar_px: float, depth_mm: float,
                   depth_gate_mm: float):
    """Triangulated epipolar pairs of one frame's blobs within the holder's depth gate, (k, 3) mm."""
    sl, sr = left(frame), right(frame)
    pairs = stereo.match_epipolar(rig, left.und[sl], right.und[sr], max_epipolar_px=max_epipolar_px,
                                  undistorted=True, depth_mm=depth_mm, depth_gate_mm=depth_gate_mm)
    return stereo.triangulate(rig, left.und[sl][pairs[:, 0]], right.und[sr][pairs[:, 1]], undistorted=True)


def _all_stereo_points(rig, left: _FrameBlobs, right: _FrameBlobs, max_epipolar_px: float, depth_mm: float,
                       depth_gate_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_stereo_points` of every frame in one vectorised call: (k, 3) mm and the (n_frames + 1,) row starts."""
    n_frames = len(left.start) - 1
    frame_left = np.repeat(np.arange(n_frames), np.diff(left.start))
    frame_right = np.repeat(np.arange(n_frames), np.diff(right.start))
    pairs = stereo.match_epipolar(rig, left.und, right.und, left_frame=frame_left, right_frame=frame_right,
                                  max_epipolar_px=max_epipolar_px, undistorted=True, depth_mm=depth_mm,
                                  depth_gate_mm=depth_gate_mm)
    points = stereo.triangulate(rig, left.und[pairs[:, 0]], right.und[pairs[:, 1]], undistorted=True)
    return points, np.searchsorted(frame_left[pairs[:, 0]], np.arange(n_frames + 1))


def _in_a_row(xyz: np.ndarray, spread_mm: float) -> bool:
    """Whether points (n, 3) lie within ``spread_mm`` (RMS) of one line.

    Markers in one row leave a rigid pose free to turn about the row, and
    match the template shifted along it.
    """
    centred = xyz - xyz.mean(0)
    return len(xyz) < 3 or np.linalg.svd(centred, compute_uv=False)[1] < spread_mm * np.sqrt(len(xyz))


def _track_layout(layout: np.ndarray, points: np.ndarray, pose: np.ndarray, *, gate_mm: float,
                  tolerance_mm: float, min_matches: int):
    """Pose of the layout in one frame from a predicted pose: association, Kabsch.

    When most associated points lie off the prediction, the layout is first
    posed robustly and associated again within ``tolerance_mm``.

    Returns (pose, assigned (c,) point index per layout marker, -1 for none), or None.
    """
    predicted = rigid.apply(pose, layout)
    assigned = _associate(predicted, points, gate_mm)
    hit = assigned >= 0
    if hit.sum() < min_matches:
        return None
    far = np.linalg.norm(predicted - points[np.maximum(assigned, 0)], axis=1) > tolerance_mm
    if (hit & ~far).sum() >= max(min_matches, 0.5 * hit.sum()):
        # The prediction holds: the few points off it are displaced blobs or strays near hidden markers.
        assigned[far] = -1
        hit = assigned >= 0
    else:
        # Moved: pose the layout robustly, then associate tightly.
        pose, inliers = rigid.fit_rigid_robust(layout[hit], points[assigned[hit]], inlier_mm=tolerance_mm)
        if not np.isfinite(pose).all() or inliers.sum() < min_matches:
            return None
        assigned = _associate(rigid.apply(pose, layout), points, tolerance_mm)
        hit = assigned >= 0
    if hit.sum() < min_matches or _in_a_row(layout[hit], 2 * tolerance_mm):
        return None
    return rigid.fit_rigid(layout[hit], points[assigned[hit]]), assigned


def template_markers(image: np.ndarray, *, min_area_fraction: float = 0.2) -> np.ndarray:
    """Marker centres of a background template image.

    A template (``Color_Markers/Background/template.png``, or
    ``template_left.png`` and ``template_right.png``) is a crop of a marker
    probability image: the markers white on black, all of them in view.

    Parameters
    ----------
    image : (h, w) or (h, w, c) uint8 ndarray
        The template; of colour channels the brightest counts.
    min_area_fraction : float
        Regions smaller than this share of the median region are specks, not
        markers.

    Returns
    -------
    (m, 2) ndarray
        Brightness-weighted centres, px of the template.
    """
    grey = np.asarray(image)
    if grey.ndim == 3:
        grey = grey[..., :3].max(axis=2)
    count, labels, stats, _ = cv2.connectedComponentsWithStats((grey > 127).astype(np.uint8), connectivity=8)
    area = stats[1:, cv2.CC_STAT_AREA]
    if len(area) == 0:
        return np.zeros((0, 2))
    keep = np.flatnonzero(area >= min_area_fraction * np.median(area)) + 1
    yy, xx = np.nonzero(labels)
    label, weight = labels[yy, xx], grey[yy, xx].astype(float)
    total = np.bincount(label, weight, minlength=count)[keep]
    centre = np.column_stack([np.bincount(label, weight * xx, minlength=count)[keep],
                              np.bincount(label, weight * yy, minlength=count)[keep]])
    return centre / total[:, None]


def session_template_markers(session_dir: str | os.PathLike) -> tuple[tuple[np.ndarray, np.ndarray] | None, str]:
    """The marker centres of a session's optional template images, left and right, and the files' names.

    Returns ``(None, "")`` when the session has none (see
    :func:`tremor.validate.background_templates`).
    """
    paths = validate.background_templates(session_dir)
    if paths is None:
        return None, ""
    # One template.png stands for both cameras: read once.
    markers = {path: template_markers(io.read_image(path)) for path in set(paths)}
    return (markers[paths[0]], markers[paths[1]]), ", ".join(sorted({path.name for path in paths}))


def place_template(template_px: np.ndarray, blob_px: np.ndarray, *, tol_fraction: float = 0.25,
                   snap_fraction: float = 0.1, max_scale_change: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """A template's markers carried onto one image's blobs.

    The image motion is taken as a similarity (rotation, translation, a
    scale near one: the template was cut from a frame of the same
    microscope). Correspondences are unknown, so ``cv2.estimateAffinePartial2D``
    alone does not apply: every pair of template markers against every pair
    of blobs as far apart (within ``max_scale_change``) gives a hypothesis;
    the one that lands the most markers near a blob wins, and
    ``cv2.estimateAffinePartial2D`` refits it on those.

    Parameters
    ----------
    template_px : (m, 2) ndarray
        Marker centres in the template, px (:func:`template_markers`).
    blob_px : (n, 2) ndarray
        Blob centres in the image, px.
    tol_fraction : float
        A marker lands on a blob within this share of the template's median
        nearest-neighbour spacing, while the motion is fitted.
    snap_fraction : float
        The same share for the final motion's markers: one this close to a
        blob takes the blob's position.
    max_scale_change : float
        Largest relative change of scale from the template to the image.

    Returns
    -------
    placed : (m, 2) ndarray
        Every template marker in the image, px: its blob where it landed,
        carried by the fitted motion where not (hidden); NaN when fewer than
        half of them (and three) land: fewer land by chance on stray blobs.
    landed : (m,) bool ndarray
    """
    template_px, blob_px = np.asarray(template_px, float), np.asarray(blob_px, float)
    placed, none = np.full(template_px.shape, np.nan), np.zeros(len(template_px), dtype=bool)
    if len(template_px) < 3 or len(blob_px) < 3:
        return placed, none
    tol_px = tol_fraction * float(np.median(cKDTree(template_px).query(template_px, k=2)[0][:, 1]))
    a, b = np.triu_indices(len(template_px), 1)
    c, d = np.nonzero(~np.eye(len(blob_px), dtype=bool))
    ab, cd = template_px[b] - template_px[a], blob_px[d] - blob_px[c]
    ratio = np.linalg.norm(cd, axis=1)[None] / np.linalg.norm(ab, axis=1)[:, None]
    i, j = np.nonzero(np.abs(ratio - 1) <= max_scale_change)
    if len(i) == 0:
        return placed, none
    angle = np.arctan2(cd[j, 1], cd[j, 0]) - np.arctan2(ab[i, 1], ab[i, 0])
    scale = ratio[i, j]
    linear = scale[:, None, None] * np.stack([np.stack([np.cos(angle), -np.sin(angle)], -1),
                                              np.stack([np.sin(angle), np.cos(angle)], -1)], -2)
    shift = blob_px[c[j]] - np.einsum("hij,hj->hi", linear, template_px[a[i]])
    moved = np.einsum("hij,mj->hmi", linear, template_px) + shift[:, None]
    needed = max(3, -(-len(template_px) // 2))
    tree = cKDTree(blob_px)
    distance, _ = tree.query(moved.reshape(-1, 2), distance_upper_bound=tol_px)
    best = int(np.argmax(np.isfinite(distance).reshape(len(moved), -1).sum(axis=1)))
    carried = moved[best]
    for _ in range(2):
        distance, onto = tree.query(carried, distance_upper_bound=tol_px)
        landed = np.isfinite(distance)
        if landed.sum() < needed:
            return placed, none
        motion, _ = cv2.estimateAffinePartial2D(template_px[landed], blob_px[onto[landed]], method=cv2.LMEDS)
        if motion is None:
            return placed, none
        carried = template_px @ motion[:, :2].T + motion[:, 2]
    # Snapped only where the fitted motion lands a marker close: a blob further off is a half-hidden marker's, or
    # another object's, and the motion carries the marker better (on the lab's images 3-6.5 px off where hidden).
    distance, onto = tree.query(carried, distance_upper_bound=snap_fraction * tol_px / tol_fraction)
    landed = np.isfinite(distance)
    if landed.sum() < needed:
        return placed, none
    placed = np.where(landed[:, None], blob_px[np.minimum(onto, len(blob_px) - 1)], carried)
    return placed, landed


def template_reference_px(rig: StereoRig, detections: Mapping[str, Any], template_left_px: np.ndarray,
                          template_right_px: np.ndarray, *, max_epipolar_px: float = 2.0,
                          source: str = "Color_Markers/Background/template*.png") -> tuple[np.ndarray, np.ndarray]:
    """The templates' markers placed in one stereo view: the start of the background's layout.

    Each camera's template is placed (:func:`place_template`) on the frame
    with the most background blobs in both cameras, and the placed markers
    are paired by the epipolar constraint.

    Parameters
    ----------
    rig : StereoRig
    detections : mapping
        As read from detections.h5.
    template_left_px, template_right_px : (m, 2) ndarray
        Marker centres of each camera's template, px of the template.
    max_epipolar_px : float
        Of :func:`stereo.match_epipolar`.
    source : str
        The template files, as an error names them.

    Returns
    -------
    (left (k, 2), right (k, 2)) ndarray
        Paired distorted pixels of that frame, for :func:`build_template`'s
        ``reference_px``.

    Raises
    ------
    io.InputError
        When a template's markers land on blobs too few (see
        :func:`place_template`), or fewer than three of them pair.
    """
    left, right = blobs(detections, "left", "background"), blobs(detections, "right", "background")
    n_frames = frame_count(detections)
    counts = np.minimum(np.bincount(left["frame"], minlength=n_frames), np.bincount(right["frame"], minlength=n_frames))
    frame = int(np.argmax(counts))
    placed = []
    for side, found, template in (("left", left, template_left_px), ("right", right, template_right_px)):
        here, landed = place_template(template, found["xy"][found["frame"] == frame])
        if not np.isfinite(here).all():
            raise io.InputError(
                f"{source}: the {side} template's {len(template)} markers land on {landed.sum()} of the "
                f"{counts[frame]} or more background blobs of frame {frame} (expected half of them or more: the "
                "template a crop of a marker probability image of this microscope, at its scale)")
        placed.append(here)
    pairs = stereo.match_epipolar(rig, placed[0], placed[1], max_epipolar_px=max_epipolar_px)
    if len(pairs) < 3:
        raise io.InputError(
            f"{source}: of the templates' {len(placed[0])} and {len(placed[1])} markers placed on frame {frame}, "
            f"{len(pairs)} pair across the cameras (expected 3 or more within {max_epipolar_px:g} px of their "
            "epipolar lines: the left and right templates cut from one stereo view)")
    return placed[0][pairs[:, 0]], placed[1][pairs[:, 1]]


def build_template(
    rig: StereoRig,
    detections: Mapping[str, Any],
    marker_count: int,
    *,
    reference_px: tuple[np.ndarray, np.ndarray] | None = None,
    max_frames: int = 40,
    max_epipolar_px: float = 2.0,
    tolerance_mm: float = 0.5,
    depth_mm: float | None = None,
    depth_gate_mm: float = 12.0,
    track_gate_mm: float = 1.5,
    min_matches: int = 4,
    min_spacing_mm: float = 2.5,
    min_seen_fraction: float = 0.1,
    max_unseen: int = 2,
    stray_ratio: float = 0.5,
    kind: str = "background",
) -> tuple[np.ndarray, dict[str, Any]]:
    """The background markers' 3D layout, from frames that each show some of them.

    No frame needs to show every marker. The frame with the most stereo
    pairs is the reference: its triangulated points are the layout, in its
    left-camera coordinates. The layout is tracked from there frame to frame
    in both directions (:func:`_track_reference`: predicted at the previous
    frame's pose, associated within ``track_gate_mm``, Kabsch; RANSAC by
    :func:`correspond_rigid` only when tracking fails). Up to ``max_frames``
    tracked frames, spread over the video, are brought into the layout's
    coordinates, so every frame adds the markers it shows, hidden in the
    reference or not; their points are clustered (DBSCAN, radius
    ``tolerance_mm``, three points at least) and the ``marker_count``
    clusters seen in most frames are the markers (a
    spurious blob is not rigidly consistent across frames). Their template
    position is the per-marker median after two rounds of generalised
    Procrustes.

    Parameters
    ----------
    rig : StereoRig
    detections : mapping
        As read from detections.h5.
    marker_count : int
        Background markers on the rigid object.
    reference_px : (left (m, 2), right (m, 2)), optional
        Distorted pixels of the markers in one stereo view (e.g. the blobs of
        template_left.png / template_right.png, in full-frame coordinates);
        they start the layout instead of the reference frame's points.
    max_frames : int
        Tracked frames, spread over the video, clustered and averaged at most.
    max_epipolar_px, tolerance_mm : float
        Stereo matching gate (px) and rigid-consistency tolerance (mm).
    depth_mm : float, optional
        Depth of the holder (left-camera z, mm); default
        :func:`background_depth`, the mode of the candidate pairs' depths.
    depth_gate_mm : float
        Stereo pairs farther than this from ``depth_mm`` are not considered,
        mm (half the holder's plausible depth extent plus the microscope's
        motion in depth).
    track_gate_mm : float
        Largest distance of a point from its predicted marker between frames,
        mm (the microscope's motion between frames; under half the markers'
        spacing).
    min_matches : int
        Fewer layout markers matched: the frame is not tracked (twice as
        many for a fresh start by RANSAC).
    min_spacing_mm : float
        A cluster this close to one seen more often is that marker's blob,
        displaced while the marker was partly hidden, mm (under the markers'
        spacing).
    min_seen_fraction : float
        A marker must be seen in at least this fraction of the frames used
        (the instrument may hide it in the others); and only
        ``marker_count`` clusters may be.
    max_unseen : int
        Up to this many of the ``marker_count`` markers may be missing (the
        instrument can hide one for a whole session): their template rows
        are NaN, with a warning.
    stray_ratio : float
        A pile beyond the ``marker_count`` seen most is an error (a wrong
        ``marker_count``) when seen in at least this fraction of as many
        frames as the least seen marker kept; below it, it is left out with
        a warning.

    Returns
    -------
    template : (marker_count, 3) ndarray
        mm, left-camera coordinates of the reference frame; NaN rows, last,
        for markers never seen.
    info : dict
        ``reference_frame`` (-1 for ``reference_px``), ``frames_used`` (list,
        the frames clustered and averaged), ``frames_tracked`` (int),
        ``seen_fraction`` (marker_count,) fraction of the frames used that
        show each marker, ``rms_mm`` (scatter of the aligned frames about the
        template), ``depth_mm`` (the depth gate's centre), ``start_pose``
        (4, 4) template -> first tracked frame, a prediction for
        :func:`fit_background`.

    Raises
    ------
    io.InputError
        When no frame shows ``min_matches`` markers (not all in one row) in
        both cameras, or not exactly ``marker_count`` rigidly consistent
        markers are seen in ``min_seen_fraction`` of the frames used (up to
        ``max_unseen`` fewer are allowed).
    """
    n_frames = frame_count(detections)
    left = _FrameBlobs(rig, detections, "left", kind, n_frames)
    right = _FrameBlobs(rig, detections, "right", kind, n_frames)
    if depth_mm is None:
        depth_mm = background_depth(rig, left, right, depth_gate_mm=depth_gate_mm, max_epipolar_px=max_epipolar_px)
    points, start = _all_stereo_points(rig, left, right, max_epipolar_px, depth_mm, depth_gate_mm)
    counts = np.diff(start)
    best_frame = int(np.argmax(counts)) if n_frames else -1
    best_count = int(counts[best_frame]) if n_frames else 0
    seen = f"at most {best_count} (frame {best_frame})" if best_count else "none"
    if best_count < max(min_matches, 3):
        raise io.InputError(
            f"detections: no frame shows {max(min_matches, 3)} or more background markers in both cameras "
            f"(stereo pairs seen: {seen}); check the background colour model and background.marker_count")

    reference_frame, pose = best_frame, np.eye(4)
    layout = points[start[best_frame]:start[best_frame + 1]]
    if reference_px is not None:
        reference_frame, layout = -1, stereo.triangulate(rig, *reference_px)
        pose, _ = correspond_rigid(layout, points[start[best_frame]:start[best_frame + 1]], tolerance_mm=tolerance_mm)
        if not np.isfinite(pose).all():
            raise io.InputError(
                f"the template images' {len(layout)} background markers are not found rigidly in frame {best_frame} "
                f"({best_count} stereo pairs); check Color_Markers/Background/template_left.png and template_right.png")
    poses = _track_reference(layout, points, start, best_frame, pose, gate_mm=track_gate_mm,
                             tolerance_mm=tolerance_mm, min_matches=min_matches)
    tracked = np.array(sorted(poses), dtype=int)
    if len(tracked) == 0:
        raise io.InputError(
            f"detections: the background markers cannot be tracked from frame {best_frame} ({best_count} stereo "
            f"pairs): fewer than {min_matches} of them, or all in one row, in every frame")
    used = tracked[np.unique(np.linspace(0, len(tracked) - 1, min(max_frames, len(tracked))).round().astype(int))]
    frame_of = np.concatenate([np.full(counts[f], f) for f in used])
    cloud = np.concatenate([rigid.apply(np.linalg.inv(poses[f]), points[start[f]:start[f + 1]]) for f in used])
    # Density clustering: a marker's points pile up over the frames, a partly hidden marker's displaced
    # centres trail off its pile, a spurious blob lands somewhere new each time.
    label = DBSCAN(eps=tolerance_mm, min_samples=3).fit_predict(cloud)
    clusters = np.unique(label[label >= 0])
    support = np.array([len(np.unique(frame_of[label == c])) for c in clusters]) / len(used)
    centre = np.array([np.median(cloud[label == c], axis=0) for c in clusters]).reshape(-1, 3)
    kept = []
    for c in np.argsort(-support, kind="stable"):
        # A pile this close to a better-seen one is that marker's blob, displaced while partly hidden.
        if all(np.linalg.norm(centre[c] - centre[k]) > min_spacing_mm for k in kept):
            kept.append(c)
    ranked, fraction, centre = clusters[kept], support[kept], centre[kept]
    n_seen = min(int((fraction >= min_seen_fraction).sum()), marker_count)
    if n_seen < marker_count - max_unseen or n_seen < max(min_matches, 3):
        consistent = int((fraction >= min_seen_fraction).sum())
        none_whole = f"; no frame shows all {marker_count} in both cameras (stereo pairs seen: {seen})" \
            if best_count < marker_count else ""
        raise io.InputError(
            f"detections: {marker_count} background markers expected (background.marker_count in session.yaml), "
            f"but over {len(used)} frames only {consistent} rigidly consistent markers are seen in "
            f"{min_seen_fraction:.0%} of them or more ({marker_count - max_unseen} needed, background.max_unseen in "
            f"the config; most seen: "
            f"{', '.join(f'{v:.0%}' for v in fraction[:marker_count + 1])}){none_whole}; check "
            "background.marker_count")
    stray = len(ranked) > marker_count and fraction[marker_count] >= min_seen_fraction
    if stray and fraction[marker_count] < stray_ratio * fraction[marker_count - 1]:
        # Seen far less often than every marker kept: a blob displaced while something half hid a marker, or
        # a reflection, not a marker that background.marker_count leaves out.
        warnings.warn(
            f"detections: a pile of background blobs seen in {fraction[marker_count]:.0%} of {len(used)} frames, "
            f"beside {marker_count} markers seen in {fraction[marker_count - 1]:.0%} or more, is left out; "
            "check background.marker_count if the holder has more markers", stacklevel=2)
    elif stray:
        raise io.InputError(
            f"detections: {marker_count} background markers expected (background.marker_count in session.yaml), "
            f"but over {len(used)} frames {int((fraction >= min_seen_fraction).sum())} rigidly consistent markers "
            f"are seen in {min_seen_fraction:.0%} of them or more (most seen: "
            f"{', '.join(f'{v:.0%}' for v in fraction[:marker_count + 1])}); check background.marker_count")
    if n_seen < marker_count:
        warnings.warn(
            f"detections: {marker_count - n_seen} of the {marker_count} background markers (background.marker_count "
            f"in session.yaml) are never seen rigidly over {len(used)} frames (hidden all session?); they are NaN "
            "in every frame", stacklevel=2)
    order = np.argsort(np.linalg.norm(centre[:n_seen] - layout.mean(0), axis=1), kind="stable")
    markers, template = ranked[:n_seen][order], centre[:n_seen][order]
    frames = np.full((len(used), n_seen, 3), np.nan)
    row = np.searchsorted(used, frame_of)
    for column, c in enumerate(markers):
        # Nearest first, so that of two blobs of one marker in one frame the nearer is kept.
        member = np.flatnonzero(label == c)
        member = member[np.argsort(-np.linalg.norm(cloud[member] - template[column], axis=1))]
        frames[row[member], column] = cloud[member]
    for _ in range(2):
        for r in np.flatnonzero(np.isfinite(frames[:, :, 0]).sum(1) >= 3):
            pose, _ = rigid.fit_rigid_robust(frames[r], template, inlier_mm=0.5 * tolerance_mm)
            frames[r] = rigid.apply(pose, frames[r])
        # The median: a partly hidden marker's blob centre, off by up to a marker radius, is an outlier.
        template = np.nanmedian(frames, axis=0)
    residual = np.linalg.norm(frames - template, axis=2)
    rms = float(np.sqrt(np.nanmean(residual ** 2)))
    # The template stays in the layout's coordinates up to the Procrustes rounds' small drift.
    start_pose = poses[tracked[0]] @ rigid.fit_rigid(template, centre[:n_seen][order])
    unseen = np.full((marker_count - n_seen, 3), np.nan)
    seen_fraction = np.concatenate([fraction[:n_seen][order], np.zeros(marker_count - n_seen)])
    info = {"reference_frame": reference_frame, "frames_used": used.tolist(), "frames_tracked": len(tracked),
            "seen_fraction": seen_fraction, "rms_mm": rms, "depth_mm": float(depth_mm), "start_pose": start_pose}
    return np.concatenate([template, unseen]), info


def _track_reference(layout, points, start, reference, pose, *, gate_mm, tolerance_mm, min_matches):
    """Pose of the reference layout in every frame it can be tracked to, from ``reference`` both ways.

    Each frame starts from the previous frame's pose; only when that fails
    (a bump beyond the gate, or a stretch of frames with too few markers)
    is the pose found afresh by :func:`correspond_rigid`.

    Returns
    -------
    dict
        Frame -> (4, 4) layout -> frame pose.
    """
    n_frames = len(start) - 1
    poses = {}
    for frames in (range(reference, n_frames), range(reference - 1, -1, -1)):
        previous = pose if frames.start == reference else poses.get(reference, pose)
        for frame in frames:
            here = points[start[frame]:start[frame + 1]]
            if len(here) < min_matches:
                continue
            result = _track_layout(layout, here, previous, gate_mm=gate_mm, tolerance_mm=tolerance_mm,
                                   min_matches=min_matches)
            if result is None and len(here) >= 2 * min_matches:
                # Without a prediction few markers may match the layout in more than one way: ask for more.
                fresh, _ = correspond_rigid(layout, here, tolerance_mm=tolerance_mm)
                if np.isfinite(fresh).all():
                    result = _track_layout(layout, here, fresh, gate_mm=gate_mm, tolerance_mm=tolerance_mm,
                                           min_matches=2 * min_matches)
            if result is not None:
                previous = poses[frame] = result[0]
    return poses


# ----------------------------------------------------------------- fitting

def fit_background(
    rig: StereoRig,
    detections: Mapping[str, Any],
    template: np.ndarray,
    *,
    gate_px: float = 25.0,
    tight_gate_px: float = 3.0,
    reject_px: float = 1.5,
    min_markers: int = 3,
    min_markers_fresh: int = 5,
    max_rms_px: float = 1.5,
    gauss_newton_steps: int = 3,
    max_epipolar_px: float = 2.0,
    tolerance_mm: float = 0.5,
    depth_mm: float | None = None,
    depth_gate_mm: float = 12.0,
    start_pose: np.ndarray | None = None,
    kind: str = "background",
) -> dict[str, np.ndarray]:
    """Fit the template in every frame; every marker gets an image position.

    Per frame: predict the pose from the last fitted frame; assign blobs
    to predicted projections within ``gate_px`` in each camera (Hungarian);
    Kabsch on the markers seen in both cameras (outliers rejected); assign
    again within ``tight_gate_px`` at that pose; Gauss-Newton on the
    reprojection error of every assigned blob in both cameras, dropping
    blobs off by more than ``reject_px``. Without a usable previous pose
    (frame 0, or when tracking fails) the pose comes from
    :func:`correspond_rigid` on the frame's triangulated stereo pairs, taken
    only when it matches ``min_markers_fresh`` markers or more. A fit whose
    markers seen in both cameras lie in one row is rejected: it leaves the
    pose free to turn about the row.

    Parameters
    ----------
    rig : StereoRig
    detections : mapping
        As read from detections.h5.
    template : (m, 3) ndarray
        From :func:`build_template`, mm.
    gate_px : float
        Largest distance of a blob from its predicted marker, px (covers the
        microscope's motion between frames).
    tight_gate_px, reject_px : float
        Association gate at the estimated pose, and largest reprojection
        residual of a blob kept in the fit, px.
    min_markers : int
        Fewer markers seen in both cameras: the frame is not fitted.
    min_markers_fresh : int
        Fewer markers matched by a fresh start: the frame is not fitted
        (without a prediction, three or four markers fit the template in
        several ways).
    max_rms_px : float
        Larger RMS reprojection error of the fit: the frame is not fitted.
    gauss_newton_steps : int
        Reprojection refinement steps at most (0: Kabsch on triangulated
        markers only); they stop once the update is negligible.
    max_epipolar_px, tolerance_mm, depth_mm, depth_gate_mm
        As :func:`build_template`, for the fresh starts; the depth gate is
        centred on the last fitted frame's holder depth once there is one.
    start_pose : (4, 4) ndarray, optional
        Predicted template -> frame 0 pose (``build_template``'s
        ``info["start_pose"]``), saving the fresh start there.

    Returns
    -------
    dict
        ``background`` (n_frames, m, 3) mm, left-camera coordinates of each
        frame, triangulated from ``background_px_left/right``
        (n_frames, m, 2) distorted px: the assigned blob where observed, else
        the fitted template's projection; ``background_observed_left/right``
        (n_frames, m) bool; ``background_fitted`` (n_frames, m, 3) the posed
        template; ``background_pose`` (n_frames, 4, 4) template -> frame;
        ``background_fit_ok`` (n_frames,) bool; ``background_rms_px``
        (n_frames,). NaN where the fit failed, and for the template's NaN
        rows (markers never seen).
    """
    template = np.asarray(template, dtype=float)
    known = np.isfinite(template).all(1)
    # A marker never seen while the template was built has no place to fit: it stays NaN in every frame.
    template = template[known]
    m = len(template)
    n_frames = frame_count(detections)
    left = _FrameBlobs(rig, detections, "left", kind, n_frames)
    right = _FrameBlobs(rig, detections, "right", kind, n_frames)
    poses = np.full((n_frames, 4, 4), np.nan)
    rms = np.full(n_frames, np.nan)
    index_left = np.full((n_frames, m), -1)
    index_right = np.full((n_frames, m), -1)
    cameras = _pinholes(rig)
    settings = dict(tight_gate_px=tight_gate_px, reject_px=reject_px, min_markers=min_markers,
                    max_rms_px=max_rms_px, steps=gauss_newton_steps, spread_mm=2 * tolerance_mm)
    previous = None if start_pose is None else np.asarray(start_pose, dtype=float)
    if depth_mm is None:
        depth_mm = background_depth(rig, left, right, depth_gate_mm=depth_gate_mm, max_epipolar_px=max_epipolar_px)
    for frame in range(n_frames):
        sl, sr = left(frame), right(frame)
        obs_left, obs_right = left.und[sl], right.und[sr]
        result = None
        if previous is not None:
            result = _track(rig, cameras, template, previous, obs_left, obs_right, gate_px, **settings)
        if result is None:
            points = _stereo_points(rig, left, right, frame, max_epipolar_px, depth_mm, depth_gate_mm)
            start, matched = correspond_rigid(template, points, tolerance_mm=tolerance_mm)
            # Without a prediction a few markers can match the template in several ways: ask for more.
            if np.isfinite(start).all() and (matched >= 0).sum() >= min_markers_fresh:
                result = _settle(rig, cameras, template, start, obs_left, obs_right, **settings)
        if result is None:
            continue
        previous, index_left[frame], index_right[frame], rms[frame] = result
        poses[frame] = previous
        depth_mm = float(np.median(rigid.apply(previous, template)[:, 2]))
        index_left[frame][index_left[frame] >= 0] += sl.start
        index_right[frame][index_right[frame] >= 0] += sr.start

    ok = np.isfinite(poses[:, 0, 0])
    fitted = np.einsum("fij,mj->fmi", poses[:, :3, :3], template) + poses[:, None, :3, 3]
    flat = fitted.reshape(-1, 3)
    px = {}
    for side, found, index in (("left", left, index_left), ("right", right, index_right)):
        projected = np.full((n_frames * m, 2), np.nan)
        valid = np.isfinite(flat[:, 0])
        projected[valid] = rig.project(flat[valid], side)
        projected = projected.reshape(n_frames, m, 2)
        observed = index >= 0
        projected[observed] = found.xy[index[observed]]
        px[side] = (projected, observed)
    background = stereo.triangulate(rig, px["left"][0].reshape(-1, 2), px["right"][0].reshape(-1, 2))
    failed = n_frames - int(ok.sum())
    if failed:
        first = np.flatnonzero(~ok)[:5].tolist()
        warnings.warn(
            f"background template not fitted in {failed} of {n_frames} frames (first: {first}); "
            f"fewer than {min_markers} markers found in both cameras there: those frames are NaN",
            stacklevel=2,
        )
    per_marker = {
        "background": background.reshape(n_frames, m, 3),
        "background_px_left": px["left"][0],
        "background_px_right": px["right"][0],
        "background_observed_left": px["left"][1],
        "background_observed_right": px["right"][1],
        "background_fitted": fitted,
    }
    for name, values in per_marker.items():
        every = np.full((n_frames, len(known)) + values.shape[2:], False if values.dtype == bool else np.nan)
        every[:, known] = values
        per_marker[name] = every
    return {
        **per_marker,
        "background_pose": poses,
        "background_fit_ok": ok,
        "background_rms_px": rms,
    }


def _track(rig, cameras, template, previous, obs_left, obs_right, gate_px, **settings):
    """Pose from the previous frame's pose, or None when tracking fails."""
    min_markers = settings["min_markers"]
    predicted_left, predicted_right = _pose_projections(cameras, template, previous)
    a_left = _associate(predicted_left, obs_left, gate_px)
    a_right = _associate(predicted_right, obs_right, gate_px)
    both = (a_left >= 0) & (a_right >= 0)
    if both.sum() < min_markers:
        return None
    far_left = ~(np.linalg.norm(predicted_left - _gather(obs_left, a_left), axis=1) <= settings["tight_gate_px"])
    far_right = ~(np.linalg.norm(predicted_right - _gather(obs_right, a_right), axis=1) <= settings["tight_gate_px"])
    if (~far_left & ~far_right).sum() >= max(min_markers, 0.5 * both.sum()):
        # Little motion: the tight association at this pose would be the same, without the few blobs off it
        # (displaced by partial occlusion, or strays next to a hidden marker).
        return _settle(rig, cameras, template, previous, obs_left, obs_right,
                       assigned=(np.where(far_left, -1, a_left), np.where(far_right, -1, a_right)), **settings)
    xyz = stereo.triangulate(rig, obs_left[a_left[both]], obs_right[a_right[both]], undistorted=True)
    pose, inliers = rigid.fit_rigid_robust(template[both], xyz)
    if not np.isfinite(pose).all() or inliers.sum() < min_markers:
        return None
    return _settle(rig, cameras, template, pose, obs_left, obs_right, **settings)


def _gather(observed: np.ndarray, assigned: np.ndarray) -> np.ndarray:
    """(m, 2) assigned blob per marker, NaN where none."""
    out = np.full((len(assigned), 2), np.nan)
    hit = assigned >= 0
    out[hit] = observed[assigned[hit]]
    return out


def _settle(rig, cameras, template, pose, obs_left, obs_right, *, tight_gate_px, reject_px, min_markers, max_rms_px,
            steps, spread_mm, assigned=None):
    """Tight association at ``pose`` (unless ``assigned``), refinement, outlier rejection.

    Returns (pose, assigned_left, assigned_right, rms_px), or None with too few markers.
    """
    if assigned is None:
        predicted_left, predicted_right = _pose_projections(cameras, template, pose)
        assigned = _associate(predicted_left, obs_left, tight_gate_px), \
            _associate(predicted_right, obs_right, tight_gate_px)
    a_left, a_right = (a.copy() for a in assigned)
    for _ in range(2):
        both = (a_left >= 0) & (a_right >= 0)
        if both.sum() < min_markers:
            return None
        seen_left, seen_right = _gather(obs_left, a_left), _gather(obs_right, a_right)
        if steps:
            pose = _refine_pose(cameras, template, pose, seen_left, seen_right, steps)
        else:
            xyz = stereo.triangulate(rig, seen_left[both], seen_right[both], undistorted=True)
            pose = rigid.fit_rigid(template[both], xyz)
        if not np.isfinite(pose).all():
            return None
        predicted_left, predicted_right = _pose_projections(cameras, template, pose)
        residual_left = np.linalg.norm(predicted_left - seen_left, axis=1)
        residual_right = np.linalg.norm(predicted_right - seen_right, axis=1)
        outlier_left, outlier_right = residual_left > reject_px, residual_right > reject_px
        if not (outlier_left.any() or outlier_right.any()):
            break
        a_left[outlier_left], a_right[outlier_right] = -1, -1
    residuals = np.concatenate([residual_left[a_left >= 0], residual_right[a_right >= 0]])
    both = (a_left >= 0) & (a_right >= 0)
    frame_rms = float(np.sqrt(np.mean(residuals ** 2))) if len(residuals) else np.inf
    if both.sum() < min_markers or frame_rms > max_rms_px or _in_a_row(template[both], spread_mm):
        return None
    return pose, a_left, a_right, frame_rms


# ----------------------------------------------------------------- points3d

def locate_markers(
    rig: StereoRig,
    detections: Mapping[str, Any],
    marker_count: int,
    *,
    template: np.ndarray | None = None,
    reference_px: tuple[np.ndarray, np.ndarray] | None = None,
    template_images_px: tuple[np.ndarray, np.ndarray] | None = None,
    template_source: str = "Color_Markers/Background/template*.png",
    max_epipolar_px: float = 2.0,
    min_disparity_px: float | None = None,
    max_disparity_px: float | None = None,
    working_distance_mm: float | None = None,
    refine_triangulation: bool = False,
    template_frames: int = 40,
    track_gate_mm: float = 1.5,
    min_seen_fraction: float = 0.1,
    max_unseen: int = 2,
    stray_ratio: float = 0.5,
    gate_px: float = 25.0,
    tight_gate_px: float = 3.0,
    reject_px: float = 1.5,
    min_markers: int = 3,
    min_markers_fresh: int = 5,
    max_rms_px: float = 1.5,
    gauss_newton_steps: int = 3,
    tolerance_mm: float = 0.5,
    depth_gate_mm: float = 12.0,
) -> dict[str, np.ndarray]:
    """Everything points3d.h5 holds: the fitted background and the tool points.

    Parameters
    ----------
    rig : StereoRig
    detections : mapping
        As read from detections.h5.
    marker_count : int
        Background markers (session.yaml ``background.marker_count``).
    template : (m, 3) ndarray, optional
        A known layout; else built by :func:`build_template`
        (from ``reference_px`` when given).
    template_images_px : (left (m, 2), right (m, 2)) ndarray, optional
        Marker centres of the session's template images (:func:`template_markers`),
        px of each template: without ``reference_px``, placed in the video
        (:func:`template_reference_px`) to start the layout.
    template_source : str
        The template files, as an error names them.
    Other parameters are those of :func:`stereo.match_epipolar`,
    :func:`build_template` and :func:`fit_background`.

    Returns
    -------
    dict
        The datasets of :func:`fit_background`, ``background_template``
        (m, 3), and ``tool_xyz`` (k, 3) mm, ``tool_frame`` (k,),
        ``tool_px_left``, ``tool_px_right`` (k, 2) distorted px,
        ``tool_reprojection_px`` (k,), ``tool_index_left``,
        ``tool_index_right`` (k,) rows of detections.h5's tool arrays.
    """
    n_frames = frame_count(detections)
    depth_mm = background_depth(rig, _FrameBlobs(rig, detections, "left", "background", n_frames),
                                _FrameBlobs(rig, detections, "right", "background", n_frames),
                                depth_gate_mm=depth_gate_mm, max_epipolar_px=max_epipolar_px)
    start_pose = None
    if template is None and reference_px is None and template_images_px is not None:
        reference_px = template_reference_px(rig, detections, *template_images_px, max_epipolar_px=max_epipolar_px,
                                             source=template_source)
    if template is None:
        template, info = build_template(rig, detections, marker_count, reference_px=reference_px,
                                        max_frames=template_frames, max_epipolar_px=max_epipolar_px,
                                        tolerance_mm=tolerance_mm, depth_mm=depth_mm, depth_gate_mm=depth_gate_mm,
                                        track_gate_mm=track_gate_mm, min_seen_fraction=min_seen_fraction,
                                        max_unseen=max_unseen, stray_ratio=stray_ratio)
        start_pose = info["start_pose"]
    points = fit_background(rig, detections, template, gate_px=gate_px, tight_gate_px=tight_gate_px,
                            reject_px=reject_px, min_markers=min_markers, min_markers_fresh=min_markers_fresh,
                            max_rms_px=max_rms_px, gauss_newton_steps=gauss_newton_steps,
                            max_epipolar_px=max_epipolar_px, tolerance_mm=tolerance_mm, depth_mm=depth_mm,
                            depth_gate_mm=depth_gate_mm, start_pose=start_pose)
    points["background_template"] = np.asarray(template, dtype=float)
    tool_left, tool_right = blobs(detections, "left", "tool"), blobs(detections, "right", "tool")
    pairs = stereo.match_epipolar(rig, tool_left["xy"], tool_right["xy"], left_frame=tool_left["frame"],
                                  right_frame=tool_right["frame"], max_epipolar_px=max_epipolar_px,
                                  min_disparity_px=min_disparity_px, max_disparity_px=max_disparity_px,
                                  working_distance_mm=working_distance_mm)
    px_left, px_right = tool_left["xy"][pairs[:, 0]], tool_right["xy"][pairs[:, 1]]
    xyz = stereo.triangulate(rig, px_left, px_right, refine=refine_triangulation)
    points.update({
        "tool_xyz": xyz.reshape(-1, 3),
        "tool_frame": tool_left["frame"][pairs[:, 0]],
        "tool_px_left": px_left.reshape(-1, 2),
        "tool_px_right": px_right.reshape(-1, 2),
        "tool_reprojection_px": stereo.reprojection_error(rig, xyz, px_left, px_right),
        "tool_index_left": tool_left["index"][pairs[:, 0]],
        "tool_index_right": tool_right["index"][pairs[:, 1]],
    })
    return points


def write_points3d(path: str | os.PathLike, points: Mapping[str, np.ndarray], *, session: str,
                   params: Mapping[str, Any]) -> Path:
    """Write :func:`locate_markers`' output as points3d.h5 (atomically)."""
    ok = np.asarray(points["background_fit_ok"], bool)
    return io.write_h5(path, dict(points), session=session, params=params,
                attrs={"n_frames": len(ok), "background_fitted_fraction": float(ok.mean()) if len(ok) else 0.0,
                       "marker_count": int(np.shape(points["background"])[1])})
