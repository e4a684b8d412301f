"""Stereo calibration against the lab's views, OpenCV's sample pairs and simulated truth."""
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.optimize import least_squares

from tremor import board, calibration, io, rigid

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
LAB = DATA / "lab_suturing_robot_05-04-17" / "Calibration"
OPENCV = DATA / "opencv_stereo"
LAB_SQUARE_MM = 2.137


def _need(folder: Path) -> None:
    if not folder.is_dir():
        pytest.skip(f"{folder} not present")


@pytest.fixture(scope="module")
def lab_detections():
    _need(LAB)
    # On this worn, JPEG-compressed print the detector's corners polished by a saddle fit beat cornerSubPix
    # (held-out edge sd 0.038 vs 0.097 mm).
    return board.detect_pairs(board.pairs_in_folder(LAB), (11, 11), refine=False)


@pytest.fixture(scope="module")
def lab_calibration(lab_detections):
    return calibration.calibrate_detections(lab_detections, LAB_SQUARE_MM, source=str(LAB))


def _edge_lengths(rig, pair_view, numbering, square_mm):
    """Triangulated lengths (mm) of the square edges between adjacent common corners of one pair."""
    sets = calibration._stereo_sets([pair_view], [numbering], square_mm)[0]
    objects, left_px, right_px = sets["common"]
    points = cv2.triangulatePoints(rig.P_left, rig.P_right, rig.undistort(left_px, "left").T,
                                   rig.undistort(right_px, "right").T)
    xyz = (points[:3] / points[3]).T
    index = {tuple(np.round(o[:2] / square_mm).astype(int)): k for k, o in enumerate(objects)}
    return np.array([np.linalg.norm(xyz[index[(x + dx, y + dy)]] - xyz[k])
                     for (x, y), k in index.items() for dx, dy in ((1, 0), (0, 1)) if (x + dx, y + dy) in index])


def test_lab_uses_every_pair_with_a_physical_model(lab_calibration):
    rig, report = lab_calibration
    assert sorted(report["pairs_used"]) == sorted(n for n in io.numbered_images(LAB / "Left_Ims"))
    assert 2207 in report["partial"]
    for K, dist in ((rig.K_left, rig.dist_left), (rig.K_right, rig.dist_right)):
        assert abs(K[0, 0] / K[1, 1] - 1) < 0.01
        assert np.all(np.abs(dist) < 5)
    assert report["epipolar_px"] < report["rms_px"] * 2


def test_lab_stereo_rms(lab_calibration):
    # The print is not flat: a flat board measured 1.212 px, the fitted board shape (0.28 mm high) 0.98 px.
    _, report = lab_calibration
    print(f"lab stereo RMS {report['rms_px']:.4f} px, board height up to {report['board_height_mm']:.3f} mm")
    assert report["rms_px"] <= 1.2


def _stereo_pose_rms(rig, board, left_px, right_px):
    """Stereo RMS (px, OpenCV's definition) of (n, 3) board points (mm) at their best pose."""
    _, rvec, tvec = cv2.solvePnP(board, left_px.astype(float), rig.K_left, rig.dist_left)

    def residual(pose):
        points = board @ cv2.Rodrigues(pose[:3])[0].T + pose[3:]
        return np.concatenate([(rig.project(points, "left") - left_px).ravel(),
                               (rig.project(points, "right") - right_px).ravel()])

    fit = least_squares(residual, np.concatenate([rvec.ravel(), tvec.ravel()]), method="lm")
    return float(np.sqrt(2 * np.mean(fit.fun ** 2)))


def _lab_sets(lab_detections, rig, report):
    """The lab views the calibration used, their right cameras' numbering and their stereo sets."""
    views = [v for v in lab_detections["views"] if v["n"] in report["pairs_used"]]
    cameras = {"left": (rig.K_left, rig.dist_left), "right": (rig.K_right, rig.dist_right)}
    numbering = calibration.match_numbering(views, cameras, (11, 11), LAB_SQUARE_MM, image_size=rig.image_size)
    return views, numbering, calibration._stereo_sets(views, numbering, LAB_SQUARE_MM)


