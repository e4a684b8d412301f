"""Drawing a scene: the two cameras' images of any frame, and the calibration views.

Every pixel is drawn first in an undistorted pinhole "canvas" (the image plus
a margin), then warped once into the distorted image with a remap computed
from ``cv2.undistortPoints``; the truth pixels come from ``cv2.projectPoints``
with the same coefficients, so images and truth agree. Edges are
anti-aliased by supersampled coverage; the sensor adds vignetting, defocus
blur and noise; with an exposure, what moves while the shutter is open is
drawn at sub-frame times and averaged (:meth:`Renderer.render`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from tremor.calibration import StereoRig
from tremor.scene import (Instrument, Scene, make_holder, make_instruments, make_rig, make_tissue, microscope_motion,
                          microscope_pose, scene_for, scene_offset)

SIDES = ("left", "right")
_SUPERSAMPLE = 8
_SHIFT = 4
_SHADOW_SCALE = 4
_LIGHT = np.array([0.35, 0.25, 1.0]) / np.linalg.norm([0.35, 0.25, 1.0])


# ----------------------------------------------------------------------------- cameras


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


# ----------------------------------------------------------------------------- rendering frames


def _dots_on_canvas(camera, Rcw, tcw, inst: Instrument, rotation: np.ndarray, tip: np.ndarray) -> np.ndarray:
    """(k, 2) canvas pixels of an instrument's dot centres in the pose (rotation, tip)."""
    return _to_canvas(camera, (inst.body @ rotation.T + tip) @ Rcw.T + tcw)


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
        offset = scene_offset(scene)
        self.holder = make_holder(scene, offset, rng)
        self.tissue = make_tissue(scene, offset, rng)
        self.texture = _tissue_texture(rng)
        self.marker_brightness = rng.uniform(0.85, 1.05, scene.n_background_markers)
        self.T_to_first, self.known_move_mm, self.move_direction = microscope_motion(scene)
        self.instruments = make_instruments(scene)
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

    def _draw_instrument(self, canvas, camera, Rcw, tcw, inst: Instrument, rotation: np.ndarray, tip: np.ndarray):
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
