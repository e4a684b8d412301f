"""The instrument: a rigid model of its green markers, tracked in every frame.

The model is learnt from the session itself: triangulated green points are
linked frame to frame into short tracks, tracks whose mutual distances stay
constant belong to one rigid body, and the body seen most is the instrument;
given the annotated frames, only bodies with points on their marker masks
count (a second green instrument, held in view all session, may be seen
more than the one annotated).
Its marker set is then fitted every frame to whichever markers are visible,
each marker keeping its identity (its row in the model). The association is
gated by the position predicted from the previous pose (carried through the
microscope motion), so a second instrument or stray blobs do not pull the
fit. The prediction turns on at the rate of the recent frames of three or
more markers: during a run of pairs the instrument may roll tens of degrees
about the pair's axis, which two points cannot give. With two matched
markers the position comes from the pair and the orientation from the
prediction, turned by the smallest rotation that aligns the pair. A start
frame's markers may fit the model in several labellings (a nearly symmetric
triple, dots nearly evenly spaced on a thin shaft): each is followed through
the session and the one matching the most points is kept, so that one
frame's noise does not name the markers wrongly for the whole session.

Given the rig and each point's pixels, every pose is then refined on the
matched markers' pixels in both cameras (:mod:`tremor.tool_poses`), and the
model's markers are fitted to them together with the poses of the frames of
three or more markers (a bundle adjustment: fitted in turn, markers and
rolls trade errors). The position stays each frame's own: the whole set's
centroid lies off the shaft's line and swings with the rotation.
Markers never seen with the seed frame's are added where unmatched points of
frames posed from three markers (else two) gather in the model's
coordinates, failing that along a linked track that no marker matches (a
marker seen only beside a pair, whose roll is extrapolated, scatters too
widely to gather), when ``marker_count`` is known. While tracking, a point
continuing a linked track keeps the marker its track was matched to: a
pair's roll drifts, and its prediction may then gate the wrong dots, or an
acquisition rename them.

``method="longest_track"`` reproduces the original prototype instead:
nearest-neighbour linking of the triangulated points, longest track kept.
"""
from __future__ import annotations

import collections
import itertools
import os
import warnings
from typing import Any, Mapping, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from tremor import io
from tremor.calibration import StereoRig
from tremor.bundle import apply_per_frame, interpolate_transforms
from tremor.rigid import apply, fit_rigid, fit_rigid_robust
from tremor.tool_poses import linearise, project_pair, refine_poses


def _by_frame(tool_frame: np.ndarray, n_frames: int) -> list[np.ndarray]:
    """Indices of the points of each frame."""
    order = np.argsort(tool_frame, kind="stable")
    bounds = np.searchsorted(tool_frame[order], np.arange(n_frames + 1))
    return [order[bounds[i]:bounds[i + 1]] for i in range(n_frames)]


def _check_points(tool_xyz, tool_frame, n_frames):
    tool_xyz = np.asarray(tool_xyz, dtype=float).reshape(-1, 3)
    tool_frame = np.asarray(tool_frame).astype(int).ravel()
    if len(tool_frame) != len(tool_xyz):
        raise io.InputError(f"tool_frame has {len(tool_frame)} entries but tool_xyz has {len(tool_xyz)} points")
    if len(tool_frame) and (tool_frame.min() < 0 or tool_frame.max() >= n_frames):
        raise io.InputError(f"tool_frame must lie in [0, {n_frames}), found {tool_frame.min()}..{tool_frame.max()}")
    finite = np.isfinite(tool_xyz).all(1)
    return tool_xyz[finite], tool_frame[finite]


def _check_pixels(tool_xyz, tool_px_left, tool_px_right):
    """Each camera's pixels of the finite points (as :func:`_check_points` keeps them)."""
    tool_xyz = np.asarray(tool_xyz, dtype=float).reshape(-1, 3)
    if tool_px_left is None or tool_px_right is None:
        raise io.InputError("refining the instrument's pose on pixels needs tool_px_left and tool_px_right")
    finite = np.isfinite(tool_xyz).all(1)
    pixels = []
    for name, px in (("tool_px_left", tool_px_left), ("tool_px_right", tool_px_right)):
        px = np.asarray(px, dtype=float)
        if px.shape != (len(tool_xyz), 2):
            raise io.InputError(f"{name} must be ({len(tool_xyz)}, 2), one pixel per tool_xyz point; got {px.shape}")
        pixels.append(px[finite])
    return pixels


def link_tracks(tool_xyz: np.ndarray, tool_frame: np.ndarray, n_frames: int, *, link_mm: float = 1.0,
                max_skip: int = 0, skip_cost_mm: float = 0.0) -> np.ndarray:
    """Nearest-neighbour linking of points frame to frame (the original's tracks).

    Parameters
    ----------
    tool_xyz : (k, 3) ndarray
        Points, mm.
    tool_frame : (k,) int ndarray
        Frame of each point.
    n_frames : int
    link_mm : float
        Largest distance between a point and its successor, mm.
    max_skip : int
        Frames a track may miss and still be continued (0: consecutive
        frames only, as the original).
    skip_cost_mm : float
        Added to the distance per frame a track has missed when choosing
        which track a point continues, mm: a marker passing where another
        hid a few frames ago continues its own track.

    Returns
    -------
    (k,) int ndarray
        Track id of each point.
    """
    track = np.full(len(tool_xyz), -1)
    last_point, last_frame = [], []
    for i, current in enumerate(_by_frame(tool_frame, n_frames)):
        active = [t for t in range(len(last_frame)) if i - last_frame[t] <= max_skip + 1]
        if active and len(current):
            previous = np.array([last_point[t] for t in active])
            distance = np.linalg.norm(previous[:, None] - tool_xyz[current][None], axis=2)
            missed = i - 1 - np.array([last_frame[t] for t in active])
            cost = distance + skip_cost_mm * missed[:, None]
            rows, cols = linear_sum_assignment(np.where(distance <= link_mm, cost, 1e6))
            keep = distance[rows, cols] <= link_mm
            track[current[cols[keep]]] = np.array(active)[rows[keep]]
        for p in current:
            if track[p] < 0:
                track[p] = len(last_frame)
                last_point.append(None)
                last_frame.append(i)
            last_point[track[p]] = tool_xyz[p]
            last_frame[track[p]] = i
    return track


def _rigid_groups(tool_xyz, tool_frame, track, *, min_overlap, rigid_tol_mm, seeds=5):
    """Groups of tracks moving as one rigid body; (n_tracks,) group label, -1 outside every group.

    Grown greedily from each of the longest tracks: a track joins when its
    distance to some member stays constant and to no member varies. Unlike
    connected components, one spurious link cannot merge two instruments.
    """
    ids, lengths = np.unique(track, return_counts=True)
    long_ids = ids[lengths >= min_overlap][np.argsort(-lengths[lengths >= min_overlap], kind="stable")]
    frames = {t: tool_frame[track == t] for t in long_ids}
    points = {t: tool_xyz[track == t] for t in long_ids}

    def relation(a, b):
        return _track_relation(frames[a], points[a], frames[b], points[b], min_overlap=min_overlap,
                               rigid_tol_mm=rigid_tol_mm)

    n = int(track.max()) + 1 if len(track) else 0
    labels = np.full(n, -1)
    for group, seed in enumerate(long_ids[:seeds]):
        if labels[seed] >= 0:
            continue
        members = [seed]
        for candidate in long_ids:
            if candidate in members or labels[candidate] >= 0:
                continue
            relations = [relation(candidate, m) for m in members]
            if 1 in relations and -1 not in relations:
                members.append(candidate)
        labels[members] = group
    return labels


