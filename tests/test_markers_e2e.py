"""Background and tool markers end to end: rendered session -> colour models -> blobs -> points3d, against truth."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.spatial import cKDTree

from tremor import background, io, rigid, stereo
from tremor.calibration import StereoRig

simulate = pytest.importorskip("tremor.simulate")
detection = pytest.importorskip("tremor.detection")
colour = pytest.importorskip("tremor.colour")

N_FRAMES = 60
SEED = 0  # rows of markers along the epipolar lines: one-to-one epipolar matching alone pairs neighbours here


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp("e2e")
    session_dir, truth_path = simulate.simulate_session(out, "e2e", seed=SEED, n_frames=N_FRAMES)
    truth, truth_attrs = io.read_h5(truth_path)
    rig = StereoRig.from_h5(truth_path)
    models = colour.fit_marker_models(session_dir / "Color_Markers")
    detections = detection.detect_video(session_dir / "left_video.avi", session_dir / "right_video.avi", models)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        points = background.locate_markers(rig, detections, truth["background_markers"].shape[0])
    ok = points["background_fit_ok"]
    assert ok.mean() > 0.9
    # Output index -> truth marker, by the nearest truth marker in each fitted frame.
    true = truth["background_camera"]
    distance = np.linalg.norm(points["background_fitted"][:, :, None] - true[:, None], axis=3)
    label = np.argmin(np.where(np.isfinite(distance), distance, np.inf), axis=2)
    order = np.array([np.bincount(label[ok, i], minlength=true.shape[1]).argmax() for i in range(true.shape[1])])
    estimate, matched = points["background"][ok], true[ok][:, order]
    alignment = rigid.fit_rigid(estimate.reshape(-1, 3), matched.reshape(-1, 3))
    return {"truth": truth, "scene": truth_attrs["params"], "rig": rig, "points": points, "detections": detections,
            "ok": ok, "label": label, "order": order, "alignment": alignment}


def _centre_error_px(session, kind: str) -> float:
    """Median distance of each fully visible marker's true projection to its nearest detected blob, px."""
    errors = []
    for side in ("left", "right"):
        group = session["detections"][side][kind]
        truth_px = session["truth"][f"{kind}_px_{side}"]
        visible = session["truth"][f"{kind}_visible_{side}"] > 0.99
        for frame in range(len(truth_px)):
            here = group["frame"] == frame
            if here.sum() and visible[frame].any():
                d, _ = cKDTree(np.column_stack([group["x"][here], group["y"][here]])).query(truth_px[frame][visible[frame]])
                errors.append(d[d < 2.0])
    return float(np.median(np.concatenate(errors)))


def test_background_index_is_one_marker_throughout(session):
    ok, label = session["ok"], session["label"]
    assert all(len(np.unique(label[ok, i])) == 1 for i in range(label.shape[1]))
    assert len(np.unique(session["order"])) == label.shape[1]


def _background_errors(session):
    ok, truth = session["ok"], session["truth"]
    estimate = session["points"]["background"][ok]
    matched = truth["background_camera"][ok][:, session["order"]]
    unaligned = np.linalg.norm(estimate - matched, axis=2)
    aligned = np.linalg.norm(rigid.apply(session["alignment"], estimate) - matched, axis=2)
    return unaligned, aligned


def test_background_median_error(session):
    unaligned, aligned = _background_errors(session)
    print(f"background median error: unaligned {np.median(unaligned):.4f} mm, aligned {np.median(aligned):.4f} mm; "
          f"detector centre error {_centre_error_px(session, 'background'):.3f} px")
    assert np.median(aligned) <= 0.05


def test_adjacent_marker_distances(session):
    ok = session["ok"]
    template_truth = session["truth"]["background_markers"][session["order"]]
    # Adjacent: each marker's nearest neighbour on the holder.
    _, nearest = cKDTree(template_truth).query(template_truth, k=2)
    a, b = np.arange(len(template_truth)), nearest[:, 1]
    estimate = session["points"]["background"][ok]
    matched = session["truth"]["background_camera"][ok][:, session["order"]]
    error = np.abs(np.linalg.norm(estimate[:, a] - estimate[:, b], axis=2) - np.linalg.norm(matched[:, a] - matched[:, b], axis=2))
    print(f"adjacent distance mean |error| {error.mean():.4f} mm")
    assert error.mean() <= 0.03


