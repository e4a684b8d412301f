"""The instrument model and trajectory against a synthetic session with known motion."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import sparse
from scipy.signal import butter, sosfiltfilt
from scipy.spatial.transform import Rotation

from test_bundle import WORKING_POINT, background_scene, triangulate
from tremor import bundle, io, tool, tool_poses
from tremor.rigid import apply, fit_rigid

FPS = 30.0
N_FRAMES = 300


def instrument_markers(n: int, length: float, radius: float, seed: int) -> np.ndarray:
    """Markers painted around a shaft (along x), model coordinates, mm."""
    rng = np.random.default_rng(seed)
    along = np.linspace(-length / 2, length / 2, n)
    angle = rng.uniform(0, 2 * np.pi, n)
    return np.stack([along, radius * np.cos(angle), radius * np.sin(angle)], 1)


def instrument_poses(n_frames: int, *, moving: bool, tremor_mm: float, offset: np.ndarray, seed: int) -> np.ndarray:
    """(n, 4, 4) model -> frame 0 coordinates: slow motion plus an 8 Hz tremor."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / FPS
    position = np.tile(WORKING_POINT + offset, (n_frames, 1))
    rotvec = np.tile(rng.normal(0, 0.4, 3), (n_frames, 1))
    if moving:
        phase = rng.uniform(0, 2 * np.pi, 3)
        position += np.stack([2.0 * np.sin(0.3 * t + phase[0]), 1.5 * np.sin(0.2 * t + phase[1]),
                              0.8 * np.sin(0.25 * t + phase[2])], 1)
        rotvec += np.outer(np.sin(0.2 * t + phase[0]), rng.normal(0, 0.1, 3))
    direction = rng.normal(size=3)
    position += tremor_mm * np.outer(np.sin(2 * np.pi * 8.0 * t), direction / np.linalg.norm(direction))
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    poses[:, :3, 3] = position
    return poses


def tool_scene(moving: bool = True, seed: int = 2) -> dict:
    rng = np.random.default_rng(seed)
    data = background_scene(N_FRAMES, seed=1)
    rig, T_true = data["rig"], data["T_true"]
    to_camera = np.linalg.inv(T_true)
    model_true = instrument_markers(5, 10.0, 0.6, seed)
    poses = instrument_poses(N_FRAMES, moving=moving, tremor_mm=0.1 if moving else 0.0,
                             offset=np.array([0.0, -2.0, -3.0]), seed=seed)
    world = np.einsum("nij,mj->nmi", poses[:, :3, :3], model_true) + poses[:, None, :3, 3]
    other_model = instrument_markers(4, 6.0, 0.5, seed + 1) * [1.3, 1, 1]
    other_poses = instrument_poses(N_FRAMES, moving=True, tremor_mm=0.05, offset=np.array([3.0, 8.0, -2.0]), seed=seed + 1)
    other_poses[:, :3, 3] += np.stack([np.zeros(N_FRAMES), -3.0 * np.sin(np.arange(N_FRAMES) / FPS * 0.5) ** 2,
                                       np.zeros(N_FRAMES)], 1)
    other_world = np.einsum("nij,mj->nmi", other_poses[:, :3, :3], other_model) + other_poses[:, None, :3, 3]

    visible = rng.random((N_FRAMES, 5)) > 0.15
    for start, keep in ((40, [0, 4]), (41, [1, 2]), (42, [2, 3]), (90, [1, 3]), (91, [0, 3]), (200, [3])):
        visible[start] = False
        visible[start, keep] = True
    visible[120:122] = False   # a short gap: filled
    visible[250:262] = False   # a long gap: NaN
    xyz, frame, truth_index, pixels_left, pixels_right = [], [], [], [], []
    for i in range(N_FRAMES):
        pts = [world[i, visible[i]], other_world[i, rng.random(4) > 0.2]]
        strays = rng.integers(0, 3)
        pts.append(WORKING_POINT + rng.uniform(-12, 12, (strays, 3)) * [1, 1, 0.3])
        points = apply(to_camera[i], np.concatenate(pts))
        px_l = rig.project(points, "left") + rng.normal(0, 0.1, (len(points), 2))
        px_r = rig.project(points, "right") + rng.normal(0, 0.1, (len(points), 2))
        xyz.append(triangulate(rig, px_l, px_r))
        pixels_left.append(px_l)
        pixels_right.append(px_r)
        frame.append(np.full(len(points), i))
        truth_index.append(np.concatenate([np.flatnonzero(visible[i]), np.full(len(points) - visible[i].sum(), -1)]))
    data.update(model_true=model_true, tool_world=world, visible=visible, tool_xyz=np.concatenate(xyz),
                tool_frame=np.concatenate(frame), tool_px_left=np.concatenate(pixels_left),
                tool_px_right=np.concatenate(pixels_right), truth_index=np.concatenate(truth_index),
                centroid_true=world.mean(1))
    return data


