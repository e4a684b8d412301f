"""The simulator's world: a scene's settings and everything in it, in mm.

:class:`Scene` holds every setting; from it and its seed come the true
stereo rig (:func:`make_rig`), the rigid U-shaped holder with its blue
markers, the tissue plane, the microscope's motion (drift, bumps, known moves;
:func:`microscope_motion`, :func:`microscope_pose` at fractional frame times)
and the instruments with their painted dots, intentional motion and tremor.
Nothing here draws: :mod:`tremor.render` draws it, :mod:`tremor.simulate`
writes a session folder and its truth from it.

Coordinates: the world is frame 0's left-camera frame (x right, y down, z
along the optical axis, mm). ``T_to_first[i]`` is the pose of frame i's left
camera in the world.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import cv2
import numpy as np
from scipy import signal
from scipy.spatial.transform import Rotation

from tremor import io
from tremor.calibration import StereoRig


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


# ----------------------------------------------------------------------------- the stereo rig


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


# ----------------------------------------------------------------------------- the world


def make_holder(scene: Scene, offset: np.ndarray, rng) -> dict:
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


def make_tissue(scene: Scene, offset: np.ndarray, rng) -> dict:
    """The tissue plane under the holder, slightly tilted: origin, in-plane axes, normal (world, mm)."""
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


def scene_offset(scene: Scene) -> np.ndarray:
    """Where the holder sits so that the known moves keep it in view."""
    if not scene.microscope_moves_mm:
        return np.zeros(3)
    return 0.5 * max(scene.microscope_moves_mm) * _move_direction(scene)


# Motion blur: the tip's sub-frame positions come from its path resampled at this many times the frame rate.
_TIME_UPSAMPLING = 16


@dataclass
class Instrument:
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
                tremor_freq, tremor_amplitude, tremor_noise, static, grey) -> Instrument:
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
    return Instrument(radius, 70.0, scene.tool_marker_diameter_mm / 2, body, angles, rotation,
                       position + tremor, tremor, grey)


def make_instruments(scene: Scene) -> list[Instrument]:
    """The annotated instrument, and with ``second_instrument`` a hand-held one beside it."""
    rng = np.random.default_rng([scene.seed, 6])
    offset = scene_offset(scene)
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