def test_lab_board_shape_predicts_held_out_views(lab_detections, lab_calibration):
    # The shape fitted on two thirds of the pairs must fit the other third better than a flat board does, so
    # it is the print's, not the views' noise. A held-out view is placed on the board by its best of the
    # board's symmetries and offsets (measured 1.345 px flat, 1.130 px shaped, every pair better by 0.14 px or
    # more; 1.39 and 1.19 px leaving out one pair at a time).
    rig, report = lab_calibration
    _, _, sets = _lab_sets(lab_detections, rig, report)
    flags = calibration.CAMERA_MODELS[report["model"]]
    fold_of = np.arange(len(sets)) % 3
    flat, shaped = [], []
    for fold in range(3):
        train = [s for s, f in zip(sets, fold_of) if f != fold]
        flat_rig = calibration._calibrate(train, rig.image_size, flags, guess=rig, board_shape=False)[0]
        shaped_rig, _, _, _, boards = calibration._calibrate(train, rig.image_size, flags, poses=True, guess=rig)
        shape = calibration._BoardShape.place(train)
        reference = np.asarray(train[shape.reference]["common"][0], float)[:, :2]
        shape.coefficients = np.linalg.lstsq(calibration._height_terms(reference, shape.centre, shape.half),
                                             boards[shape.reference][:, 2], rcond=None)[0]
        for s in (s for s, f in zip(sets, fold_of) if f == fold):
            objects, left_px, right_px = (np.asarray(a, float) for a in s["common"])
            flat.append(_stereo_pose_rms(flat_rig, objects, left_px, right_px))
            candidates = []
            for M, t in shape._candidates(objects[:, :2]):
                board = objects.copy()
                board[:, 2] = shape.placed_terms(objects[:, :2], M, t) @ shape.coefficients
                candidates.append(_stereo_pose_rms(shaped_rig, board, left_px, right_px))
            shaped.append(min(candidates))
    flat, shaped = np.array(flat), np.array(shaped)
    print(f"held-out pairs' stereo RMS: flat board {np.sqrt(np.mean(flat ** 2)):.3f} px, "
          f"fitted board {np.sqrt(np.mean(shaped ** 2)):.3f} px, better in {np.sum(shaped < flat)} of {len(flat)} "
          f"(least gain {np.min(flat - shaped):.3f} px)")
    assert np.sqrt(np.mean(shaped ** 2)) < 0.9 * np.sqrt(np.mean(flat ** 2))
    assert np.all(shaped < flat)


@pytest.fixture(scope="module")
def lab_held_out_edge_errors(lab_detections, lab_calibration):
    rig, report = lab_calibration
    views, numbering, sets = _lab_sets(lab_detections, rig, report)
    errors = []
    for k, (view, right_xy) in enumerate(zip(views, numbering)):
        # The chosen model, warm-started from the full calibration, refitted without this pair.
        fold_rig = calibration._calibrate(sets[:k] + sets[k + 1:], rig.image_size,
                                          calibration.CAMERA_MODELS[report["model"]], guess=rig)[0]
        errors.append(_edge_lengths(fold_rig, view, right_xy, LAB_SQUARE_MM) - LAB_SQUARE_MM)
    errors = np.concatenate(errors)
    print(f"held-out edge error mean {errors.mean():.4f} mm, sd {errors.std():.4f} mm, {len(errors)} edges")
    return errors


def test_lab_held_out_pairs_measure_the_square(lab_held_out_edge_errors):
    assert abs(lab_held_out_edge_errors.mean()) < 0.005


def test_lab_held_out_edge_spread(lab_held_out_edge_errors):
    assert lab_held_out_edge_errors.std() < 0.045


def test_wrong_board_size_names_the_size_found():
    _need(LAB)
    pairs = board.pairs_in_folder(LAB)[:4]
    with pytest.raises(io.InputError, match="11x11"):
        board.detect_pairs(pairs, (10, 11))


def test_opencv_sample_pairs():
    _need(OPENCV)
    pairs = [(int(p.stem[4:]), p, OPENCV / f"right{p.stem[4:]}.jpg") for p in sorted(OPENCV.glob("left*.jpg"))]
    detections = board.detect_pairs(pairs, (9, 6))
    assert not detections["skipped"] and all(len(v[side][0]) == 54 for v in detections["views"] for side in ("left", "right"))
    rig, report = calibration.calibrate_detections(detections, 30.0, source=str(OPENCV))
    assert len(report["pairs_used"]) >= 12
    assert report["rms_px"] <= 0.45
    assert abs(np.linalg.norm(rig.T) - 99.8) < 0.998