@pytest.fixture(scope="module")
def moving():
    data = tool_scene(moving=True)
    with pytest.warns(UserWarning):
        data["motion"] = bundle.compensate(data["rig"], data["background"], data["px_left"], data["px_right"],
                                           data["observed_left"], data["observed_right"])
    T = data["motion"]["T_to_first"]
    data["model"] = tool.learn_tool_model(data["tool_xyz"], data["tool_frame"], N_FRAMES, T_to_first=T)
    data["track"] = tool.track_tool(data["model"], data["tool_xyz"], data["tool_frame"], N_FRAMES, T_to_first=T)
    data["traj"] = tool.trajectory(data["track"], T, FPS)
    return data


def _aligned_rmse(xyz, truth):
    good = np.isfinite(xyz).all(1)
    transform = fit_rigid(xyz[good], truth[good])
    return (np.sqrt(np.mean(np.sum((apply(transform, xyz[good]) - truth[good]) ** 2, 1))),
            np.sqrt(np.mean(np.sum((xyz[good] - truth[good]) ** 2, 1))))


def test_learnt_model_matches_the_instrument(moving):
    model = moving["model"]
    assert model.shape == (5, 3)
    true = moving["model_true"] - moving["model_true"].mean(0)
    distances = np.linalg.norm(model[:, None] - model[None], axis=2)
    true_distances = np.linalg.norm(true[:, None] - true[None], axis=2)
    assert np.allclose(np.sort(distances.ravel()), np.sort(true_distances.ravel()), atol=0.03)


def test_trajectory_follows_the_centroid(moving):
    traj, truth = moving["traj"], moving["centroid_true"]
    aligned, unaligned = _aligned_rmse(traj["xyz"], truth)
    two_visible = moving["visible"].sum(1) >= 2
    fraction = traj["tracked"][two_visible].mean()
    print(f"\nxyz RMSE aligned {aligned:.4f} mm, unaligned {unaligned:.4f} mm, tracked {fraction:.3f} "
          f"of frames with >= 2 markers")
    assert aligned <= 0.05
    assert fraction >= 0.95
    # The two-marker frames are tracked too.
    assert traj["tracked"][[40, 41, 42, 90, 91]].all()


def test_fit_on_pixels_beats_the_fit_in_3d(moving):
    T = moving["motion"]["T_to_first"]
    pixels = dict(rig=moving["rig"], tool_px_left=moving["tool_px_left"], tool_px_right=moving["tool_px_right"])
    model = tool.learn_tool_model(moving["tool_xyz"], moving["tool_frame"], N_FRAMES, T_to_first=T, **pixels)
    track = tool.track_tool(model, moving["tool_xyz"], moving["tool_frame"], N_FRAMES, T_to_first=T, **pixels)
    traj = tool.trajectory(track, T, FPS)
    assert model.shape == (5, 3)
    aligned, _ = _aligned_rmse(traj["xyz"], moving["centroid_true"])
    aligned_3d, _ = _aligned_rmse(moving["traj"]["xyz"], moving["centroid_true"])
    print(f"\nxyz RMSE aligned: fit on pixels {aligned:.4f} mm, fit in 3D {aligned_3d:.4f} mm")
    assert aligned < aligned_3d and aligned <= 0.05
    assert np.array_equal(traj["tracked"], moving["traj"]["tracked"])


def test_pixels_of_the_wrong_shape_are_refused(moving):
    with pytest.raises(io.InputError, match="tool_px_right"):
        tool.track_tool(moving["model"], moving["tool_xyz"], moving["tool_frame"], N_FRAMES, rig=moving["rig"],
                        tool_px_left=moving["tool_px_left"], tool_px_right=moving["tool_px_right"][1:])


