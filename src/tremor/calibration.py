"""Stereo calibration of the microscope from checkerboard image pairs."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from tremor import io, rigid
from tremor.board import detect_pairs, pairs_in_folder, size_name


@dataclass
class StereoRig:
    """A calibrated stereo pair: ``x_right = R @ x_left + T`` (mm).

    Attributes
    ----------
    K_left, K_right : (3, 3) ndarray
        Camera matrices, px.
    dist_left, dist_right : (k,) ndarray
        OpenCV distortion coefficients.
    R : (3, 3) ndarray
        Rotation of the right camera relative to the left.
    T : (3,) ndarray
        Translation of the right camera relative to the left, mm.
    image_size : tuple of int
        (width, height), px.
    """

    K_left: np.ndarray
    dist_left: np.ndarray
    K_right: np.ndarray
    dist_right: np.ndarray
    R: np.ndarray
    T: np.ndarray
    image_size: tuple[int, int]

    @property
    def P_left(self) -> np.ndarray:
        """(3, 4) projection matrix of the left camera for undistorted pixels."""
        return self.K_left @ np.hstack([np.eye(3), np.zeros((3, 1))])

    @property
    def P_right(self) -> np.ndarray:
        """(3, 4) projection matrix of the right camera for undistorted pixels."""
        return self.K_right @ np.hstack([self.R, self.T.reshape(3, 1)])

    def camera(self, side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(K, dist, rvec, tvec) of one camera, ``side`` 'left' or 'right'."""
        if side == "left":
            return self.K_left, self.dist_left, np.zeros(3), np.zeros(3)
        if side == "right":
            return self.K_right, self.dist_right, cv2.Rodrigues(self.R)[0].ravel(), self.T.astype(float)
        raise ValueError(f"side must be 'left' or 'right', not {side!r}")

    def project(self, points: np.ndarray, side: str) -> np.ndarray:
        """Project (n, 3) left-camera points (mm) to (n, 2) distorted pixels of one camera."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        if len(points) == 0:
            return np.zeros((0, 2))
        K, dist, rvec, tvec = self.camera(side)
        pixels, _ = cv2.projectPoints(points, rvec, tvec, K, dist)
        return pixels.reshape(-1, 2)

    def undistort(self, pixels: np.ndarray, side: str) -> np.ndarray:
        """Map (n, 2) distorted pixels of one camera to undistorted pixels (same K)."""
        pixels = np.asarray(pixels, dtype=float).reshape(-1, 1, 2)
        if len(pixels) == 0:
            return np.zeros((0, 2))
        K, dist, _, _ = self.camera(side)
        return cv2.undistortPoints(pixels, K, dist, P=K).reshape(-1, 2)

    def to_datasets(self) -> dict[str, np.ndarray]:
        """The contract's calibration.h5 datasets."""
        return {
            "K_left": self.K_left, "K_right": self.K_right,
            "dist_left": self.dist_left, "dist_right": self.dist_right,
            "R": self.R, "T": self.T,
            "P_left": self.P_left, "P_right": self.P_right,
        }

    @classmethod
    def from_h5(cls, path: str | os.PathLike) -> "StereoRig":
        """Load a calibration.h5 (or a simulator truth file, which has the same keys)."""
        data, attrs = io.read_h5(path)
        missing = [key for key in ("K_left", "K_right", "dist_left", "dist_right", "R", "T") if key not in data]
        if missing or "image_size" not in attrs:
            raise io.InputError(f"{path}: not a calibration file (missing {', '.join(missing) or 'attr image_size'})")
        width, height = (int(v) for v in attrs["image_size"])
        return cls(
            data["K_left"], np.ravel(data["dist_left"]), data["K_right"], np.ravel(data["dist_right"]),
            data["R"], np.ravel(data["T"]), (width, height),
        )


# Candidate camera models, simplest first. A stereo microscope is nearly
# telecentric: focal length trades against depth and a principal point (PP)
# shift against a camera rotation, so every freed coefficient must earn its
# place on held-out views, and "_centre" models hold the PP at the image
# centre. Tangential and tilted-sensor terms stand for the channels looking
# off-axis through the common main objective.
_FIXED_ASPECT = cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_FIX_K3
_CENTRE = cv2.CALIB_FIX_PRINCIPAL_POINT
CAMERA_MODELS: dict[str, int] = {
    "k1_centre": _FIXED_ASPECT | _CENTRE | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K2,
    "k1": _FIXED_ASPECT | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K2,
    "k1_tangential_centre": _FIXED_ASPECT | _CENTRE | cv2.CALIB_FIX_K2,
    "k1_tangential": _FIXED_ASPECT | cv2.CALIB_FIX_K2,
    "k1k2": _FIXED_ASPECT | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2_tangential": _FIXED_ASPECT,
    "k1_tangential_tilted_centre": _FIXED_ASPECT | _CENTRE | cv2.CALIB_FIX_K2 | cv2.CALIB_TILTED_MODEL,
    "k1k2k3_tangential": cv2.CALIB_FIX_ASPECT_RATIO,
    "free_aspect": 0,
}
# Candidates tried by default; the last two of CAMERA_MODELS over-fit a microscope.
DEFAULT_MODELS = ("k1_centre", "k1", "k1_tangential_centre", "k1_tangential", "k1_tangential_tilted_centre")
# The rough rig for numbering, pair and corner rejection: physical, and fast (the PP is not searched).
_ROUGH = "k1_tangential_centre"

