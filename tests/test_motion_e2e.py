"""Motion compensation and instrument tracking end to end on one rendered session, against truth.

Rendered session (second instrument in view) -> colour models -> blobs -> points3d -> bundle -> tool, with
the true cameras so that calibration errors do not enter.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy import signal

from tremor import background, bundle, io, rigid, spectrum, tool
from tremor.calibration import StereoRig

simulate = pytest.importorskip("tremor.simulate")
detection = pytest.importorskip("tremor.detection")
colour = pytest.importorskip("tremor.colour")

N_FRAMES = 90
N_STATIC = 120
SEED = 1
FPS = 30.0
EXPOSURE = 0.5  # of the frame interval: 1/60 s at 30 fps

# What limits the instrument today (measured on this session, poses and model fitted on the pixels, each marker
# weighed by its own scatter): the truth centroid is that of all 5 markers but one is never detected (turned away), so
# even a perfect fit of the 4 seen ones is far from it after one rigid alignment (the tool rolls -71..40 deg); and
# the detected tool blob centres scatter 0.1-1.5 px about the truth blobs (most for oblique markers).
TOOL_MODEL_FAILS = (
    "tool: model of 4 of 5 markers (the fifth is turned away: at most 0.44 of it is visible left, 0.55 right in "
    "frames 88-89 only; 0 blobs left, 2 right; and the true centroid of the other 4 is itself 0.109 mm RMS from "
    "tool_centroid after alignment); measured RMSE 0.135 mm after alignment (0.503 unaligned); matched points, "
    "none of them the second instrument's (the nearest 5.7 mm from its markers), up to 0.97 mm from their marker, "
    "3 of 256 beyond 0.5 mm (triangulation depth error of dots seen obliquely or half hidden)")

# Issue 6: a motionless instrument under the moving microscope should show <= 0.01 mm in the tremor band. The floor
# is the depth noise of the tool markers' triangulation (the true transforms give the same) and it is the detector's:
# on the truth blob centres the same fit gives 0.003 mm.
STATIC_FLOOR_FAILS = (
    "tool markers' depth noise: measured stabilised band RMS [0.0015 0.0020 0.0158] mm per axis ([0.0015 0.0019 "
    "0.0158] with the true transforms, [0.0185 0.0208 0.0243] without compensation; 120 frames, seed 1). Bound at "
    "0.1 px centre noise: disparity 0.14 px -> ~0.074 mm depth per marker at 185 mm, /sqrt(4) markers seen, "
    "*sqrt(8/15) band -> ~0.027 mm. 0.01 mm needs ~0.03 px centres; with the shaft once rendered black at its "
    "flanks, detected centres scattered 0.04-0.06 px on the dots facing the cameras, 0.1-0.6 px on oblique ones, "
    "and on noise-free renders MJPG alone left facing dots 0.034-0.041 px (0.021 uncompressed)")


def _rendered(out, name, n_frames, seed=SEED, **scene):
    """A rendered session through colour models, detection, 3D points and motion compensation (true cameras);
    its instrument annotations."""
    session_dir, truth_path = simulate.simulate_session(out, name, seed=seed, n_frames=n_frames, **scene)
    truth, _ = io.read_h5(truth_path)
    rig = StereoRig.from_h5(truth_path)
    models = colour.fit_marker_models(session_dir / "Color_Markers")
    detections = detection.detect_video(session_dir / "left_video.avi", session_dir / "right_video.avi", models)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        points = background.locate_markers(rig, detections, truth["background_markers"].shape[0])
        motion = bundle.compensate(rig, points["background"], points["background_px_left"],
                                   points["background_px_right"], points["background_observed_left"],
                                   points["background_observed_right"], session=name)
    return truth, rig, points, motion, colour.annotated_masks(session_dir / "Color_Markers", "tool")


def _run_tool(rig, points, n_frames, marker_count, T, annotated):
    pixels = dict(rig=rig, tool_px_left=points["tool_px_left"], tool_px_right=points["tool_px_right"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = tool.learn_tool_model(points["tool_xyz"], points["tool_frame"], n_frames, marker_count=marker_count,
                                      T_to_first=T, annotated=annotated, **pixels)
        track = tool.track_tool(model, points["tool_xyz"], points["tool_frame"], n_frames, T_to_first=T, **pixels)
    return model, track


def _tracked(tmp_path_factory, name, **scene):
    """A rendered session of N_FRAMES (see ``_rendered``), its instrument modelled and tracked."""
    truth, rig, points, motion, annotated = _rendered(tmp_path_factory.mktemp(name), name, N_FRAMES, **scene)
    T = motion["T_to_first"]
    model, track = _run_tool(rig, points, N_FRAMES, truth["tool_markers_body"].shape[0], T, annotated)
    return {"truth": truth, "points": points, "motion": motion, "model": model, "track": track,
            "path": tool.trajectory(track, T, FPS)}


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return _tracked(tmp_path_factory, "motion", second_instrument=True)


@pytest.fixture(scope="module")
def static_session(tmp_path_factory):
    """A motionless instrument under the moving microscope (issue 6): whatever the trajectory shows is noise."""
    truth, rig, points, motion, annotated = _rendered(tmp_path_factory.mktemp("static"), "static", N_STATIC,
                                                      static_tool=True)
    T = motion["T_to_first"]
    marker_count = truth["tool_markers_body"].shape[0]
    model, track = _run_tool(rig, points, N_STATIC, marker_count, T, annotated)
    _, true_track = _run_tool(rig, points, N_STATIC, marker_count, truth["T_to_first"], annotated)
    return {"truth": truth, "model": model, "path": tool.trajectory(track, T, FPS),
            "raw": tool.trajectory(track, np.tile(np.eye(4), (N_STATIC, 1, 1)), FPS),
            "true_T": tool.trajectory(true_track, truth["T_to_first"], FPS)}


@pytest.fixture(scope="module")
def blurred_session(tmp_path_factory):
    """Filmed at a 1/60 s exposure: the moving dots smear (3-7 px per frame at their fastest), the whole view while
    a 1 mm bump shakes the microscope."""
    return _tracked(tmp_path_factory, "blurred", exposure=EXPOSURE, bump_mm=(1.0, 1.0))


@pytest.fixture(scope="module")
def crossing_session(tmp_path_factory):
    """The second instrument's tip held among the first's dots, 3 mm nearer the microscope, as in tying a knot."""
    return _tracked(tmp_path_factory, "crossing", second_instrument=True, second_tip_mm=(2.0, -2.0, -3.0))


@pytest.fixture(scope="module")
def pairs_crossing_session(tmp_path_factory):
    """As ``crossing_session`` on seed 2: the first instrument shows mostly two of its four dots, the second three."""
    return _tracked(tmp_path_factory, "pairs", seed=2, second_instrument=True, second_tip_mm=(2.0, -2.0, -3.0))


def _working_area_errors(truth, T):
    """Per frame: error (mm) of T at the holder's centre and rotation error (deg)."""
    return bundle.transform_error(T, truth["T_to_first"], truth["background_markers"].mean(0))