def test_an_unmodelled_marker_does_not_rename_the_tracked_ones():
    # Markers evenly spaced along the shaft: the triple 1-2-3 fits the model of 0-1-2 shifted by one marker.
    angle = np.radians([90.0, 60.0, 110.0, 80.0])
    body = np.stack([1.8 * np.arange(4), 0.7 * np.cos(angle), 0.7 * np.sin(angle)], 1)
    model = body[:3] - body[:3].mean(0)
    n = 20
    t = np.arange(n) / FPS
    xyz, frame, truth_index = [], [], []
    for i in range(n):
        seen = [0, 1, 2] if i < 10 else [1, 2, 3]
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_rotvec([0.3, 0.1 + 0.05 * t[i], 0.0]).as_matrix()
        pose[:3, 3] = WORKING_POINT + [0.2 * t[i], 0.0, 0.0]
        xyz.append(apply(pose, body[seen]))
        frame += [i] * 3
        truth_index += seen
    track = tool.track_tool(model, np.concatenate(xyz), np.array(frame), n)
    index, truth_index = track["marker_index"], np.array(truth_index)
    assert (index[truth_index == 3] == -1).all()
    for marker in (1, 2):
        assert (index[truth_index == marker] == marker).all()
    assert (track["n_markers_used"] >= 2).all()


def test_a_nearly_symmetric_start_does_not_swap_the_markers():
    # Four dots round a thin shaft, two or three seen at a time: the first three nearly evenly spaced (1.98 and 1.95
    # mm), and the model (as learnt, a few hundredths of a mm off) fits them slightly better turned end for end.
    # Acquired from the start frame alone, the labelling came out swapped (true 0 as row 2, 2 as row 0) for the whole
    # session, the fourth dot was never matched and the last 30 frames, which show only dots 2 and 3, were lost
    # (tracked 0.667).
    angle = np.radians([90.0, 200.0, 320.0, 60.0])
    body = np.stack([np.array([0.0, 1.8, 3.55, 5.4]), 0.5 * np.cos(angle), 0.5 * np.sin(angle)], 1)
    model = body.copy()
    model[1, 0] -= 0.04
    model -= model.mean(0)
    n = 90
    t = np.arange(n) / FPS
    rng = np.random.default_rng(0)
    xyz, frame, truth_index = [], [], []
    for i in range(n):
        seen = [0, 1, 2] if i < 20 else [1, 2] if i < 40 else [1, 2, 3] if i < 60 else [2, 3]
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_rotvec([0.3, 0.2 + 0.3 * t[i], 0.1]).as_matrix()
        pose[:3, 3] = WORKING_POINT + [0.5 * t[i], 0.2 * np.sin(t[i]), 0.0] + 0.05 * np.sin(2 * np.pi * 8 * t[i])
        xyz.append(apply(pose, body[seen]) + rng.normal(0, 0.01, (len(seen), 3)))
        frame += [i] * len(seen)
        truth_index += seen
    track = tool.track_tool(model, np.concatenate(xyz), np.array(frame), n)
    assert np.array_equal(track["marker_index"], np.array(truth_index))
    assert (track["n_markers_used"] >= 2).all()


def assert_every_marker_tracked(angle_deg, along_mm, seen_at, *, seed, n=90, roll_deg=30.0, roll_hz=0.5):
    """Dots round a shaft (0.6 mm radius) rolling +-``roll_deg`` at ``roll_hz`` while drifting, with an 8 Hz tremor;
    ``seen_at(i)`` lists frame i's dots, triangulated with 0.02 mm noise. Every dot must be modelled, and every
    point matched to its own dot's row in every frame."""
    angle = np.radians(angle_deg)
    body = np.stack([np.asarray(along_mm, float), 0.6 * np.cos(angle), 0.6 * np.sin(angle)], 1)
    t = np.arange(n) / FPS
    roll = np.radians(roll_deg) * np.sin(2 * np.pi * roll_hz * t)
    rng = np.random.default_rng(seed)
    xyz, frame, truth_index = [], [], []
    for i in range(n):
        seen = seen_at(i)
        pose = np.eye(4)
        pose[:3, :3] = (Rotation.from_rotvec([0.3, 0.2, 0.1]) * Rotation.from_rotvec([roll[i], 0.0, 0.0])).as_matrix()
        pose[:3, 3] = WORKING_POINT + [0.5 * t[i], 0.2 * np.sin(t[i]), 0.0] + 0.05 * np.sin(2 * np.pi * 8 * t[i])
        xyz.append(apply(pose, body[seen]) + rng.normal(0, 0.02, (len(seen), 3)))
        frame += [i] * len(seen)
        truth_index += seen
    xyz, frame = np.concatenate(xyz), np.array(frame)
    model = tool.learn_tool_model(xyz, frame, n, marker_count=len(body))
    track = tool.track_tool(model, xyz, frame, n)
    assert model.shape == body.shape
    assert (track["n_markers_used"] >= 2).all()
    assert (track["marker_index"] >= 0).all()
    assert len(set(zip(truth_index, track["marker_index"]))) == len(body)