_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-9)
# The eight symmetries of a square grid, as integer matrices acting on (col, row).
_SYMMETRIES = [np.array(m) for m in (
    [[1, 0], [0, 1]], [[-1, 0], [0, -1]], [[-1, 0], [0, 1]], [[1, 0], [0, -1]],
    [[0, 1], [1, 0]], [[0, -1], [-1, 0]], [[0, -1], [1, 0]], [[0, 1], [-1, 0]],
)]


def _pose(object_points: np.ndarray, image_points: np.ndarray, K: np.ndarray, dist: np.ndarray):
    """(R (3,3), t (3,)) of a planar board in one camera."""
    _, rvec, tvec = cv2.solvePnP(object_points.astype(np.float64), image_points.astype(np.float64), K, dist,
                                 flags=cv2.SOLVEPNP_IPPE)
    return cv2.Rodrigues(rvec)[0], tvec.ravel()


def _numbering_candidates(left_xy, right_xy, board):
    """Every (symmetry, offset) that puts the right grid inside the board beside the left one."""
    candidates = []
    for M in _SYMMETRIES:
        turned = right_xy @ M.T
        turned = turned - turned.min(axis=0)
        span = turned.max(axis=0)
        for ox in range(-int(span[0]), int(left_xy[:, 0].max()) + 1):
            for oy in range(-int(span[1]), int(left_xy[:, 1].max()) + 1):
                union = np.vstack([left_xy, turned + (ox, oy)])
                extent = tuple(union.max(axis=0) - union.min(axis=0) + 1)
                if extent <= board or extent <= board[::-1] or (extent[0] <= board[0] and extent[1] <= board[1]) \
                        or (extent[0] <= board[1] and extent[1] <= board[0]):
                    candidates.append(turned + (ox, oy))
    return candidates


def board_fit_px(rig: StereoRig, object_points: np.ndarray, left_px: np.ndarray, right_px: np.ndarray) -> float:
    """RMS px of a board triangulated, fitted rigidly with its true geometry, and reprojected into both cameras.

    Small only where left and right corners really correspond and the rig
    gives the board its true size, so it both checks a corner numbering and
    tests a calibration on a pair it did not see.

    Parameters
    ----------
    rig : StereoRig
    object_points : (n, 3) ndarray
        Board coordinates of the corners, mm.
    left_px, right_px : (n, 2) ndarray
        The same corners in each image (distorted px).
    """
    points = cv2.triangulatePoints(rig.P_left, rig.P_right, rig.undistort(left_px, "left").T.astype(float),
                                   rig.undistort(right_px, "right").T.astype(float))
    board = rigid.apply(rigid.fit_rigid(object_points, (points[:3] / points[3]).T), object_points)
    errors = np.concatenate([rig.project(board, "left") - left_px, rig.project(board, "right") - right_px])
    return float(np.sqrt(np.mean(errors ** 2)))


def _relative_rotation_deg(view, right_xy, cameras) -> float:
    R_l, _ = _pose(view["left"][0], view["left"][1], *cameras["left"])
    R_r, _ = _pose(np.column_stack([right_xy, np.zeros(len(right_xy))]), view["right"][1], *cameras["right"])
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(R_r @ R_l.T)[0])))