def _track_relation(frames_a, points_a, frames_b, points_b, *, min_overlap, rigid_tol_mm):
    """Two tracks (frames (n,), points (n, 3) mm each): 1 rigid, -1 not, 0 sharing fewer than ``min_overlap`` frames.

    Rigid: the standard deviation of their distance over the shared frames is
    within ``rigid_tol_mm``.
    """
    common, ia, ib = np.intersect1d(frames_a, frames_b, return_indices=True)
    if len(common) < min_overlap:
        return 0
    return 1 if np.std(np.linalg.norm(points_a[ia] - points_b[ib], axis=1)) <= rigid_tol_mm else -1


def learn_tool_model(
    tool_xyz: np.ndarray,
    tool_frame: np.ndarray,
    n_frames: int,
    *,
    marker_count: int | None = None,
    T_to_first: np.ndarray | None = None,
    link_mm: float = 1.0,
    max_skip: int = 5,
    skip_cost_mm: float = 0.1,
    min_overlap: int = 30,
    rigid_tol_mm: float = 0.15,
    gate_mm: float = 1.0,
    grow_cluster_mm: float = 0.3,
    grow_min_frames: int = 8,
    refinements: int = 2,
    turn_smoothness_deg: float | None = 0.3,
    rig: StereoRig | None = None,
    tool_px_left: np.ndarray | None = None,
    tool_px_right: np.ndarray | None = None,
    annotated: Sequence[tuple[int, np.ndarray]] = (),
) -> np.ndarray:
    """Learn the instrument's rigid marker set from the session.

    Parameters
    ----------
    tool_xyz : (k, 3) ndarray
        Every triangulated green blob, mm, its frame's left-camera coordinates.
    tool_frame : (k,) int ndarray
        Frame of each point.
    n_frames : int
    marker_count : int, optional
        Markers on the instrument (session.yaml ``tool.marker_count``); learnt
        when not given.
    T_to_first : (n_frames, 4, 4) ndarray, optional
        Microscope motion; linking is done in frame 0's coordinates when given.
    link_mm : float
        Linking distance between consecutive frames, mm.
    max_skip : int
        Frames a marker may be missing and its track still continue.
    skip_cost_mm : float
        Linking cost per missed frame, mm (see :func:`link_tracks`).
    min_overlap : int
        Frames two tracks must share to be compared (half as many for a track
        of no rigid group against the modelled instrument's, while the model
        is short of ``marker_count``).
    rigid_tol_mm : float
        Largest standard deviation of the distance between two tracks of one
        rigid body, mm.
    gate_mm : float
        Association gate of the refining :func:`track_tool` passes, mm.
    grow_cluster_mm : float
        With ``marker_count`` given, a marker missing from the seed frame is
        added where unmatched points
        of posed frames gather within this distance in the model's
        coordinates, mm.
    grow_min_frames : int
        Frames such a gathering must span.
    refinements : int
        Passes of tracking, averaging in the model's coordinates and growing;
        while markers are still being added, one more pass after each that
        added one (up to ``marker_count`` more).
    turn_smoothness_deg : float or None
        Of the tracking passes' pixel refinement (see :func:`refine_poses`).
    rig : StereoRig, optional
        With ``tool_px_left`` and ``tool_px_right``: poses and marker positions
        are refined on the pixels (see :func:`track_tool`).
    tool_px_left, tool_px_right : (k, 2) ndarray, optional
    annotated : sequence of (frame, (h, w) bool ndarray)
        The instrument's annotated frames (``Color_Markers/Tool``: frame
        number and marker mask, from either camera). With the pixels given
        and a point on a mask, only the rigid bodies with points on a mask
        are candidates, the one with most of them first; when none of the
        tracks on a mask is in a rigid group, the longest of them with the
        tracks rigid beside it over ``min_overlap // 2`` frames is one.

    Returns
    -------
    (n_markers, 3) ndarray
        Marker positions in the model's own coordinates (centred on their
        centroid), mm; (0, 3) with a warning when no rigid set of at least two
        markers is seen.
    """
    if rig is not None:
        tool_px_left, tool_px_right = _check_pixels(tool_xyz, tool_px_left, tool_px_right)
    tool_xyz, tool_frame = _check_points(tool_xyz, tool_frame, n_frames)
    linked = apply_per_frame(T_to_first[tool_frame], tool_xyz) if T_to_first is not None else tool_xyz
    track = link_tracks(linked, tool_frame, n_frames, link_mm=link_mm, max_skip=max_skip, skip_cost_mm=skip_cost_mm)
    labels = _rigid_groups(tool_xyz, tool_frame, track, min_overlap=min_overlap, rigid_tol_mm=rigid_tol_mm)
    point_group = labels[track] if len(track) else np.zeros(0, dtype=int)
    on_mask = (_on_annotation(tool_frame, tool_px_left, tool_px_right, annotated)
               if tool_px_left is not None else np.zeros(len(tool_frame), bool))
    sizes = np.bincount(labels[labels >= 0]) if (labels >= 0).any() else np.zeros(0, int)
    if on_mask.any() and not any(sizes[g] >= 2 for g in np.unique(point_group[on_mask & (point_group >= 0)])):
        # The annotated instrument's tracks make no rigid group (its dots seen mostly in pairs, their tracks cut
        # short where another instrument hides them): the longest of them, with the tracks rigid beside it over a
        # shorter overlap, is its group, so that the other instrument's is not taken for it.
        marked = sorted(np.unique(track[on_mask]).tolist(), key=lambda t: -int((track == t).sum()))
        for t in marked:
            beside = _rigid_beside(tool_xyz, tool_frame, track, [c for c in range(len(labels)) if c != t], [t],
                                   min_overlap=min_overlap // 2, rigid_tol_mm=rigid_tol_mm)
            if beside:
                labels[[t, *beside]] = labels.max() + 1
                point_group = labels[track]
                break
    best, best_score = None, (0, 0)
    for group in np.unique(labels[labels >= 0]):
        members = np.flatnonzero(labels == group)
        if len(members) < 2:
            continue
        in_group = point_group == group
        # With annotations, only a body with points on them: another instrument crossing the annotated one may
        # have a few there too, so the most such points wins.
        score = (int(on_mask[in_group].sum()), int(in_group.sum()))
        if on_mask.any() and score[0] == 0:
            continue
        if score > best_score:
            best, best_score = group, score
    if best is None:
        warnings.warn("no rigid set of two or more tool markers is seen together; the instrument cannot be modelled",
                      stacklevel=2)
        return np.zeros((0, 3))
    in_group = point_group == best
    per_frame = np.bincount(tool_frame[in_group], minlength=n_frames)
    if marker_count is not None and (per_frame == marker_count).any():
        seed_frame = int(np.flatnonzero(per_frame == marker_count)[0])
    else:
        seed_frame = int(np.argmax(per_frame))
    model = tool_xyz[in_group & (tool_frame == seed_frame)]
    model = model - model.mean(0)
    pixels = dict(rig=rig, tool_px_left=tool_px_left, tool_px_right=tool_px_right) if rig is not None else {}
    passes, grown = 0, False
    # A marker added in the last pass is matched and fitted only by a further one; markers seen mostly in pairs
    # are added one pass at a time.
    while passes < refinements or (grown and passes < refinements + (marker_count or 0)):
        passes += 1
        fitted = track_tool(model, tool_xyz, tool_frame, n_frames, T_to_first=T_to_first, gate_mm=gate_mm,
                            max_gap=0, start_frame=seed_frame, link_mm=link_mm, link_skip=max_skip,
                            link_skip_cost_mm=skip_cost_mm, turn_smoothness_deg=turn_smoothness_deg, **pixels)
        model = _model_from_poses(model, tool_xyz, tool_frame, fitted, min_markers=3)
        # A marker added where the instrument's points never come again (placed from a wrongly posed run) would only
        # shift the centroid: dropped, and its place left to be grown anew.
        model, fitted = _drop_unmatched(model, fitted, tool_frame, min_points=3)
        before = len(model)
        if marker_count is not None and len(model) < marker_count:
            # Frames posed from a pair carry its roll from the previous frame: their points land off the marker.
            for posed_from in (3, 2):
                model = _grow_model(model, tool_xyz, tool_frame, track, fitted, gate_mm=gate_mm,
                                    cluster_mm=grow_cluster_mm, min_frames=grow_min_frames, max_markers=marker_count,
                                    min_markers=posed_from)
        if marker_count is not None and len(model) == before < marker_count and passes >= refinements:
            # Only once gatherings add no more: a track's median, from frames posed from a pair, is the rougher
            # place. The instrument's own tracks first: two frames posed from three markers or more place one better
            # than any number posed from a pair (the roll carried drifts: 0.7-1.7 mm off on a rendered session). Then
            # the tracks of no rigid group rigid to them over a shorter overlap (a marker of a chain of pairs, seen
            # with the posed ones a few frames only); any other track of no rigid group (seen with the others too
            # briefly to be grouped) needs as many frames as a gathering.
            sizes = np.bincount(labels[labels >= 0])
            own = set(np.flatnonzero(labels == best).tolist())
            alone = np.flatnonzero((labels < 0) | (sizes[np.maximum(labels, 0)] == 1) & (labels != best))
            beside = _rigid_beside(tool_xyz, tool_frame, track, alone, sorted(own), min_overlap=min_overlap // 2,
                                   rigid_tol_mm=rigid_tol_mm)
            needed = {**{t: (2, 3) for t in sorted(own)}, **{t: (3, 3) for t in beside},
                      **{int(t): (grow_min_frames,) * 2 for t in alone if t not in beside}}
            model = _grow_from_tracks(model, tool_xyz, tool_frame, track, needed, fitted, grouped=own, gate_mm=gate_mm,
                                      rigid_tol_mm=rigid_tol_mm)
        grown = len(model) > before
        if rig is not None:
            model = _refine_model(model, rig, tool_px_left, tool_px_right, tool_frame, fitted)
        model = model - model.mean(0)
    if marker_count is not None and len(model) < marker_count:
        warnings.warn(f"only {len(model)} of the instrument's {marker_count} markers are seen in both cameras with "
                      f"others (at most {per_frame.max()} together); modelling {len(model)}", stacklevel=2)
    return model


def _model_from_poses(model, tool_xyz, tool_frame, fitted, *, min_markers):
    """Every frame's matched markers carried into the model's coordinates, median per marker (generalised Procrustes)."""
    matched = fitted["marker_index"] >= 0
    use = matched & (fitted["n_markers_used"] >= min_markers)[tool_frame]
    body = np.full((len(tool_xyz), 3), np.nan)
    body[use] = apply_per_frame(np.linalg.inv(fitted["pose"][tool_frame[use]]), tool_xyz[use])
    return np.array([np.median(body[use & (fitted["marker_index"] == j)], axis=0)
                     if (use & (fitted["marker_index"] == j)).any() else model[j] for j in range(len(model))])


def _grow_model(model, tool_xyz, tool_frame, track, fitted, *, gate_mm, cluster_mm, min_frames, max_markers,
                min_markers=2, min_fraction=0.6):
    """Markers never seen with the seed frame's: unmatched points that stay at one place in the model's coordinates.

    Only points of frames posed from ``min_markers`` or more known markers are used. A
    gathering is kept when most of its tracks' points fall in it: a
    second instrument or stray blob, moving in those coordinates, gathers
    only for a while along its track.
    """
    posed = np.isfinite(fitted["pose"]).all((1, 2)) & (fitted["n_markers_used"] >= min_markers)
    candidate = np.flatnonzero((fitted["marker_index"] < 0) & posed[tool_frame])
    body = apply_per_frame(np.linalg.inv(fitted["pose"][tool_frame[candidate]]), tool_xyz[candidate])
    if len(model):
        keep = np.linalg.norm(body[:, None] - model[None], axis=2).min(1) > gate_mm
        body, candidate = body[keep], candidate[keep]
    frame, track = tool_frame[candidate], track[candidate]
    if len(body) == 0:
        return model
    neighbours = cKDTree(body).query_ball_point(body, cluster_mm)
    support = np.array([len(np.unique(frame[row])) for row in neighbours])
    taken = np.zeros(len(body), dtype=bool)
    for best in np.argsort(-support, kind="stable"):
        if support[best] < min_frames or (max_markers is not None and len(model) >= max_markers):
            break
        members = np.array([j for j in neighbours[best] if not taken[j]], dtype=int)
        if len(np.unique(frame[members])) < min_frames:
            continue
        own_tracks = np.isin(track, track[members]) & ~taken
        if len(members) < min_fraction * own_tracks.sum():
            continue
        model = np.vstack([model, np.median(body[members], axis=0)])
        # Its scattered points beyond cluster_mm are its own too, not a marker beside it.
        taken |= np.linalg.norm(body - model[-1], axis=1) <= gate_mm
        taken[members] = True
    return model


def _on_annotation(tool_frame, tool_px_left, tool_px_right, annotated):
    """(k,) bool: the point's pixel, left or right, lies on its frame's annotated marker mask."""
    hit = np.zeros(len(tool_frame), bool)
    for frame, mask in annotated:
        here = np.flatnonzero(tool_frame == frame)
        for px in (tool_px_left[here], tool_px_right[here]):
            col, row = np.round(np.nan_to_num(px, nan=-1.0)).astype(int).T
            inside = (col >= 0) & (row >= 0) & (col < mask.shape[1]) & (row < mask.shape[0])
            hit[here[inside]] |= mask[row[inside], col[inside]]
    return hit


def _grow_from_tracks(model, tool_xyz, tool_frame, track, needed, fitted, *, grouped, gate_mm, rigid_tol_mm,
                      min_fraction=0.6):
    """A marker from a linked track that no model marker matches, placed at its median in the model's coordinates.

    A marker seen with the modelled ones only in frames posed from a pair
    lands wherever the pair's roll, carried from the prediction, puts it: its
    points scatter too widely to gather (:func:`_grow_model`), yet its track
    (one marker followed frame to frame) names it. ``needed`` maps each
    candidate track, in order, to the frames it must be unmatched in, posed
    from three or more markers and from two: its points in the first are
    used when that many exist, else those in both; it is added when
    ``min_fraction`` of those lie within ``gate_mm`` of their median (not two
    markers linked into one), the median lies beyond ``gate_mm`` of every
    marker and, for a track not in ``grouped`` (the instrument's rigid
    group), its distance to each matched marker seen in that many of those
    frames varies by at most ``rigid_tol_mm`` (standard deviation; a second
    instrument's does more, whatever the roll). The first such track is
    added, one only: the next is placed from the poses it changes.
    """
    posed = np.isfinite(fitted["pose"]).all((1, 2))
    matched = np.flatnonzero(fitted["marker_index"] >= 0)
    point_of = {(f, r): k for f, r, k in zip(tool_frame[matched], fitted["marker_index"][matched], matched)}
    for t, counts in needed.items():
        own = (track == t) & (fitted["marker_index"] < 0) & posed[tool_frame]
        for posed_from, min_frames in zip((3, 2), counts):
            use = np.flatnonzero(own & (fitted["n_markers_used"] >= posed_from)[tool_frame])
            if len(np.unique(tool_frame[use])) >= min_frames:
                break
        else:
            continue
        body = apply_per_frame(np.linalg.inv(fitted["pose"][tool_frame[use]]), tool_xyz[use])
        centre = np.median(body, axis=0)
        if (np.linalg.norm(body - centre, axis=1) <= gate_mm).mean() < min_fraction:
            continue
        if t not in grouped and not _rigid_to_model(tool_xyz, tool_frame, use, point_of, len(model), min_frames,
                                                    rigid_tol_mm):
            continue
        if len(model) and np.linalg.norm(model - centre, axis=1).min() <= gate_mm:
            continue
        return np.vstack([model, centre])
    return model


def _rigid_beside(tool_xyz, tool_frame, track, candidates, members, *, min_overlap, rigid_tol_mm):
    """The candidate tracks rigid to one of ``members`` at least and to none not (see :func:`_track_relation`).

    A shorter ``min_overlap`` than the grouping's: only a track left out of
    every rigid group, and placed only when the model is still short of
    markers, is tested against the modelled instrument's tracks.
    """
    lengths = np.bincount(track)
    tracks = {t: (tool_frame[track == t], tool_xyz[track == t])
              for t in [*members, *(c for c in candidates if lengths[c] >= min_overlap)]}
    beside = []
    for t in candidates:
        if lengths[t] < min_overlap:
            continue
        relations = [_track_relation(*tracks[t], *tracks[m], min_overlap=min_overlap, rigid_tol_mm=rigid_tol_mm)
                     for m in members]
        if 1 in relations and -1 not in relations:
            beside.append(int(t))
    return beside


def _drop_unmatched(model, fitted, tool_frame, *, min_points):
    """The model without markers matched in fewer than ``min_points`` points; ``fitted`` renumbered to match."""
    index = fitted["marker_index"]
    keep = np.bincount(index[index >= 0], minlength=len(model)) >= min_points
    if keep.all():
        return model, fitted
    index = np.where(index >= 0, np.where(keep, np.cumsum(keep) - 1, -1)[np.maximum(index, 0)], -1)
    used = np.bincount(tool_frame[index >= 0], minlength=len(fitted["n_markers_used"]))
    return model[keep], dict(fitted, marker_index=index, n_markers_used=used)


def _rigid_to_model(tool_xyz, tool_frame, use, point_of, n_markers, min_frames, rigid_tol_mm):
    """Whether the points ``use`` keep a constant distance to the matched markers.

    Each marker matched (``point_of``: (frame, model row) -> point) in
    ``min_frames`` or more of their frames counts, and one at least must: the
    distance's standard deviation within ``rigid_tol_mm``.
    """
    spread = []
    for row in range(n_markers):
        pairs = [(k, point_of[f, row]) for k, f in zip(use, tool_frame[use]) if (f, row) in point_of]
        if len(pairs) >= min_frames:
            a, b = np.array(pairs).T
            spread.append(np.std(np.linalg.norm(tool_xyz[a] - tool_xyz[b], axis=1)))
    return bool(spread) and max(spread) <= rigid_tol_mm


def _refine_model(model, rig, tool_px_left, tool_px_right, tool_frame, fitted, *, iterations=8, huber_px=0.6,
                  pixel_sigma_px=0.2, prior_mm=0.5):
    """The model's markers and the poses of frames of three or more markers, fitted together to their pixels.

    A bundle adjustment (Levenberg-Marquardt, Huber, the poses eliminated by
    their Schur complement). Re-fitting the markers with the poses held and
    the poses with the markers held, in turn, converges slowly: the roll about
    the shaft is weakly given by dots nearly on its line, and the markers'
    errors and the rolls' trade against each other; on rendered sessions'
    exact pixels that left the markers 0.07-0.10 mm RMS off, the joint fit
    0.0002 mm. Each marker is held loosely to where it starts (``prior_mm``,
    weighed as one observation of ``pixel_sigma_px`` noise): that fixes the
    set's own frame, free otherwise, and keeps a marker seen from few
    directions from running along its line of sight. The poses found are
    not returned: :func:`track_tool` fits them again with the new model.

    Parameters
    ----------
    model : (m, 3) ndarray
        Start, model coordinates, mm.
    rig : StereoRig
    tool_px_left, tool_px_right : (k, 2) ndarray
        Each point's detected (distorted) pixel in each camera.
    tool_frame : (k,) int ndarray
    fitted : dict
        :func:`track_tool`'s result: ``pose`` (the start), ``marker_index``,
        ``n_markers_used``.
    iterations : int
    huber_px, pixel_sigma_px : float
        As :func:`refine_poses`.
    prior_mm : float

    Returns
    -------
    (m, 3) ndarray
        Marker positions, model coordinates, mm.
    """
    pose = fitted["pose"]
    use = (fitted["marker_index"] >= 0) & np.isfinite(pose[tool_frame]).all((1, 2))
    use &= (fitted["n_markers_used"] >= 3)[tool_frame]
    use &= np.isfinite(tool_px_left).all(1) & np.isfinite(tool_px_right).all(1)
    model = np.array(model, dtype=float)
    if not use.any():
        return model
    frames, frame = np.unique(tool_frame[use], return_inverse=True)
    marker = fitted["marker_index"][use]
    observed = np.hstack([tool_px_left[use], tool_px_right[use]])
    n_frames, n_markers = len(frames), len(model)
    rotation0, translation0 = Rotation.from_matrix(pose[frames, :3, :3]), pose[frames, :3, 3]
    seen = np.repeat(np.bincount(marker, minlength=n_markers) >= 2, 3)
    start = model.copy()
    strength = (pixel_sigma_px / prior_mm) ** 2
    state = np.zeros((n_frames, 6))

    def project(state, points):
        rotation = Rotation.from_rotvec(state[:, :3]) * rotation0
        return project_pair(rig, rotation[frame].apply(points[marker]) + translation0[frame] + state[frame, 3:])

    def cost(state, model):
        norm = np.linalg.norm((observed - project(state, model)).reshape(-1, 2, 2), axis=2)
        robust = np.where(norm <= huber_px, norm ** 2, 2 * huber_px * norm - huber_px ** 2).sum()
        return robust + strength * np.sum((model - start) ** 2)

    # Levenberg-Marquardt: a frame's roll is weakly given, and plain Gauss-Newton steps overshoot it. By hand rather
    # than least_squares: on test_model_and_poses_fitted_together's shaft its "trf" with the sparse Jacobian (lsmr)
    # took 110-130 iterations with tight lsmr tolerances and did not converge in 200 with the defaults, where these
    # Schur-complement steps take 8; its exact solvers need the dense Jacobian (six columns a frame).
    damping, current = 1e-3, cost(state, model)
    for _ in range(iterations):
        residual, jf, weight = linearise(lambda x: project(x, model), state, observed, huber_px)
        _, jm, _ = linearise(lambda x: project(state, x), model, observed, huber_px)
        h_ff = np.zeros((n_frames, 6, 6))
        g_f = np.zeros((n_frames, 6))
        np.add.at(h_ff, frame, np.einsum("kri,kr,krj->kij", jf, weight, jf))
        np.add.at(g_f, frame, np.einsum("kri,kr,kr->ki", jf, weight, residual))
        h_fm = np.zeros((n_frames, n_markers, 6, 3))
        np.add.at(h_fm, (frame, marker), np.einsum("kri,kr,krj->kij", jf, weight, jm))
        h_fm = h_fm.transpose(0, 2, 1, 3).reshape(n_frames, 6, 3 * n_markers)
        h_mm = np.zeros((3 * n_markers, 3 * n_markers))
        g_m = np.zeros((n_markers, 3))
        blocks = np.zeros((n_markers, 3, 3))
        np.add.at(blocks, marker, np.einsum("kri,kr,krj->kij", jm, weight, jm))
        np.add.at(g_m, marker, np.einsum("kri,kr,kr->ki", jm, weight, residual))
        for j in range(n_markers):
            h_mm[3 * j:3 * j + 3, 3 * j:3 * j + 3] = blocks[j]
        h_mm += strength * np.eye(3 * n_markers)
        g_m = g_m.ravel() - strength * (model - start).ravel()
        for _ in range(10):
            h_ff_inv = np.linalg.inv(h_ff + damping * np.einsum("fii->fi", h_ff)[:, :, None] * np.eye(6))
            schur = h_mm + damping * np.diag(np.diag(h_mm)) - np.einsum("fai,fab,fbj->ij", h_fm, h_ff_inv, h_fm)
            rhs = g_m - np.einsum("fai,fab,fb->i", h_fm, h_ff_inv, g_f)
            step = np.zeros(3 * n_markers)
            step[seen] = np.linalg.solve(schur[np.ix_(seen, seen)], rhs[seen])
            trial_state = state + np.einsum("fab,fb->fa", h_ff_inv, g_f - np.einsum("fai,i->fa", h_fm, step))
            trial_model = model + step.reshape(n_markers, 3)
            trial = cost(trial_state, trial_model)
            if trial < current:
                state, model, current, damping = trial_state, trial_model, trial, damping / 3
                break
            damping *= 4
        else:
            break
    return model


def _align_pair(previous_rotation, model_pair, observed_pair):
    """Previous orientation turned by the smallest rotation taking the model pair's direction onto the observed one."""
    predicted = previous_rotation @ (model_pair[1] - model_pair[0])
    observed = observed_pair[1] - observed_pair[0]
    turn, _ = Rotation.align_vectors(observed[None], predicted[None])
    return turn.as_matrix() @ previous_rotation


def _associate(predicted, points, gate_mm):
    """Model rows and point rows matched one to one within ``gate_mm`` of the predicted markers."""
    if len(points) == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    distance = np.linalg.norm(predicted[:, None] - points[None], axis=2)
    rows, cols = linear_sum_assignment(np.where(distance <= gate_mm, distance, 1e6))
    keep = distance[rows, cols] <= gate_mm
    return rows[keep], cols[keep]


def _labellings(model, points, tol_mm, *, limit=500):
    """Every distinct labelling of the points by a distance-consistent triple, refitted on all it matches.

    Returns
    -------
    list of (transform, rows, cols, residual_mm)
        One per distinct set of (model row, point row) matches of three or
        more markers, most matches first, then smallest RMS residual.
    """
    if len(points) < 3 or len(model) < 3:
        return []
    model_triples = np.array(list(itertools.combinations(range(len(model)), 3)))
    point_triples = np.array(list(itertools.permutations(range(len(points)), 3)))

    def sides(xyz, triples):
        a, b, c = xyz[triples[:, 0]], xyz[triples[:, 1]], xyz[triples[:, 2]]
        return np.stack([np.linalg.norm(a - b, axis=1), np.linalg.norm(b - c, axis=1), np.linalg.norm(a - c, axis=1)], 1)

    mismatch = np.abs(sides(model, model_triples)[:, None] - sides(points, point_triples)[None]).max(2)
    mi, pi = np.nonzero(mismatch <= tol_mm)
    found = {}
    for m, p in zip(mi[:limit], pi[:limit]):
        transform = fit_rigid(model[model_triples[m]], points[point_triples[p]])
        rows, cols = _associate(apply(transform, model), points, 2 * tol_mm)
        if len(rows) < 3:
            continue
        key = tuple(sorted(zip(rows.tolist(), cols.tolist())))
        if key in found:
            continue
        transform = fit_rigid(model[rows], points[cols])
        residual = float(np.sqrt(np.mean(np.sum((apply(transform, model[rows]) - points[cols]) ** 2, axis=1))))
        found[key] = (transform, rows, cols, residual)
    return sorted(found.values(), key=lambda c: (-len(c[1]), c[3]))


def _acquire(model, points, tol_mm, near=None, posed=None, reach_mm=np.inf):
    """Pose from distance-consistent triples (no prediction needed); None when no triple fits.

    Only labellings whose centroid lies within ``reach_mm`` of ``near`` (a
    predicted centroid) and whose rotation is within ``posed`` (rotation
    (3, 3), largest turn from it, degrees) are taken. The labelling matching
    most markers wins, then the one turned least from ``posed``'s rotation
    (another instrument's dots close by fit the model in another
    orientation, and so does a nearly symmetric set turned end for end),
    then the one nearest ``near``, then the best fitting.
    """
    def key(c):
        distance = 0.0 if near is None else float(np.linalg.norm(apply(c[0], model.mean(0)) - near))
        turn = 0.0 if posed is None else _turn_deg(c[0][:3, :3], posed[0])
        return (-len(c[1]), turn, distance, c[3])

    keys = [(key(c), c) for c in _labellings(model, points, tol_mm)]
    keys = [(k, c) for k, c in keys if k[2] <= reach_mm and (posed is None or k[1] <= posed[1])]
    return min(keys, key=lambda item: item[0])[1][0] if keys else None


def track_tool(
    model: np.ndarray,
    tool_xyz: np.ndarray,
    tool_frame: np.ndarray,
    n_frames: int,
    *,
    T_to_first: np.ndarray | None = None,
    gate_mm: float = 1.0,
    inlier_mm: float = 0.3,
    max_gap: int = 3,
    start_frame: int | None = None,
    rig: StereoRig | None = None,
    tool_px_left: np.ndarray | None = None,
    tool_px_right: np.ndarray | None = None,
    pixel_sigma_px: float = 0.2,
    rotation_prior_deg: float = 2.0,
    turn_smoothness_deg: float | None = 0.3,
    marker_weights: bool = True,
    max_labellings: int = 6,
    ambiguous_mm: float = 0.1,
    link_mm: float = 1.0,
    link_skip: int = 5,
    link_skip_cost_mm: float = 0.1,
) -> dict[str, np.ndarray]:
    """Fit the rigid model every frame to whichever of its markers are visible.

    Parameters
    ----------
    model : (n_markers, 3) ndarray
        From :func:`learn_tool_model`, mm.
    tool_xyz : (k, 3) ndarray
        Every triangulated green blob, mm, its frame's left-camera coordinates.
    tool_frame : (k,) int ndarray
    n_frames : int
    T_to_first : (n_frames, 4, 4) ndarray, optional
        Microscope motion: the prediction from the previous pose follows it,
        and short gaps are filled in frame 0's coordinates.
    gate_mm : float
        A point is matched to a marker only within this distance of the
        marker's predicted position, mm.
    inlier_mm : float
        Residual below which a matched marker is always kept by the rigid
        fit, mm.
    max_gap : int
        Gaps of at most this many frames between tracked frames are filled by
        interpolating the pose (and flagged); longer gaps stay NaN.
    start_frame : int, optional
        Frame where tracking starts; earlier frames are tracked backwards.
        By default the frame where the most markers fit the model best (with
        few markers seen, or markers evenly spaced along the shaft, a poor
        start can name them wrongly for as long as they stay in view).
    rig : StereoRig, optional
        With ``tool_px_left`` and ``tool_px_right`` (points3d's, one row per
        ``tool_xyz`` point): each pose is refined by :func:`refine_poses` on
        the markers' pixels.
    tool_px_left, tool_px_right : (k, 2) ndarray, optional
    pixel_sigma_px, rotation_prior_deg : float
    turn_smoothness_deg : float or None
    marker_weights : bool
        See :func:`refine_poses`.
    max_labellings : int
        Labellings of the start frame's markers (by distance-consistent
        triples, best fitting first) each followed through the session; the
        one matching the most points over the session is kept, so a start
        frame that fits a nearly symmetric marker set as well turned end for
        end does not name the markers wrongly for the whole session.
    ambiguous_mm : float
        Only labellings matching as many markers as the best and fitting
        within this RMS distance of it are followed, mm.
    link_mm, link_skip, link_skip_cost_mm : float, int, float
        Points are linked frame to frame in frame 0's coordinates as by
        :func:`link_tracks` (``link_mm``, ``max_skip``, ``skip_cost_mm``); a
        point continuing a track keeps the marker its track was last matched
        to, unless the prediction matches three or more markers otherwise.

    Returns
    -------
    dict
        ``centroid_raw`` (n_frames, 3) centroid of the whole marker set, mm,
        each frame's left-camera coordinates (NaN where not tracked);
        ``pose`` (n_frames, 4, 4) model to left camera (NaN where not
        tracked); ``n_markers_used`` (n_frames,) matched markers;
        ``centroid_covariance`` (n_frames, 3, 3) covariance of
        ``centroid_raw`` from the pixel refinement (see
        :func:`refine_poses`), mm^2, each frame's left-camera coordinates
        (NaN where not refined on pixels: no ``rig``, not tracked, filled);
        ``filled`` (n_frames,) bool; ``marker_index`` (k,) model row matched
        by each input point, -1 for unmatched (the finite points, in order).
    """
    model = np.asarray(model, dtype=float).reshape(-1, 3)
    pixels = _check_pixels(tool_xyz, tool_px_left, tool_px_right) if rig is not None else None
    tool_xyz, tool_frame = _check_points(tool_xyz, tool_frame, n_frames)
    motion = np.tile(np.eye(4), (n_frames, 1, 1)) if T_to_first is None else np.asarray(T_to_first, dtype=float)
    pose = np.full((n_frames, 4, 4), np.nan)
    used = np.zeros(n_frames, dtype=int)
    marker_index = np.full(len(tool_xyz), -1)
    by_frame = _by_frame(tool_frame, n_frames)
    if len(model) >= 2:
        if start_frame is None:
            start_frame = _start_frame(model, tool_xyz, by_frame, tol_mm=inlier_mm)
        # A start frame's markers may fit the model in several labellings (a triple nearly symmetric, dots evenly
        # spaced): each is followed through the session, and the one explaining the most points wins.
        labellings = _labellings(model, tool_xyz[by_frame[start_frame]], inlier_mm)
        starts = [c[0] for c in labellings[:max_labellings]
                  if len(c[1]) == len(labellings[0][1]) and c[3] <= labellings[0][3] + ambiguous_mm]
        # A marker keeps its identity along its linked track while the set seen changes around it.
        links = link_tracks(apply_per_frame(motion[tool_frame], tool_xyz), tool_frame, n_frames, link_mm=link_mm,
                            max_skip=link_skip, skip_cost_mm=link_skip_cost_mm)
        best = None
        for start_pose in starts or [None]:
            followed = _follow(model, tool_xyz, by_frame, motion, start_frame, start_pose, links, gate_mm=gate_mm,
                               inlier_mm=inlier_mm)
            score = (followed[1].sum(), -followed[3])
            if best is None or score > best[0]:
                best = (score, followed)
        pose, used, marker_index = best[1][:3]
    tracked = used >= 2
    pose_covariance = np.full((n_frames, 6, 6), np.nan)
    if pixels is not None:
        pose, pose_covariance = refine_poses(model, pose, rig, *pixels, tool_frame, marker_index,
                                             pixel_sigma_px=pixel_sigma_px, rotation_prior_deg=rotation_prior_deg,
                                             turn_smoothness_deg=turn_smoothness_deg, marker_weights=marker_weights,
                                             return_covariance=True)
    filled = np.zeros(n_frames, dtype=bool)
    if tracked.any() and max_gap > 0:
        world = np.where(tracked[:, None, None], motion @ np.where(tracked[:, None, None], pose, np.eye(4)), np.eye(4))
        interpolated = interpolate_transforms(world, tracked)
        frames = np.flatnonzero(tracked)
        for a, b in zip(frames[:-1], frames[1:]):
            if 1 < b - a <= max_gap + 1:
                gap = np.arange(a + 1, b)
                pose[gap] = np.linalg.inv(motion[gap]) @ interpolated[gap]
                filled[gap] = True
    centroid = model.mean(0) if len(model) else np.full(3, np.nan)
    has_pose = np.isfinite(pose).all((1, 2))
    centroid_raw = np.full((n_frames, 3), np.nan)
    centroid_raw[has_pose] = apply_per_frame(pose[has_pose], np.tile(centroid, (has_pose.sum(), 1)))
    return {"centroid_raw": centroid_raw, "centroid_covariance": _centroid_covariance(pose, pose_covariance, centroid),
            "pose": pose, "n_markers_used": used, "filled": filled, "marker_index": marker_index}


def _centroid_covariance(pose, pose_covariance, centroid):
    """(n, 3, 3) covariance of ``pose @ centroid``, mm^2, from the pose's (see :func:`refine_poses`).

    A left perturbation moves the point R c + t by d_t - [R c]x d_rot.
    """
    arm = np.einsum("nij,j->ni", np.nan_to_num(pose[:, :3, :3]), centroid)
    jacobian = np.zeros((len(pose), 3, 6))
    jacobian[:, :, 3:] = np.eye(3)
    jacobian[:, 0, 1], jacobian[:, 0, 2] = arm[:, 2], -arm[:, 1]
    jacobian[:, 1, 0], jacobian[:, 1, 2] = -arm[:, 2], arm[:, 0]
    jacobian[:, 2, 0], jacobian[:, 2, 1] = arm[:, 1], -arm[:, 0]
    return jacobian @ pose_covariance @ jacobian.transpose(0, 2, 1)


# Turning faster than this, degrees per frame, is a fit gone wrong (a prediction's rate, an acquisition's turn).
_MAX_TURN_DEG = 5.0


def _follow(model, tool_xyz, by_frame, motion, start_frame, start_pose, links, *, gate_mm, inlier_mm, turn_count=8,
            max_turn_deg=_MAX_TURN_DEG):
    """Frame-to-frame tracking from ``start_frame`` (``start_pose`` its prediction, None: acquired), then backwards.

    Each prediction is the last tracked pose (or the last prediction that a
    single marker, on the track its identity came by, moved onto itself)
    carried through the microscope motion and turned on at the rate of the
    last ``turn_count`` frames of three or more markers (see
    :func:`_turn_rate`). ``links`` (k,) is each point's track
    (:func:`link_tracks`): a point on a track already matched carries that
    marker's identity into the frame (see :func:`_fit_frame`). An
    acquisition turned more than ``max_turn_deg`` per frame from the nearest
    frame of three or more markers is refused (as in :func:`_turn_rate`,
    faster is a fit gone wrong).

    Returns
    -------
    pose : (n_frames, 4, 4) ndarray
    used : (n_frames,) int ndarray
    marker_index : (k,) int ndarray
    residual_mm : float
        Sum over the tracked frames of the matched markers' RMS distance to the fitted model.
    """
    n_frames = len(by_frame)
    pose = np.full((n_frames, 4, 4), np.nan)
    used = np.zeros(n_frames, dtype=int)
    marker_index = np.full(len(tool_xyz), -1)
    residual = 0.0
    last = None
    turned = collections.deque(maxlen=turn_count)
    turned_forward = []
    row_of_link = {}
    # The pose each prediction starts from: the fitted one, or where a single marker, on its own track, pinned
    # the prediction (it gives no pose, but keeps the prediction on the instrument while it moves).
    reference = np.full((n_frames, 4, 4), np.nan)
    for i in list(range(start_frame, n_frames)) + list(range(start_frame - 1, -1, -1)):
        if i == start_frame - 1:
            last = start_frame if np.isfinite(reference[start_frame]).all() else None
            # Going backwards, the rate comes from the frames just after the start, nearest last.
            near_start = sorted(turned_forward, key=lambda item: -item[0])[-turn_count:] if turned_forward else []
            turned = collections.deque(near_start, maxlen=turn_count)
        points_index = by_frame[i]
        points = tool_xyz[points_index]
        if i == start_frame:
            predicted_pose = start_pose
        elif last is None:
            predicted_pose = None
        else:
            predicted_pose = np.linalg.inv(motion[i]) @ motion[last] @ reference[last]
            # Turning on at the rate of the recent frames that give the whole rotation: a run of pairs gives none
            # about its axis, and the instrument may roll tens of degrees meanwhile.
            turn = _turn_rate(turned, i, last)
            if turn is not None:
                predicted_pose[:3, :3] = (motion[i][:3, :3].T @ Rotation.from_rotvec(turn * (i - last)).as_matrix()
                                          @ motion[last][:3, :3] @ reference[last][:3, :3])
        known = {c: row_of_link[link] for c, link in enumerate(links[points_index]) if link in row_of_link}
        # An acquisition turned faster than that since the nearest frame of three or more markers is a fit gone
        # wrong: two of another instrument's dots and one of its own fit the model too, in another orientation.
        posed = None
        if turned:
            k, rotation = min(turned, key=lambda item: abs(item[0] - i))
            posed = (motion[i][:3, :3].T @ rotation, max_turn_deg * abs(i - k))
        transform, rows, cols = _fit_frame(model, points, predicted_pose, known, posed, gate_mm=gate_mm,
                                           inlier_mm=inlier_mm)
        if transform is None:
            if predicted_pose is not None and len(rows) == 1 and known.get(int(cols[0])) == rows[0]:
                reference[i] = predicted_pose
                reference[i, :3, 3] += points[cols[0]] - apply(predicted_pose, model[rows[0]])
                last = i
            continue
        row_of_link.update(zip(links[points_index[cols]].tolist(), rows.tolist()))
        pose[i] = reference[i] = transform
        used[i] = len(rows)
        if len(rows) >= 3:
            turned.append((i, motion[i][:3, :3] @ transform[:3, :3]))
            if i >= start_frame and i - start_frame < turn_count:
                turned_forward.append(turned[-1])
        marker_index[points_index[cols]] = rows
        residual += float(np.sqrt(np.mean(np.sum((apply(transform, model[rows]) - points[cols]) ** 2, axis=1))))
        last = i
    return pose, used, marker_index, residual


def _turn_rate(turned, frame, last, *, reach=20, max_deg=_MAX_TURN_DEG):
    """Angular velocity (rotation vector per frame, frame 0's coordinates) of recent frames of three or more markers.

    A straight line in time through the rotations ``turned`` ((frame,
    (3, 3) rotation in frame 0's coordinates) pairs) within ``reach`` frames
    of ``last``; None with fewer than three spanning three frames, or turning
    faster than ``max_deg`` per frame (a fit gone wrong).
    """
    near = [(k, rotation) for k, rotation in turned if abs(k - last) <= reach]
    if len(near) < 3:
        return None
    lag = np.array([k for k, _ in near], dtype=float)
    if np.ptp(lag) < 2:
        return None
    rotations = Rotation.from_matrix(np.array([rotation for _, rotation in near]))
    turn = (rotations * rotations[int(np.argmin(np.abs(lag - frame)))].inv()).as_rotvec()
    lag -= lag.mean()
    rate = (lag @ (turn - turn.mean(0))) / (lag @ lag)
    return rate if np.degrees(np.linalg.norm(rate)) <= max_deg else None


def _start_frame(model, tool_xyz, by_frame, *, tol_mm, candidates=30):
    """Among the frames showing the most points, the one whose acquisition matches most markers, best fitting."""
    counts = np.array([len(index) for index in by_frame])
    best, best_key = 0, None
    for i in np.argsort(-counts, kind="stable")[:candidates]:
        points = tool_xyz[by_frame[i]]
        acquired = _acquire(model, points, tol_mm)
        if acquired is None:
            continue
        rows, cols = _associate(apply(acquired, model), points, 2 * tol_mm)
        residual = np.sqrt(np.mean(np.sum((apply(acquired, model[rows]) - points[cols]) ** 2, axis=1)))
        key = (-len(rows), residual)
        if best_key is None or key < best_key:
            best, best_key = int(i), key
    return best


def _acquire_pair(model, points, tol_mm):
    """A two-marker model's pose from the point pair whose distance fits best; None when none fits within tol_mm.

    Its roll about the pair's axis is arbitrary and which end is which is a
    guess: neither moves the centroid, the pair's midpoint.
    """
    if len(points) < 2:
        return None
    i, j = np.triu_indices(len(points), 1)
    mismatch = np.abs(np.linalg.norm(points[i] - points[j], axis=1) - np.linalg.norm(model[1] - model[0]))
    best = int(np.argmin(mismatch))
    if mismatch[best] > tol_mm:
        return None
    transform = np.eye(4)
    transform[:3, :3] = _align_pair(np.eye(3), model, points[[i[best], j[best]]])
    transform[:3, 3] = points[[i[best], j[best]]].mean(0) - transform[:3, :3] @ model.mean(0)
    return transform


def _fit_frame(model, points, predicted_pose, known=None, posed=None, *, gate_mm, inlier_mm):
    """One frame's pose: gated association to the prediction, else acquisition from triples (pairs for a pair).

    ``known`` maps point rows to the model rows their tracks carry: where
    the prediction matches fewer than three markers, two or more such
    identities override it (a pair's roll drifts, and the prediction then
    gates the wrong dots), and an acquisition must agree with them.
    ``posed`` is (rotation (3, 3), largest turn from it, degrees): an
    acquisition turned further from that rotation is refused.
    """
    transform, rows, cols = None, np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    if predicted_pose is not None:
        rows, cols = _associate(apply(predicted_pose, model), points, gate_mm)
    carried_rows, carried_cols = _carried(known or {}, model, points, 2 * inlier_mm)
    known = dict(zip(carried_cols, carried_rows))
    contradicted = any(known.get(c, r) != r for r, c in zip(rows, cols))
    if len(rows) < 3 and len(carried_rows) >= 2 and (contradicted or len(carried_rows) > len(rows)):
        rows, cols = carried_rows, carried_cols
    if len(rows) < 3 and len(points) >= 3:
        near = None if predicted_pose is None else apply(predicted_pose, model.mean(0))
        acquired = _acquire(model, points, inlier_mm, near=near, posed=posed, reach_mm=5 * gate_mm)
        if acquired is not None:
            acquired_rows, acquired_cols = _associate(apply(acquired, model), points, gate_mm)
            # A triple that fits only by renaming the predicted markers (an unmodelled marker standing in, or the
            # set turned end for end) must not override a tracked pair.
            kept = dict(zip(acquired_cols, acquired_rows))
            if (len(rows) < 2 or all(kept.get(c) == r for r, c in zip(rows, cols))) and all(
                    kept.get(c, r) == r for c, r in known.items()):
                rows, cols = acquired_rows, acquired_cols
    if predicted_pose is None and len(rows) < 2 and len(model) == 2:
        predicted_pose = _acquire_pair(model, points, inlier_mm)
        if predicted_pose is not None:
            rows, cols = _associate(apply(predicted_pose, model), points, gate_mm)
    for _ in range(2):
        if len(rows) >= 3:
            transform, inliers = fit_rigid_robust(model[rows], points[cols], inlier_mm=inlier_mm)
            rows, cols = rows[inliers], cols[inliers]
        elif len(rows) == 2 and predicted_pose is not None and abs(
                np.linalg.norm(np.subtract(*points[cols])) - np.linalg.norm(np.subtract(*model[rows]))) <= 2 * inlier_mm:
            # A pair keeps its length: one of its dots with another instrument's dot beside the other rarely does.
            transform = np.eye(4)
            transform[:3, :3] = _align_pair(predicted_pose[:3, :3], model[rows], points[cols])
            transform[:3, 3] = points[cols].mean(0) - transform[:3, :3] @ model[rows].mean(0)
        else:
            return None, rows, cols
        # Re-associate with the fitted pose: markers the prediction missed may now fall inside the gate.
        rows, cols = _associate(apply(transform, model), points, gate_mm / 2)
    if len(rows) < 2:
        return None, rows, cols
    return transform, rows, cols


def _turn_deg(rotation_a, rotation_b):
    """Angle between two (3, 3) rotations, degrees."""
    cosine = (np.trace(rotation_a @ rotation_b.T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def _carried(known, model, points, tol_mm):
    """(model rows, point rows) of the identities carried by tracks; none unless one point per row, rigidly consistent.

    Two markers' tracks may be linked into one where one hides as the other
    passes near its last place: identities whose points' distances differ
    from the model's by more than ``tol_mm`` are not trusted at all.
    """
    rows = np.array(list(known.values()), dtype=int)
    cols = np.array(list(known.keys()), dtype=int)
    empty = np.zeros(0, dtype=int)
    if len(np.unique(rows)) < len(rows):
        return empty, empty
    i, j = np.triu_indices(len(rows), 1)
    mismatch = np.abs(np.linalg.norm(points[cols[i]] - points[cols[j]], axis=1)
                      - np.linalg.norm(model[rows[i]] - model[rows[j]], axis=1))
    if (mismatch > tol_mm).any():
        return empty, empty
    return rows, cols


def longest_track(tool_xyz: np.ndarray, tool_frame: np.ndarray, n_frames: int, *, link_mm: float = 1.0) -> dict:
    """The original prototype's trajectory: the longest nearest-neighbour track of single points.

    Returns
    -------
    dict
        As :func:`track_tool`: ``centroid_raw`` (n_frames, 3) the track's
        point (NaN outside it), ``n_markers_used`` (1 on the track),
        ``filled`` (all False), ``pose`` (NaN), ``centroid_covariance``
        (NaN: no pixels are given).
    """
    tool_xyz, tool_frame = _check_points(tool_xyz, tool_frame, n_frames)
    centroid_raw = np.full((n_frames, 3), np.nan)
    used = np.zeros(n_frames, dtype=int)
    if len(tool_xyz):
        track = link_tracks(tool_xyz, tool_frame, n_frames, link_mm=link_mm)
        longest = np.argmax(np.bincount(track))
        on = track == longest
        centroid_raw[tool_frame[on]] = tool_xyz[on]
        used[tool_frame[on]] = 1
    return {"centroid_raw": centroid_raw, "centroid_covariance": np.full((n_frames, 3, 3), np.nan),
            "pose": np.full((n_frames, 4, 4), np.nan), "n_markers_used": used, "filled": np.zeros(n_frames, dtype=bool)}


def trajectory(
    track: Mapping[str, np.ndarray] | None,
    T_to_first: np.ndarray,
    fps: float,
    *,
    method: str = "rigid_model",
    tool_xyz: np.ndarray | None = None,
    tool_frame: np.ndarray | None = None,
    link_mm: float = 1.0,
) -> dict[str, Any]:
    """The instrument's stabilised trajectory.

    Parameters
    ----------
    track : dict or None
        :func:`track_tool`'s result (``method="rigid_model"``); ignored for
        ``"longest_track"``.
    T_to_first : (n_frames, 4, 4) ndarray
        Microscope motion.
    fps : float
        Frame rate, Hz.
    method : {"rigid_model", "longest_track"}
        ``"longest_track"`` reproduces the original prototype from
        ``tool_xyz`` and ``tool_frame``.
    tool_xyz, tool_frame : ndarray, optional
        The triangulated tool points, for ``"longest_track"``.
    link_mm : float
        Linking distance of ``"longest_track"``, mm.

    Returns
    -------
    dict
        ``xyz`` (n_frames, 3) stabilised, frame 0's coordinates, mm;
        ``xyz_raw`` (n_frames, 3) without compensation; ``xyz_covariance``
        (n_frames, 3, 3) the measurement covariance of ``xyz`` from the
        track's ``centroid_covariance`` turned into frame 0's coordinates,
        mm^2 (the microscope motion's own error not included; NaN where the
        track has none: not tracked, filled, ``"longest_track"``); ``tracked``
        (n_frames,) bool, measured in that frame; ``filled`` (n_frames,) bool;
        ``n_markers_used``; ``insufficient`` bool; ``method``; ``fps``.
    """
    T_to_first = np.asarray(T_to_first, dtype=float)
    n_frames = len(T_to_first)
    if method == "longest_track":
        if tool_xyz is None or tool_frame is None:
            raise ValueError("method 'longest_track' needs tool_xyz and tool_frame")
        track = longest_track(tool_xyz, tool_frame, n_frames, link_mm=link_mm)
        needed = 1
    elif method == "rigid_model":
        needed = 2
    else:
        raise ValueError(f"method must be 'rigid_model' or 'longest_track', not {method!r}")
    xyz_raw = np.asarray(track["centroid_raw"], dtype=float)
    xyz = apply_per_frame(T_to_first, xyz_raw)
    covariance = track.get("centroid_covariance")
    covariance = np.full((n_frames, 3, 3), np.nan) if covariance is None else np.asarray(covariance, dtype=float)
    turn = T_to_first[:, :3, :3]
    xyz_covariance = turn @ covariance @ turn.transpose(0, 2, 1)
    tracked = (np.asarray(track["n_markers_used"]) >= needed) & ~np.asarray(track["filled"], dtype=bool)
    insufficient = not tracked.any()
    if insufficient:
        warnings.warn(f"the instrument is never seen with {needed} matched marker(s): its trajectory is all NaN "
                      "(flagged 'insufficient')", stacklevel=2)
    return {"xyz": xyz, "xyz_raw": xyz_raw, "xyz_covariance": xyz_covariance, "tracked": tracked, "filled": np.asarray(track["filled"], dtype=bool),
            "n_markers_used": np.asarray(track["n_markers_used"]), "insufficient": insufficient,
            "method": method, "fps": float(fps)}


def write_trajectory(path: str | os.PathLike, traj: Mapping[str, Any], *, session: str,
                     params: Mapping[str, Any], fps: float, model: np.ndarray | None = None,
                     exposure_ms: float = 0.0) -> os.PathLike:
    """Write trajectory.h5: ``xyz``, ``xyz_raw``, ``xyz_covariance`` (when given), the per-frame flags, attr ``fps``.

    Attribute ``exposure_ms``: the cameras' exposure (session.yaml; 0 where not given), which the
    spectrum divides out.

    With ``model`` ((m, 3) mm, the instrument's markers in its own
    coordinates, of which ``xyz`` is the centroid) also ``tool_model`` and
    the attribute ``model_markers``: a marker never seen with the others is
    not in it, and the centroid is then that of the ``m`` modelled.
    """
    datasets = {
        "xyz": np.asarray(traj["xyz"], dtype=float),
        "xyz_raw": np.asarray(traj["xyz_raw"], dtype=float),
        "tracked": np.asarray(traj["tracked"], dtype=bool),
        "filled": np.asarray(traj["filled"], dtype=bool),
        "n_markers_used": np.asarray(traj["n_markers_used"], dtype=int),
    }
    if traj.get("xyz_covariance") is not None:
        datasets["xyz_covariance"] = np.asarray(traj["xyz_covariance"], dtype=float)
    attrs = {"fps": float(fps), "method": str(traj.get("method", "rigid_model")),
             "insufficient": bool(traj.get("insufficient", False)), "exposure_ms": float(exposure_ms)}
    if model is not None:
        datasets["tool_model"] = np.asarray(model, dtype=float).reshape(-1, 3)
        attrs["model_markers"] = len(datasets["tool_model"])
    return io.write_h5(path, datasets, session=session, params=params, attrs=attrs)