def test_a_marker_seen_only_beside_a_pair_is_modelled():
    # Four dots round a shaft rolling +-50 degrees: the first three seen for a second, then only dots 1 and 2, then
    # the fourth joins them and the last second shows only dots 2 and 3. Frames posed from the pair carry the roll
    # extrapolated from the triples (here off by tens of degrees), so the fourth dot's points scattered in the model's
    # coordinates, never gathered, and it was not modelled: the last 30 frames were lost (model of 3, tracked 0.667).
    # Its linked track names it a marker. Its roll about the shaft stays unobservable (never seen with dot 0): it is
    # modelled where the extrapolated roll puts it (the model 0.25-0.3 mm per marker off the truth after alignment).
    assert_every_marker_tracked(
        [90.0, 200.0, 320.0, 60.0], [0.0, 1.8, 3.6, 5.4],
        lambda i: [0, 1, 2] if i < 30 else [1, 2] if i < 50 else [1, 2, 3] if i < 60 else [2, 3], seed=0,
        roll_deg=50.0, roll_hz=0.6)


def test_a_chain_of_pairs_is_modelled():
    # Four dots round a shaft rolling +-30 degrees, seen in pairs that hand over: dots 2 and 3, then 1 and 2, then 0
    # and 1, three together for a few frames at each handover (as a rendered session with a second instrument).
    # Dot 1 shares 29 frames with dot 2, short of the 30 that group two tracks, and stands beside the posed pair in
    # only the 7 frames of the first handover, short of a gathering's 8: the pair alone was modelled and the
    # instrument lost from the frame dot 3 left on (model of 2, tracked 0.56).
    assert_every_marker_tracked(
        [90.0, 200.0, 320.0, 60.0], [3.6, 1.8, 5.4, 7.2],
        lambda i: [2, 3] if i < 43 else [1, 2, 3] if i < 50 else [1, 2] if i < 63 else [0, 1, 2] if i < 72 else [0, 1],
        seed=1)


def test_a_marker_seen_twice_beside_three_then_beside_one_is_modelled():
    # Five dots round a shaft: four seen for 38 frames, then the fifth with three of them for two frames, then only
    # the fifth and dot 1. Its track is the instrument's (rigid to dot 1's over 52 frames), but it stood beside three
    # modelled dots in two frames only and beside a posed pair in none: three were needed, it was not modelled and the
    # last 50 frames were lost (model of 4, tracked 0.44). On a rendered session the frames posed from a pair that made
    # up the count placed it 1-2 mm off (the roll carried drifts) and lost as many.
    assert_every_marker_tracked(
        [90.0, 200.0, 320.0, 60.0, 150.0], [0.0, 1.8, 3.6, 5.4, 7.2],
        lambda i: [0, 1, 2, 3] if i < 38 else [0, 1, 2, 4] if i < 40 else [1, 4], seed=2)


def test_a_marker_passing_where_another_hid_keeps_its_own_track():
    # Two dots 1.8 mm apart along a shaft moving along it at 0.4 mm per frame; the leading dot hides from frame 10.
    # Four frames later the trailing dot stands 0.2 mm from where the hidden one was last seen, nearer than its own
    # previous place (0.4 mm): linked by distance alone it took over the hidden dot's track (two markers on one track,
    # which split the instrument's rigid group on a rendered session and lost 40 % of its frames).
    n = 20
    x = 0.4 * np.arange(n)
    xyz = np.concatenate([np.stack([x, np.zeros(n), np.zeros(n)], 1),
                          np.stack([x[:10] + 1.8, np.zeros(10), np.zeros(10)], 1)])
    frame = np.concatenate([np.arange(n), np.arange(10)])
    track = tool.link_tracks(xyz, frame, n, link_mm=1.0, max_skip=5, skip_cost_mm=0.1)
    assert len(np.unique(track[:n])) == 1
    assert not np.isin(track[n:], track[:n]).any()