def match_numbering(views: list[dict], cameras: dict, inner_corners: tuple[int, int], square_mm: float, *,
                    tolerance: float = 0.25, image_size: tuple[int, int] | None = None) -> list[np.ndarray | None]:
    """Number each right view's corners as the left view's (the same physical corner, the same coordinates).

    A square board can be numbered from any of its corners and a partial one
    has an unknown offset. Pairs showing the whole board in both images are
    numbered by the symmetry with the smallest left-to-right rotation (so the
    right camera must be turned less than 45 degrees from the left); a
    first rig calibrated on them then numbers the partial pairs: of every
    symmetry and offset that fits the board, the one whose triangulated
    board has the board's true shape and size (:func:`board_fit_px`).

    Parameters
    ----------
    views : list of dict
        From :func:`detect_pairs`.
    cameras : dict
        ``{"left": (K, dist), "right": (K, dist)}``, first-pass intrinsics.
    inner_corners : (int, int)
        The board.
    square_mm : float
        Edge of one square, mm.
    tolerance : float
        A partial pair is accepted when its board fit is within this
        fraction of a square (RMS px), and no other numbering is.
    image_size : (int, int)
        (w, h), px.

    Returns
    -------
    list
        Per view, (n, 2) right grid coordinates in the left view's numbering,
        or None where no unambiguous numbering was found.
    """
    board = tuple(inner_corners)
    numbering: list[np.ndarray | None] = [None] * len(views)
    for i, view in enumerate(views):
        if len(view["left"][0]) == len(view["right"][0]) == board[0] * board[1]:
            candidates = [xy for xy in _numbering_candidates(view["left"][0][:, :2], view["right"][0][:, :2], board)
                          if set(map(tuple, xy.astype(int))) == set(map(tuple, view["left"][0][:, :2].astype(int)))]
            numbering[i] = min(candidates, key=lambda xy: _relative_rotation_deg(view, xy, cameras))
    partial = [i for i, xy in enumerate(numbering) if xy is None]
    if not partial or len(views) - len(partial) < 3:
        return numbering
    seen = [i for i, xy in enumerate(numbering) if xy is not None]
    rig = _calibrate(_stereo_sets([views[i] for i in seen], [numbering[i] for i in seen], square_mm),
                     image_size, CAMERA_MODELS[_ROUGH])[0]
    for i in partial:
        view = views[i]
        left_index = {tuple(p): k for k, p in enumerate(view["left"][0][:, :2].astype(int))}
        spacing = np.median(np.linalg.norm(np.diff(view["right"][1], axis=0), axis=1))
        scores = []
        for xy in _numbering_candidates(view["left"][0][:, :2], view["right"][0][:, :2], board):
            common = [(left_index[key], k) for k, key in enumerate(map(tuple, xy.astype(int))) if key in left_index]
            if len(common) < 6:
                continue
            li, ri = np.array(common).T
            scores.append((board_fit_px(rig, view["left"][0][li] * square_mm, view["left"][1][li],
                                        view["right"][1][ri]), xy, len(li)))
        # A numbering that overlaps the left view on only a few corners fits any rig: compare the largest overlaps.
        most = max((count for _, _, count in scores), default=0)
        scores = sorted(((fit, xy) for fit, xy, count in scores if count >= 0.6 * most), key=lambda s: s[0])
        if scores and scores[0][0] < tolerance * spacing and (len(scores) == 1 or scores[1][0] > 2 * scores[0][0]):
            numbering[i] = scores[0][1]
    return numbering


def _stereo_sets(views, numbering, square_mm):
    """Per pair: left (obj, px), right (obj, px) in common numbering, and their common corners."""
    sets = []
    for view, right_xy in zip(views, numbering):
        left_obj, left_px = view["left"][0] * square_mm, view["left"][1]
        right_obj = np.column_stack([right_xy, np.zeros(len(right_xy))]) * square_mm
        right_px = view["right"][1]
        left_index = {tuple(np.round(p[:2] / square_mm).astype(int)): k for k, p in enumerate(left_obj)}
        common = [(left_index[key], k) for k, key in enumerate(map(tuple, np.round(right_xy).astype(int)))
                  if key in left_index]
        li, ri = (np.array(c, dtype=int) for c in zip(*common)) if common else (np.zeros(0, int),) * 2
        sets.append({
            "n": view["n"], "partial": view.get("partial", False) or len(common) != len(left_obj),
            "left": (left_obj.astype(np.float32), left_px.astype(np.float32)),
            "right": (right_obj.astype(np.float32), right_px.astype(np.float32)),
            "common": (left_obj[li].astype(np.float32), left_px[li].astype(np.float32), right_px[ri].astype(np.float32)),
        })
    return sets


def initial_camera_matrix(object_points: list[np.ndarray], image_points: list[np.ndarray],
                          image_size: tuple[int, int]) -> np.ndarray:
    """(3, 3) camera matrix from board homographies, principal point at the image centre, square pixels.

    Zhang's closed form reduced to the one unknown ``1 / f**2``: a nearly
    telecentric microscope leaves OpenCV's ``initCameraMatrix2D`` (which
    also solves for the aspect ratio) badly conditioned.

    Parameters
    ----------
    object_points : list of (n, 3) ndarray
        Board corners per view (z = 0), mm.
    image_points : list of (n, 2) ndarray
        The same corners in the image, px.
    image_size : (int, int)
        (w, h), px.
    """
    centre = np.array([[1.0, 0, -(image_size[0] - 1) / 2], [0, 1.0, -(image_size[1] - 1) / 2], [0, 0, 1.0]])
    rows, rhs = [], []
    for obj, img in zip(object_points, image_points):
        H, _ = cv2.findHomography(np.asarray(obj, float)[:, :2], np.asarray(img, float).reshape(-1, 2))
        if H is None:
            continue
        h = centre @ H
        h /= np.linalg.norm(h[:2, :2])
        h1, h2 = h[:, 0], h[:, 1]
        rows += [h1[0] * h2[0] + h1[1] * h2[1], h1[0] ** 2 + h1[1] ** 2 - h2[0] ** 2 - h2[1] ** 2]
        rhs += [-h1[2] * h2[2], -(h1[2] ** 2 - h2[2] ** 2)]
    rows, rhs = np.array(rows), np.array(rhs)
    inverse_f2 = float(rows @ rhs / (rows @ rows)) if len(rows) else 0.0
    # Without perspective (fronto-parallel boards) the constraint vanishes: fall back to a 30 degree field.
    f = 1 / np.sqrt(inverse_f2) if inverse_f2 > 0 else image_size[0] / (2 * np.tan(np.radians(15)))
    return np.array([[f, 0, (image_size[0] - 1) / 2], [0, f, (image_size[1] - 1) / 2], [0, 0, 1.0]])