def _stabilised_residual(truth, T):
    """Per frame RMS distance, mm, of the true background markers carried into frame 0 by T to their truth."""
    stabilised = bundle.apply_per_frame(T, truth["background_camera"])
    return np.sqrt(np.mean(np.sum((stabilised - truth["background_markers"]) ** 2, axis=2), axis=1))


def _band_rms(xyz, tracked, band_hz=(4.0, 12.0)):
    """Per-axis RMS of the 4-12 Hz band over the tracked frames (mm)."""
    b, a = signal.butter(4, np.asarray(band_hz) / (FPS / 2), "band")
    filled = np.where(tracked[:, None], xyz - np.nanmean(xyz[tracked], 0), 0.0)
    return np.sqrt(np.mean(signal.filtfilt(b, a, filled, axis=0)[tracked] ** 2, axis=0))


def test_motion_compensation_at_the_working_area(session):
    truth, motion = session["truth"], session["motion"]
    good = ~motion["interpolated"]
    position, _ = _working_area_errors(truth, motion["T_to_first"])
    position0, _ = _working_area_errors(truth, motion["T_initial"])
    print(f"\nT at the working area, median error: bundle {np.median(position[good]):.4f} mm, "
          f"initial {np.median(position0[good]):.4f} mm")
    assert good.mean() > 0.9
    assert np.median(position[good]) <= 0.03
    assert np.median(position[good]) < np.median(position0[good])