@pytest.fixture(scope="module")
def simulated_calibration(tmp_path_factory):
    simulate = pytest.importorskip("tremor.simulate")
    session_dir, truth_path = simulate.simulate_session(tmp_path_factory.mktemp("sim"), "sim", condition="manual",
                                                        seed=3, n_frames=2)
    board = io.load_yaml(session_dir / "session.yaml")["checkerboard"]
    rig, report = calibration.calibrate_folder(session_dir, tuple(board["inner_corners"]), float(board["square_mm"]))
    return rig, report, truth_path


def test_simulated_session_recovers_truth(simulated_calibration):
    rig, report, truth_path = simulated_calibration
    truth = calibration.StereoRig.from_h5(truth_path)
    print(report["model"], report["rms_px"], report["rejected"], report["skipped"])
    for K, K_true in ((rig.K_left, truth.K_left), (rig.K_right, truth.K_right)):
        assert np.allclose(np.diag(K)[:2], np.diag(K_true)[:2], rtol=0.005)
    assert abs(np.linalg.norm(rig.T) / np.linalg.norm(truth.T) - 1) < 0.005
    assert report["rms_px"] < 0.5
    assert report["epipolar_px"] < 0.5


def test_simulated_session_triangulates_board_corners(simulated_calibration):
    # What users need from R: the true corners of every board pose, seen through the true
    # cameras and triangulated by the calibrated rig, keep their true shape and distances
    # (up to one rigid motion of the whole set, which a principal-point error implies).
    rig, _, truth_path = simulated_calibration
    truth = calibration.StereoRig.from_h5(truth_path)
    data, _ = io.read_h5(truth_path)
    true_points, found = [], []
    for pose in data["calibration_board_T"]:
        corners = data["calibration_object_points"] @ pose[:3, :3].T + pose[:3, 3]
        left, right = truth.project(corners, "left"), truth.project(corners, "right")
        seen = np.all([(p >= 0).all(axis=1) & (p < rig.image_size).all(axis=1) for p in (left, right)], axis=0)
        corners, left, right = corners[seen], left[seen], right[seen]
        points = cv2.triangulatePoints(rig.P_left, rig.P_right, rig.undistort(left, "left").T,
                                       rig.undistort(right, "right").T)
        true_points.append(corners)
        found.append((points[:3] / points[3]).T)
    true_points, found = np.concatenate(true_points), np.concatenate(found)
    errors = np.linalg.norm(rigid.apply(rigid.fit_rigid(true_points, found), true_points) - found, axis=1)
    print(f"corner error mean {errors.mean():.4f} mm, max {errors.max():.4f} mm")
    assert errors.mean() < 0.05


@pytest.mark.xfail(strict=True, reason="measured 0.28 deg: near-telecentric views leave the principal points "
                                       "loose (freed, they land up to 110 px off the truth and R 1.5-2.3 deg off), "
                                       "and held at the centre the true PPs' 14 px x difference turns R by 14 / 2960 "
                                       "rad = 0.27 deg")
def test_simulated_session_recovers_rotation(simulated_calibration):
    rig, _, truth_path = simulated_calibration
    truth = calibration.StereoRig.from_h5(truth_path)
    angle = np.degrees(np.linalg.norm(cv2.Rodrigues(rig.R @ truth.R.T)[0]))
    assert angle < 0.05


def test_implausible_intrinsics_are_named():
    K = np.array([[8000.0, 0, 599.5], [0, 8000.0, 449.5], [0, 0, 1]])
    good = calibration.StereoRig(K, np.zeros(5), K.copy(), np.zeros(5), np.eye(3), np.array([30.0, 0, 0]), (1200, 900))
    assert calibration.implausible(good) is None
    off = calibration.StereoRig(K, np.zeros(5), K.copy(), np.zeros(5), np.eye(3), np.array([30.0, 0, 0]), (1200, 900))
    off.K_right = np.array([[8000.0, 0, 1191.0], [0, 8000.0, 312.0], [0, 0, 1]])
    assert "right principal point" in calibration.implausible(off)
    stretched = calibration.StereoRig(np.diag([8000.0, 7800.0, 1.0]), np.zeros(5), K, np.zeros(5), np.eye(3),
                                      np.array([30.0, 0, 0]), (1200, 900))
    stretched.K_left[:2, 2] = (599.5, 449.5)
    assert "fx/fy" in calibration.implausible(stretched)