def test_the_annotated_instrument_is_modelled_not_the_one_seen_most():
    # A second instrument held in view all session is seen more than the one annotated, which leaves the view for
    # the last third: without the annotations its three dots were modelled (the most points).
    n = 90
    t = np.arange(n) / FPS
    bodies = {"annotated": np.array([[0.0, 0.0, 0.0], [1.8, 0.3, 0.0], [3.6, -0.2, 0.4]]),
              "second": np.array([[0.0, 0.0, 0.0], [2.5, 0.0, 0.5], [1.0, 1.5, 0.0]])}
    frames = {"annotated": np.arange(60), "second": np.arange(n)}
    xyz, frame, owner = [], [], []
    for k, (name, body) in enumerate(bodies.items()):
        for i in frames[name]:
            pose = np.eye(4)
            pose[:3, :3] = Rotation.from_rotvec([0.2 * np.sin(t[i] + k), 0.1 * k, 0.3 * t[i]]).as_matrix()
            pose[:3, 3] = WORKING_POINT + [4.0 * k + 0.3 * t[i], 0.2 * np.sin(2 * t[i] + k), 0.0]
            xyz.append(apply(pose, body))
            frame += [i] * len(body)
            owner += [name] * len(body)
    xyz, frame, owner = np.concatenate(xyz), np.array(frame), np.array(owner)
    # Pixels of a camera looking down the z axis, 20 px per mm; the right camera is 30 px to the left.
    px_left = 20 * xyz[:, :2] + [320.0, 240.0]
    px_right = px_left - [30.0, 0.0]
    annotated = []
    for annotated_frame, side in ((10, px_left), (40, px_right)):
        mask = np.zeros((480, 640), bool)
        for x, y in np.round(side[(frame == annotated_frame) & (owner == "annotated")]).astype(int):
            mask[y - 4:y + 5, x - 4:x + 5] = True
        annotated.append((annotated_frame, mask))

    def distances(points):
        return np.sort(np.linalg.norm(points[:, None] - points[None], axis=2).ravel())

    for given, expected in (((), "second"), (annotated, "annotated")):
        model = tool.learn_tool_model(xyz, frame, n, marker_count=3, tool_px_left=px_left, tool_px_right=px_right,
                                      annotated=given)
        assert model.shape == (3, 3)
        assert np.abs(distances(model) - distances(bodies[expected])).max() < 1e-6, expected


def test_gaps_short_filled_long_nan(moving):
    traj = moving["traj"]
    assert traj["filled"][120:122].all() and np.isfinite(traj["xyz"][120:122]).all()
    assert not traj["tracked"][120:122].any()
    assert np.isnan(traj["xyz"][252:260]).all() and not traj["filled"][252:260].any()
    error = np.linalg.norm(traj["xyz"][120:122] - moving["centroid_true"][120:122], axis=1)
    assert error.max() < 0.2


def test_identities_kept_and_second_instrument_ignored(moving):
    track = moving["track"]
    index, truth = track["marker_index"], moving["truth_index"]
    matched = index >= 0
    # Never a point of the second instrument or a stray blob.
    assert (truth[matched] >= 0).all()
    # One fixed relabelling from true markers to model rows.
    pairs = {(t, m) for t, m in zip(truth[matched], index[matched])}
    assert len(pairs) == 5
    error = np.linalg.norm(moving["traj"]["xyz"] - moving["centroid_true"], axis=1)
    assert np.nanmax(error[moving["traj"]["tracked"]]) < 0.3


def test_longest_track_reproduces_the_original(moving):
    old = tool.trajectory(None, moving["motion"]["T_to_first"], FPS, method="longest_track",
                          tool_xyz=moving["tool_xyz"], tool_frame=moving["tool_frame"])
    fraction_old, fraction_new = old["tracked"].mean(), moving["traj"]["tracked"].mean()
    print(f"\ntracked fraction longest_track {fraction_old:.3f}, rigid_model {fraction_new:.3f}")
    assert 0 < fraction_old < fraction_new
    # The original follows one unbroken run of single points.
    on = np.flatnonzero(old["tracked"])
    assert np.array_equal(on, np.arange(on[0], on[-1] + 1))
    assert (old["n_markers_used"][on] == 1).all()


