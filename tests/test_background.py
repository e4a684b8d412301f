"""The background template: build, fit in every frame, triangulate (synthetic, no rendering)."""
from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from tremor import background, colour, detection, io, rigid
from tremor.calibration import StereoRig

LAB = Path(__file__).resolve().parents[2] / "shared" / "data" / "lab_suturing_robot_05-04-17" / "Color_Markers" / "Background"

N_FRAMES = 200
BUMP_FRAME = 120
SPARSE_FRAMES = range(150, 154)  # fewer than 3 markers visible in both cameras


def microscope_rig() -> StereoRig:
    """Stereo microscope: f ~2950 px, 640x480, 22 mm baseline converging at 185 mm."""
    K_left = np.array([[2950.0, 0, 322], [0, 2950.0, 238], [0, 0, 1]])
    K_right = np.array([[2962.0, 0, 317], [0, 2962.0, 243], [0, 0, 1]])
    centre_right = np.array([22.0, 0.3, 0.0])
    toe_in = np.arctan2(22.0, 185.0)
    R = cv2.Rodrigues(np.array([0.002, toe_in, 0.001]))[0]
    T = -R @ centre_right
    return StereoRig(K_left, np.array([-0.25, 0.0, 0.0, 0.0, 0.0]), K_right,
                     np.array([-0.2, 0.0, 0.0, 0.0, 0.0]), R, T, (640, 480))


def holder_markers() -> np.ndarray:
    """15 non-coplanar markers: a 5.51 mm long side and two 3.955 mm ends, heights varying."""
    rng = np.random.default_rng(7)
    long_side = [(5.51 * i, 0.0) for i in range(5)]
    ends = [(x, 3.955 * k) for x in (0.0, 4 * 5.51) for k in range(1, 6)]
    xy = np.array(long_side + ends)
    z = 0.35 * xy[:, 1] + 0.08 * xy[:, 0] + rng.uniform(-0.6, 0.6, len(xy))
    markers = np.column_stack([xy, z])
    return markers - markers.mean(0)


def tool_markers() -> np.ndarray:
    """5 markers on a rigid instrument, mm in the instrument's frame."""
    return np.array([[0, 0, 0], [3.0, 0.4, 0.2], [6.2, -0.3, 0.5], [9.1, 0.5, 1.1], [4.0, 2.5, -0.6]])


def _pose(rotvec, translation) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(np.asarray(rotvec, float))[0]
    pose[:3, 3] = translation
    return pose


def _blob_group(frames, xy) -> dict[str, np.ndarray]:
    frames, xy = np.asarray(frames, int), np.asarray(xy, float).reshape(-1, 2)
    return {"frame": frames, "x": xy[:, 0], "y": xy[:, 1], "area": np.full(len(frames), 40.0),
            "score": np.full(len(frames), 0.9)}