def _mono(sets, side, image_size, flags, guess=None):
    """(K, dist) of one camera: from a warm start ``guess`` or from :func:`initial_camera_matrix`."""
    objects, pixels = [s[side][0] for s in sets], [s[side][1] for s in sets]
    if guess is None:
        K = initial_camera_matrix(objects, pixels, image_size)
        # Focal length first, with the principal point held, then everything the model frees.
        _, K, dist, _, _ = cv2.calibrateCamera(objects, pixels, image_size, K, np.zeros(5), criteria=_CRITERIA,
                                               flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT)
    else:
        K, dist = guess
    _, K, dist, _, _ = cv2.calibrateCamera(objects, pixels, image_size, K.copy(), np.ravel(dist).copy(),
                                           flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS, criteria=_CRITERIA)
    return K, dist.ravel()


# The board shape alternates with the rig until a round lowers the RMS by less than this fraction.
_SHAPE_TOLERANCE = 1e-3
_SHAPE_ROUNDS = 5


def _stereo_calibrate(sets, image_size, flags, guess, heights=None, mono=True):
    """Mono (unless not ``mono``) then joint stereo calibration; returns (rig, rms, per-view (n, 2) RMS px, board poses).

    ``heights(k, xy)`` gives the (n,) heights (mm) of view ``k``'s (n, 2)
    board points; None is a flat board. Without ``mono`` the stereo
    calibration starts from the intrinsics of ``guess``.
    """
    def board(k, points):
        return _lifted(points, k, heights).astype(np.float32)

    if mono:
        views = [{side: (board(k, s[side][0]), s[side][1]) for side in ("left", "right")} for k, s in enumerate(sets)]
        K_l, d_l = _mono(views, "left", image_size, flags, None if guess is None else (guess.K_left, guess.dist_left))
        K_r, d_r = _mono(views, "right", image_size, flags, None if guess is None else (guess.K_right, guess.dist_right))
    else:
        K_l, d_l, K_r, d_r = guess.K_left.copy(), guess.dist_left.copy(), guess.K_right.copy(), guess.dist_right.copy()
    result = cv2.stereoCalibrateExtended(
        [board(k, s["common"][0]) for k, s in enumerate(sets)], [s["common"][1] for s in sets],
        [s["common"][2] for s in sets], K_l, d_l, K_r, d_r, image_size, None, None,
        flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS, criteria=_CRITERIA)
    rms, K_l, d_l, K_r, d_r, R, T = result[:7]
    rig = StereoRig(K_l, d_l.ravel(), K_r, d_r.ravel(), R, T.ravel(), tuple(image_size))
    return rig, float(rms), np.asarray(result[-1]).reshape(-1, 2), list(zip(result[9], result[10]))


def _calibrate(sets, image_size, flags, poses=False, guess: StereoRig | None = None, board_shape: bool = True):
    """Stereo calibration, warm-started from ``guess``, of a board that need not be flat.

    With ``board_shape`` the board's height is fitted as one cubic surface
    for every view (:class:`_BoardShape`), alternating with the rig and the
    poses until the RMS settles (:data:`_SHAPE_TOLERANCE`).

    Returns
    -------
    rig : StereoRig
    rms : float
        OpenCV's stereo RMS: sqrt of the summed squared left and right
        residuals over twice the number of common corners, px.
    per_view : (n, 2) ndarray
        Left and right RMS per view, px.
    board_poses, boards : list
        With ``poses``: each view's board pose (rvec, tvec) in the left
        camera and its (n, 3) common corners on the fitted board, mm.
    """
    rig, rms, per_view, board_poses = _stereo_calibrate(sets, image_size, flags, guess)
    shape = _BoardShape.place(sets) if board_shape else None
    for _ in range(_SHAPE_ROUNDS if shape is not None else 0):
        coefficients = shape.coefficients
        shape.refit(rig, sets, board_poses)
        try:
            fitted = _stereo_calibrate(sets, image_size, flags, rig, shape.heights, mono=False)
        except cv2.error:  # a freed principal point left the image on the way: the last rig stands
            shape.coefficients = coefficients
            break
        converged = fitted[1] > (1 - _SHAPE_TOLERANCE) * rms
        rig, rms, per_view, board_poses = fitted
        if converged:
            break
    if not poses:
        return rig, rms, per_view
    boards = [_lifted(s["common"][0], k, None if shape is None else shape.heights) for k, s in enumerate(sets)]
    return rig, rms, per_view, board_poses, boards


def _lifted(points, k: int, heights) -> np.ndarray:
    """(n, 3) float64 board points of view ``k`` with their heights (``heights(k, xy)``, mm; None: flat)."""
    points = np.array(points, dtype=np.float64)
    if heights is not None:
        points[:, 2] = heights(k, points[:, :2])
    return points