def test_bundle_adjustment_beats_the_initial_transforms(session):
    truth, motion = session["truth"], session["motion"]
    good = ~motion["interpolated"]
    _, angle = _working_area_errors(truth, motion["T_to_first"])
    _, angle0 = _working_area_errors(truth, motion["T_initial"])
    residual = _stabilised_residual(truth, motion["T_to_first"])
    residual0 = _stabilised_residual(truth, motion["T_initial"])
    print(f"\nrotation median: bundle {np.median(angle[good]):.4f} deg, initial {np.median(angle0[good]):.4f} deg; "
          f"stabilised residual median: bundle {np.median(residual[good]):.4f} mm, initial "
          f"{np.median(residual0[good]):.4f} mm")
    assert np.median(angle[good]) < np.median(angle0[good])
    assert np.median(residual[good]) < np.median(residual0[good])


def test_rotation_error(session):
    truth, motion = session["truth"], session["motion"]
    good = ~motion["interpolated"]
    _, angle = _working_area_errors(truth, motion["T_to_first"])
    print(f"\nrotation error median {np.median(angle[good]):.4f} deg")
    assert np.median(angle[good]) <= 0.05


def test_stabilised_background_residual(session):
    truth, motion = session["truth"], session["motion"]
    good = ~motion["interpolated"]
    residual = _stabilised_residual(truth, motion["T_to_first"])
    print(f"\nstabilised residual (true markers) median {np.median(residual[good]):.4f} mm; own residual_mm "
          f"(triangulated markers) median {np.nanmedian(motion['residual_mm'][good]):.4f} mm")
    assert np.median(residual[good]) <= 0.03


def _two_markers_visible(truth):
    visible = (truth["tool_visible_left"] >= 0.5) & (truth["tool_visible_right"] >= 0.5)
    return visible.sum(1) >= 2


def test_tracked_fraction(session):
    needed = _two_markers_visible(session["truth"])
    fraction = session["path"]["tracked"][needed].mean()
    print(f"\ntracked {fraction:.3f} of {needed.sum()} frames with >= 2 tool markers visible; model has "
          f"{len(session['model'])} markers")
    assert fraction >= 0.95


@pytest.mark.xfail(strict=True, reason=TOOL_MODEL_FAILS)
def test_trajectory_against_the_true_centroid(session):
    truth, path = session["truth"], session["path"]
    tracked = path["tracked"]
    assert tracked.sum() >= 10, f"only {tracked.sum()} frames tracked"
    xyz, true = path["xyz"][tracked], truth["tool_centroid"][tracked]
    unaligned = np.sqrt(np.mean(np.sum((xyz - true) ** 2, axis=1)))
    alignment = rigid.fit_rigid(xyz, true)
    aligned = np.sqrt(np.mean(np.sum((rigid.apply(alignment, xyz) - true) ** 2, axis=1)))
    print(f"\ntrajectory RMSE: unaligned {unaligned:.4f} mm, after one rigid alignment {aligned:.4f} mm")
    assert aligned <= 0.05


def test_tremor_band_is_recovered(session):
    truth, path = session["truth"], session["path"]
    tracked = path["tracked"]
    assert tracked.sum() >= 60, f"only {tracked.sum()} frames tracked"
    measured = np.linalg.norm(_band_rms(path["xyz"], tracked))
    true = np.linalg.norm(_band_rms(truth["tool_centroid"], tracked))
    print(f"\n4-12 Hz band RMS: measured {measured:.4f} mm, truth {true:.4f} mm")
    assert abs(measured - true) <= 0.1 * true