def _band_rms_per_axis(xyz, n=250):
    """Per-axis RMS (mm) of the 4-12 Hz band of the first n frames, gaps at the mean, filter edges cut."""
    sos = butter(4, [4.0, 12.0], btype="bandpass", fs=FPS, output="sos")
    segment = xyz[:n]
    segment = np.where(np.isfinite(segment), segment, np.nanmean(segment, 0))
    return np.sqrt(np.mean(sosfiltfilt(sos, segment - segment.mean(0), axis=0)[20:-20] ** 2, axis=0))


@pytest.mark.xfail(strict=True, reason=(
    "issue 6 target 0.01 mm is below the physics bound: 0.1 px centre noise -> 0.14 px disparity -> ~0.074 mm depth "
    "per marker at 185 mm, /sqrt(5) markers, *sqrt(8/15) band -> ~0.024 mm (more when markers hide). Measured "
    "stabilised [0.0039 0.0042 0.0263] mm per axis, z being the depth noise (without compensation [0.0185 0.0051 "
    "0.0261])"))
def test_noise_floor_motionless_instrument(moving):
    data = tool_scene(moving=False)
    T = moving["motion"]["T_to_first"]  # same microscope motion and background
    pixels = dict(rig=data["rig"], tool_px_left=data["tool_px_left"], tool_px_right=data["tool_px_right"])
    model = tool.learn_tool_model(data["tool_xyz"], data["tool_frame"], N_FRAMES, T_to_first=T, marker_count=5,
                                  **pixels)
    track = tool.track_tool(model, data["tool_xyz"], data["tool_frame"], N_FRAMES, T_to_first=T, **pixels)
    rms = _band_rms_per_axis(tool.trajectory(track, T, FPS)["xyz"])
    raw = _band_rms_per_axis(tool.trajectory(track, np.tile(np.eye(4), (N_FRAMES, 1, 1)), FPS)["xyz"])
    print(f"\nband RMS 4-12 Hz per axis, stabilised {np.round(rms, 4)} mm, without compensation {np.round(raw, 4)} mm")
    assert (rms <= 0.01).all()


def test_no_two_markers_gives_nan_trajectory():
    rng = np.random.default_rng(0)
    n = 50
    xyz = WORKING_POINT + rng.uniform(-10, 10, (n, 3))
    frame = np.arange(n)
    with pytest.warns(UserWarning, match="no rigid set"):
        model = tool.learn_tool_model(xyz, frame, n)
    track = tool.track_tool(model, xyz, frame, n)
    with pytest.warns(UserWarning, match="insufficient"):
        traj = tool.trajectory(track, np.tile(np.eye(4), (n, 1, 1)), FPS)
    assert traj["insufficient"] and np.isnan(traj["xyz"]).all()


def test_write_trajectory(tmp_path, moving):
    path = tool.write_trajectory(tmp_path / "trajectory.h5", moving["traj"], session="s", params={"gate_mm": 1.0},
                                 fps=FPS)
    data, attrs = io.read_h5(path)
    assert data["xyz"].shape == (N_FRAMES, 3) and data["xyz_raw"].shape == (N_FRAMES, 3)
    assert attrs["fps"] == FPS and attrs["session"] == "s" and "tool_model" not in data
    path = tool.write_trajectory(tmp_path / "modelled.h5", moving["traj"], session="s", params={}, fps=FPS,
                                 model=moving["model"])
    data, attrs = io.read_h5(path)
    np.testing.assert_array_equal(data["tool_model"], moving["model"])
    assert attrs["model_markers"] == len(moving["model"])