def test_lab_partial_board_has_every_line(lab_detections):
    # On 2207 the detector's exhaustive search locks onto every other line of the worn board.
    view = next(v for v in lab_detections["views"] if v["n"] == 2207)
    for side in ("left", "right"):
        objects, pixels = view[side]
        index = {tuple(p[:2].astype(int)): k for k, p in enumerate(objects)}
        edges = np.array([np.linalg.norm(pixels[index[(x + dx, y + dy)]] - pixels[k]) for (x, y), k in index.items()
                          for dx, dy in ((1, 0), (0, 1)) if (x + dx, y + dy) in index])
        assert len(objects) >= 88 and edges.max() < 1.5 * np.median(edges)


def _bent_board_sets(coefficients, seed=0, n_views=10, noise_px=0.2):
    """Stereo sets of an 11 x 11 board of 2 mm squares whose height is ``coefficients`` of the board shape, the
    numbering of each view starting at a random corner, the last view partial; and each view's true heights (mm)."""
    rng = np.random.default_rng(seed)
    K = np.array([[7000.0, 0, 599.5], [0, 7000.0, 449.5], [0, 0, 1]])
    rig = calibration.StereoRig(K, np.zeros(5), K.copy(), np.zeros(5), cv2.Rodrigues(np.array([0.0, -0.11, 0.0]))[0],
                                np.array([31.0, 0.0, 5.6]), (1200, 900))
    grid = np.stack(np.meshgrid(np.arange(11), np.arange(11)), -1).reshape(-1, 2).astype(float)
    centre = np.array([5.0, 5.0])
    physical = calibration._height_terms(grid * 2.0, centre * 2.0, 10.0) @ coefficients
    sets, truth = [], []
    for n in range(n_views):
        tilt = np.radians(rng.uniform(30, 45))
        R = cv2.Rodrigues(np.array([tilt, 0, 0]))[0] @ cv2.Rodrigues(np.array([0, 0, rng.uniform(0, 2 * np.pi)]))[0]
        board = np.column_stack([grid * 2.0, physical])
        t = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), 270.0]) - R @ np.array([10.0, 10.0, 0.0])
        points = board @ R.T + t
        left = rig.project(points, "left") + rng.normal(0, noise_px, (len(grid), 2))
        right = rig.project(points, "right") + rng.normal(0, noise_px, (len(grid), 2))
        M = calibration._SYMMETRIES[rng.integers(8)]
        numbered = (grid - centre) @ M.T + centre
        keep = np.ones(len(grid), bool) if n < n_views - 1 else numbered[:, 1] <= 7
        numbered = numbered[keep] - numbered[keep].min(axis=0)
        objects = np.column_stack([numbered * 2.0, np.zeros(keep.sum())]).astype(np.float32)
        left, right = left[keep].astype(np.float32), right[keep].astype(np.float32)
        sets.append({"n": n, "partial": n == n_views - 1, "left": (objects, left), "right": (objects, right),
                     "common": (objects, left, right)})
        truth.append(np.linalg.det(M) * physical[keep])
    return sets, truth


@pytest.mark.parametrize("coefficients", [np.array([0, -0.03, 0, 0, 0, 0, 0.2]), np.zeros(7)])
def test_board_shape_recovers_a_bent_board(coefficients):
    sets, truth = _bent_board_sets(coefficients)
    flags = calibration.CAMERA_MODELS["k1_centre"]
    _, flat_rms, _ = calibration._calibrate(sets, (1200, 900), flags, board_shape=False)
    _, rms, _, _, boards = calibration._calibrate(sets, (1200, 900), flags, poses=True)
    errors = np.concatenate([board[:, 2] - z for board, z in zip(boards, truth)])
    print(f"flat {flat_rms:.3f} px, shaped {rms:.3f} px, height error rms {np.sqrt(np.mean(errors ** 2)):.4f} mm")
    assert np.sqrt(np.mean(errors ** 2)) < 0.01
    assert rms < 0.3  # the noise alone: 0.2 px per coordinate is 0.28 px per corner


