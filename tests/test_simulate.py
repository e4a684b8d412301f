"""Tests of the synthetic-session simulator against its own ground truth."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import yaml

from tremor import io, simulate
from tremor.calibration import StereoRig
from tremor.render import Renderer, render_calibration_views
from tremor.scene import make_instruments, microscope_motion

SEED = 1
N_FRAMES = 60
KINDS = ("Background", "Tool")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    session_dir, truth_path = simulate.simulate_session(out, "s01", condition="manual", subject="S01", seed=SEED,
                                                        n_frames=N_FRAMES)
    truth, attrs = io.read_h5(truth_path)
    return session_dir, truth_path, truth, attrs


@pytest.fixture(scope="module")
def renderer():
    return Renderer(simulate.scene_for("manual", SEED, subject="S01", n_frames=N_FRAMES))


def _centroid(weights: np.ndarray) -> np.ndarray:
    yy, xx = np.mgrid[:weights.shape[0], :weights.shape[1]]
    return np.array([(xx * weights).sum(), (yy * weights).sum()]) / weights.sum()


# ----------------------------------------------------------------------------- the folder


def test_folder_matches_contract(session):
    session_dir, truth_path, truth, attrs = session
    assert truth_path.parent == session_dir.parent and not any(session_dir.rglob("*.h5"))
    meta = yaml.safe_load((session_dir / "session.yaml").read_text())
    assert meta["condition"] == "manual" and meta["subject"] == "S01" and meta["fps"] == 30.0
    assert meta["checkerboard"]["inner_corners"] == [9, 6] and 1.5 <= meta["checkerboard"]["square_mm"] <= 2.0
    assert meta["background"]["marker_count"] == truth["background_markers"].shape[0] == 15
    assert meta["tool"]["marker_count"] == truth["tool_markers_first"].shape[1]
    left, right = io.calibration_folders(session_dir)
    assert list(io.numbered_images(left)) == list(io.numbered_images(right))
    assert len(io.numbered_images(left)) == 15
    infos = [io.video_info(session_dir / f"{side}_video.avi") for side in ("left", "right")]
    for info in infos:
        assert (info["width"], info["height"]) == (640, 480) and info["fps"] == pytest.approx(30.0)
    decoded = [sum(frame is not None for _, frame in io.iter_video(session_dir / f"{side}_video.avi"))
               for side in ("left", "right")]
    assert decoded == [N_FRAMES, N_FRAMES]
    for kind in KINDS:
        images = io.numbered_images(session_dir / "Color_Markers" / kind / "images")
        masks = io.numbered_images(session_dir / "Color_Markers" / kind / "binary_masks")
        assert 2 <= len(images) <= 4 and list(images) == list(masks)
        for n, path in images.items():
            image = io.read_image(path)
            raw = cv2.imread(str(masks[n]), cv2.IMREAD_UNCHANGED)
            assert raw.ndim == 2 and set(np.unique(raw)) <= {0, 255}
            assert raw.shape == image.shape[:2] == (480, 640)
            assert io.read_mask(masks[n]).sum() > 30


def test_truth_datasets(session):
    _, _, truth, attrs = session
    n_bg, n_tool = truth["background_markers"].shape[0], truth["tool_markers_first"].shape[1]
    shapes = {
        "T_to_first": (N_FRAMES, 4, 4), "background_camera": (N_FRAMES, n_bg, 3),
        "background_px_left": (N_FRAMES, n_bg, 2), "background_visible_right": (N_FRAMES, n_bg),
        "tool_markers_camera": (N_FRAMES, n_tool, 3), "tool_px_right": (N_FRAMES, n_tool, 2),
        "tool_visible_left": (N_FRAMES, n_tool), "tool_centroid": (N_FRAMES, 3), "tool_tremor": (N_FRAMES, 3),
        "K_left": (3, 3), "R": (3, 3), "T": (3,),
    }
    for name, shape in shapes.items():
        assert truth[name].shape == shape, name
    for key in ("condition", "subject", "seed", "fps", "tremor_freq_hz", "tremor_amplitude_mm", "session", "params"):
        assert key in attrs
    assert tuple(attrs["image_size"]) == (640, 480)
    np.testing.assert_array_equal(truth["T_to_first"][0], np.eye(4))
    np.testing.assert_allclose(truth["tool_centroid"], truth["tool_markers_first"].mean(axis=1), atol=1e-12)
    rig = StereoRig.from_h5(session[1])
    back = np.einsum("nij,nkj->nki", truth["T_to_first"][:, :3, :3], truth["background_camera"]) \
        + truth["T_to_first"][:, None, :3, 3]
    np.testing.assert_allclose(back, np.broadcast_to(truth["background_markers"], back.shape), atol=1e-9)
    np.testing.assert_allclose(rig.project(truth["tool_markers_camera"][7], "right"), truth["tool_px_right"][7], atol=1e-9)
    # The microscope really moves: drift and bumps.
    assert np.abs(truth["T_to_first"][-1, :3, 3]).max() > 0.05


def test_rig_is_a_plausible_microscope(session):
    rig = StereoRig.from_h5(session[1])
    assert 2700 < rig.K_left[0, 0] < 3200
    assert 0.002 < abs(rig.K_left[0, 0] / rig.K_right[0, 0] - 1) < 0.02
    assert 20 <= np.linalg.norm(rig.T) <= 25
    angle = math.degrees(np.linalg.norm(cv2.Rodrigues(rig.R)[0]))
    assert 3 < angle < 10
    corner = np.array([[0.0, 0.0], [639.0, 479.0]])
    for side in ("left", "right"):
        shift = np.linalg.norm(rig.undistort(corner, side) - corner, axis=1)
        assert 0.3 < shift.max() < 3.0


# ----------------------------------------------------------------------------- images agree with the truth


def test_background_blob_centres_match_truth(session, renderer):
    """Marker coverage rendered through the image pipeline vs cv2.projectPoints of the truth."""
    _, truth_path, truth, _ = session
    rig = StereoRig.from_h5(truth_path)
    errors = []
    for frame in (0, 17, 41, 59):
        for side in ("left", "right"):
            result = renderer.render(frame, side, coverage=True)
            expected = truth[f"background_px_{side}"][frame]
            np.testing.assert_allclose(result["background_visible"], truth[f"background_visible_{side}"][frame])
            for k, coverage in enumerate(result["background_coverage"]):
                if truth[f"background_visible_{side}"][frame, k] > 0.9999:
                    errors.append(np.linalg.norm(_centroid(coverage) - expected[k]))
    assert len(errors) > 80
    assert max(errors) < 0.3, max(errors)
    assert rig.image_size == (640, 480)


def test_background_colour_blobs_match_truth(session):
    """Blue blobs segmented in a noise-free image land on the projected truth centres."""
    _, _, truth, _ = session
    scene = simulate.scene_for("manual", SEED, subject="S01", n_frames=N_FRAMES, noise_sigma=0.0, blur_sigma_px=0.0,
                               vignetting=0.0, flicker=0.0)
    clean = Renderer(scene)
    errors = []
    for frame, side in ((5, "left"), (33, "right")):
        image = clean.render(frame, side)["image"].astype(float) / 255
        blue = (image[..., 0] - image[..., 2] > 0.3).astype(np.uint8)
        n, labels, stats, centres = cv2.connectedComponentsWithStats(blue)
        expected = truth[f"background_px_{side}"][frame]
        visible = truth[f"background_visible_{side}"][frame]
        for k in np.flatnonzero(visible > 0.9999):
            distance = np.linalg.norm(centres[1:] - expected[k], axis=1)
            errors.append(distance.min())
    assert len(errors) >= 20
    assert max(errors) < 0.3, max(errors)


def _expected_dot_centroid(renderer, frame, side, k, samples=60):
    """Area-weighted centroid of the front-facing part of tool dot k, by dense sampling and cv2.projectPoints."""
    inst = renderer.instruments[0]
    rotation, tip = inst.rotation[frame], inst.tip[frame]
    Rcw, tcw = renderer.pose(frame, side)
    centre = -Rcw.T @ tcw
    along0, angle0 = inst.body[k, 0], inst.angles[k]
    u, v = np.meshgrid(np.linspace(-1, 1, samples), np.linspace(-1, 1, samples))
    inside = u ** 2 + v ** 2 <= 1
    theta = angle0 + u[inside] * inst.dot_radius / inst.radius
    along = along0 + v[inside] * inst.dot_radius
    normals = np.column_stack([np.zeros_like(theta), np.cos(theta), np.sin(theta)]) @ rotation.T
    points = np.column_stack([along, inst.radius * np.cos(theta), inst.radius * np.sin(theta)]) @ rotation.T + tip
    ray = centre - points
    cosine = (normals * ray).sum(1) / np.linalg.norm(ray, axis=1)
    front = cosine > 0
    weights = cosine[front] / (np.linalg.norm(ray[front], axis=1) ** 2)
    camera = points[front] @ Rcw.T + tcw
    K = renderer.cameras[side].K
    dist = renderer.cameras[side].dist
    pixels = cv2.projectPoints(camera, np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
    return (pixels * weights[:, None]).sum(0) / weights.sum()


def test_tool_blob_centres_match_truth(session, renderer):
    """Tool dots: rendered coverage vs an independent dense-sampling model of the dot, and vs the projected
    truth centre where the dot faces the camera (a dot wrapped round a thin shaft seen obliquely has its
    blob centroid off its centre's projection, as on a real instrument)."""
    _, _, truth, _ = session
    model_errors = []
    for frame in range(0, N_FRAMES, 6):
        for side in ("left", "right"):
            result = renderer.render(frame, side, coverage=True)
            for k, coverage in enumerate(result["tool_coverage"][0]):
                if truth[f"tool_visible_{side}"][frame, k] > 0.9999:
                    model = _expected_dot_centroid(renderer, frame, side, k)
                    model_errors.append(np.linalg.norm(_centroid(coverage) - model))
                    model_errors.append(np.linalg.norm(truth[f"tool_blob_px_{side}"][frame, k] - model))
    assert len(model_errors) >= 40
    assert max(model_errors) < 0.3, max(model_errors)
    facing_errors = []
    for side in ("left", "right"):
        facing = (truth[f"tool_facing_{side}"] > math.cos(math.radians(8))) & (truth[f"tool_visible_{side}"] > 0.9999)
        for frame, k in np.argwhere(facing)[::7][:4]:
            coverage = renderer.render(frame, side, coverage=True)["tool_coverage"][0][k]
            facing_errors.append(np.linalg.norm(_centroid(coverage) - truth[f"tool_px_{side}"][frame, k]))
    assert len(facing_errors) >= 2
    assert max(facing_errors) < 0.3, max(facing_errors)


# ----------------------------------------------------------------------------- motion and tremor


def _detrend(series: np.ndarray) -> np.ndarray:
    t = np.arange(len(series))
    coefficients = np.polynomial.polynomial.polyfit(t, series, 3)
    return series - np.polynomial.polynomial.polyval(t, coefficients).T


def test_tremor_band_peak(session):
    _, _, truth, attrs = session
    fps, freq = attrs["fps"], attrs["tremor_freq_hz"]
    for series in (truth["tool_tremor"], truth["tool_centroid"]):
        detrended = _detrend(series)
        spectrum = np.abs(np.fft.rfft(detrended * np.hanning(N_FRAMES)[:, None], axis=0)).sum(1)
        freqs = np.fft.rfftfreq(N_FRAMES, 1 / fps)
        band = (freqs >= 4) & (freqs <= 15)
        peak = freqs[band][np.argmax(spectrum[band])]
        assert abs(peak - freq) <= fps / N_FRAMES, (peak, freq)


def test_manual_tremor_larger_than_robot():
    for seed in range(5):
        manual = simulate.scene_for("manual", seed)
        robot = simulate.scene_for("robot", seed)
        assert 0.05 <= manual.tremor_amplitude_mm <= 0.12 and 7 <= manual.tremor_freq_hz <= 11
        assert 5 <= manual.tremor_amplitude_mm / robot.tremor_amplitude_mm <= 10
    tremor = {c: make_instruments(simulate.scene_for(c, 3, n_frames=300))[0].tremor for c in ("manual", "robot")}
    assert tremor["manual"].std() > 4 * tremor["robot"].std()


def test_static_tool_and_known_moves():
    scene = simulate.scene_for("manual", 2, n_frames=120, static_tool=True)
    markers = make_instruments(scene)[0].markers()
    np.testing.assert_allclose(markers, np.broadcast_to(markers[0], markers.shape), atol=1e-12)
    T, _, _ = microscope_motion(scene)
    assert np.abs(T[:, :3, 3]).max() > 0.05
    moves = (6.3, 12.6, 18.9, 25.2)
    scene = simulate.scene_for("manual", 2, n_frames=300, microscope_moves_mm=moves)
    T, known, _ = microscope_motion(scene)
    distance = np.linalg.norm(T[:, :3, 3], axis=1)
    held = np.isfinite(known)
    np.testing.assert_allclose(distance[held], known[held], atol=1e-9)
    assert set(np.unique(known[held])) == {0.0, *moves}
    renderer = Renderer(scene)
    for frame in np.flatnonzero(held)[::10]:
        for side in ("left", "right"):
            Rcw, tcw = renderer.pose(frame, side)
            px = renderer.rig.project(renderer.holder["markers"] @ Rcw.T + tcw, side)
            assert (px > 10).all() and (px < [630, 470]).all(), (frame, side)


# ----------------------------------------------------------------------------- motion blur


def _colour_blobs(image: np.ndarray, channel: int) -> tuple[np.ndarray, np.ndarray]:
    """How far one BGR channel (0 blue, 1 green) exceeds the other two in a noise-free render; its blobs' labels."""
    planes = [image[..., c].astype(float) for c in range(3)]
    others = np.maximum(*[p for c, p in enumerate(planes) if c != channel])
    excess = np.clip(planes[channel] - others - 3, 0, None)
    _, labels = cv2.connectedComponents((excess > 0).astype(np.uint8))
    return excess, labels


def _spread(weights: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, float]:
    """Weighted centroid (x, y) and RMS extent along ``direction`` of a blob's weights."""
    yy, xx = np.nonzero(weights)
    w = weights[yy, xx]
    centre = np.array([(xx * w).sum(), (yy * w).sum()]) / w.sum()
    along = (np.column_stack([xx, yy]) - centre) @ direction
    return centre, float(np.sqrt((w * along ** 2).sum() / w.sum()))


def test_motion_blur_smears_a_moving_dot_along_its_path_about_its_true_centre():
    sharp_scene, blurred_scene = (simulate.scene_for("manual", SEED, n_frames=N_FRAMES, noise_sigma=0.0, flicker=0.0,
                                                     exposure=exposure) for exposure in (0.0, 1.0))
    sharp, blurred = Renderer(sharp_scene), Renderer(blurred_scene)
    residuals, truth_moved = [], []
    for frame in range(1, N_FRAMES - 1, 2):
        before, after = (sharp.render(f, "left") for f in (frame - 1, frame + 1))
        result = {name: r.render(frame, "left") for name, r in (("sharp", sharp), ("blurred", blurred))}
        motion = (after["tool_blob"][0] - before["tool_blob"][0]) / 2
        fast = np.flatnonzero((np.linalg.norm(motion, axis=1) > 3) & (result["sharp"]["tool_visible"][0] > 0.9)
                              & (result["sharp"]["tool_facing"][0] > 0.7))
        instrument, (Rcw, tcw) = sharp.instruments[0], sharp.pose(frame, "left")
        paths = np.array([sharp.rig.project((instrument.body @ rotation.T + tip) @ Rcw.T + tcw, "left")
                          for rotation, tip in (instrument.pose_at(frame, o) for o in np.linspace(-0.5, 0.5, 33))])
        for k in fast:
            centre = result["sharp"]["tool_blob"][0][k]
            direction = motion[k] / np.linalg.norm(motion[k])
            spreads, centres = [], []
            for name in ("sharp", "blurred"):
                green, labels = _colour_blobs(result[name]["image"], 1)
                label = labels[int(round(centre[1])), int(round(centre[0]))]
                assert label > 0, (frame, k, name)
                c, spread = _spread(np.where(labels == label, green, 0), direction)
                spreads.append(spread)
                centres.append(c)
            # A whole frame's exposure: the dot's path over one frame, +-|motion|/2, adds |motion|^2 / 12 in square.
            expected = math.sqrt(spreads[0] ** 2 + np.linalg.norm(motion[k]) ** 2 / 12)
            assert abs(spreads[1] - expected) < 0.25 * np.linalg.norm(motion[k]) / math.sqrt(12), (frame, k, spreads)
            # On its curved (tremor) path the dot's mean position over the exposure is not its middle one; the truth's
            # blob centre is where a perfect detector finds the smeared blob.
            shift = paths[:, k].mean(0) - paths[16, k]
            residuals.append(np.linalg.norm(centres[1] - centres[0] - shift))
            truth_moved.append(np.linalg.norm(result["blurred"]["tool_blob"][0][k] - centre - shift))
    assert len(residuals) >= 20
    # Measured 0.031 px median, 0.15 px at most (the dot also rolls during the exposure), the truth's 0.009 px; a
    # blur started at the frame's time instead of centred on it would move the blobs by half their 3-7 px smear.
    assert np.median(residuals) < 0.06 and max(residuals) < 0.25, residuals
    assert np.median(truth_moved) < 0.02, truth_moved


def test_a_motionless_instrument_under_a_still_microscope_is_sharp_at_any_exposure():
    images = [Renderer(simulate.scene_for("manual", SEED, n_frames=60, static_tool=True, n_bumps=0,
                                                   exposure=e)).render(30, "right")["image"] for e in (0.0, 1.0)]
    np.testing.assert_array_equal(images[0], images[1])


def test_a_bump_smears_the_background_about_its_mean_position_over_the_exposure():
    options = dict(n_frames=N_FRAMES, noise_sigma=0.0, flicker=0.0, n_bumps=1, bump_mm=(1.0, 1.0))
    sharp, blurred = (Renderer(simulate.scene_for("manual", SEED, exposure=e, **options)) for e in (0.0, 1.0))
    markers = sharp.holder["markers"]

    def projected(frame, offset=0.0):
        Rcw, tcw = sharp.pose(frame, "left", offset)
        return sharp.rig.project(markers @ Rcw.T + tcw, "left")

    motion = np.array([(projected(f + 1) - projected(f - 1)) / 2 for f in range(1, N_FRAMES - 1)])
    fastest = 1 + np.argsort(-np.median(np.linalg.norm(motion, axis=2), axis=1))[:3]
    ratios, centre_errors, truth_errors, smears = [], [], [], []
    for frame in fastest:
        result = {name: r.render(frame, "left") for name, r in (("sharp", sharp), ("blurred", blurred))}
        path = np.array([projected(frame, o) for o in (np.arange(33) + 0.5) / 33 - 0.5])  # the open shutter's
        regions = _blob_regions(result["blurred"]["image"], result["sharp"]["background_blob"])  # the larger
        areas = np.array([np.count_nonzero(region) for region in regions])
        for k in np.flatnonzero((result["sharp"]["background_visible"] > 0.99)
                                & (np.abs(areas / np.median(areas) - 1) < 0.3)):  # not merged with another blob
            direction = path[-1, k] - path[0, k]
            smears.append(np.linalg.norm(direction))
            direction /= smears[-1]
            (sharp_centre, sharp_spread), (blurred_centre, blurred_spread) = (
                _spread(_darkness(result[name]["image"], regions[k]), direction) for name in ("sharp", "blurred"))
            # The shutter averages the marker over its path: the blob's variance along it grows by the path's.
            ratios.append((blurred_spread ** 2 - sharp_spread ** 2) / np.var(path[:, k] @ direction))
            shift = path[:, k].mean(0) - path[len(path) // 2, k]
            centre_errors.append(np.linalg.norm(blurred_centre - sharp_centre - shift))
            truth_errors.append(np.linalg.norm(result["blurred"]["background_blob"][k]
                                               - result["sharp"]["background_blob"][k] - shift))
    print(f"\n{len(ratios)} markers smeared {min(smears):.1f}-{max(smears):.1f} px: variance ratio median "
          f"{np.median(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f}), centres "
          f"{min(centre_errors):.3f}-{max(centre_errors):.3f} px from the path's mean, the truth's "
          f"{min(truth_errors):.3f}-{max(truth_errors):.3f} px")
    assert len(ratios) >= 30
    assert abs(np.median(ratios) - 1) < 0.1 and np.all(np.abs(np.array(ratios) - 1) < 0.3), ratios
    assert np.median(centre_errors) < 0.03 and max(centre_errors) < 0.08, centre_errors
    assert max(truth_errors) < 0.03, truth_errors


def _blob_regions(image: np.ndarray, centres: np.ndarray, grow: int = 5) -> list[np.ndarray]:
    """Per centre (k, 2) the blue blob under it in a noise-free render, grown by ``grow`` px (all False if none)."""
    _, labels = _colour_blobs(image, 0)
    regions = []
    for x, y in centres:
        label = labels[int(round(y)), int(round(x))] if np.isfinite(x) else 0
        grown = cv2.dilate((labels == label).astype(np.uint8), np.ones((2 * grow + 1,) * 2, np.uint8)) > 0
        regions.append(grown if label else np.zeros(labels.shape, bool))
    return regions


def _darkness(image: np.ndarray, region: np.ndarray) -> np.ndarray:
    """How much darker in red than the grey around it each pixel of ``region`` is: linear in a marker's cover."""
    red = image[..., 2].astype(float)
    ring = (cv2.dilate(region.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0) & ~region
    return np.where(region, np.clip(np.median(red[ring]) - red, 0, None), 0.0)


def test_exposure_averages_a_sinusoidal_tremor_by_its_sinc():
    """Band-limited sub-frame poses: a tremor at f Hz seen over an exposure of e frames reads sinc(f e / fps)."""
    scene = simulate.scene_for("manual", SEED, n_frames=300, tremor_noise_mm=0.0, tremor_freq_jitter=0.0,
                               intentional_amplitude_mm=0.0, exposure=0.5)
    instrument = make_instruments(scene)[0]
    frames = np.arange(30, 270)
    offsets = np.linspace(-0.25, 0.25, 21)
    exposed = np.mean([[instrument.pose_at(f, o)[1] for f in frames] for o in offsets], axis=0)
    tremor = instrument.tip[frames] - instrument.tip[frames].mean(0)
    ratio = np.linalg.norm(exposed - exposed.mean(0)) / np.linalg.norm(tremor)
    assert ratio == pytest.approx(np.sinc(scene.tremor_freq_hz * 0.5 / scene.fps), abs=0.01)
    # The poses a frame is drawn at average a motion as the open shutter does, however few they are.
    renderer = Renderer(scene)
    for frame in range(0, 300, 7):
        offsets, _ = renderer._exposure_offsets(frame, "left")
        assert len(offsets) % 2 == 1 and offsets[len(offsets) // 2] == pytest.approx(0.0, abs=1e-12)
        for freq_hz in (5.0, 10.0, 14.0):
            drawn = np.cos(2 * np.pi * freq_hz * offsets / scene.fps).mean()
            # Off by at most 0.009 (three poses, 14 Hz); poses from one end of the exposure to the other, 0.084.
            assert drawn == pytest.approx(np.sinc(freq_hz * 0.5 / scene.fps), abs=0.01), (frame, offsets)


# ----------------------------------------------------------------------------- visibility


def test_occlusion_and_turning_away(session):
    _, _, truth, _ = session
    for kind in ("background", "tool"):
        visible = np.concatenate([truth[f"{kind}_visible_{s}"].ravel() for s in ("left", "right")])
        assert ((visible > 0.02) & (visible < 0.98)).any(), kind
    px = truth["tool_px_left"]
    in_image = (px[..., 0] > 0) & (px[..., 0] < 639) & (px[..., 1] > 0) & (px[..., 1] < 479)
    assert (in_image & (truth["tool_visible_left"] == 0)).any()
    # A dot whose whole patch (half-angle ~41 degrees) is past the silhouette is hidden.
    turned = truth["tool_facing_left"] < -0.7
    assert turned.any()
    assert (truth["tool_visible_left"][turned] == 0).all()
    # The instrument passes over background markers: some are hidden while inside the image.
    bg_px = truth["background_px_left"]
    bg_in = (bg_px[..., 0] > 10) & (bg_px[..., 0] < 629) & (bg_px[..., 1] > 10) & (bg_px[..., 1] < 469)
    assert (bg_in & (truth["background_visible_left"] < 0.5)).any()


def test_calibration_views(session):
    _, _, truth, attrs = session
    total = 9 * 6
    left, right = truth["calibration_corners_in_view_left"], truth["calibration_corners_in_view_right"]
    assert ((left > 0) & (left < total)).sum() + ((right > 0) & (right < total)).sum() >= 2
    assert ((left == 0) ^ (right == 0)).any() or ((left == 0) & (right == 0)).any()
    assert (np.minimum(left, right) == total).sum() >= 8
    tilts = [math.degrees(math.acos(abs(T[2, 2]))) for T in truth["calibration_board_T"]]
    assert max(tilts) > 30


def test_render_calibration_views_alone(tmp_path):
    scene = simulate.scene_for("manual", 4, image_size=(1200, 900), n_calibration_views=4, n_partial_views=1,
                               n_one_camera_views=0)
    info = render_calibration_views(tmp_path, scene)
    image = io.read_image(tmp_path / "Left_Imgs" / "1.png", grey=True)
    assert image.shape == (900, 1200)
    found, corners = cv2.findChessboardCorners(image, (9, 6))
    assert found
    corners = cv2.cornerSubPix(image, corners, (7, 7), (-1, -1), (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4))
    pose = info["board_T"][0]
    expected = info["rig"].project(info["object_points"] @ pose[:3, :3].T + pose[:3, 3], "left")
    assert np.median(np.linalg.norm(corners.reshape(-1, 2) - expected, axis=1)) < 0.3


# ----------------------------------------------------------------------------- determinism


def test_deterministic(tmp_path):
    runs = []
    for name in ("a", "b"):
        session_dir, truth_path = simulate.simulate_session(tmp_path / name, "s", seed=7, n_frames=12,
                                                            n_calibration_views=4, n_partial_views=1)
        runs.append((session_dir, io.read_h5(truth_path)[0]))
    (dir_a, truth_a), (dir_b, truth_b) = runs
    for key, value in truth_a.items():
        np.testing.assert_array_equal(value, truth_b[key], err_msg=key)
    pngs = sorted(p.relative_to(dir_a) for p in dir_a.rglob("*.png"))
    assert pngs and pngs == sorted(p.relative_to(dir_b) for p in dir_b.rglob("*.png"))
    for rel in pngs:
        assert (dir_a / rel).read_bytes() == (dir_b / rel).read_bytes(), rel
    for side in ("left", "right"):
        assert (dir_a / f"{side}_video.avi").read_bytes() == (dir_b / f"{side}_video.avi").read_bytes()
    other = Renderer(simulate.scene_for("manual", 8, n_frames=12))
    same = Renderer(simulate.scene_for("manual", 7, n_frames=12))
    assert not np.allclose(other.T_to_first, same.T_to_first)
    assert not np.array_equal(other.render(3, "left")["image"], same.render(3, "left")["image"])
    np.testing.assert_allclose(same.T_to_first, truth_a["T_to_first"])


def test_bad_settings_raise_input_error(tmp_path):
    with pytest.raises(io.InputError, match="tremor_freq"):
        simulate.simulate_session(tmp_path, "s", tremor_freq=9.0)
    with pytest.raises(io.InputError, match="condition"):
        simulate.scene_for("laparoscopic", 0)
    with pytest.raises(io.InputError, match="n_frames"):
        simulate.simulate_session(tmp_path, "s", n_frames=0)
    with pytest.raises(io.InputError, match="exposure is the fraction"):
        simulate.simulate_session(tmp_path, "s", n_frames=2, exposure=1.5)
    assert not (tmp_path / "s").exists()
    for name in ("../outside", "a/b", "..", ""):
        with pytest.raises(io.InputError, match="expected a folder name"):
            simulate.simulate_session(tmp_path / "out", name, n_frames=2)
    assert not any(tmp_path.iterdir())


def test_second_instrument_and_lossless_codec(tmp_path):
    session_dir, truth_path = simulate.simulate_session(tmp_path, "s2", seed=5, n_frames=30, n_calibration_views=3,
                                                        n_partial_views=1, second_instrument=True, codec="FFV1")
    truth, _ = io.read_h5(truth_path)
    second = truth["second_tool_markers_first"]
    assert second.shape == (30, 3, 3) and truth["second_tool_visible_left"].shape == (30, 3)
    assert not np.allclose(second[0], second[-1])
    assert (truth["second_tool_visible_left"] > 0.5).any()
    # The two instruments move independently.
    first_motion = truth["tool_centroid"] - truth["tool_centroid"][0]
    second_motion = truth["second_tool_centroid"] - truth["second_tool_centroid"][0]
    assert np.abs(first_motion - second_motion).max() > 0.1
    frames = [frame for _, frame in io.iter_video(session_dir / "left_video.avi")]
    assert len(frames) == 30 and all(frame is not None for frame in frames)
    # FFV1 is lossless: the decoded frame is the rendered frame, bit for bit.
    renderer = Renderer(simulate.scene_for("manual", 5, n_frames=30, n_calibration_views=3,
                                                    n_partial_views=1, second_instrument=True, codec="FFV1"))
    np.testing.assert_array_equal(frames[0], renderer.render(0, "left", rng=renderer.noise_rng())["image"])


def test_jpeg_quality_reaches_the_video(tmp_path):
    sizes = {}
    for quality in (30, 95):
        session_dir, _ = simulate.simulate_session(tmp_path / str(quality), "q", seed=1, n_frames=2,
                                                   jpeg_quality=quality, n_calibration_views=1)
        sizes[quality] = (session_dir / "left_video.avi").stat().st_size
    assert sizes[95] > 1.5 * sizes[30]


def test_the_shaft_is_shaded_across_its_whole_width():
    """Each strip of the shaft is full width from the tip on; only the cone narrows (the flanks were once black)."""
    renderer = Renderer(simulate.Scene(seed=4, n_frames=2))
    instrument = renderer.instruments[0]
    for side in ("left", "right"):
        camera = renderer.cameras[side]
        canvas = np.zeros((camera.canvas_size[1], camera.canvas_size[0], 3), np.float32)
        x0, y0, alpha = renderer._draw_instrument(canvas, camera, *renderer.pose(0, side), instrument,
                                              *instrument.pose_at(0))[0]
        shaft = canvas[y0:y0 + alpha.shape[0], x0:x0 + alpha.shape[1]][alpha > 0.99]
        # The darkest strip is 0.4 x the steel's grey (0.24), a dot's green at least 0.3 x 0.78 (0.23).
        assert shaft.max(axis=1).min() >= 0.2, side
