"""Synthetic stereo-microscope sessions with ground truth.

A session folder (CONTRACT.md section 1) is rendered from a physical scene: a
converging stereo pair with distortion looking down at tissue, a rigid,
non-coplanar U-shaped holder with blue markers, and an instrument with green
painted dots that moves (intentional motion plus tremor) while the microscope
drifts and gets bumped. With an ``exposure`` the moving instruments, and the
whole view while the microscope is bumped or moved, smear over it (motion
blur; session.yaml then gives ``exposure_ms``, as a lab's camera settings
would), the truth being the poses at the frame's time. The
truth file ``<session>.truth.h5`` is written beside the folder
(docs/architecture.md, "The simulator writes...").

Coordinates: the world is frame 0's left-camera frame (x right, y down, z
along the optical axis, mm). ``T_to_first[i]`` is the pose of frame i's left
camera in the world.

Every pixel is drawn first in an undistorted pinhole "canvas" (the image plus
a margin), then warped once into the distorted image with a remap computed
from ``cv2.undistortPoints``; the truth pixels come from ``cv2.projectPoints``
with the same coefficients, so images and truth agree.

Besides the datasets of docs/architecture.md the truth file holds:
``P_left``, ``P_right``; ``background_blob_px_*``, ``tool_blob_px_*``
(centroid of the visible part of each blob, image px, NaN where unseen: what a
perfect detector finds, averaged over the exposure for a moving blob; a dot
wrapped round the thin shaft and seen obliquely has its blob centre up to
~1.5 px off the projection of its point);
``tool_facing_*`` (cosine between a dot's normal and the direction to the
camera, about the shaft axis); ``tool_markers_body`` (the rigid dot model, mm,
x along the shaft from the tip); ``tool_rotation_first``, ``tool_tip_first``;
``background_normal``; ``known_move_mm``, ``move_direction``;
``flicker_gain``; ``calibration_board_T``, ``calibration_object_points``,
``calibration_corners_in_view_*``; ``annotated_*_frames`` ((frame, camera)
rows, camera 0 left, 1 right); with a second instrument ``second_tool_*``.
A tool dot's 3D point is the centroid of its painted patch (slightly inside
the shaft surface), on the line of sight of its blob centre when it faces the
camera. No point of a curved dot is followed by its blob centres in both
cameras: facing them, they triangulate ~0.08 mm deeper on the default 1.4 mm
shaft (tests/test_markers_e2e.py).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy import signal
from scipy.spatial.transform import Rotation

from tremor import io
from tremor.calibration import StereoRig

SIDES = ("left", "right")
_SUPERSAMPLE = 8
_SHIFT = 4
_SHADOW_SCALE = 4
_LIGHT = np.array([0.35, 0.25, 1.0]) / np.linalg.norm([0.35, 0.25, 1.0])


@dataclass
class Scene:
    """Every knob of a synthetic session (lengths mm, angles degrees, times s).

    Attributes
    ----------
    condition, subject, seed : str, str or None, int
        Group label, operator, and the seed of every random draw.
    n_frames, fps, image_size : int, float, (int, int)
        Video length, frame rate, (width, height) px.
    working_distance_mm, baseline_mm, field_of_view_mm : float
        Distance to the working point, stereo baseline, field width at the
        working distance (sets the focal length, scaled with image width).
    focal_mismatch : float
        Relative difference of the two focal lengths (about 1 %).
    principal_offset_px : float
        Largest offset of each principal point from the centre, px at 640 wide.
    distortion_corner_px : float
        Typical radial distortion displacement at the image corner, px at 640 wide.
    right_rotation_jitter_deg : float
        Random rotation of the right camera besides its convergence.
    inner_corners, square_mm : (int, int), float
        Checkerboard (OpenCV patternSize) and square edge.
    n_calibration_views, calibration_max_tilt_deg : int, float
        Stereo views of the board and the strongest board tilt.
    n_partial_views, n_one_camera_views : int
        Views with the board cut by the image edge, and views with the board
        outside one camera entirely.
    n_background_markers, holder_spacing_mm, holder_long_spacing_mm : int, float, float
        Blue markers on the holder; spacing along its two arms and along its long side.
    background_marker_diameter_mm, holder_arm_width_mm : float
        Marker disc diameter; width of the holder's arms.
    holder_arm_heights_mm : (float, float, float)
        Height of the top faces of the long, top and bottom arms relative to
        the working distance (negative: nearer the camera).
    holder_tilt_deg, tissue_depth_mm : float
        Tilt of the holder; depth of the tissue plane below the working point.
    n_tool_markers, tool_marker_diameter_mm, shaft_diameter_mm : int, float, float
        Green dots on the instrument shaft, their diameter, the shaft diameter.
    tool_elevation_deg : float
        Angle of the shaft above the tissue plane.
    intentional_amplitude_mm, intentional_max_freq_hz : float
        Size and highest frequency of the slow intentional motion of the tip.
    roll_amplitude_deg, tilt_amplitude_deg : float
        Slow roll of the shaft about its axis; slow tilts of the axis.
    tremor_freq_hz, tremor_amplitude_mm : float
        Dominant tremor sinusoid: frequency and 3D amplitude (along a fixed
        random unit direction, so per-axis amplitudes are A * |direction|).
    tremor_freq_jitter, tremor_noise_mm, tremor_noise_band_hz : float, float, (float, float)
        Relative wander of the tremor frequency; RMS and band of the added
        band-limited tremor noise (per axis).
    static_tool : bool
        Instrument motionless in the world (no intentional motion, no tremor).
    second_instrument : bool
        A second hand-held instrument with its own green dots and motion.
    second_tip_mm : (float, float, float)
        Where the second instrument's tip rests, from the first's nominal resting
        place (x, y across the view, z along the optical axis: negative is
        nearer the microscope); its shaft points the other way.
    drift_translation_mm, drift_rotation_deg : float
        Microscope drift per 10 s.
    n_bumps, bump_mm, bump_settle_s, bump_freq_hz : int, (float, float), float, float
        Sudden microscope shifts: count, size range, settling time constant,
        ringing frequency.
    microscope_moves_mm : tuple of float or None
        Known-motion scenario: the microscope translates in steps (hold, move,
        hold...) so that at the k-th hold it is ``microscope_moves_mm[k]`` from
        its frame-0 position, along one fixed direction in the image plane.
        Drift and bumps default to zero and the holder is made compact so that
        it stays in view.
    move_duration_s : float
        Duration of each move of the known-motion scenario.
    exposure : float
        Fraction of the frame interval the shutter is open: the instruments
        smear along their motion over it, and the whole view along the
        microscope's where that smears it by more than half a pixel (a bump,
        a known move; motion blur; 0 renders all sharp). The truth is the
        pose at the middle of the exposure, the frame's time.
    noise_sigma, blur_sigma_px, vignetting, flicker, flicker_freq_hz : float
        Sensor noise (fraction of full scale), defocus blur (px at 640 wide),
        corner darkening fraction, illumination flicker (relative amplitude)
        and its apparent frequency (mains light aliased by the frame rate).
    shadow_strength : float
        Darkening in the shadows (which are tinted blue).
    codec, jpeg_quality : str, int
        Video fourcc (MJPG uses OpenCV's own writer at that quality).
    n_annotated_frames : int
        Annotated colour-marker frames per marker kind.
    """

    condition: str = "manual"
    subject: str | None = None
    seed: int = 0
    n_frames: int = 300
    fps: float = 30.0
    image_size: tuple[int, int] = (640, 480)
    working_distance_mm: float = 185.0
    baseline_mm: float = 22.0
    field_of_view_mm: float = 40.0
    focal_mismatch: float = 0.01
    principal_offset_px: float = 25.0
    distortion_corner_px: float = 1.2
    right_rotation_jitter_deg: float = 0.15
    inner_corners: tuple[int, int] = (9, 6)
    square_mm: float = 1.8
    n_calibration_views: int = 15
    calibration_max_tilt_deg: float = 40.0
    n_partial_views: int = 3
    n_one_camera_views: int = 1
    n_background_markers: int = 15
    holder_spacing_mm: float = 4.5
    holder_long_spacing_mm: float = 3.9
    background_marker_diameter_mm: float = 1.0
    holder_arm_width_mm: float = 2.6
    holder_arm_heights_mm: tuple[float, float, float] = (0.0, -1.6, 1.1)
    holder_tilt_deg: float = 3.0
    tissue_depth_mm: float = 4.0
    n_tool_markers: int = 5
    tool_marker_diameter_mm: float = 1.0
    shaft_diameter_mm: float = 1.4
    tool_elevation_deg: float = 30.0
    intentional_amplitude_mm: float = 2.5
    intentional_max_freq_hz: float = 1.2
    roll_amplitude_deg: float = 80.0
    tilt_amplitude_deg: float = 4.0
    tremor_freq_hz: float = 9.0
    tremor_amplitude_mm: float = 0.08
    tremor_freq_jitter: float = 0.01
    tremor_noise_mm: float = 0.012
    tremor_noise_band_hz: tuple[float, float] = (3.0, 14.0)
    static_tool: bool = False
    second_instrument: bool = False
    second_tip_mm: tuple[float, float, float] = (4.5, 5.5, 0.0)
    drift_translation_mm: float = 0.5
    drift_rotation_deg: float = 0.2
    n_bumps: int = 1
    bump_mm: tuple[float, float] = (0.2, 1.0)
    bump_settle_s: float = 0.12
    bump_freq_hz: float = 4.0
    microscope_moves_mm: tuple[float, ...] | None = None
    move_duration_s: float = 0.6
    exposure: float = 0.0
    noise_sigma: float = 0.012
    blur_sigma_px: float = 0.8
    vignetting: float = 0.45
    flicker: float = 0.015
    flicker_freq_hz: float = 10.0
    shadow_strength: float = 0.4
    codec: str = "MJPG"
    jpeg_quality: int = 75
    n_annotated_frames: int = 3


_FIELDS = {f.name for f in fields(Scene)}


def scene_for(condition: str, seed: int, **overrides) -> Scene:
    """The scene of one condition's profile, drawn from ``seed``.

    Parameters
    ----------
    condition : {'manual', 'robot'}
        'manual': tremor 0.05-0.12 mm at 7-11 Hz; 'robot': the same kind of
        draw, amplitude 5-10x smaller, slower intentional motion.
    seed : int
        Seed of the profile's draws and of every later random draw.
    **overrides
        Scene fields that replace the profile's values.

    Raises
    ------
    io.InputError
        For an unknown condition or an unknown override.
    """
    if condition not in ("manual", "robot"):
        raise io.InputError(f"condition must be 'manual' or 'robot', not {condition!r}")
    unknown = sorted(set(overrides) - _FIELDS)
    if unknown:
        raise io.InputError(f"unknown scene setting(s): {', '.join(unknown)} (known: {', '.join(sorted(_FIELDS))})")
    rng = np.random.default_rng([seed, 1])
    amplitude = rng.uniform(0.05, 0.12)
    profile = dict(
        condition=condition, seed=seed,
        tremor_freq_hz=float(rng.uniform(7.0, 11.0)),
        tremor_amplitude_mm=float(amplitude),
        n_tool_markers=int(rng.integers(4, 7)),
        n_bumps=int(rng.integers(1, 3)),
        square_mm=float(rng.choice([1.5, 1.75, 2.0])),
    )
    ratio = rng.uniform(5.0, 10.0)
    if condition == "robot":
        profile.update(tremor_amplitude_mm=float(amplitude / ratio), tremor_noise_mm=0.012 / ratio,
                       intentional_amplitude_mm=1.5, intentional_max_freq_hz=0.8)
    if overrides.get("microscope_moves_mm") is not None:
        overrides["microscope_moves_mm"] = tuple(float(v) for v in overrides["microscope_moves_mm"])
        profile.update(drift_translation_mm=0.0, drift_rotation_deg=0.0, n_bumps=0,
                       holder_spacing_mm=2.2, holder_long_spacing_mm=2.2,
                       background_marker_diameter_mm=0.8, holder_arm_width_mm=1.8)
    for key in ("image_size", "inner_corners", "holder_arm_heights_mm", "bump_mm", "tremor_noise_band_hz",
                "second_tip_mm"):
        if key in overrides:
            overrides[key] = tuple(overrides[key])
    profile.update(overrides)
    return Scene(**profile)


# ----------------------------------------------------------------------------- cameras


def make_rig(scene: Scene) -> StereoRig:
    """The true stereo rig of a scene: converging, slightly unequal cameras.

    Returns
    -------
    StereoRig
        ``x_right = R x_left + T`` (mm); 5 distortion coefficients each.
    """
    rng = np.random.default_rng([scene.seed, 2])
    width, height = scene.image_size
    scale = width / 640.0
    focal = width * scene.working_distance_mm / scene.field_of_view_mm
    cameras = []
    for k in range(2):
        fx = focal * (1.0 + (k - 0.5) * scene.focal_mismatch * rng.uniform(0.7, 1.3))
        fy = fx * (1.0 + rng.uniform(-0.002, 0.002))
        if k == 0:
            cx = (width - 1) / 2 + rng.uniform(-1, 1) * scene.principal_offset_px * scale
            cy = (height - 1) / 2 + rng.uniform(-1, 1) * scene.principal_offset_px * scale
            first = (cx, cy)
        else:
            # Both optical paths are aligned on the working point: little vertical disparity there.
            cx = first[0] + rng.uniform(-0.6, 0.6) * scene.principal_offset_px * scale
            cy = first[1] + rng.uniform(-4, 4) * scale
        corner = math.hypot(width / 2, height / 2) / fx
        shift = scene.distortion_corner_px * scale * rng.uniform(0.6, 1.2) * rng.choice([-1.0, 1.0])
        k1 = shift / (corner ** 3 * fx)
        k2 = rng.uniform(-0.4, 0.4) * k1 / corner ** 2
        p1, p2 = rng.uniform(-1, 1, 2) * 2e-5
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        cameras.append((K, np.array([k1, k2, p1, p2, 0.0])))
    centre = np.array([scene.baseline_mm, rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)])
    # The right camera converges on the working point on the left optical axis.
    z_axis = np.array([0.0, 0.0, scene.working_distance_mm]) - centre
    z_axis /= np.linalg.norm(z_axis)
    x_axis = np.array([1.0, 0.0, 0.0]) - z_axis[0] * z_axis
    x_axis /= np.linalg.norm(x_axis)
    R = np.vstack([x_axis, np.cross(z_axis, x_axis), z_axis])
    jitter = Rotation.from_rotvec(rng.normal(size=3) / math.sqrt(3) * math.radians(scene.right_rotation_jitter_deg))
    R = jitter.as_matrix() @ R
    T = -R @ centre
    return StereoRig(cameras[0][0], cameras[0][1], cameras[1][0], cameras[1][1], R, T, (width, height))


@dataclass
class _Camera:
    """One camera with its undistorted drawing canvas and the remap into its image."""

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    margin: int
    K_canvas: np.ndarray
    canvas_size: tuple[int, int]
    map_x: np.ndarray
    map_y: np.ndarray
    valid: np.ndarray
    vignette: np.ndarray


def _make_camera(K, dist, R, t, image_size, vignetting, rng) -> _Camera:
    width, height = image_size
    corner_shift = abs(dist[0]) * (math.hypot(width / 2, height / 2) / K[0, 0]) ** 3 * K[0, 0]
    margin = int(math.ceil(3 * corner_shift + 6 * width / 640))
    K_canvas = K.copy()
    K_canvas[0, 2] += margin
    K_canvas[1, 2] += margin
    canvas_size = (width + 2 * margin, height + 2 * margin)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pixels = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    ideal = cv2.undistortPoints(pixels, K, dist, R=None, P=K, criteria=criteria).reshape(height, width, 2)
    map_x = (ideal[..., 0] + margin).astype(np.float32)
    map_y = (ideal[..., 1] + margin).astype(np.float32)
    cu, cv_ = np.meshgrid(np.arange(canvas_size[0], dtype=np.float64) - margin,
                          np.arange(canvas_size[1], dtype=np.float64) - margin)
    rays = np.stack([(cu.ravel() - K[0, 2]) / K[0, 0], (cv_.ravel() - K[1, 2]) / K[1, 1], np.ones(cu.size)], axis=1)
    seen, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)
    seen = seen.reshape(canvas_size[1], canvas_size[0], 2)
    valid = ((seen[..., 0] >= -0.5) & (seen[..., 0] < width - 0.5)
             & (seen[..., 1] >= -0.5) & (seen[..., 1] < height - 0.5)).astype(np.float32)
    centre = np.array([K[0, 2], K[1, 2]]) + rng.normal(size=2) * 0.03 * width
    rho = np.hypot(u - centre[0], v - centre[1]) / math.hypot(width / 2, height / 2)
    vignette = np.clip(1.0 - vignetting * rho ** 2.2, 0.05, 1.0).astype(np.float32)
    return _Camera(K, np.asarray(dist, float), np.asarray(R, float), np.asarray(t, float), margin, K_canvas,
                   canvas_size, map_x, map_y, valid, vignette[..., None])


def _cameras(scene: Scene, rig: StereoRig) -> dict[str, _Camera]:
    rng = np.random.default_rng([scene.seed, 3])
    return {
        "left": _make_camera(rig.K_left, rig.dist_left, np.eye(3), np.zeros(3), rig.image_size, scene.vignetting, rng),
        "right": _make_camera(rig.K_right, rig.dist_right, rig.R, rig.T, rig.image_size, scene.vignetting, rng),
    }


def _to_canvas(camera: _Camera, points_cam: np.ndarray) -> np.ndarray:
    """(n, 3) camera-frame points to (n, 2) undistorted canvas pixels."""
    normalised = points_cam[:, :2] / points_cam[:, 2:3]
    return normalised @ camera.K_canvas[:2, :2].T + camera.K_canvas[:2, 2]


def _canvas_to_image(camera: _Camera, points: np.ndarray) -> np.ndarray:
    """(n, 2) canvas pixels to distorted image pixels (NaN stays NaN)."""
    out = np.full(points.shape, np.nan)
    ok = np.isfinite(points).all(1)
    if ok.any():
        ideal = points[ok] - camera.margin
        rays = np.column_stack([(ideal - camera.K[:2, 2]) @ np.linalg.inv(camera.K[:2, :2]).T, np.ones(ok.sum())])
        out[ok] = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), camera.K, camera.dist)[0].reshape(-1, 2)
    return out


def _finish(camera: _Camera, canvas: np.ndarray, gain: float, scene: Scene,
            rng: np.random.Generator | None) -> np.ndarray:
    """Canvas (float BGR 0..1) to the camera's distorted, vignetted, blurred, noisy uint8 image."""
    image = cv2.remap(canvas, camera.map_x, camera.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    image *= camera.vignette * np.float32(gain)
    sigma = scene.blur_sigma_px * scene.image_size[0] / 640.0
    if sigma > 0:
        image = cv2.GaussianBlur(image, (0, 0), sigma)
    if rng is not None and scene.noise_sigma > 0:
        image += _noise_window(rng, image.shape) * np.float32(scene.noise_sigma / _NOISE_LEVELS)
    return np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)


_NOISE_LEVELS = 24.0
_NOISE_BANK: dict = {}


def _noise_window(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Unit Gaussian sensor noise (int8, scaled by ``_NOISE_LEVELS``) for one image.

    A window at a random offset into one of a few larger pre-drawn fields:
    drawing fresh Gaussian noise for every pixel of every frame would cost
    more than the rest of the rendering.
    """
    bank = _NOISE_BANK.get(shape)
    if bank is None:
        bank_rng = np.random.default_rng(list(shape))
        bank = [np.clip(np.round(bank_rng.standard_normal((shape[0] + 64, shape[1] + 64, shape[2])) * _NOISE_LEVELS),
                        -127, 127).astype(np.int8) for _ in range(6)]
        _NOISE_BANK.clear()
        _NOISE_BANK[shape] = bank
    field_ = bank[int(rng.integers(len(bank)))]
    dy, dx = (int(v) for v in rng.integers(0, 64, 2))
    return field_[dy:dy + shape[0], dx:dx + shape[1]]


# ----------------------------------------------------------------------------- rasterising


def _bbox(points: np.ndarray, size: tuple[int, int], pad: int = 2) -> tuple[int, int, int, int] | None:
    x0 = max(int(math.floor(points[:, 0].min())) - pad, 0)
    y0 = max(int(math.floor(points[:, 1].min())) - pad, 0)
    x1 = min(int(math.ceil(points[:, 0].max())) + pad + 1, size[0])
    y1 = min(int(math.ceil(points[:, 1].max())) + pad + 1, size[1])
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def _coverage(polygon: np.ndarray, size: tuple[int, int]):
    """Exact-ish area coverage of a small polygon, by supersampling.

    Hand-written because OpenCV's anti-aliased fill is approximate and blob
    centres must be right to a few hundredths of a pixel.

    Returns
    -------
    (x0, y0, alpha) or None
        ``alpha`` is the (h, w) float32 coverage of the canvas pixels from (x0, y0).
    """
    box = _bbox(polygon, size)
    if box is None or not np.isfinite(polygon).all():
        return None
    x0, y0, x1, y1 = box
    s = _SUPERSAMPLE
    fine = np.zeros(((y1 - y0) * s, (x1 - x0) * s), np.uint8)
    pts = ((polygon - [x0, y0] + 0.5) * s - 0.5) * (1 << _SHIFT)
    cv2.fillPoly(fine, [np.round(pts).astype(np.int32)], 255, cv2.LINE_8, _SHIFT)
    alpha = cv2.resize(fine, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    return x0, y0, alpha


def _fill_alpha(polygons: list[np.ndarray], size: tuple[int, int]):
    """Anti-aliased coverage of large polygons (instrument silhouettes, holder faces)."""
    allpts = np.vstack(polygons)
    box = _bbox(allpts, size)
    if box is None:
        return None
    x0, y0, x1, y1 = box
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    pts = [np.round((p - [x0, y0]) * (1 << _SHIFT)).astype(np.int32) for p in polygons]
    cv2.fillPoly(mask, pts, 255, cv2.LINE_AA, _SHIFT)
    return x0, y0, mask.astype(np.float32) / 255.0


def _blend(canvas: np.ndarray, x0: int, y0: int, alpha: np.ndarray, colour) -> None:
    h, w = alpha.shape
    region = canvas[y0:y0 + h, x0:x0 + w]
    a = alpha[..., None]
    region *= 1.0 - a
    region += a * np.asarray(colour, np.float32)


def _shade(canvas: np.ndarray, shadow: np.ndarray, strength: float, blur: float) -> None:
    """Darken the canvas under a coarse (1/4 scale) shadow mask, softened by ``blur`` canvas px."""
    if not shadow.any():
        return
    soft = cv2.GaussianBlur(shadow, (0, 0), blur / _SHADOW_SCALE)
    soft = cv2.resize(soft, (canvas.shape[1], canvas.shape[0]), interpolation=cv2.INTER_LINEAR)
    rows = np.flatnonzero(soft.max(axis=1) > 1e-3)
    if len(rows) == 0:
        return
    band = soft[rows[0]:rows[-1] + 1]
    # Shadows keep more blue than red: ambient light from the sky-blue drapes.
    tint = np.array([0.55, 0.85, 1.0], np.float32) * np.float32(strength)
    factor = cv2.merge([1.0 - band * t for t in tint])
    canvas[rows[0]:rows[-1] + 1] *= factor


# ----------------------------------------------------------------------------- textures


def _smooth_noise(rng, shape, sigmas) -> np.ndarray:
    """Sum of Gaussian-smoothed white noise layers, each of unit RMS times its weight."""
    out = np.zeros(shape, np.float32)
    for sigma, weight in sigmas:
        # Broad layers are drawn on a coarse grid and enlarged: same look, a fraction of the cost.
        step = max(1, int(sigma // 3))
        small = rng.standard_normal((shape[0] // step + 2, shape[1] // step + 2)).astype(np.float32)
        small = cv2.GaussianBlur(small, (0, 0), sigma / step)
        layer = cv2.resize(small, (shape[1] + 2 * step, shape[0] + 2 * step), interpolation=cv2.INTER_CUBIC)
        layer = layer[step:step + shape[0], step:step + shape[1]]
        out += weight * layer / (layer.std() + 1e-9)
    return out


def _tissue_texture(rng, size: int = 1600) -> np.ndarray:
    """Tissue-like BGR uint8 texture: blotchy pink/red/beige, fibres, specular spots."""
    shape = (size, size)
    mix = _smooth_noise(rng, shape, [(90, 1.0), (25, 0.6), (6, 0.25)])
    red = _smooth_noise(rng, shape, [(40, 1.0), (10, 0.4)])
    pink = np.array([0.62, 0.62, 0.92], np.float32)
    beige = np.array([0.62, 0.78, 0.90], np.float32)
    deep = np.array([0.35, 0.33, 0.72], np.float32)
    w = np.clip(0.5 + 0.25 * mix, 0, 1)[..., None]
    r = np.clip(0.5 * red - 0.3, 0, 1)[..., None]
    texture = (pink * (1 - w) + beige * w) * (1 - r) + deep * r
    fibres = np.zeros(shape, np.float32)
    angle = rng.uniform(0, np.pi)
    for _ in range(900):
        x, y = rng.uniform(0, size, 2)
        a = angle + rng.normal(0, 0.15)
        length = rng.uniform(30, 200)
        bend = rng.normal(0, 6)
        t = np.linspace(-0.5, 0.5, 6)
        px = x + t * length * np.cos(a) - bend * (t ** 2) * np.sin(a)
        py = y + t * length * np.sin(a) + bend * (t ** 2) * np.cos(a)
        cv2.polylines(fibres, [np.round(np.c_[px, py] * 4).astype(np.int32)], False,
                      float(rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 1.0)), 1, cv2.LINE_AA, 2)
    fibres = cv2.GaussianBlur(fibres, (0, 0), 1.0)
    texture *= (1.0 + 0.12 * fibres)[..., None]
    texture *= (1.0 + 0.03 * _smooth_noise(rng, shape, [(1.5, 1.0)]))[..., None]
    # Veins: dark, blue-purple, branching lines (they look blue to a colour detector, as on real tissue).
    veins = np.zeros(shape, np.float32)
    for _ in range(14):
        point = rng.uniform(0, size, 2)
        heading = rng.uniform(0, 2 * np.pi)
        width = int(rng.integers(2, 6))
        for _ in range(int(rng.integers(8, 20))):
            heading += rng.normal(0, 0.35)
            step = point + rng.uniform(20, 45) * np.array([np.cos(heading), np.sin(heading)])
            cv2.line(veins, tuple(np.round(point * 4).astype(int)), tuple(np.round(step * 4).astype(int)),
                     1.0, width, cv2.LINE_AA, 2)
            point = step
            width = max(1, width - int(rng.random() < 0.2))
    veins = cv2.GaussianBlur(veins, (0, 0), 1.5)[..., None]
    texture = texture * (1 - 0.55 * veins) + np.array([0.42, 0.22, 0.30], np.float32) * 0.55 * veins
    spots = np.zeros(shape, np.float32)
    for _ in range(260):
        x, y = rng.uniform(0, size, 2)
        cv2.ellipse(spots, ((float(x), float(y)), (float(rng.uniform(1, 5)), float(rng.uniform(1, 3))),
                            float(rng.uniform(0, 180))), 1.0, -1, cv2.LINE_AA)
    spots = cv2.GaussianBlur(spots, (0, 0), 1.2)
    texture = texture * (1 - spots[..., None]) + 0.98 * spots[..., None]
    return np.clip(texture * 255, 0, 255).astype(np.uint8)


def _plane_homography(camera: _Camera, Rcw, tcw, origin, u_axis, v_axis, texel_mm, centre_px, scale=1.0):
    """Homography from texture pixels of a textured plane to canvas pixels."""
    K = camera.K_canvas.copy()
    if scale != 1.0:
        K[:2] *= scale
        K[:2, 2] += (scale - 1) / 2
    M = np.array([[texel_mm, 0, -centre_px[0] * texel_mm], [0, texel_mm, -centre_px[1] * texel_mm], [0, 0, 1]])
    H = K @ np.column_stack([Rcw @ u_axis, Rcw @ v_axis, Rcw @ origin + tcw]) @ M
    return H


# ----------------------------------------------------------------------------- the world


def _holder(scene: Scene, offset: np.ndarray, rng) -> dict:
    """The rigid U-shaped holder: marker centres and normals, arm boxes (world, mm)."""
    n = scene.n_background_markers
    n_side = n // 3
    n_top = (n - n_side + 1) // 2
    n_bottom = n - n_side - n_top
    s, sl, aw = scene.holder_spacing_mm, scene.holder_long_spacing_mm, scene.holder_arm_width_mm
    h_side, h_top, h_bottom = scene.holder_arm_heights_mm
    half = (n_side + 1) * sl / 2
    x0 = -(max(n_top, n_bottom) - 1) * s / 2 - 0.3 * s
    depth = scene.tissue_depth_mm + 0.5
    local = [(x0, -half + k * sl, h_side) for k in range(1, n_side + 1)]
    local += [(x0 + k * s, -half, h_side if k == 0 else h_top) for k in range(n_top)]
    local += [(x0 + k * s, half, h_side if k == 0 else h_bottom) for k in range(n_bottom)]
    local = np.array(local, float)
    local[:, 2] -= 0.02
    reach = (max(n_top, n_bottom) - 1) * s + aw / 2 + 1.0
    boxes = [
        (x0 - aw / 2, x0 + aw / 2, -half - aw / 2, half + aw / 2, h_side),
        (x0 + aw / 2, x0 + reach, -half - aw / 2, -half + aw / 2, h_top),
        (x0 + aw / 2, x0 + reach, half - aw / 2, half + aw / 2, h_bottom),
    ]
    corners = [np.array([[xa, ya, z], [xb, ya, z], [xb, yb, z], [xa, yb, z],
                         [xa, ya, depth], [xb, ya, depth], [xb, yb, depth], [xa, yb, depth]])
               for xa, xb, ya, yb, z in boxes]
    tilt = Rotation.from_rotvec(np.r_[rng.normal(size=2), 0] / math.sqrt(2) * math.radians(scene.holder_tilt_deg))
    R = tilt.as_matrix()
    centre = np.array([0.0, 0.0, scene.working_distance_mm]) + offset
    return {
        "markers": local @ R.T + centre,
        "normal": R @ np.array([0.0, 0.0, -1.0]),
        "axes": (R[:, 0], R[:, 1]),
        "boxes": [c @ R.T + centre for c in corners],
    }


def _tissue(scene: Scene, offset: np.ndarray, rng) -> dict:
    tilt = Rotation.from_rotvec(np.r_[rng.normal(size=2), 0] / math.sqrt(2) * math.radians(5.0)).as_matrix()
    origin = np.array([0.0, 0.0, scene.working_distance_mm + scene.tissue_depth_mm]) + offset
    return {"origin": origin, "u": tilt[:, 0], "v": tilt[:, 1], "normal": tilt[:, 2], "texel_mm": 0.06}


def _smooth_random(rng, t: np.ndarray, max_freq: float, n: int = 3) -> np.ndarray:
    """Zero-mean sum of slow sinusoids with unit RMS, sampled at t."""
    freqs = rng.uniform(0.08, max_freq, n)
    amps = rng.uniform(0.5, 1.0, n)
    phases = rng.uniform(0, 2 * np.pi, n)
    out = (amps[:, None] * np.sin(2 * np.pi * freqs[:, None] * t + phases[:, None])).sum(0)
    return out / math.sqrt((amps ** 2).sum() / 2)


def microscope_motion(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True microscope motion.

    Returns
    -------
    T_to_first : (n_frames, 4, 4) ndarray
        Pose of each frame's left camera in frame 0's left-camera coordinates.
    known_move_mm : (n_frames,) ndarray
        Known-motion scenario: the distance from frame 0 during each hold, NaN
        during moves (all NaN otherwise).
    move_direction : (3,) ndarray
        Unit direction of the known moves (zeros otherwise).
    """
    n = scene.n_frames
    known = np.full(n, np.nan)
    move_direction = np.zeros(3)
    if scene.microscope_moves_mm:
        move_direction = _move_direction(scene)
        for distance, first, last in _holds(scene):
            known[first:last] = distance
    return microscope_pose(scene, np.arange(n)), known, move_direction


def microscope_pose(scene: Scene, frames: np.ndarray) -> np.ndarray:
    """(m, 4, 4) pose of the left camera in frame 0's at (fractional) frame times ``frames`` (m,).

    Drift, bumps and known moves are smooth functions of time, so that a frame's exposure can be drawn
    at the microscope's poses while the shutter is open.
    """
    rng = np.random.default_rng([scene.seed, 4])
    n, fps = scene.n_frames, scene.fps
    frames = np.asarray(frames, float)
    t, t_end = frames / fps, (n - 1) / fps
    translation = np.zeros((len(frames), 3))
    rotvec = np.zeros((len(frames), 3))
    direction = rng.normal(size=3) * [1, 1, 0.3]
    direction /= np.linalg.norm(direction)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    translation += scene.drift_translation_mm * (t / 10.0)[:, None] * direction
    wander = _smooth_random(rng, t, 0.3) * t / max(t_end, 1e-9)
    translation += 0.1 * scene.drift_translation_mm * np.outer(wander, [1, 1, 0.3])
    rotvec += math.radians(scene.drift_rotation_deg) * (t / 10.0)[:, None] * axis
    for _ in range(scene.n_bumps):
        start = rng.uniform(0.15, 0.85) * t_end if n > 1 else 0.0
        step = rng.normal(size=3) * [1, 1, 0.3]
        step *= rng.uniform(*scene.bump_mm) / np.linalg.norm(step)
        dt = np.clip(t - start, 0, None)
        ringing = np.exp(-dt / scene.bump_settle_s) * np.cos(2 * np.pi * scene.bump_freq_hz * dt)
        profile = np.where(t > start, 1.0 - ringing, 0.0)
        translation += profile[:, None] * step
        rotvec += profile[:, None] * rng.normal(size=3) * math.radians(0.03)
    if scene.microscope_moves_mm:
        level = np.zeros(len(frames))
        previous, cursor = 0.0, _hold_frames(scene)
        move_frames = _move_frames(scene)
        for d in scene.microscope_moves_mm:
            smooth = np.clip((frames - cursor) / move_frames, 0, 1)
            level += (d - previous) * (3 * smooth ** 2 - 2 * smooth ** 3)
            previous, cursor = d, cursor + move_frames + _hold_frames(scene)
        translation += level[:, None] * _move_direction(scene)
    T = np.tile(np.eye(4), (len(frames), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:, :3, 3] = translation
    return T


def _move_frames(scene: Scene) -> int:
    return max(int(round(scene.move_duration_s * scene.fps)), 1)


def _hold_frames(scene: Scene) -> int:
    n_moves = len(scene.microscope_moves_mm)
    return max((scene.n_frames - n_moves * _move_frames(scene)) // (n_moves + 1), 1)


def _holds(scene: Scene) -> list[tuple[float, int, int]]:
    """The known-motion scenario's holds: (distance from frame 0 mm, first frame, end frame)."""
    hold, move = _hold_frames(scene), _move_frames(scene)
    holds, cursor = [(0.0, 0, hold)], hold
    for d in scene.microscope_moves_mm:
        holds.append((float(d), cursor + move, cursor + move + hold))
        cursor += move + hold
    last_distance, _, _ = holds[-1]
    holds.append((last_distance, cursor - hold, scene.n_frames))
    return holds


def _move_direction(scene: Scene) -> np.ndarray:
    angle = 0.42 * np.random.default_rng([scene.seed, 5]).choice([-1.0, 1.0])
    return np.array([math.cos(angle), math.sin(angle), 0.0])


def _scene_offset(scene: Scene) -> np.ndarray:
    """Where the holder sits so that the known moves keep it in view."""
    if not scene.microscope_moves_mm:
        return np.zeros(3)
    return 0.5 * max(scene.microscope_moves_mm) * _move_direction(scene)


@dataclass
class _Instrument:
    """A shaft with painted dots, its pose in every frame (world)."""

    radius: float
    length: float
    dot_radius: float
    body: np.ndarray            # (k, 3) dot centres in the body frame (x along the shaft from the tip)
    angles: np.ndarray          # (k,) angle of each dot about the shaft
    rotation: np.ndarray        # (n, 3, 3) body to world
    tip: np.ndarray             # (n, 3) world
    tremor: np.ndarray          # (n, 3) tremor part of the translation
    grey: float
    green: np.ndarray = field(default_factory=lambda: np.array([0.45, 0.78, 0.22], np.float32))
    _tip_fine: np.ndarray | None = field(default=None, repr=False)

    def markers(self) -> np.ndarray:
        """(n, k, 3) dot centres in the world."""
        return np.einsum("nij,kj->nki", self.rotation, self.body) + self.tip[:, None, :]

    def pose_at(self, frame: int, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(rotation (3, 3), tip (3,)) at ``frame + offset`` (|offset| <= 1 frame), between the frames.

        The tip (tremor up to near the Nyquist frequency) is interpolated band-limited: a straight line
        between frames would flatten a 9 Hz tremor at 30 fps by a fifth over a half-frame exposure. The
        rotation (slow roll and tilt) is interpolated along the shortest turn.
        """
        if offset == 0.0 or len(self.tip) < 2:
            return self.rotation[frame], self.tip[frame]
        other = int(np.clip(frame + np.sign(offset), 0, len(self.tip) - 1))
        share = abs(offset) if other != frame else 0.0
        turn = Rotation.from_matrix(self.rotation[frame].T @ self.rotation[other]).as_rotvec()
        rotation = self.rotation[frame] @ Rotation.from_rotvec(share * turn).as_matrix()
        fine = self._fine_tip()
        position = np.clip((frame + offset) * _TIME_UPSAMPLING, 0, len(fine) - 1)
        return rotation, np.array([np.interp(position, np.arange(len(fine)), axis) for axis in fine.T])

    def _fine_tip(self) -> np.ndarray:
        """(n * _TIME_UPSAMPLING, 3) tip, band-limited between the frames (made once)."""
        if self._tip_fine is None:
            # About the mean: the filter's DC gain is 1 only to ~1e-3 of the 190 mm working distance.
            middle = self.tip.mean(axis=0)
            self._tip_fine = middle + signal.resample_poly(self.tip - middle, _TIME_UPSAMPLING, 1, axis=0,
                                                           padtype="line")
        return self._tip_fine


def _dots_on_canvas(camera, Rcw, tcw, inst: _Instrument, rotation: np.ndarray, tip: np.ndarray) -> np.ndarray:
    """(k, 2) canvas pixels of an instrument's dot centres in the pose (rotation, tip)."""
    return _to_canvas(camera, (inst.body @ rotation.T + tip) @ Rcw.T + tcw)


def _axis_frame(azimuth: np.ndarray, elevation: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations whose first column is the shaft axis (tip towards the hand)."""
    axis = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), -np.sin(elevation)], -1)
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    up = np.cross(axis, side)
    b1 = np.cos(roll)[:, None] * side + np.sin(roll)[:, None] * up
    b2 = -np.sin(roll)[:, None] * side + np.cos(roll)[:, None] * up
    return np.stack([axis, b1, b2], axis=-1)


def _tremor(rng, t, fps, freq, amplitude, jitter, noise_mm, band) -> np.ndarray:
    n = len(t)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    wander = cv2.GaussianBlur(rng.standard_normal((n + 64, 1)), (1, 0), 0.5 * fps).ravel()[32:32 + n]
    wander /= wander.std() + 1e-12
    phase = 2 * np.pi * np.cumsum(freq * (1 + jitter * wander)) / fps + rng.uniform(0, 2 * np.pi)
    tremor = amplitude * np.sin(phase)[:, None] * direction
    if noise_mm > 0:
        sos = signal.butter(2, [band[0], min(band[1], 0.45 * fps)], btype="bandpass", fs=fps, output="sos")
        noise = signal.sosfiltfilt(sos, rng.standard_normal((n + 400, 3)), axis=0)[200:200 + n]
        tremor += noise / (noise.std(axis=0) + 1e-12) * noise_mm
    return tremor


def _instrument(scene: Scene, rng, *, tip, azimuth_deg, n_markers, radius, amplitude, max_freq,
                tremor_freq, tremor_amplitude, tremor_noise, static, grey) -> _Instrument:
    n = scene.n_frames
    t = np.arange(n) / scene.fps
    azimuth = np.full(n, math.radians(azimuth_deg))
    elevation = np.full(n, math.radians(scene.tool_elevation_deg))
    roll0 = rng.uniform(-0.3, 0.3)
    roll = np.full(n, roll0)
    position = np.tile(tip, (n, 1))
    tremor = np.zeros((n, 3))
    if not static:
        for axis, weight in enumerate((1.0, 1.0, 0.3)):
            position[:, axis] += 0.5 * amplitude * weight * _smooth_random(rng, t, max_freq)
        roll = roll0 + math.radians(scene.roll_amplitude_deg) * np.sin(2 * np.pi * rng.uniform(0.12, 0.25) * t
                                                                       + rng.uniform(0, 2 * np.pi))
        azimuth += math.radians(scene.tilt_amplitude_deg) * _smooth_random(rng, t, 0.5) / math.sqrt(2)
        elevation += math.radians(scene.tilt_amplitude_deg) * _smooth_random(rng, t, 0.5) / math.sqrt(2)
        tremor = _tremor(rng, t, scene.fps, tremor_freq, tremor_amplitude, scene.tremor_freq_jitter,
                         tremor_noise, scene.tremor_noise_band_hz)
    rotation = _axis_frame(azimuth, elevation, roll)
    # Dots on the side facing the microscope (angle pi/2 at zero roll), spread so that rolling hides some.
    angles = np.pi / 2 + np.linspace(-1.9, 1.9, n_markers) * (n_markers > 1) + rng.uniform(-0.15, 0.15, n_markers)
    order = rng.permutation(n_markers)
    along = 2.0 + 1.5 * np.arange(n_markers)[order] + rng.uniform(-0.2, 0.2, n_markers)
    # The dot's point is the centroid of its painted patch, a little inside the curved surface: on the line of
    # sight of the blob centre when the dot faces the camera.
    half_angle = scene.tool_marker_diameter_mm / 2 / radius
    u, v = np.meshgrid(np.linspace(-1, 1, 101), np.linspace(-1, 1, 101))
    inward = float(np.cos(half_angle * u[u ** 2 + v ** 2 <= 1]).mean())
    body = np.column_stack([along, inward * radius * np.cos(angles), inward * radius * np.sin(angles)])
    return _Instrument(radius, 70.0, scene.tool_marker_diameter_mm / 2, body, angles, rotation,
                       position + tremor, tremor, grey)


def _instruments(scene: Scene) -> list[_Instrument]:
    rng = np.random.default_rng([scene.seed, 6])
    offset = _scene_offset(scene)
    working_area = np.array([-1.5, -0.5, scene.working_distance_mm + scene.tissue_depth_mm - 1.5])
    tools = [_instrument(scene, rng, tip=working_area + offset + np.r_[rng.normal(0, 0.5, 2), 0],
                         azimuth_deg=-65 + rng.uniform(-5, 5), n_markers=scene.n_tool_markers,
                         radius=scene.shaft_diameter_mm / 2, amplitude=scene.intentional_amplitude_mm,
                         max_freq=scene.intentional_max_freq_hz, tremor_freq=scene.tremor_freq_hz,
                         tremor_amplitude=scene.tremor_amplitude_mm, tremor_noise=scene.tremor_noise_mm,
                         static=scene.static_tool, grey=0.62)]
    if scene.second_instrument:
        tools.append(_instrument(scene, rng, tip=working_area + scene.second_tip_mm + offset,
                                 azimuth_deg=100,
                                 n_markers=3, radius=0.75, amplitude=3.0, max_freq=1.0,
                                 tremor_freq=rng.uniform(5, 12), tremor_amplitude=rng.uniform(0.04, 0.1),
                                 tremor_noise=0.01, static=False, grey=0.45))
    return tools


# ----------------------------------------------------------------------------- rendering frames


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _clip_band(polygon: np.ndarray, low: float, high: float) -> np.ndarray:
    """Clip a convex (m, 2) polygon to low <= x <= high (Sutherland-Hodgman)."""
    for bound, sign in ((low, 1.0), (high, -1.0)):
        if len(polygon) == 0:
            break
        inside = sign * (polygon[:, 0] - bound) >= 0
        out = []
        for i in range(len(polygon)):
            a, b = polygon[i], polygon[(i + 1) % len(polygon)]
            ia, ib = inside[i], inside[(i + 1) % len(polygon)]
            if ia:
                out.append(a)
            if ia != ib:
                out.append(a + (b - a) * (bound - a[0]) / (b[0] - a[0]))
        polygon = np.array(out).reshape(-1, 2)
    return polygon


def _polygon_area(polygon: np.ndarray) -> float:
    if len(polygon) < 3:
        return 0.0
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


# Motion blur: an instrument is drawn at no more than this many sub-frame poses plus one.
_MAX_EXPOSURE_STEPS = 8
# Motion blur: the tip's sub-frame positions come from its path resampled at this many times the frame rate.
_TIME_UPSAMPLING = 16

_CIRCLE = np.stack([np.cos(np.linspace(0, 2 * np.pi, 48, endpoint=False)),
                    np.sin(np.linspace(0, 2 * np.pi, 48, endpoint=False))], axis=1)


class Renderer:
    """Renders the frames of one scene; holds what is computed once per session.

    Parameters
    ----------
    scene : Scene
        The scene.
    """

    def __init__(self, scene: Scene):
        self.scene = scene
        self.rig = make_rig(scene)
        self.cameras = _cameras(scene, self.rig)
        rng = np.random.default_rng([scene.seed, 7])
        offset = _scene_offset(scene)
        self.holder = _holder(scene, offset, rng)
        self.tissue = _tissue(scene, offset, rng)
        self.texture = _tissue_texture(rng)
        self.marker_brightness = rng.uniform(0.85, 1.05, scene.n_background_markers)
        self.T_to_first, self.known_move_mm, self.move_direction = microscope_motion(scene)
        self.instruments = _instruments(scene)
        self.instrument_markers = [inst.markers() for inst in self.instruments]
        flicker_rng = np.random.default_rng([scene.seed, 8])
        t = np.arange(scene.n_frames) / scene.fps
        self.gain = 1.0 + scene.flicker * (np.sin(2 * np.pi * scene.flicker_freq_hz * t + flicker_rng.uniform(0, 6.3))
                                           + 0.3 * flicker_rng.standard_normal(scene.n_frames))

    def noise_rng(self) -> np.random.Generator:
        """The session's sensor-noise stream (the videos draw left, right, left, ... from it)."""
        return np.random.default_rng([self.scene.seed, 11])

    def pose(self, frame: int, side: str, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) taking world points into the camera's coordinates at ``frame + offset`` (frames)."""
        T = self.T_to_first[frame] if offset == 0.0 else microscope_pose(self.scene, [frame + offset])[0]
        inverse = np.linalg.inv(T)
        camera = self.cameras[side]
        return camera.R @ inverse[:3, :3], camera.R @ inverse[:3, 3] + camera.t

    def render(self, frame: int, side: str, *, rng: np.random.Generator | None = None, coverage: bool = False) -> dict:
        """Render one camera's image of one frame.

        Parameters
        ----------
        frame : int
            Frame index.
        side : {'left', 'right'}
            Camera.
        rng : Generator, optional
            Source of the sensor noise; None renders without noise.
        coverage : bool
            Also return each marker's visible coverage in image pixels.

        Returns
        -------
        dict
            ``image`` (H, W, 3) uint8; ``background_visible`` (n_bg,) and
            ``tool_visible`` (list per instrument of (k,)) visible fractions;
            ``background_blob`` (n_bg, 2) and ``tool_blob`` (list of (k, 2))
            centroids of the visible part of each marker's blob in image
            pixels (NaN where unseen);
            ``tool_facing`` (list of (k,)) cosine between dot normal and the
            direction to the camera; with ``coverage``: ``background_coverage``
            and ``tool_coverage`` lists of (H, W) float32 maps.
        """
        scene, camera = self.scene, self.cameras[side]
        offsets, microscope_moves = self._exposure_offsets(frame, side)
        middle, order = len(offsets) // 2, self._depth_order(frame, side)
        canvas, still, background_path, dot_paths = None, None, [], []
        for k, offset in enumerate(offsets):
            camera_offset = offset if microscope_moves else 0.0
            Rcw, tcw = self.pose(frame, side, camera_offset)
            if still is None or microscope_moves:
                still = self._draw_still_scene(camera, Rcw, tcw, frame, camera_offset)
            layer = still[0].copy() if len(offsets) > 1 else still[0]
            drawn = self._draw_instruments(layer, camera, Rcw, tcw, order, frame, offset)
            background_path.append(_to_canvas(camera, self.holder["markers"] @ Rcw.T + tcw))
            dot_paths.append([_dots_on_canvas(camera, Rcw, tcw, inst, *inst.pose_at(frame, offset))
                              for inst in self.instruments])
            if k == middle:
                bg_patches, (alphas, dots) = still[1], drawn
            canvas = layer if canvas is None else canvas + layer
        canvas *= np.float32(1 / len(offsets))
        # The truth's blob centres are the exposure's mean: on a curved path (a tremor, a bump's ringing)
        # not the position at the frame's time.
        background_smear = np.mean(background_path, axis=0) - background_path[middle]
        dot_smear = [np.mean(path, axis=0) - path[middle] for path in zip(*dot_paths)]
        occluder = np.zeros((camera.canvas_size[1], camera.canvas_size[0]), np.float32)
        after = {}
        for j in order[::-1]:
            after[j] = occluder.copy()
            if alphas[j] is not None:
                x0, y0, a = alphas[j]
                region = occluder[y0:y0 + a.shape[0], x0:x0 + a.shape[1]]
                region += a * (1 - region)
        result = {"image": _finish(camera, canvas, self.gain[frame], scene, rng)}
        result["background_visible"], result["background_blob"], bg_cov = self._visible(
            camera, bg_patches, [1.0] * len(bg_patches), occluder, coverage, background_smear)
        result["tool_visible"], result["tool_blob"], result["tool_facing"], tool_cov = [], [], [], []
        for j in range(len(self.instruments)):
            patches, fronts, facing = dots[j]
            visible, blob, cov = self._visible(camera, patches, fronts, after[j], coverage, dot_smear[j])
            result["tool_visible"].append(visible)
            result["tool_blob"].append(blob)
            result["tool_facing"].append(facing)
            tool_cov.append(cov)
        if coverage:
            result["background_coverage"] = bg_cov
            result["tool_coverage"] = tool_cov
        return result

    def _depth_order(self, frame: int, side: str) -> np.ndarray:
        """Instrument indices, farthest from the camera first."""
        Rcw, tcw = self.pose(frame, side)
        depth = [float((m[frame] @ Rcw.T + tcw)[:, 2].mean()) for m in self.instrument_markers]
        return np.argsort(depth)[::-1]

    def _draw_still_scene(self, camera, Rcw, tcw, frame: int, offset: float):
        """The canvas (H, W, 3) float32 of tissue, holder, background markers and shadows; the markers' patches."""
        scene, size = self.scene, camera.canvas_size
        tissue = self.tissue
        H = _plane_homography(camera, Rcw, tcw, tissue["origin"], tissue["u"], tissue["v"], tissue["texel_mm"],
                              (self.texture.shape[1] / 2, self.texture.shape[0] / 2))
        canvas = cv2.warpPerspective(self.texture, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        canvas = canvas.astype(np.float32) * np.float32(1 / 255)
        shadow = np.zeros((size[1] // _SHADOW_SCALE + 1, size[0] // _SHADOW_SCALE + 1), np.float32)
        for box in self.holder["boxes"]:
            cast = self._onto_tissue(box[:4])
            self._draw_shadow(shadow, _to_canvas(camera, cast @ Rcw.T + tcw))
        _shade(canvas, shadow, scene.shadow_strength, 4.0 * size[0] / 640)
        centre_world = -Rcw.T @ tcw
        self._draw_holder(canvas, camera, Rcw, tcw, centre_world)
        bg_patches = self._draw_background_markers(canvas, camera, Rcw, tcw, centre_world)
        shadow[:] = 0
        for inst in self.instruments:
            rotation, tip = inst.pose_at(frame, offset)
            ends = np.array([tip, tip + inst.length * rotation[:, 0]])
            cast = _to_canvas(camera, self._onto_tissue(ends) @ Rcw.T + tcw)
            width = 2.6 * inst.radius * camera.K_canvas[0, 0] / scene.working_distance_mm / _SHADOW_SCALE
            ends = np.round((cast + 0.5) / _SHADOW_SCALE * 16).astype(int)
            cv2.line(shadow, tuple(ends[0]), tuple(ends[1]), 1.0, max(int(round(width)), 1), cv2.LINE_AA, 4)
        _shade(canvas, shadow, scene.shadow_strength, 3.0 * size[0] / 640)
        return canvas, bg_patches

    def _draw_instruments(self, canvas, camera, Rcw, tcw, order, frame: int, offset: float) -> tuple[dict, dict]:
        """Draw the instruments in ``order`` (farthest first) at ``frame + offset``; their alphas and dots."""
        alphas, dots = {}, {}
        for j in order:
            inst = self.instruments[j]
            alphas[j], dots[j] = self._draw_instrument(canvas, camera, Rcw, tcw, inst, *inst.pose_at(frame, offset))
        return alphas, dots

    def _onto_tissue(self, points: np.ndarray) -> np.ndarray:
        normal, origin = self.tissue["normal"], self.tissue["origin"]
        lam = (normal @ origin - points @ normal) / (_LIGHT @ normal)
        return points + lam[:, None] * _LIGHT

    def _draw_shadow(self, shadow, polygon):
        cv2.fillPoly(shadow, [np.round((polygon + 0.5) / _SHADOW_SCALE * 16).astype(np.int32)], 1.0, cv2.LINE_AA, 4)

    def _draw_holder(self, canvas, camera, Rcw, tcw, centre_world):
        faces = []
        for box in self.holder["boxes"]:
            for idx, base in (((0, 1, 2, 3), 0.66), ((4, 5, 1, 0), 0.42), ((6, 7, 3, 2), 0.38),
                              ((7, 4, 0, 3), 0.46), ((5, 6, 2, 1), 0.40)):
                quad = box[list(idx)]
                normal = quad.mean(0) - box.mean(0)
                if normal @ (quad.mean(0) - centre_world) >= 0:
                    continue
                faces.append((float(np.linalg.norm(quad.mean(0) - centre_world)), quad, base))
        for _, quad, base in sorted(faces, key=lambda f: -f[0]):
            filled = _fill_alpha([_to_canvas(camera, quad @ Rcw.T + tcw)], camera.canvas_size)
            if filled is not None:
                _blend(canvas, *filled, (base * 0.98, base, base * 1.01))

    def _draw_background_markers(self, canvas, camera, Rcw, tcw, centre_world):
        e1, e2 = self.holder["axes"]
        radius = self.scene.background_marker_diameter_mm / 2
        patches = []
        for k, centre in enumerate(self.holder["markers"]):
            outline = centre + radius * (_CIRCLE[:, :1] * e1 + _CIRCLE[:, 1:] * e2)
            polygon = _to_canvas(camera, outline @ Rcw.T + tcw)
            patch = _coverage(polygon, camera.canvas_size)
            patches.append(patch)
            if patch is None:
                continue
            x0, y0, alpha = patch
            middle = _to_canvas(camera, (centre @ Rcw.T + tcw)[None])[0]
            reach = 0.5 * (np.ptp(polygon[:, 0]) + np.ptp(polygon[:, 1])) / 2
            yy, xx = np.mgrid[y0:y0 + alpha.shape[0], x0:x0 + alpha.shape[1]]
            rho2 = ((xx - middle[0]) ** 2 + (yy - middle[1]) ** 2) / reach ** 2
            dome = (0.78 + 0.22 * np.clip(1 - rho2, 0, 1)).astype(np.float32)[..., None]
            colour = np.array([0.86, 0.36, 0.07], np.float32) * np.float32(self.marker_brightness[k]) * dome
            region = canvas[y0:y0 + alpha.shape[0], x0:x0 + alpha.shape[1]]
            a = alpha[..., None]
            region *= 1 - a
            region += a * colour
        return patches

    def _exposure_offsets(self, frame: int, side: str) -> tuple[np.ndarray, bool]:
        """Sub-frame times (frames) to draw at, and whether the microscope moves over the exposure.

        An odd number of times, about one canvas pixel of the fastest smear (a dot's or a background
        marker's) apart. Each stands for an equal share of the exposure, at its middle: samples at both ends
        of the exposure, equally weighted, would weigh its ends twice (a 10 Hz motion at a 1/60 s exposure
        reads 0.91 of itself from three such samples instead of the shutter's 0.955). The still scene is
        drawn again at each time only where the microscope smears it by more than half a canvas pixel (a
        bump, a known move): less adds under a twentieth of the defocus blur's variance.
        """
        exposure = self.scene.exposure
        if exposure <= 0:
            return np.zeros(1), False
        camera, ends = self.cameras[side], (-exposure / 2, exposure / 2)
        poses = [self.pose(frame, side, offset) for offset in ends]
        background = [_to_canvas(camera, self.holder["markers"] @ Rcw.T + tcw) for Rcw, tcw in poses]
        smear = float(np.max(np.linalg.norm(background[1] - background[0], axis=1)))
        microscope_moves = smear > 0.5
        if not microscope_moves:
            poses, smear = [self.pose(frame, side)] * 2, 0.0
        for inst in self.instruments:
            dots = [_dots_on_canvas(camera, Rcw, tcw, inst, *inst.pose_at(frame, offset))
                    for (Rcw, tcw), offset in zip(poses, ends)]
            smear = max(smear, float(np.nanmax(np.linalg.norm(dots[1] - dots[0], axis=1), initial=0.0)))
        # A hundredth of a pixel is no smear (rounding between the interpolated poses of a motionless body).
        count = min(2 * math.ceil(max(smear - 0.01, 0.0) / 2), _MAX_EXPOSURE_STEPS) + 1
        return exposure * ((np.arange(count) + 0.5) / count - 0.5), microscope_moves

    def _draw_instrument(self, canvas, camera, Rcw, tcw, inst: _Instrument, rotation: np.ndarray, tip: np.ndarray):
        axis_c = Rcw @ rotation[:, 0]
        tip_c = Rcw @ tip + tcw
        far_c = tip_c + inst.length * axis_c
        view = tip_c + 10.0 * axis_c
        view /= np.linalg.norm(view)
        across = np.cross(axis_c, view)
        across /= np.linalg.norm(across)
        towards = -(view - (view @ axis_c) * axis_c)
        towards /= np.linalg.norm(towards)
        light = -(Rcw @ _LIGHT)
        half = (light + towards) / np.linalg.norm(light + towards)
        cone = tip_c - 1.2 * axis_c
        silhouette = [_to_canvas(camera, np.array([tip_c - inst.radius * across, far_c - inst.radius * across,
                                                   far_c + inst.radius * across, tip_c + inst.radius * across])),
                      _to_canvas(camera, np.array([tip_c - inst.radius * across, tip_c + inst.radius * across,
                                                   cone + 0.15 * across, cone - 0.15 * across]))]
        filled = _fill_alpha(silhouette, camera.canvas_size)
        patches, fronts, facing = [], [], []
        if filled is not None:
            x0, y0, alpha = filled
            colour = np.zeros(alpha.shape + (3,), np.float32)
            edges = np.sin(np.linspace(-np.pi / 2, np.pi / 2, 10))
            edges[0], edges[-1] = -1.3, 1.3
            for u0, u1 in zip(edges[:-1], edges[1:]):
                u = np.clip((u0 + u1) / 2, -1, 1)
                normal = u * across + math.sqrt(1 - u * u) * towards
                level = inst.grey * (0.4 + 0.6 * max(0.0, normal @ light)) + 0.45 * max(0.0, normal @ half) ** 30
                o0, o1 = inst.radius * u0 * across, inst.radius * u1 * across
                # Full width from the tip on; only the cone narrows.
                strip = _to_canvas(camera, np.array([cone + 0.2 * o0, tip_c + o0, far_c + o0,
                                                     far_c + o1, tip_c + o1, cone + 0.2 * o1]))
                cv2.fillPoly(colour, [np.round((strip - [x0, y0]) * 16).astype(np.int32)],
                             (level * 0.97, level, level * 1.02), cv2.LINE_8, 4)
            a = alpha[..., None]
            region = canvas[y0:y0 + alpha.shape[0], x0:x0 + alpha.shape[1]]
            region *= 1 - a
            region += a * colour
        centre_body = rotation.T @ (-Rcw.T @ tcw - tip)
        for along, angle in zip(inst.body[:, 0], inst.angles):
            towards_body = centre_body[1:]
            distance = float(np.hypot(*towards_body))
            view_angle = math.atan2(towards_body[1], towards_body[0])
            limit = math.acos(min(inst.radius / distance, 1.0))
            facing.append(math.cos(_wrap(angle - view_angle)))
            disc = np.column_stack([_wrap(angle - view_angle) + inst.dot_radius / inst.radius * _CIRCLE[:, 0],
                                    along + inst.dot_radius * _CIRCLE[:, 1]])
            front = _clip_band(disc, -limit, limit)
            fraction = _polygon_area(front) / _polygon_area(disc)
            fronts.append(fraction)
            if fraction <= 0:
                patches.append(None)
                continue
            theta = front[:, 0] + view_angle
            body = np.column_stack([front[:, 1], inst.radius * np.cos(theta), inst.radius * np.sin(theta)])
            points_c = (body @ rotation.T + tip) @ Rcw.T + tcw
            patch = _coverage(_to_canvas(camera, points_c), camera.canvas_size)
            patches.append(patch)
            if patch is None:
                continue
            normal = Rcw @ (rotation @ np.array([0.0, math.cos(angle), math.sin(angle)]))
            level = 0.3 + 0.75 * max(0.0, normal @ light) + 0.15 * max(0.0, normal @ half) ** 20
            _blend(canvas, patch[0], patch[1], patch[2], inst.green * np.float32(level))
        return filled, (patches, fronts, np.array(facing))

    def _visible(self, camera, patches, fronts, occluder, coverage, smear=None):
        """Visible fractions, blob centroids (image px; moved by ``smear``, (k, 2) canvas px), coverage maps."""
        visible = np.zeros(len(patches))
        centres = np.full((len(patches), 2), np.nan)
        maps = []
        for k, patch in enumerate(patches):
            if patch is None:
                maps.append(np.zeros((camera.map_x.shape), np.float32) if coverage else None)
                continue
            x0, y0, alpha = patch
            h, w = alpha.shape
            seen = alpha * (1 - occluder[y0:y0 + h, x0:x0 + w]) * camera.valid[y0:y0 + h, x0:x0 + w]
            total = alpha.sum()
            visible[k] = fronts[k] * seen.sum() / total if total > 0 else 0.0
            if seen.sum() > 1e-3:
                yy, xx = np.mgrid[y0:y0 + h, x0:x0 + w]
                centres[k] = (xx * seen).sum() / seen.sum(), (yy * seen).sum() / seen.sum()
            if coverage:
                full = np.zeros((camera.canvas_size[1], camera.canvas_size[0]), np.float32)
                full[y0:y0 + h, x0:x0 + w] = seen
                maps.append(cv2.remap(full, camera.map_x, camera.map_y, cv2.INTER_LINEAR))
        if smear is not None:
            centres += smear
        return np.clip(visible, 0.0, 1.0), _canvas_to_image(camera, centres), maps


# ----------------------------------------------------------------------------- calibration views


def _board_texture(inner_corners: tuple[int, int], texels: int) -> tuple[np.ndarray, np.ndarray]:
    """Printed board (grey uint8) with a one-square white margin, and its coverage mask."""
    cols, rows = inner_corners[0] + 1, inner_corners[1] + 1
    squares = (np.add.outer(np.arange(rows), np.arange(cols)) % 2 == 0)
    board = np.where(squares, 20, 215).astype(np.uint8)
    board = np.kron(board, np.ones((texels, texels), np.uint8))
    board = cv2.copyMakeBorder(board, texels, texels, texels, texels, cv2.BORDER_CONSTANT, value=215)
    return board, np.full_like(board, 255)


def _board_poses(scene: Scene, rig: StereoRig, rng) -> tuple[np.ndarray, list[str]]:
    """(n_views, 4, 4) board-to-left-camera poses and the kind of each view."""
    n = scene.n_calibration_views
    cols, rows = scene.inner_corners
    sq = scene.square_mm
    middle = np.array([(cols - 1) * sq / 2, (rows - 1) * sq / 2, 0.0])
    outline = np.array([[-2 * sq, -2 * sq, 0], [(cols + 1) * sq, -2 * sq, 0],
                        [(cols + 1) * sq, (rows + 1) * sq, 0], [-2 * sq, (rows + 1) * sq, 0]])
    kinds = ["whole"] * n
    n_one = min(scene.n_one_camera_views, n)
    n_partial = min(scene.n_partial_views, n - n_one)
    for k in range(n_partial):
        kinds[1 + 2 * k if 1 + 2 * k < n else k] = "partial"
    placed = [i for i in range(n) if kinds[i] == "whole"][::-1][:n_one]
    for i in placed:
        kinds[i] = "one_camera"
    tilts = rng.permutation(np.linspace(8, scene.calibration_max_tilt_deg, n))
    width, height = rig.image_size
    poses = np.tile(np.eye(4), (n, 1, 1))

    def bbox(pose, side):
        pts = rig.project(outline @ pose[:3, :3].T + pose[:3, 3], side)
        return pts.min(0), pts.max(0)

    edge = 0
    for v in range(n):
        psi = rng.uniform(0, 2 * np.pi)
        R = (Rotation.from_rotvec(math.radians(tilts[v]) * np.array([math.cos(psi), math.sin(psi), 0.0]))
             * Rotation.from_euler("z", rng.uniform(-25, 25), degrees=True)).as_matrix()
        depth = scene.working_distance_mm + rng.uniform(-6, 6)
        centre = np.array([rng.uniform(-3, 3), rng.uniform(-2, 2), depth])
        pose = np.eye(4)
        pose[:3, :3] = R
        pose[:3, 3] = centre - R @ middle
        if kinds[v] == "partial":
            low, high = bbox(pose, "left")
            cut = rng.uniform(0.2, 0.45) * (high - low)
            axis, sign = divmod(edge % 4, 2)
            edge += 1
            limit = (width, height)[axis]
            move = (limit - high[axis] + cut[axis]) if sign == 0 else (-low[axis] - cut[axis])
            pose[axis, 3] += move * centre[2] / rig.K_left[axis, axis]
        elif kinds[v] == "one_camera":
            corners = np.column_stack([np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), -1).reshape(-1, 2) * sq,
                                       np.zeros(cols * rows)])
            best, best_count = None, 0
            # Nearer than the working point the views separate (disparity), so the board can leave one view only.
            for closer in (35.0, 50.0, 65.0, 80.0):
                for shift in np.linspace(-40, 40, 401):
                    trial = pose.copy()
                    trial[:3, 3] += [shift, 0.0, -closer]
                    counts, outside = [], []
                    for side in SIDES:
                        low, high = bbox(trial, side)
                        outside.append(high[0] < -1 or low[0] > width or high[1] < -1 or low[1] > height)
                        px = rig.project(corners @ trial[:3, :3].T + trial[:3, 3], side)
                        counts.append(int(((px >= 0) & (px <= [width - 1, height - 1])).all(1).sum()))
                    for seen, unseen in ((0, 1), (1, 0)):
                        if outside[unseen] and counts[seen] > best_count:
                            best, best_count = trial, counts[seen]
                if best is not None:
                    break
            pose = best if best is not None else pose
        poses[v] = pose
    return poses, kinds


def render_calibration_views(calibration_dir, scene: Scene | None = None, rig: StereoRig | None = None,
                             **overrides) -> dict:
    """Render stereo checkerboard views into ``Left_Imgs/<n>.png`` and ``Right_Imgs/<n>.png``.

    Parameters
    ----------
    calibration_dir : path-like
        Folder that receives ``Left_Imgs`` and ``Right_Imgs``.
    scene : Scene, optional
        The scene (board, cameras, image formation); default
        ``scene_for('manual', 0, **overrides)``.
    rig : StereoRig, optional
        The cameras; default :func:`make_rig` of the scene.

    Returns
    -------
    dict
        ``board_T`` (n_views, 4, 4) board-to-left-camera poses (board origin
        at the first inner corner, mm); ``corners_in_view_left/right``
        (n_views,) inner corners inside each image; ``object_points``
        (n_corners, 3) board corners, mm; ``kind`` list of 'whole',
        'partial', 'one_camera'; ``rig``.
    """
    scene = scene if scene is not None else scene_for("manual", 0, **overrides)
    rig = rig if rig is not None else make_rig(scene)
    cameras = _cameras(scene, rig)
    rng = np.random.default_rng([scene.seed, 9])
    poses, kinds = _board_poses(scene, rig, rng)
    cols, rows = scene.inner_corners
    sq = scene.square_mm
    grid = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), -1).reshape(-1, 2) * sq
    object_points = np.column_stack([grid, np.zeros(len(grid))])
    texels = 48
    board, mask = _board_texture(scene.inner_corners, texels)
    texel_mm = sq / texels
    # Texture pixel centres: the first inner corner sits between texels 2*texels-1 and 2*texels.
    first_corner = (2 * texels - 0.5, 2 * texels - 0.5)
    noise_rng = np.random.default_rng([scene.seed, 10])
    desk_shape = (max(c.canvas_size[1] for c in cameras.values()), max(c.canvas_size[0] for c in cameras.values()))
    desk = 0.30 + 0.05 * _smooth_noise(rng, desk_shape, [(40, 1.0), (3, 0.3)])
    folders = {side: Path(calibration_dir) / f"{side.capitalize()}_Imgs" for side in SIDES}
    counts = {side: np.zeros(len(poses), int) for side in SIDES}
    width, height = rig.image_size
    for side in SIDES:
        folders[side].mkdir(parents=True, exist_ok=True)
    for v, pose in enumerate(poses):
        corners_left = object_points @ pose[:3, :3].T + pose[:3, 3]
        for side in SIDES:
            camera = cameras[side]
            px = rig.project(corners_left, side)
            counts[side][v] = int(((px >= 0) & (px <= [width - 1, height - 1])).all(axis=1).sum())
            Rcw, tcw = camera.R @ pose[:3, :3], camera.R @ pose[:3, 3] + camera.t
            H = _plane_homography(camera, Rcw, tcw, np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]),
                                  texel_mm, first_corner, scale=2.0)
            big = (2 * camera.canvas_size[0], 2 * camera.canvas_size[1])
            printed = cv2.warpPerspective(board, H, big, flags=cv2.INTER_LINEAR)
            cover = cv2.warpPerspective(mask, H, big, flags=cv2.INTER_LINEAR)
            printed = cv2.resize(printed, camera.canvas_size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255
            cover = cv2.resize(cover, camera.canvas_size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255
            canvas = printed * cover + desk[:cover.shape[0], :cover.shape[1]] * (1 - cover)
            canvas = np.repeat(canvas[..., None], 3, axis=2) * np.array([0.97, 1.0, 1.02], np.float32)
            image = _finish(camera, canvas, 1.0, scene, noise_rng)
            cv2.imwrite(str(folders[side] / f"{v + 1}.png"), image)
    return {"board_T": poses, "corners_in_view_left": counts["left"], "corners_in_view_right": counts["right"],
            "object_points": object_points, "kind": kinds, "rig": rig}


# ----------------------------------------------------------------------------- the session


def _video_writer(path: Path, scene: Scene) -> cv2.VideoWriter:
    size = tuple(int(v) for v in scene.image_size)
    if scene.codec.upper() == "MJPG":
        writer = cv2.VideoWriter(str(path), cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter_fourcc(*"MJPG"), float(scene.fps),
                                 size)
        # The constructor's parameter list does not reach OpenCV's own MJPEG encoder; the property does.
        writer.set(cv2.VIDEOWRITER_PROP_QUALITY, int(scene.jpeg_quality))
    else:
        fourcc = cv2.VideoWriter_fourcc(*scene.codec.ljust(4)[:4])
        writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, fourcc, float(scene.fps), size)
    if not writer.isOpened():
        raise io.InputError(f"{path}: OpenCV cannot write a video with codec {scene.codec!r} (try MJPG or FFV1)")
    return writer


def _annotation_frames(visible: dict, n_pick: int, n_frames: int) -> list[tuple[int, str]]:
    """Frames (and camera) where a person would annotate: many markers well visible, spread in time."""
    picks = []
    windows = np.array_split(np.arange(n_frames), max(min(n_pick, n_frames), 1))
    for k, window in enumerate(windows):
        side = SIDES[k % 2]
        score = (visible[side][window] > 0.8).sum(1) + 0.01 * visible[side][window].sum(1)
        picks.append((int(window[np.argmax(score)]), side))
    return picks


def _draw_mask(coverages: list[np.ndarray], visible: np.ndarray, rng) -> np.ndarray:
    """A mask as a person draws it: rough outlines, off by a pixel, over- or under-drawn."""
    height, width = coverages[0].shape if coverages else (0, 0)
    mask = np.zeros((height, width), np.uint8)
    for cov, fraction in zip(coverages, visible):
        if fraction < 0.25:
            continue
        blob = (cov > rng.uniform(0.3, 0.7)).astype(np.uint8)
        change = rng.choice([-1, 0, 0, 1])
        if change:
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
            blob = cv2.dilate(blob, kernel) if change > 0 else cv2.erode(blob, kernel)
        blob = np.roll(blob, tuple(int(v) for v in rng.integers(-1, 2, 2)), axis=(0, 1))
        contours, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        outlines = [cv2.approxPolyDP(c, 0.9, True) for c in contours if len(c) >= 3]
        cv2.fillPoly(mask, outlines, 255)
    return mask


def simulate_session(out_dir, session: str, *, condition: str = "manual", subject: str | None = None, seed: int = 0,
                     n_frames: int = 300, fps: float = 30.0, image_size: tuple[int, int] = (640, 480),
                     **overrides) -> tuple[Path, Path]:
    """Render a synthetic session folder and write its truth beside it.

    Parameters
    ----------
    out_dir : path-like
        Parent folder; receives ``<session>/`` and ``<session>.truth.h5``.
    session : str
        Session id (folder name).
    condition, subject, seed, n_frames, fps, image_size
        As the :class:`Scene` fields of the same names.
    **overrides
        Further :class:`Scene` fields.

    Returns
    -------
    session_dir, truth_path : Path

    Raises
    ------
    io.InputError
        For an impossible scene, or a session folder that exists and is not empty.
    """
    scene = scene_for(condition, seed, subject=subject, n_frames=int(n_frames), fps=float(fps),
                      image_size=tuple(int(v) for v in image_size), **overrides)
    if (scene.n_frames < 1 or scene.fps <= 0 or min(scene.image_size) < 64 or scene.n_background_markers < 3
            or scene.n_tool_markers < 1 or scene.n_calibration_views < 1):
        raise io.InputError(
            f"session {session!r}: needs n_frames >= 1, fps > 0, image_size >= 64 px, n_background_markers >= 3, "
            f"n_tool_markers >= 1 and n_calibration_views >= 1 (got {scene.n_frames}, {scene.fps}, "
            f"{scene.image_size}, {scene.n_background_markers}, {scene.n_tool_markers}, {scene.n_calibration_views})")
    if not 0 <= scene.exposure <= 1:
        raise io.InputError(f"session {session!r}: exposure is the fraction of the frame interval the shutter is open, "
                            f"0 to 1 (got {scene.exposure})")
    if session in ("", ".", "..") or Path(session).name != session or "\\" in session:
        raise io.InputError(f"session {session!r}: expected a folder name (no path separators), the session's id")
    out_dir = Path(out_dir)
    session_dir = out_dir / session
    if session_dir.is_dir() and any(session_dir.iterdir()):
        # Rendering over an earlier session would leave its annotated frames beside the new ones.
        raise io.InputError(f"{session_dir} exists and is not empty; remove it or choose another session name")
    session_dir.mkdir(parents=True, exist_ok=True)
    renderer = Renderer(scene)
    rig = renderer.rig
    calibration = render_calibration_views(session_dir / "Calibration", scene, rig)
    n = scene.n_frames
    visible = {f"{kind}_{side}": [] for kind in ("background", "tool") for side in SIDES}
    facing = {side: [] for side in SIDES}
    blobs = {f"{kind}_{side}": [] for kind in ("background", "tool") for side in SIDES}
    extra_visible = {side: [] for side in SIDES}
    writers = {side: _video_writer(session_dir / f"{side}_video.avi", scene) for side in SIDES}
    noise_rng = renderer.noise_rng()
    try:
        for i in range(n):
            for side in SIDES:
                result = renderer.render(i, side, rng=noise_rng)
                writers[side].write(result["image"])
                visible[f"background_{side}"].append(result["background_visible"])
                visible[f"tool_{side}"].append(result["tool_visible"][0])
                facing[side].append(result["tool_facing"][0])
                blobs[f"background_{side}"].append(result["background_blob"])
                blobs[f"tool_{side}"].append(result["tool_blob"][0])
                extra_visible[side].append(result["tool_visible"][1:])
    finally:
        for writer in writers.values():
            writer.release()
    visible = {key: np.array(value) for key, value in visible.items()}
    annotated = _write_annotations(session_dir, renderer, visible, scene)

    truth = _truth(renderer, visible, facing, extra_visible, calibration, annotated)
    truth.update({f"{key.split('_')[0]}_blob_px_{key.split('_')[1]}": np.array(value) for key, value in blobs.items()})
    (session_dir / "session.yaml").write_text(yaml.safe_dump(_session_yaml(scene), sort_keys=False))
    truth_path = out_dir / f"{session}.truth.h5"
    params = {key: value for key, value in asdict(scene).items()}
    io.write_h5(truth_path, truth, session=session, params=params, attrs={
        "condition": scene.condition, "subject": scene.subject or "", "seed": int(scene.seed), "fps": float(scene.fps),
        "tremor_freq_hz": float(scene.tremor_freq_hz), "tremor_amplitude_mm": float(scene.tremor_amplitude_mm),
        "image_size": np.array(scene.image_size, int), "n_frames": int(n),
        "calibration_kinds": calibration["kind"],
    })
    return session_dir, truth_path


def _session_yaml(scene: Scene) -> dict:
    content = {"condition": scene.condition}
    if scene.subject:
        content["subject"] = scene.subject
    content.update({
        "fps": float(scene.fps),
        **({"exposure_ms": round(1000.0 * scene.exposure / scene.fps, 6)} if scene.exposure > 0 else {}),
        "checkerboard": {"inner_corners": [int(v) for v in scene.inner_corners], "square_mm": float(scene.square_mm)},
        "background": {"marker_count": int(scene.n_background_markers)},
        "tool": {"marker_count": int(scene.n_tool_markers)},
    })
    return content


def _write_annotations(session_dir: Path, renderer: Renderer, visible: dict, scene: Scene) -> dict:
    """Annotated colour-marker frames, decoded from the videos, and their hand-drawn-like masks."""
    picks = {
        kind: _annotation_frames({s: visible[f"{kind.lower()}_{s}"] for s in SIDES}, scene.n_annotated_frames,
                                 scene.n_frames)
        for kind in ("Background", "Tool")
    }
    wanted = {side: sorted({f for kind in picks.values() for f, s in kind if s == side}) for side in SIDES}
    decoded = {}
    for side in SIDES:
        stop = max(wanted[side]) + 1 if wanted[side] else 0
        for index, frame in io.iter_video(session_dir / f"{side}_video.avi", 0, stop):
            if index in wanted[side] and frame is not None:
                decoded[(index, side)] = frame
    rng = np.random.default_rng([scene.seed, 12])
    out = {}
    for kind, chosen in picks.items():
        images = session_dir / "Color_Markers" / kind / "images"
        masks = session_dir / "Color_Markers" / kind / "binary_masks"
        images.mkdir(parents=True, exist_ok=True)
        masks.mkdir(parents=True, exist_ok=True)
        for frame, side in chosen:
            result = renderer.render(frame, side, coverage=True)
            if kind == "Background":
                mask = _draw_mask(result["background_coverage"], result["background_visible"], rng)
            else:
                mask = _draw_mask(result["tool_coverage"][0], result["tool_visible"][0], rng)
            cv2.imwrite(str(images / f"{frame}.png"), decoded.get((frame, side), result["image"]))
            cv2.imwrite(str(masks / f"{frame}.png"), mask)
        out[kind] = np.array([(f, SIDES.index(s)) for f, s in chosen], int).reshape(-1, 2)
    return out


def _truth(renderer: Renderer, visible: dict, facing: dict, extra_visible: dict, calibration: dict,
           annotated: dict) -> dict:
    scene, rig = renderer.scene, renderer.rig
    T = renderer.T_to_first
    inverse = np.linalg.inv(T)
    n = scene.n_frames

    def to_camera(points_first):
        return np.einsum("nij,nkj->nki", inverse[:, :3, :3], points_first) + inverse[:, None, :3, 3]

    def project(points_camera, side):
        flat = rig.project(points_camera.reshape(-1, 3), side)
        return flat.reshape(points_camera.shape[:-1] + (2,))

    background = renderer.holder["markers"]
    background_camera = to_camera(np.broadcast_to(background, (n,) + background.shape))
    tool = renderer.instruments[0]
    tool_first = renderer.instrument_markers[0]
    tool_camera = to_camera(tool_first)
    truth = {
        "K_left": rig.K_left, "K_right": rig.K_right, "dist_left": rig.dist_left, "dist_right": rig.dist_right,
        "R": rig.R, "T": rig.T, "P_left": rig.P_left, "P_right": rig.P_right,
        "T_to_first": T,
        "background_markers": background,
        "background_camera": background_camera,
        "background_px_left": project(background_camera, "left"),
        "background_px_right": project(background_camera, "right"),
        "background_visible_left": visible["background_left"],
        "background_visible_right": visible["background_right"],
        "background_normal": renderer.holder["normal"],
        "tool_markers_camera": tool_camera,
        "tool_markers_first": tool_first,
        "tool_px_left": project(tool_camera, "left"),
        "tool_px_right": project(tool_camera, "right"),
        "tool_visible_left": visible["tool_left"],
        "tool_visible_right": visible["tool_right"],
        "tool_facing_left": np.array(facing["left"]),
        "tool_facing_right": np.array(facing["right"]),
        "tool_centroid": tool_first.mean(axis=1),
        "tool_tremor": tool.tremor,
        "tool_markers_body": tool.body,
        "tool_rotation_first": tool.rotation,
        "tool_tip_first": tool.tip,
        "known_move_mm": renderer.known_move_mm,
        "move_direction": renderer.move_direction,
        "flicker_gain": renderer.gain,
        "calibration_board_T": calibration["board_T"],
        "calibration_object_points": calibration["object_points"],
        "calibration_corners_in_view_left": calibration["corners_in_view_left"],
        "calibration_corners_in_view_right": calibration["corners_in_view_right"],
        "annotated_background_frames": annotated["Background"],
        "annotated_tool_frames": annotated["Tool"],
    }
    for j, (inst, markers) in enumerate(zip(renderer.instruments[1:], renderer.instrument_markers[1:])):
        camera = to_camera(markers)
        truth.update({
            "second_tool_markers_first": markers, "second_tool_markers_camera": camera,
            "second_tool_px_left": project(camera, "left"), "second_tool_px_right": project(camera, "right"),
            "second_tool_visible_left": np.array([v[j] for v in extra_visible["left"]]),
            "second_tool_visible_right": np.array([v[j] for v in extra_visible["right"]]),
            "second_tool_centroid": markers.mean(axis=1), "second_tool_tremor": inst.tremor,
        })
    return truth