def shaft_scene(rig, *, n=240, seed=0, subsets=((0, 1, 2), (1, 2, 3), (2, 3, 4), (0, 1, 3), (1, 3, 4)), every=15):
    """Five dots round a thin shaft (nearly on a line), the ``subsets`` of them seen in turn, each for ``every``
    frames; the instrument rolls slowly by +-40 degrees. The warm start's roll is
    off by 8 degrees RMS, independently each frame, as a fit in 3D gives it."""
    rng = np.random.default_rng(seed)
    angle = np.pi / 2 + np.linspace(-1.9, 1.9, 5)
    body = np.stack([np.array([0.0, 4.5, 1.5, 6.0, 3.0]), 0.6 * np.cos(angle), 0.6 * np.sin(angle)], 1)
    body -= body.mean(0)
    t = np.arange(n) / FPS
    rotation = Rotation.from_rotvec([0.2, 0.5, 0.1]) * Rotation.from_rotvec(
        np.outer(np.radians(40) * np.sin(2 * np.pi * 0.2 * t), [1.0, 0.0, 0.0]))
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = rotation.as_matrix()
    poses[:, :3, 3] = WORKING_POINT + [0.0, -2.0, -3.0] + np.outer(np.sin(2 * np.pi * 8.0 * t), [0.01, 0.0, 0.0])
    seen = [list(subsets[(i // every) % len(subsets)]) for i in range(n)]
    frame = np.concatenate([np.full(len(s), i) for i, s in enumerate(seen)])
    marker = np.concatenate(seen)
    points = np.einsum("kij,kj->ki", poses[frame, :3, :3], body[marker]) + poses[frame, :3, 3]
    px_left = rig.project(points, "left") + rng.normal(0, 0.1, (len(points), 2))
    px_right = rig.project(points, "right") + rng.normal(0, 0.1, (len(points), 2))
    warm = poses.copy()
    warm[:, :3, :3] = (rotation * Rotation.from_rotvec(np.outer(rng.normal(0, np.radians(8), n), [1.0, 0.0, 0.0]))
                       ).as_matrix()
    warm[:, :3, 3] += rng.normal(0, 0.03, (n, 3))
    return body, poses, warm, px_left, px_right, frame, marker


def test_roll_is_not_held_to_the_warm_start(moving):
    # With three or more dots the pixels give the roll; a prior towards a warm start fitted in 3D (its roll
    # several degrees off) put that error into the whole set's centroid (y band RMS 0.0046 mm here, 0.0026 without).
    body, poses, warm, px_left, px_right, frame, marker = shaft_scene(moving["rig"])
    refined = tool_poses.refine_poses(body, warm, moving["rig"], px_left, px_right, frame, marker)
    assert np.isfinite(refined).all()
    error = _band_rms_per_axis(refined[:, :3, 3] - poses[:, :3, 3], n=len(poses))
    print(f"\ncentroid of dots nearly on the shaft's line, 4-12 Hz band RMS error per axis {np.round(error, 4)} mm")
    assert (error[:2] <= 0.0035).all()


PAIRS_BETWEEN = ((0, 1, 2), (1, 3), (2, 3, 4), (0, 4), (0, 1, 3), (2, 4), (1, 3, 4), (0, 2))


def test_a_pair_takes_its_roll_from_the_frames_around(moving):
    # Two dots cannot give the roll about their axis; held to its warm start (8 degrees off, independently each
    # frame) it swings the whole set's centroid, which lies off the pair's line, every frame.
    body, poses, warm, px_left, px_right, frame, marker = shaft_scene(moving["rig"], subsets=PAIRS_BETWEEN, every=5)
    errors = {}
    for smoothness in (None, 0.3):
        refined = tool_poses.refine_poses(body, warm, moving["rig"], px_left, px_right, frame, marker,
                                    turn_smoothness_deg=smoothness)
        assert np.isfinite(refined).all()
        errors[smoothness] = _band_rms_per_axis(refined[:, :3, 3] - poses[:, :3, 3], n=len(poses))
    print(f"\nthree dots and pairs in turn, centroid 4-12 Hz band RMS error per axis: each frame's own rotation "
          f"{np.round(errors[None], 4)} mm, turning chain {np.round(errors[0.3], 4)} mm")
    assert (errors[0.3][:2] <= 0.0035).all()
    assert (errors[0.3][:2] <= 0.5 * errors[None][:2]).all()


def test_inverse_diagonal_blocks_match_the_dense_inverse():
    rng = np.random.default_rng(2)
    n, block = 40, 3
    band = sparse.random(n * block, n * block, density=0.2, random_state=3, format="csr")
    rows, cols = band.nonzero()
    band = sparse.csr_matrix((band.data * (np.abs(rows - cols) <= 7), (rows, cols)), shape=band.shape)
    matrix = band @ band.T + sparse.diags(rng.uniform(0.5, 2.0, n * block))
    dense = np.linalg.inv(matrix.toarray())
    expected = np.stack([dense[i:i + block, i:i + block] for i in range(0, n * block, block)])
    assert np.allclose(tool_poses._inverse_diagonal_blocks(matrix.tocsr(), block), expected, rtol=1e-9, atol=1e-12)


def test_model_and_poses_fitted_together(moving):
    # Dots nearly on the shaft's line: re-fitting the markers with the poses held (their rolls 8 degrees off) and
    # the poses with the markers held, in turn, left the markers 0.01-0.03 mm off on these exact pixels (0.07 and 0.10
    # mm RMS on two rendered sessions' exact pixels); fitted together they land on the instrument.
    body, poses, warm, px_left, px_right, frame, marker = shaft_scene(moving["rig"])
    rng = np.random.default_rng(4)
    start = body + rng.normal(0, 0.1, body.shape)
    fitted = {"pose": warm, "marker_index": marker, "n_markers_used": np.full(len(poses), 3)}
    points = np.einsum("kij,kj->ki", poses[frame, :3, :3], body[marker]) + poses[frame, :3, 3]
    for name, left, right, bound in (("exact", moving["rig"].project(points, "left"),
                                      moving["rig"].project(points, "right"), 0.001),
                                     ("0.1 px noise", px_left, px_right, 0.01)):
        model = tool._refine_model(start, moving["rig"], left, right, frame, fitted)
        error = np.linalg.norm(apply(fit_rigid(model, body), model) - body, axis=1)
        print(f"\nmodel from {name} pixels, error per marker {np.round(error, 4)} mm")
        assert error.max() <= bound


def test_centroid_covariance_matches_the_scatter(moving):
    # A motionless instrument seen with 0.1 px pixel noise (the refinement's prior says 0.2) under a microscope
    # turning 60 degrees about its vertical axis: frame 0's x then takes a growing share of the depth noise. The
    # model's origin lies 5 mm off the markers' centroid, so the centroid's error also comes through the pose's
    # rotation (lever arm). Measured predicted / empirical per axis [0.89 0.91 0.92] (300 frames); without R C R^T
    # into frame 0's coordinates x came out [0.11], without the lever arm y [1.68].
    rig, n = moving["rig"], 300
    rng = np.random.default_rng(7)
    body = instrument_markers(5, 10.0, 0.6, seed=3)
    model = body + [5.0, 0.0, 0.0]
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.outer(np.radians(np.linspace(0, 60, n)), [0, 1, 0])).as_matrix()
    pose_world = np.eye(4)
    pose_world[:3, :3] = Rotation.from_rotvec([0.3, 0.5, 0.2]).as_matrix()
    centroid_world = WORKING_POINT + np.array([0.0, -2.0, -3.0])
    pose_world[:3, 3] = centroid_world - pose_world[:3, :3] @ model.mean(0)
    # The camera turns about the tool: each frame sees it at the working point's distance.
    T[:, :3, 3] = centroid_world - np.einsum("nij,j->ni", T[:, :3, :3], centroid_world)
    poses = np.linalg.inv(T) @ pose_world
    points = np.einsum("nij,mj->nmi", poses[:, :3, :3], model) + poses[:, None, :3, 3]
    points = points.reshape(-1, 3)
    px_left = rig.project(points, "left") + rng.normal(0, 0.1, (len(points), 2))
    px_right = rig.project(points, "right") + rng.normal(0, 0.1, (len(points), 2))
    frame = np.repeat(np.arange(n), len(model))
    track = tool.track_tool(model, triangulate(rig, px_left, px_right), frame, n, T_to_first=T, rig=rig,
                            tool_px_left=px_left, tool_px_right=px_right)
    traj = tool.trajectory(track, T, FPS)
    assert traj["xyz_covariance"].shape == (n, 3, 3) and np.isfinite(traj["xyz_covariance"]).all()
    empirical = np.sqrt(np.mean((traj["xyz"] - centroid_world) ** 2, axis=0))
    predicted = np.sqrt(np.mean(np.einsum("nii->ni", traj["xyz_covariance"]), axis=0))
    print(f"\ncentroid noise per axis, predicted {np.round(predicted, 4)} mm, empirical {np.round(empirical, 4)} mm")
    assert np.allclose(predicted / empirical, 1.0, atol=0.25)
    # Each frame's error against its own covariance: a Mahalanobis distance of three degrees of freedom.
    error = traj["xyz"] - centroid_world
    mahalanobis = np.einsum("ni,nij,nj->n", error, np.linalg.inv(traj["xyz_covariance"]), error)
    assert 0.75 <= mahalanobis.mean() / 3 <= 1.33