def _checker_corner_image(corner, angle_deg, size=80, supersample=8):
    """A (size, size) uint8 image of a checkerboard corner at ``corner`` (x, y) px, area-sampled."""
    step = (np.arange(size * supersample) + 0.5) / supersample - 0.5
    x, y = np.meshgrid(step - corner[0], step - corner[1])
    angle = np.radians(angle_deg)
    u, v = np.cos(angle) * x + np.sin(angle) * y, -np.sin(angle) * x + np.cos(angle) * y
    fine = np.where(u * v > 0, 200.0, 40.0)
    return fine.reshape(size, supersample, size, supersample).mean(axis=(1, 3)).astype(np.uint8)


def test_saddle_points_recover_a_sub_pixel_corner():
    corner = np.array([40.3, 39.6])
    image = _checker_corner_image(corner, 20)
    start = np.array([corner + (1.2, -0.8), [3.0, 3.0]], np.float32)
    found = board.saddle_points(image, start, 10)
    assert np.linalg.norm(found[0] - corner) < 0.05
    assert np.array_equal(found[1], start[1])  # its window leaves the image: left where it was


def _write_pairs(folder: Path, images) -> None:
    for side in ("Left_Imgs", "Right_Imgs"):
        (folder / side).mkdir(parents=True, exist_ok=True)
    for n, (left, right) in enumerate(images, start=1):
        cv2.imwrite(str(folder / "Left_Imgs" / f"{n}.png"), left)
        cv2.imwrite(str(folder / "Right_Imgs" / f"{n}.png"), right)


def test_folder_without_images(tmp_path):
    (tmp_path / "Left_Imgs").mkdir()
    (tmp_path / "Right_Imgs").mkdir()
    with pytest.raises(io.InputError, match="no calibration images"):
        calibration.calibrate_folder(tmp_path, (9, 6), 2.0)


def test_too_few_usable_pairs(tmp_path):
    _need(OPENCV)
    board = [(cv2.imread(str(OPENCV / f"left0{n}.jpg")), cv2.imread(str(OPENCV / f"right0{n}.jpg"))) for n in (1, 2)]
    blank = np.full((480, 640, 3), 128, np.uint8)
    _write_pairs(tmp_path, board + [(blank, blank)])
    with pytest.raises(io.InputError, match=r"only 2 usable calibration pairs.*3: board not found"):
        calibration.calibrate_folder(tmp_path, (9, 6), 30.0)


def test_unreadable_image(tmp_path):
    blank = np.full((48, 64), 128, np.uint8)
    _write_pairs(tmp_path, [(blank, blank)])
    (tmp_path / "Left_Imgs" / "1.png").write_bytes(b"not a png")
    with pytest.raises(io.InputError, match=r"1\.png: cannot read"):
        calibration.calibrate_folder(tmp_path, (9, 6), 2.0)


def test_left_and_right_of_different_sizes(tmp_path):
    _write_pairs(tmp_path, [(np.zeros((48, 64), np.uint8), np.zeros((40, 64), np.uint8))])
    with pytest.raises(io.InputError, match="same size"):
        calibration.calibrate_folder(tmp_path, (9, 6), 2.0)


def test_write_calibration_follows_the_contract(tmp_path, lab_calibration):
    rig, report = lab_calibration
    path = calibration.write_calibration(tmp_path / "calibration.h5", rig, report, session="lab", params={"a": 1})
    data, attrs = io.read_h5(path)
    for key, shape in (("K_left", (3, 3)), ("K_right", (3, 3)), ("R", (3, 3)), ("T", (3,)),
                       ("P_left", (3, 4)), ("P_right", (3, 4))):
        assert data[key].shape == shape
    assert attrs["pairs_used"] == len(report["pairs_used"])
    assert tuple(attrs["image_size"]) == (1200, 900)
    assert attrs["session"] == "lab" and attrs["rms_px"] == pytest.approx(report["rms_px"])
    assert np.allclose(calibration.StereoRig.from_h5(path).T, rig.T)