def test_hidden_markers_follow_the_visible_fit(session):
    ok, truth, order, points = session["ok"], session["truth"], session["order"], session["points"]
    hidden = (truth["background_visible_left"][:, order] < 0.01) & (truth["background_visible_right"][:, order] < 0.01)
    seen = (truth["background_visible_left"][:, order] > 0.99) & (truth["background_visible_right"][:, order] > 0.99)
    errors = []
    for frame in np.flatnonzero(ok & hidden.any(1)):
        true = truth["background_camera"][frame, order]
        pose = rigid.fit_rigid(true[seen[frame]], points["background"][frame, seen[frame]])
        errors.append(np.linalg.norm(points["background"][frame, hidden[frame]] - rigid.apply(pose, true[hidden[frame]]), axis=1))
    assert errors, "the session hides no background marker"
    errors = np.concatenate(errors)
    print(f"hidden markers: {len(errors)}, max {errors.max():.4f} mm, median {np.median(errors):.4f} mm")
    assert errors.max() <= 0.1


@pytest.mark.xfail(strict=True, reason=(
    "tool blob centres 0.63 px from the true projections of the dots' centres (median; 0.07-0.11 px from the "
    "visible blobs' own centres, test_detection: a dot on the round shaft, seen obliquely or partly hidden, shows "
    "its visible part, not its centre); the tool points within 1 mm of a true dot are 0.115 mm from it (median), "
    "above 0.06 mm, and a perfect detector's 0.111 mm (test_the_true_blob_centres_triangulate_beyond_the_target)"))
def test_tool_markers_median_error(session):
    points, truth = session["points"], session["truth"]
    xyz = rigid.apply(session["alignment"], points["tool_xyz"])
    errors = []
    for frame in range(len(truth["tool_markers_camera"])):
        here = points["tool_frame"] == frame
        if here.any():
            d, _ = cKDTree(truth["tool_markers_camera"][frame]).query(xyz[here])
            errors.append(d[d < 1.0])
    errors = np.concatenate(errors)
    print(f"tool markers: {len(errors)} within 1 mm of a true marker, median {np.median(errors):.4f} mm; "
          f"detector centre error {_centre_error_px(session, 'tool'):.3f} px")
    assert np.median(errors) <= 0.06


def test_the_true_blob_centres_triangulate_beyond_the_target(session):
    """What bounds the tool markers' 3D error: a dot wrapped round the thin shaft has no point that its blob
    centre follows in both cameras. As the shaft turns, the blob centre of a dot facing the cameras moves with
    the point r mean(cos 2a) / mean(cos a) from the axis (a: the angle about the axis over the dot's area), not
    with the painted patch's centroid at r mean(cos a), the truth's point: the blob centres triangulate deeper.
    Seen obliquely or half hidden, the blob is the visible part, further off. This is the perfect detector: the
    exact visible centroid in each camera."""
    truth, scene = session["truth"], session["scene"]
    left, right = truth["tool_blob_px_left"], truth["tool_blob_px_right"]
    true = truth["tool_markers_camera"]
    xyz = stereo.triangulate(session["rig"], left.reshape(-1, 2), right.reshape(-1, 2)).reshape(true.shape)
    error = np.linalg.norm(xyz - true, axis=2)
    near = error < 1.0
    radius, dot_radius = scene["shaft_diameter_mm"] / 2, scene["tool_marker_diameter_mm"] / 2
    u, v = np.meshgrid(np.linspace(-1, 1, 401), np.linspace(-1, 1, 401))
    angle = u[u ** 2 + v ** 2 <= 1] * dot_radius / radius
    deeper = radius * (np.cos(angle).mean() - np.cos(2 * angle).mean() / np.cos(angle).mean())
    facing = ((np.minimum(truth["tool_facing_left"], truth["tool_facing_right"]) > 0.9)
              & (np.minimum(truth["tool_visible_left"], truth["tool_visible_right"]) > 0.99) & near)
    depth = np.median((xyz - true)[facing][:, 2])
    print(f"perfect detector: {near.sum()} tool points within 1 mm of their dot, median {np.median(error[near]):.4f} "
          f"mm; {facing.sum()} facing both cameras {depth:.4f} mm deeper (median), the shaft's curvature says "
          f"{deeper:.4f} mm")
    assert facing.sum() >= 20
    assert 0.8 * deeper <= depth <= 1.2 * deeper
    assert np.median(error[near]) > 0.06