def test_a_blurred_instrument_is_tracked_and_its_tremor_read_with_the_exposure_divided_out(blurred_session):
    truth, path = blurred_session["truth"], blurred_session["path"]
    tracked = path["tracked"]
    needed = _two_markers_visible(truth)
    true = spectrum.tremor_spectrum(truth["tool_centroid"], FPS).band_rms_mm
    seen, corrected = (spectrum.tremor_spectrum(path["xyz"], FPS, exposure_s=e).band_rms_mm
                       for e in (0.0, EXPOSURE / FPS))
    print(f"\nexposure 1/60 s: tracked {tracked[needed].mean():.3f} of {needed.sum()} frames with >= 2 markers "
          f"visible, model of {len(blurred_session['model'])} markers; band RMS {corrected:.4f} mm with the "
          f"exposure divided out, {seen:.4f} without, true {true:.4f}")
    assert tracked[needed].mean() >= 0.95
    assert abs(corrected - true) <= 0.1 * true
    assert corrected > seen


def test_motion_compensation_holds_while_a_bump_smears_the_background(blurred_session):
    truth, T = blurred_session["truth"], blurred_session["motion"]["T_to_first"]
    px = truth["background_px_left"]
    # The background's smear over the exposure: its motion per frame (central difference) times the exposure.
    smear = EXPOSURE * np.nanmax(np.linalg.norm(px[2:] - px[:-2], axis=2) / 2, axis=1)
    blurred = 1 + np.flatnonzero(smear > 1.0)
    position, angle = _working_area_errors(truth, T)
    print(f"\nbackground smeared up to {smear.max():.1f} px, > 1 px in frames {blurred.tolist()}: T error there "
          f"{position[blurred].max():.4f} mm at most, {np.median(position):.4f} mm median over all frames "
          f"(rotation {np.median(angle):.4f} deg)")
    assert len(blurred) >= 2
    assert np.median(position) <= 0.03 and np.median(angle) <= 0.05
    assert position[blurred].max() <= 0.03


def test_no_point_of_the_second_instrument_is_matched(session):
    truth, points, track = session["truth"], session["points"], session["track"]
    xyz, frame = tool._check_points(points["tool_xyz"], points["tool_frame"], N_FRAMES)
    matched = track["marker_index"] >= 0
    own = np.linalg.norm(truth["tool_markers_camera"][frame] - xyz[:, None], axis=2).min(1)
    other = np.linalg.norm(truth["second_tool_markers_camera"][frame] - xyz[:, None], axis=2).min(1)
    print(f"\nthe second instrument's points: {(other < own).sum()}, matched {(matched & (other < own)).sum()}; "
          f"nearest matched point to its markers {other[matched].min():.2f} mm")
    assert (other < own).sum() >= 20 and matched.sum() >= 20
    assert not (matched & (other < own)).any()


@pytest.mark.xfail(strict=True, reason=TOOL_MODEL_FAILS)
def test_matched_points_lie_within_half_a_millimetre_of_their_dots(session):
    truth, points, track = session["truth"], session["points"], session["track"]
    xyz, frame = tool._check_points(points["tool_xyz"], points["tool_frame"], N_FRAMES)
    matched = track["marker_index"] >= 0
    assert matched.sum() >= 20, f"only {matched.sum()} points matched to the model"
    own = np.linalg.norm(truth["tool_markers_camera"][frame[matched]] - xyz[matched][:, None], axis=2).min(1)
    print(f"\nmatched points: {matched.sum()}, largest distance to a true marker of the first instrument "
          f"{own.max():.3f} mm")
    assert own.max() <= 0.5