def synthetic_session(seed: int = 0, noise_px: float = 0.1, n_frames: int = N_FRAMES, bump_mm: float = 1.0,
                      always_hidden: int = 0) -> dict:
    """Detections and truth of a moving microscope over the holder and a tremoring tool.

    ``always_hidden`` markers are hidden in both cameras in every frame (the
    instrument sweeping over the holder, a new pair every 10 frames), so that
    no frame shows them all.
    """
    rng = np.random.default_rng(seed)
    rig = microscope_rig()
    markers = holder_markers()
    t = np.arange(n_frames)
    drift = np.column_stack([0.004 * t, -0.003 * t, 0.002 * t])
    tilt = np.column_stack([0.00008 * t, 0.00005 * t, -0.0001 * t])
    bump = (t >= BUMP_FRAME)[:, None]
    poses = np.array([_pose([0.35, -0.2, 0.1] + tilt[i] + bump[i] * np.array([0.0, 0.012, 0.015]),
                            [0.5, -1.0, 185.0] + drift[i] + bump[i] * bump_mm * np.array([0.6, 0.4, 0.8]))
                      for i in range(n_frames)])
    truth = np.einsum("fij,mj->fmi", poses[:, :3, :3], markers) + poses[:, None, :3, 3]
    m = len(markers)

    visible = {side: np.ones((n_frames, m), bool) for side in ("left", "right")}
    for side in visible:
        for _ in range(25):
            start = rng.integers(15, n_frames)
            visible[side][start:start + rng.integers(3, 30), rng.integers(m)] = False
    for _ in range(12):  # the instrument covers a marker in both views
        start, marker = rng.integers(15, n_frames), rng.integers(m)
        for side in visible:
            visible[side][start:start + rng.integers(3, 25), marker] = False
    for frame in range(n_frames):
        for side in visible:
            visible[side][frame, (frame // 10 + np.arange(always_hidden)) % m] = False
    for frame in (f for f in SPARSE_FRAMES if f < n_frames):
        keep = rng.choice(m, 2, replace=False)
        for side in visible:
            visible[side][frame] = False
            visible[side][frame, keep] = True

    tool = tool_markers()
    tool_poses = np.array([_pose([0.1, 0.3 + 0.002 * i, -0.2],
                                 [-3.0 + 0.02 * i + 0.08 * np.sin(2 * np.pi * 8 * i / 30),
                                  2.0 + 0.05 * np.sin(2 * np.pi * 0.3 * i / 30), 181.0])
                           for i in range(n_frames)])
    tool_truth = np.einsum("fij,mj->fmi", tool_poses[:, :3, :3], tool) + tool_poses[:, None, :3, 3]
    tool_visible = {side: rng.random((n_frames, len(tool))) > 0.1 for side in ("left", "right")}

    detections: dict = {"n_frames": n_frames}
    truth_px = {}
    for side in ("left", "right"):
        px = rig.project(truth.reshape(-1, 3), side).reshape(n_frames, m, 2)
        truth_px[side] = px
        frames, xy, is_marker = [], [], []
        observed = px + rng.normal(0, noise_px, px.shape)
        f, k = np.nonzero(visible[side])
        frames.append(f), xy.append(observed[f, k]), is_marker.append(np.ones(len(f), bool))
        near_frames = rng.choice(n_frames, 150)
        offset = rng.uniform(6, 20, (150, 1)) * np.exp(1j * rng.uniform(0, 2 * np.pi, (150, 1)))
        near = px[near_frames, rng.integers(m, size=150)] + np.column_stack([offset.real, offset.imag])
        frames.append(near_frames), xy.append(near), is_marker.append(np.zeros(150, bool))
        far_frames = rng.choice(n_frames, 200)
        frames.append(far_frames), xy.append(rng.uniform([0, 0], [640, 480], (200, 2)))
        is_marker.append(np.zeros(200, bool))
        frames, xy, is_marker = np.concatenate(frames), np.concatenate(xy), np.concatenate(is_marker)
        order = rng.permutation(len(frames))
        detections.setdefault(side, {})["background"] = _blob_group(frames[order], xy[order])

        tool_px = rig.project(tool_truth.reshape(-1, 3), side).reshape(n_frames, len(tool), 2)
        f, k = np.nonzero(tool_visible[side])
        spurious_frames = rng.choice(n_frames, 2 * n_frames)
        tool_frames = np.concatenate([f, spurious_frames])
        tool_xy = np.concatenate([tool_px[f, k] + rng.normal(0, noise_px, (len(f), 2)),
                                  rng.uniform([0, 0], [640, 480], (len(spurious_frames), 2))])
        tool_id = np.concatenate([k, np.full(len(spurious_frames), -1)])
        order = rng.permutation(len(tool_frames))
        detections[side]["tool"] = _blob_group(tool_frames[order], tool_xy[order])
        detections[side]["tool_truth_id"] = tool_id[order]
    return {"rig": rig, "detections": detections, "markers": markers, "poses": poses, "truth": truth,
            "truth_px": truth_px, "visible": visible, "tool_truth": tool_truth}


@pytest.fixture(scope="module")
def session():
    return synthetic_session()


@pytest.fixture(scope="module")
def fitted(session):
    template, info = background.build_template(session["rig"], session["detections"], 15)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = background.fit_background(session["rig"], session["detections"], template)
    return {"template": template, "info": info, "result": result, "warnings": caught}


def _marker_order(template: np.ndarray, markers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which true marker each template index is, and the template -> truth transform."""
    pose, assigned = background.correspond_rigid(markers, template, tolerance_mm=0.3)
    assert (assigned >= 0).all()
    order = np.empty(len(markers), int)
    order[assigned] = np.arange(len(markers))
    return order, pose


def test_template_matches_holder_shape(session, fitted):
    template = fitted["template"]
    order, _ = _marker_order(template, session["markers"])
    reference = fitted["info"]["reference_frame"]
    # Template in the reference frame's left-camera coordinates.
    error = np.linalg.norm(template - session["truth"][reference][order], axis=1)
    assert np.median(error) < 0.03
    assert len(fitted["info"]["frames_used"]) >= 10


def test_indices_consistent_and_accurate(session, fitted):
    result = fitted["result"]
    order, _ = _marker_order(fitted["template"], session["markers"])
    truth = session["truth"][:, order]
    ok = result["background_fit_ok"]
    error = np.linalg.norm(result["background"] - truth, axis=2)
    # Every fitted frame: every index is the same physical marker (a swap would be millimetres off).
    assert np.nanmax(error[ok]) < 0.5
    aligned = rigid.apply(rigid.fit_rigid(result["background"][ok].reshape(-1, 3), truth[ok].reshape(-1, 3)),
                          result["background"][ok])
    assert np.median(np.linalg.norm(aligned - truth[ok], axis=2)) <= 0.05
    edges = [(i, i + 1) for i in range(4)] + [(0, 5)] + [(k, k + 1) for k in range(5, 9)] + \
            [(4, 10)] + [(k, k + 1) for k in range(10, 14)]
    inverse = np.argsort(order)
    a, b = inverse[[e[0] for e in edges]], inverse[[e[1] for e in edges]]
    true = np.linalg.norm(truth[ok][:, a] - truth[ok][:, b], axis=2)
    # Triangulated: per-frame noise ~0.05 mm (0.1 px at 185 mm), so compared on the average over frames.
    measured = np.linalg.norm(result["background"][ok][:, a] - result["background"][ok][:, b], axis=2)
    assert np.mean(np.abs(measured.mean(0) - true.mean(0))) <= 0.03
    # The fitted template, every frame.
    fitted_distance = np.linalg.norm(result["background_fitted"][ok][:, a] - result["background_fitted"][ok][:, b], axis=2)
    assert np.mean(np.abs(fitted_distance - true)) <= 0.03


def test_hidden_markers_follow_the_fit(session, fitted):
    result = fitted["result"]
    order, _ = _marker_order(fitted["template"], session["markers"])
    visible_left, visible_right = session["visible"]["left"][:, order], session["visible"]["right"][:, order]
    ok = result["background_fit_ok"][:, None]
    hidden = ~visible_left & ~visible_right & ok
    assert hidden.sum() > 50
    error = np.linalg.norm(result["background"] - session["truth"][:, order], axis=2)
    assert np.max(error[hidden]) <= 0.1
    assert not result["background_observed_left"][hidden].any()
    # Observed flags follow visibility (spurious blobs are not taken for hidden markers).
    seen = result["background_observed_left"] & ok
    assert (seen == (visible_left & ok)).mean() > 0.99


def test_bump_and_sparse_frames(session, fitted):
    ok = fitted["result"]["background_fit_ok"]
    sparse = np.zeros(N_FRAMES, bool)
    sparse[list(SPARSE_FRAMES)] = True
    assert not ok[sparse].any()
    assert np.isnan(fitted["result"]["background"][sparse]).all()
    assert ok[~sparse].all(), np.flatnonzero(~ok & ~sparse)
    assert ok[BUMP_FRAME - 2:BUMP_FRAME + 3].all()
    assert any("4 of 200" in str(w.message) for w in fitted["warnings"])


def test_large_bump_recovers_by_reinitialising(session, fitted):
    jumpy = synthetic_session(bump_mm=4.0, n_frames=140)  # ~50 px in one frame: beyond the tracking gate
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = background.fit_background(jumpy["rig"], jumpy["detections"], fitted["template"])
    assert result["background_fit_ok"][BUMP_FRAME - 5:].all()
    order, _ = _marker_order(fitted["template"], jumpy["markers"])
    error = np.linalg.norm(result["background_fitted"][BUMP_FRAME:] - jumpy["truth"][BUMP_FRAME:, order], axis=2)
    assert np.max(error) < 0.1


def test_no_frame_shows_all_markers_is_an_input_error(session):
    with pytest.raises(io.InputError, match=r"no frame shows all 18 .*at most 1[5-9] \(frame \d+\)"):
        background.build_template(session["rig"], session["detections"], 18)


def test_a_marker_never_seen_is_nan_and_the_others_are_placed(session, fitted):
    """The instrument can hide a marker for a whole session: up to ``max_unseen`` markers are NaN, with a warning."""
    with pytest.warns(UserWarning, match="1 of the 16 background markers .* never seen"):
        template, info = background.build_template(session["rig"], session["detections"], 16)
    assert template.shape == (16, 3) and np.isnan(template[15]).all() and np.isfinite(template[:15]).all()
    assert info["seen_fraction"].shape == (16,) and info["seen_fraction"][15] == 0
    np.testing.assert_allclose(template[:15], fitted["template"], atol=1e-9)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = background.fit_background(session["rig"], session["detections"], template)
    for name in ("background", "background_px_left", "background_fitted"):
        assert np.isnan(result[name][:, 15]).all()
        np.testing.assert_allclose(result[name][:, :15], fitted["result"][name], atol=1e-9)
    assert not result["background_observed_left"][:, 15].any()
    too_many = r"17 background markers expected.* only 15 rigidly consistent.*\(16 needed, background.max_unseen"
    with pytest.raises(io.InputError, match=too_many):
        background.build_template(session["rig"], session["detections"], 17, max_unseen=1)


def test_background_never_fitted_is_flagged_not_crashed(session, fitted):
    empty = {side: {kind: {key: np.zeros(0) for key in ("frame", "x", "y", "area", "score")}
                    for kind in ("background", "tool")} for side in ("left", "right")}
    empty["n_frames"] = 5
    with pytest.warns(UserWarning, match="not fitted in 5 of 5 frames"):
        result = background.fit_background(session["rig"], empty, fitted["template"])
    assert result["background"].shape == (5, 15, 3)
    assert not result["background_fit_ok"].any() and np.isnan(result["background"]).all()


def test_locate_markers_writes_points3d(session, tmp_path: Path):
    with pytest.warns(UserWarning, match="not fitted in 4 of 200"):
        points = background.locate_markers(session["rig"], session["detections"], 15)
    assert points["background"].shape == (N_FRAMES, 15, 3)
    tool_truth = session["tool_truth"]
    ids = session["detections"]["left"]["tool_truth_id"][points["tool_index_left"]]
    true = ids >= 0
    error = np.linalg.norm(points["tool_xyz"][true] - tool_truth[points["tool_frame"][true], ids[true]], axis=1)
    assert np.median(error) <= 0.06
    background.write_points3d(tmp_path / "points3d.h5", points, session="synthetic", params={"a": 1})
    data, attrs = io.read_h5(tmp_path / "points3d.h5")
    assert attrs["session"] == "synthetic" and data["background"].shape == (N_FRAMES, 15, 3)
    assert data["tool_xyz"].shape == (len(points["tool_frame"]), 3)


def test_template_from_frames_that_each_miss_markers():
    """No frame shows all 15 markers: the template is chained from frames that show most of them."""
    occluded = synthetic_session(seed=3, n_frames=100, always_hidden=2)
    shown = occluded["visible"]["left"] & occluded["visible"]["right"]
    assert shown.sum(1).max() == 13
    template, info = background.build_template(occluded["rig"], occluded["detections"], 15)
    order, _ = _marker_order(template, occluded["markers"])
    reference = info["reference_frame"]
    error = np.linalg.norm(template - occluded["truth"][reference][order], axis=1)
    assert np.median(error) < 0.03 and error.max() < 0.1
    # Each marker is found in the frames that show it, and only there.
    seen_truth = shown[info["frames_used"]][:, order].mean(0)
    assert np.abs(info["seen_fraction"] - seen_truth).max() <= 0.05 and (seen_truth < 1).all()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = background.fit_background(occluded["rig"], occluded["detections"], template)
    ok = result["background_fit_ok"]
    # Left unfitted: frames with fewer than 3 markers, or with all of them in one row, in both cameras.
    assert ok.mean() > 0.8
    fitted = np.linalg.norm(result["background_fitted"][ok] - occluded["truth"][ok][:, order], axis=2)
    assert np.max(fitted) < 0.15 and np.median(fitted) < 0.05
    # The markers' count is still checked against what the frames agree on, both ways.
    with pytest.raises(io.InputError, match=r"18 background markers expected.* only 15 rigidly consistent") as raised:
        background.build_template(occluded["rig"], occluded["detections"], 18)
    # Template images only start the layout; the markers the video shows stay what they are: no advice to provide them.
    assert "template_left.png" not in str(raised.value)
    with pytest.raises(io.InputError, match=r"14 background markers expected.* 15 rigidly consistent"):
        background.build_template(occluded["rig"], occluded["detections"], 14)


def test_a_pile_seen_far_less_than_every_marker_is_left_out_with_a_warning():
    # A pile of blobs 2.9 mm from the nearest marker, seen in 12 % of the frames beside markers seen in 57-100 %,
    # stopped a simulated session with a second instrument held over the holder (seed 5). Only a pile seen about
    # as often as the markers says that background.marker_count is wrong.
    base = synthetic_session(seed=1, n_frames=100)
    detections = {side: dict(group) for side, group in base["detections"].items() if side != "n_frames"}
    detections["n_frames"] = base["detections"]["n_frames"]
    stray = base["markers"][0] + np.array([2.9, 0.4, 0.0])
    frames = np.arange(40, 52)
    points = np.einsum("fij,j->fi", base["poses"][frames, :3, :3], stray) + base["poses"][frames, :3, 3]
    for side in ("left", "right"):
        group = base["detections"][side]["background"]
        extra = _blob_group(frames, base["rig"].project(points, side))
        detections[side]["background"] = {k: np.concatenate([group[k], extra[k]]) for k in group}
    with pytest.warns(UserWarning, match=r"seen in 1\d% of 40 frames.* left out"):
        template, info = background.build_template(base["rig"], detections, 15)
    order, _ = _marker_order(template, base["markers"])
    error = np.linalg.norm(template - base["truth"][info["reference_frame"]][order], axis=1)
    assert len(template) == 15 and len(set(order.tolist())) == 15 and error.max() < 0.1


def test_template_from_reference_view(session):
    """The template images' markers start the layout; the template keeps their coordinates and order."""
    view = session["truth"][0]
    reference_px = session["rig"].project(view, "left"), session["rig"].project(view, "right")
    template, info = background.build_template(session["rig"], session["detections"], 15, reference_px=reference_px)
    assert info["reference_frame"] == -1
    order, _ = _marker_order(template, session["markers"])
    assert np.median(np.linalg.norm(template - view[order], axis=1)) < 0.03


def _moved(points, angle_deg, shift, scale=1.0):
    angle = np.radians(angle_deg)
    turn = scale * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return points @ turn.T + shift


def test_a_template_lands_on_the_blobs_and_places_the_hidden_markers():
    rng = np.random.default_rng(3)
    template = np.array([[x, 0.0] for x in range(0, 500, 100)] + [[0.0, y] for y in range(100, 600, 100)]
                        + [[x, 600.0] for x in range(100, 500, 100)]) + rng.normal(0, 5, (14, 2))
    truth = _moved(template, 4.0, [180.0, 90.0], scale=1.01)
    hidden = [2, 7, 11]
    blobs = np.vstack([np.delete(truth, hidden, axis=0) + rng.normal(0, 0.3, (11, 2)), rng.uniform(0, 800, (5, 2))])
    placed, landed = background.place_template(template, rng.permutation(blobs))
    assert landed.sum() == 11 and not landed[hidden].any()
    assert np.abs(placed[hidden] - truth[hidden]).max() < 1.5
    assert np.abs(placed[~landed] - truth[~landed]).max() < 1.5 and np.abs(placed - truth).max() < 1.5
    none, nothing = background.place_template(template, rng.uniform(0, 800, (6, 2)))
    assert np.isnan(none).all() and not nothing.any()


def test_template_images_start_the_layout(session):
    """Template images of one stereo view, cropped and turned: their markers placed in the video start the layout."""
    view = session["truth"][0]
    crops = [_moved(session["rig"].project(view, side), 2.0, [-150.0, -60.0]) for side in ("left", "right")]
    reference_px = background.template_reference_px(session["rig"], session["detections"], *crops)
    template, info = background.build_template(session["rig"], session["detections"], 15, reference_px=reference_px)
    assert len(reference_px[0]) == 15 and info["reference_frame"] == -1
    order, _ = _marker_order(template, session["markers"])
    assert len(set(order.tolist())) == 15
    with pytest.raises(io.InputError, match=r"template_left.png: the left template's 15 markers land on 0 "):
        background.template_reference_px(session["rig"], session["detections"], crops[0] * 3.0, crops[1],
                                         source="template_left.png")


@pytest.mark.skipif(not (LAB / "template_left.png").is_file(), reason=f"real data not present: {LAB}")
def test_the_lab_template_places_the_markers_the_forceps_hides():
    """The lab's left template on each annotated image's background blobs: where the forceps hides markers, they are
    placed where the image with all 15 in view shows them (the microscope did not move between these frames)."""
    models = colour.fit_marker_models(LAB.parent)
    (template, right), files = background.session_template_markers(LAB.parents[1])
    assert len(template) == len(right) == 15 and files == "template_left.png, template_right.png"

    def placed_on(path):
        blobs = detection.detect_blobs(models["background"], io.read_image(path))
        return background.place_template(template, np.column_stack([blobs["x"], blobs["y"]]))

    whole, landed = placed_on(LAB / "images" / "81.jpg")
    assert landed.all()
    spacing = np.median(np.sort(np.linalg.norm(whole[:, None] - whole[None], axis=2), axis=1)[:, 1])
    hidden_any = 0
    for path in sorted((LAB.parent / "Tool" / "images").glob("*.jpg")):
        placed, landed = placed_on(path)
        hidden_any += int((~landed).sum())
        error = np.linalg.norm(placed - whole, axis=1)
        print(f"\n{path.name}: {landed.sum()} of 15 landed, hidden ones {np.round(error[~landed], 1)} px from 81.jpg's, "
              f"landed ones {np.round(np.median(error[landed]), 2)} px (median), at most {error.max():.1f} px; spacing "
              f"{spacing:.0f} px")
        # Every marker, hidden or half hidden (its blob displaced), within a tenth of the markers' spacing of where it
        # is: the layout they start associates each with the right marker.
        assert landed.sum() >= 11 and np.median(error[landed]) < 1.5 and error.max() < 0.1 * spacing
    assert hidden_any >= 4