def _height_terms(xy: np.ndarray, centre: np.ndarray, half: float) -> np.ndarray:
    """(n, 7) quadratic and cubic monomials of (n, 2) board points (mm), scaled by the board's half-width.

    The constant and linear terms of a height are a board pose, so they are left out.
    """
    u, v = ((np.asarray(xy, float) - centre) / half).T
    return np.column_stack([u * u, u * v, v * v, u ** 3, u * u * v, u * v * v, v ** 3])


class _BoardShape:
    """A board's height (mm, along its normal) as one cubic polynomial over the board, shared by every view.

    A printed board is not flat: the lab's print rises and falls by up to
    0.28 mm, mostly as a cubic along one side, and on views tilted 37
    degrees that moves corners by up to a pixel along the tilt, which a flat
    board leaves as reprojection error (RMS 1.21 px flat, 0.98 px fitted;
    fitted on the other views, the shape lowers every held-out view's stereo
    RMS, 1.39 to 1.19 px overall). One shape for all views adds seven
    unknowns; a shape per view also fits each view's noise (lab held-out
    edge sd 0.0378 mm). A square board's numbering starts at a different
    corner in each view and a partial board's has an unknown offset, so each
    view is placed on a reference view (the one with the most corners, a
    whole board) by the symmetry and offset under which the height fitted to
    that view alone agrees best with the reference's own.

    Attributes
    ----------
    coefficients : (7,) ndarray
        Of :func:`_height_terms` in the reference view's board frame, mm.
    placements : list of ((2, 2), (2,)) or None
        Per view, the symmetry ``M`` and offset ``t`` (mm) that map its board
        points ``p`` to the reference's, ``M @ p + t``; None until placed.
    """

    def __init__(self, grid: np.ndarray, square: float, n_views: int, reference: int):
        self.low, self.high, self.square, self.reference = grid.min(axis=0), grid.max(axis=0), square, reference
        self.centre, self.half = (self.low + self.high) / 2, float(np.max(self.high - self.low) / 2)
        self.coefficients = np.zeros(7)
        self.placements: list = [None] * n_views
        self.placements[reference] = (np.eye(2), np.zeros(2))

    @classmethod
    def place(cls, sets) -> "_BoardShape | None":
        """A flat shape over the sets' reference view, or None when no view shows the whole board."""
        counts = [len(s["common"][0]) for s in sets]
        reference = int(np.argmax(counts))
        grid = np.asarray(sets[reference]["common"][0], float)[:, :2]
        steps = np.diff(np.unique(np.round(grid, 6)))
        if len(steps) == 0 or np.max(np.ptp(grid, axis=0)) == 0:
            return None
        square = float(steps.min())
        nodes = np.prod(np.round(np.ptp(grid, axis=0) / square) + 1)
        return cls(grid, square, len(sets), reference) if nodes == counts[reference] else None

    def heights(self, k: int, xy: np.ndarray) -> np.ndarray:
        """(n,) heights (mm) of view ``k``'s (n, 2) board points (mm); 0 where the view is not placed."""
        if self.placements[k] is None:
            return np.zeros(len(xy))
        return self._terms(k, xy) @ self.coefficients

    def _terms(self, k, xy):
        return self.placed_terms(xy, *self.placements[k])

    def placed_terms(self, xy: np.ndarray, M: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(n, 7) :func:`_height_terms` of (n, 2) board points (mm) placed on the reference by ``M @ p + t``."""
        # A mirrored numbering turns the board over, so its heights change sign.
        return np.linalg.det(M) * _height_terms(np.asarray(xy, float) @ M.T + t, self.centre, self.half)

    def _candidates(self, xy):
        """Every (M, t) that puts (n, 2) board points (mm) on the reference's grid."""
        out = []
        for M in _SYMMETRIES:
            turned = np.asarray(xy, float) @ M.T
            first = np.round((self.low - turned.min(axis=0)) / self.square)
            last = np.round((self.high - turned.max(axis=0)) / self.square)
            out += [(M.astype(float), np.array([i, j]) * self.square)
                    for i in np.arange(first[0], last[0] + 1) for j in np.arange(first[1], last[1] + 1)]
        return out

    @staticmethod
    def _normal_equations(rig, s, rvec, tvec, terms, lifted):
        """(A, b) of a Gauss-Newton step of height coefficients on one view, its pose set free.

        ``terms`` (n, m) maps the coefficients to the common corners'
        heights, ``lifted`` (n,) are their current heights (mm). The pose is
        eliminated (Schur complement), so the step is the part of the
        residual that moving the board cannot take up.
        """
        objects, left_px, right_px = s["common"]
        flat = np.asarray(objects, float)

        def predict(pose, lift=0.0):
            R = cv2.Rodrigues(pose[:3])[0]
            board = flat @ R.T + pose[3:] + np.outer(lifted + lift, R[:, 2])
            return np.hstack([rig.project(board, "left"), rig.project(board, "right")]).ravel()

        pose = np.concatenate([np.ravel(rvec), np.ravel(tvec)]).astype(float)
        base = predict(pose)
        residual = base - np.hstack([left_px, right_px]).ravel()
        response = ((predict(pose, 1e-3) - base) / 1e-3).reshape(-1, 4)  # px per mm of height, per corner
        J_c = (response[:, :, None] * terms[:, None, :]).reshape(-1, terms.shape[1])
        steps = np.array([1e-6] * 3 + [1e-4] * 3)
        J_p = np.column_stack([(predict(pose + step) - base) / step[i] for i, step in enumerate(np.diag(steps))])
        J_c = J_c - J_p @ np.linalg.lstsq(J_p, J_c, rcond=None)[0]
        return J_c.T @ J_c, -J_c.T @ residual

    def refit(self, rig: StereoRig, sets, board_poses) -> None:
        """One Gauss-Newton step of the coefficients given the rig and poses; places the views first."""
        if any(p is None for p in self.placements):
            self._place(rig, sets, board_poses)
        A, b = np.zeros((7, 7)), np.zeros(7)
        for k, (s, (rvec, tvec)) in enumerate(zip(sets, board_poses)):
            if self.placements[k] is None:
                continue
            xy = np.asarray(s["common"][0], float)[:, :2]
            a_k, b_k = self._normal_equations(rig, s, rvec, tvec, self._terms(k, xy), self.heights(k, xy))
            A, b = A + a_k, b + b_k
        self.coefficients = self.coefficients + np.linalg.lstsq(A, b, rcond=None)[0]

    def _place(self, rig, sets, board_poses):
        """Place each view by the symmetry and offset that best match its own fitted height to the reference's."""
        terms = [_height_terms(np.asarray(s["common"][0], float)[:, :2], self.centre, self.half) for s in sets]
        own = [np.linalg.lstsq(*self._normal_equations(rig, s, rvec, tvec, view_terms, np.zeros(len(view_terms))),
                               rcond=None)[0] for s, (rvec, tvec), view_terms in zip(sets, board_poses, terms)]
        for k, s in enumerate(sets):
            if self.placements[k] is not None:
                continue
            xy = np.asarray(s["common"][0], float)[:, :2]
            mine = terms[k] @ own[k]
            misfits = [(np.sum((mine - self.placed_terms(xy, M, t) @ own[self.reference]) ** 2), i, (M, t))
                       for i, (M, t) in enumerate(self._candidates(xy))]
            self.placements[k] = min(misfits)[2] if misfits else None


def epipolar_px(rig: StereoRig, sets) -> float:
    """Mean distance (px, undistorted) of corners to the epipolar lines of their partners, both ways."""
    left = np.concatenate([rig.undistort(s["common"][1], "left") for s in sets])
    right = np.concatenate([rig.undistort(s["common"][2], "right") for s in sets])
    tx = np.array([[0, -rig.T[2], rig.T[1]], [rig.T[2], 0, -rig.T[0]], [-rig.T[1], rig.T[0], 0]])
    F = np.linalg.inv(rig.K_right).T @ tx @ rig.R @ np.linalg.inv(rig.K_left)
    hl, hr = np.column_stack([left, np.ones(len(left))]), np.column_stack([right, np.ones(len(right))])
    lines_r, lines_l = hl @ F.T, hr @ F
    d_r = np.abs(np.sum(lines_r * hr, axis=1)) / np.linalg.norm(lines_r[:, :2], axis=1)
    d_l = np.abs(np.sum(lines_l * hl, axis=1)) / np.linalg.norm(lines_l[:, :2], axis=1)
    return float(np.mean(np.concatenate([d_l, d_r])))


def _drop_outlier_corners(sets, image_size, factor, board_shape=True) -> int:
    """Drop, in place, common corners whose stereo residual exceeds ``factor`` times the RMS."""
    rig, rms, _, poses, boards = _calibrate(sets, image_size, CAMERA_MODELS[_ROUGH], poses=True,
                                            board_shape=board_shape)
    dropped = 0
    for s, (rvec, tvec), fitted in zip(sets, poses, boards):
        objects, left_px, right_px = s["common"]
        board = fitted.astype(float) @ cv2.Rodrigues(rvec)[0].T + np.ravel(tvec)
        residual = np.maximum(np.linalg.norm(rig.project(board, "left") - left_px, axis=1),
                              np.linalg.norm(rig.project(board, "right") - right_px, axis=1))
        keep = residual <= factor * rms
        if keep.sum() >= 6:
            s["common"] = (objects[keep], left_px[keep], right_px[keep])
            dropped += int((~keep).sum())
    return dropped


def implausible(rig: StereoRig, *, max_pp_offset: float = 0.15, max_aspect: float = 0.01,
                max_distortion: float = 5.0) -> str | None:
    """Why a calibration is not a model of a microscope, or None when it is plausible.

    Parameters
    ----------
    rig : StereoRig
    max_pp_offset : float
        Largest distance of a principal point from the image centre, as a
        fraction of the image width (x) and height (y).
    max_aspect : float
        Largest relative difference of fx and fy.
    max_distortion : float
        Largest magnitude of any distortion coefficient.
    """
    size = np.asarray(rig.image_size, float)
    for side, K, dist in (("left", rig.K_left, rig.dist_left), ("right", rig.K_right, rig.dist_right)):
        offset = np.abs(K[:2, 2] - (size - 1) / 2) / size
        if np.any(offset > max_pp_offset):
            return f"{side} principal point ({K[0, 2]:.0f}, {K[1, 2]:.0f}) px is off the central region"
        if abs(K[0, 0] / K[1, 1] - 1) > max_aspect:
            return f"{side} fx/fy = {K[0, 0] / K[1, 1]:.3f}"
        if np.max(np.abs(dist)) > max_distortion:
            return f"{side} distortion coefficient {np.ravel(dist)[np.abs(dist).argmax()]:.3g}"
    return None


def _select_model(sets, image_size, models, folds, min_gain, plausibility, board_shape=True):
    """Stepwise over the plausible models: a later one must cut the held-out error by ``min_gain``.

    Returns the chosen name, the held-out RMS px per model tried and the
    reason each implausible model was set aside.
    """
    fold_of = np.arange(len(sets)) % min(folds, len(sets))
    scores, set_aside, chosen = {}, {}, None
    for name in models:
        reason = implausible(_calibrate(sets, image_size, CAMERA_MODELS[name], board_shape=board_shape)[0],
                             **plausibility)
        if reason:
            set_aside[name] = reason
            continue
        errors = []
        for fold in np.unique(fold_of):
            train = [s for s, f in zip(sets, fold_of) if f != fold]
            rig = _calibrate(train, image_size, CAMERA_MODELS[name], board_shape=board_shape)[0]
            errors += [board_fit_px(rig, *s["common"]) for s, f in zip(sets, fold_of) if f == fold]
        scores[name] = float(np.sqrt(np.mean(np.square(errors))))
        if chosen is None or scores[name] < scores[chosen] * (1 - min_gain):
            chosen = name
    if chosen is None:
        raise io.InputError("no candidate camera model is physically plausible: "
                            + "; ".join(f"{name}: {why}" for name, why in set_aside.items()))
    return chosen, scores, set_aside


def calibrate_detections(
    detections: dict,
    square_mm: float,
    *,
    source: str = "calibration images",
    models: tuple[str, ...] = DEFAULT_MODELS,
    model: str | None = None,
    folds: int = 3,
    min_gain: float = 0.03,
    reject_factor: float = 4.0,
    reject_min_px: float = 0.5,
    corner_factor: float = 3.0,
    max_pp_offset: float = 0.15,
    max_aspect: float = 0.01,
    max_distortion: float = 5.0,
    board_shape: bool = True,
) -> tuple[StereoRig, dict]:
    """Calibrate the stereo rig from boards found by :func:`detect_pairs`.

    Parameters
    ----------
    detections : dict
        From :func:`detect_pairs`.
    square_mm : float
        Edge of one square, mm.
    source : str
        The folder, for messages.
    models : tuple of str
        Candidate models (keys of :data:`CAMERA_MODELS`), simplest first.
    model : str, optional
        Use this model and skip the held-out selection.
    folds : int
        Folds of the leave-views-out model selection.
    min_gain : float
        Relative drop of the held-out error a freer model must bring.
    reject_factor, reject_min_px : float
        A pair whose reprojection RMS exceeds both ``reject_factor`` times
        the median pair's and ``reject_min_px`` is rejected.
    corner_factor : float
        A corner whose residual exceeds this times the RMS is dropped (a
        worn print misplaces single corners).
    max_pp_offset, max_aspect, max_distortion : float
        A candidate model outside these bounds is set aside (see
        :func:`implausible`) before the held-out comparison.
    board_shape : bool
        Fit the printed board's height as one smooth surface for all views
        (:class:`_BoardShape`); False takes the board as flat.

    Returns
    -------
    rig : StereoRig
    report : dict
        ``rms_px``, ``epipolar_px``, ``rms_left_px``, ``rms_right_px``,
        ``board_height_mm`` (largest height of the fitted board at a corner),
        ``pairs_used`` (list of n), ``partial`` (n of pairs with partial
        boards), ``skipped``, ``rejected`` (``{"n", "reason"}``), ``model``,
        ``model_flags``, ``held_out_px`` (per candidate model),
        ``implausible`` (model: reason), ``image_size``.

    Raises
    ------
    InputError
        Fewer than 3 usable pairs, or no plausible candidate model.
    """
    views, skipped, image_size = detections["views"], list(detections["skipped"]), detections["image_size"]

    def enough(count):
        if count < 3:
            pairs_by_reason: dict[str, list[str]] = {}
            for item in skipped:
                pairs_by_reason.setdefault(item["reason"], []).append(str(item["n"]))
            reasons = "; ".join(f"{', '.join(ns)}: {why}" for why, ns in pairs_by_reason.items()) or "none found"
            board = detections.get("inner_corners")
            hint = "" if board is None else (
                f"; check that the board has {size_name(tuple(board))} inner corners (checkerboard.inner_corners in "
                "session.yaml, --board for tremor calibrate)")
            raise io.InputError(f"{source}: only {count} usable calibration pairs, at least 3 needed ({reasons}){hint}")

    enough(len(views))
    cameras = {side: _mono([{side: (v[side][0].astype(np.float32), v[side][1])} for v in views], side, image_size,
                           CAMERA_MODELS[_ROUGH]) for side in ("left", "right")}
    numbering = match_numbering(views, cameras, detections["inner_corners"], square_mm, image_size=image_size)
    for view, right_xy in zip(views, numbering):
        if right_xy is None:
            skipped.append({"n": view["n"], "reason": "partial board: no unambiguous match of its left and right corners "
                                                       "(needs 3 whole-board pairs, and one numbering that fits the rig)"})
    sets = [s for s in _stereo_sets([v for v, r in zip(views, numbering) if r is not None],
                                    [r for r in numbering if r is not None], square_mm)
            if len(s["common"][0]) >= 6]
    enough(len(sets))
    rejected = []
    while True:
        _, _, per_view = _calibrate(sets, image_size, CAMERA_MODELS[_ROUGH], board_shape=board_shape)
        error = per_view.max(axis=1)
        limit = max(reject_factor * np.median(error), reject_min_px)
        worst = int(error.argmax())
        if error[worst] <= limit or len(sets) <= 3:
            break
        rejected.append({"n": sets[worst]["n"], "reason": f"reprojection RMS {error[worst]:.2f} px, above "
                                                          f"{reject_factor:g} x the median pair's {np.median(error):.2f} px"})
        sets.pop(worst)
    dropped = _drop_outlier_corners(sets, image_size, corner_factor, board_shape)
    plausibility = {"max_pp_offset": max_pp_offset, "max_aspect": max_aspect, "max_distortion": max_distortion}
    if model is None:
        model, scores, set_aside = _select_model(sets, image_size, models, folds, min_gain, plausibility, board_shape)
    else:
        scores, set_aside = {}, {}
    rig, rms, per_view, _, boards = _calibrate(sets, image_size, CAMERA_MODELS[model], poses=True,
                                               board_shape=board_shape)
    counts = np.array([len(s["common"][0]) for s in sets])
    side_rms = np.sqrt((per_view ** 2 * counts[:, None]).sum(axis=0) / counts.sum())
    report = {
        "rms_px": rms, "epipolar_px": epipolar_px(rig, sets),
        "board_height_mm": float(max(np.abs(board[:, 2]).max() for board in boards)),
        "rms_left_px": float(side_rms[0]), "rms_right_px": float(side_rms[1]),
        "pairs_used": [s["n"] for s in sets], "partial": [s["n"] for s in sets if s["partial"]],
        "skipped": skipped, "rejected": rejected, "corners_dropped": dropped,
        "model": model, "model_flags": CAMERA_MODELS[model], "held_out_px": scores,
        "implausible": set_aside, "image_size": tuple(image_size), "inner_corners": tuple(detections["inner_corners"]), "square_mm": square_mm,
    }
    return rig, report


def calibrate_folder(
    folder: str | os.PathLike,
    inner_corners: tuple[int, int],
    square_mm: float,
    *,
    partial: bool = True,
    refine: bool = False,
    **params,
) -> tuple[StereoRig, dict]:
    """Calibrate the stereo rig from a folder of checkerboard pairs.

    Parameters
    ----------
    folder : path-like
        Holds ``Left_Imgs``/``Right_Imgs`` (or ``Left_Ims``/``Right_Ims``),
        directly or under ``Calibration/``; images pair by frame number.
    inner_corners : (int, int)
        Inner corners per row, per column.
    square_mm : float
        Edge of one square, mm.
    partial : bool
        Accept partial boards.
    refine : bool
        Refine corners with ``cornerSubPix`` instead of the saddle-point fit
        (see :func:`tremor.board.find_board`).
    **params
        Passed to :func:`calibrate_detections`.

    Returns
    -------
    rig : StereoRig
    report : dict
        See :func:`calibrate_detections`.
    """
    detections = detect_pairs(pairs_in_folder(folder), inner_corners, partial=partial, refine=refine)
    return calibrate_detections(detections, square_mm, source=str(folder), **params)


def write_calibration(path: str | os.PathLike, rig: StereoRig, report: dict, *, session: str, params: dict) -> Path:
    """Write calibration.h5 (contract section 3) with the report's figures as attributes."""
    attrs = {
        "rms_px": report["rms_px"], "image_size": np.asarray(rig.image_size, dtype=int),
        "pairs_used": len(report["pairs_used"]), "epipolar_px": report["epipolar_px"],
        "rms_left_px": report["rms_left_px"], "rms_right_px": report["rms_right_px"],
        "pairs": [int(n) for n in report["pairs_used"]], "partial_pairs": [int(n) for n in report["partial"]],
        "skipped": report["skipped"], "rejected": report["rejected"],
        "model": report["model"], "model_flags": int(report["model_flags"]), "held_out_px": report["held_out_px"],
        "board_height_mm": report["board_height_mm"],
    }
    return io.write_h5(path, rig.to_datasets(), session=session, params=params, attrs=attrs)