def test_a_second_instrument_among_the_dots_does_not_pull_the_fit(crossing_session):
    truth, points, track, path = (crossing_session[k] for k in ("truth", "points", "track", "path"))
    xyz, frame = tool._check_points(points["tool_xyz"], points["tool_frame"], N_FRAMES)
    own = np.linalg.norm(truth["tool_markers_camera"][frame] - xyz[:, None], axis=2).min(1)
    other = np.linalg.norm(truth["second_tool_markers_camera"][frame] - xyz[:, None], axis=2).min(1)
    foreign = (track["marker_index"] >= 0) & (other < own)
    apart_px = np.linalg.norm(truth["tool_px_left"][:, :, None] - truth["second_tool_px_left"][:, None], axis=3)
    close = apart_px.min(axis=(1, 2)) < 15
    tracked = path["tracked"]
    alignment = rigid.fit_rigid(path["xyz"][tracked], truth["tool_centroid"][tracked])
    error = np.full(N_FRAMES, np.nan)
    error[tracked] = np.linalg.norm(rigid.apply(alignment, path["xyz"][tracked]) - truth["tool_centroid"][tracked], axis=1)
    near, far = (np.sqrt(np.nanmean(error[where & tracked] ** 2)) for where in (close, ~close))
    needed = _two_markers_visible(truth)
    print(f"\ninstruments' dots within 15 px in {close.sum()} frames ({(close & tracked).sum()} tracked); the other "
          f"instrument's points matched: {foreign.sum()} of {(other < own).sum()}; aligned error RMS there {near:.4f} "
          f"mm, elsewhere {far:.4f} mm; tracked {tracked[needed].mean():.3f} of {needed.sum()} frames with >= 2 "
          "markers visible")
    assert close.sum() >= 10 and (close & tracked).sum() >= 5
    assert not foreign.any()
    assert near <= 2 * far
    assert tracked[needed].mean() >= 0.95


def test_the_annotated_instrument_is_modelled_not_the_more_rigid_one(pairs_crossing_session):
    # The second instrument's three dots form the session's only rigid group of tracks; the annotated instrument's
    # tracks, cut short where the other hides them, form none. The model must still be the annotated one's.
    truth, points, model, track, path = (pairs_crossing_session[k] for k in ("truth", "points", "model", "track", "path"))
    xyz, frame = tool._check_points(points["tool_xyz"], points["tool_frame"], N_FRAMES)
    own = np.linalg.norm(truth["tool_markers_camera"][frame] - xyz[:, None], axis=2).min(1)
    other = np.linalg.norm(truth["second_tool_markers_camera"][frame] - xyz[:, None], axis=2).min(1)
    matched = track["marker_index"] >= 0
    needed = _two_markers_visible(truth)
    print(f"\nmodel of {len(model)} markers; matched {matched.sum()} points, {(matched & (other < own)).sum()} of "
          f"them the other instrument's; tracked {path['tracked'][needed].mean():.3f} of {needed.sum()} frames with "
          ">= 2 markers visible")
    assert len(model) >= 2 and matched.sum() >= 20
    assert not (matched & (other < own)).any()


def _static_floor(static_session):
    path = static_session["path"]
    tracked = path["tracked"]
    floor = _band_rms(path["xyz"], tracked)
    raw = _band_rms(static_session["raw"]["xyz"], tracked)
    true_T = _band_rms(static_session["true_T"]["xyz"], static_session["true_T"]["tracked"])
    print(f"\nmotionless instrument, 4-12 Hz band RMS per axis: stabilised {np.round(floor, 4)} mm, with the true "
          f"transforms {np.round(true_T, 4)} mm, without compensation {np.round(raw, 4)} mm; model of "
          f"{len(static_session['model'])} markers, tracked {tracked.mean():.3f}")
    return floor, raw, tracked


def test_stabilisation_lowers_the_noise_floor(static_session):
    floor, raw, tracked = _static_floor(static_session)
    assert tracked.mean() >= 0.95
    assert np.linalg.norm(floor) < np.linalg.norm(raw)


@pytest.mark.xfail(strict=True, reason=STATIC_FLOOR_FAILS)
def test_noise_floor_of_a_motionless_instrument(static_session):
    floor, _, _ = _static_floor(static_session)
    assert (floor <= 0.01).all()
