"""Checkerboard corners in the calibration image pairs.

OpenCV's sector-based detector (``cv2.findChessboardCornersSBWithMeta``)
finds the board, whole or, with ``partial``, the part in view grown from a
small seed; each corner is then polished to the image's saddle point, or
with ``refine`` by ``cv2.cornerSubPix``. :func:`detect_pairs` does that for every
numbered pair of a session's Calibration folder and checks the board's size
against the configured one.
"""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from tremor import io

_DETECT_FLAGS = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_LARGER
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-9)


def size_name(shape: tuple[int, int]) -> str:
    """(columns, rows) -> 'COLUMNSxROWS', as a board's inner corners are named."""
    return f"{shape[0]}x{shape[1]}"


def find_board(
    image_grey: np.ndarray,
    inner_corners: tuple[int, int],
    *,
    partial: bool = True,
    refine: bool = False,
    grid_tolerance: float = 0.35,
    checker_min: float = 0.6,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Find a checkerboard, or a part of it grown from a small seed.

    Parameters
    ----------
    image_grey : (h, w) uint8 ndarray
        The image.
    inner_corners : (int, int)
        Inner corners per row and per column (OpenCV ``patternSize``).
    partial : bool
        Where the whole grid is not found, look for a grid grown
        from a 4 x 4 or 5 x 4 seed (a worn print, a board cut by the image edge).
    refine : bool
        Refine the corners with ``cornerSubPix`` (a window of 0.3 square)
        instead of polishing the sector-based detector's own sub-pixel
        corners with a saddle-point fit (:func:`saddle_points`), which
        measured better on the lab's worn print, the OpenCV sample and
        simulated views.
    grid_tolerance : float
        A grid is accepted when a homography fits every corner within this
        fraction of a square (the exhaustive search can skip a column).
    checker_min : float
        A grid is accepted when the squares between its corners alternate
        dark and light this clearly (1 = perfectly, see :func:`_checker_score`);
        on a worn print the exhaustive search can lock onto every other line
        of the board, and those lines are then filled in.

    Returns
    -------
    object_points : (n, 3) float64 ndarray
        Grid coordinates (col, row, 0) of the corners found, in squares. A
        partial board's numbering starts at its own first corner, so its
        offset within the board (and, for a square board, its orientation) is
        unknown.
    image_points : (n, 2) float32 ndarray
        Sub-pixel corner positions, px.
    None
        When no grid is found. The grid found may be larger than
        ``inner_corners`` (``CALIB_CB_LARGER``): the caller checks its size.
    """
    # The exhaustive search is slow and, on a whole board, can return a
    # spurious larger grid: only the partial-board fallback uses it.
    # Equalising the histogram moves the corners on a worn JPEG print (lab
    # held-out edge sd 0.042 vs 0.051 mm), so the raw image comes first; it is
    # trusted only with the configured size, as it can return a spurious larger
    # grid (OpenCV sample left04).
    configured = {tuple(inner_corners)[::-1], tuple(inner_corners)}
    attempts = [(tuple(inner_corners), cv2.CALIB_CB_LARGER, True), (tuple(inner_corners), _DETECT_FLAGS, False)]
    if partial:
        # Small seeds grown with CALIB_CB_LARGER; the detector's growth is fragile, so a few seeds.
        attempts += [(seed, _DETECT_FLAGS | cv2.CALIB_CB_EXHAUSTIVE, False) for seed in ((4, 4), (5, 4), (4, 5))]
    for seed, flags, exact in attempts:
        found, corners, meta = cv2.findChessboardCornersSBWithMeta(image_grey, seed, flags)
        if not found or (exact and tuple(meta.shape) not in configured):
            continue
        grid = corners.reshape(meta.shape + (2,)).astype(np.float32)
        if _checker_score(image_grey, grid) < checker_min:
            grid = _insert_skipped_lines(image_grey, grid, checker_min)
        if grid is not None and _is_grid(grid, grid_tolerance):
            break
    else:
        return None
    rows, cols = grid.shape[:2]
    corners = grid.reshape(-1, 1, 2)
    if refine:
        corners = cv2.cornerSubPix(image_grey, corners, (_subpix_half(grid),) * 2, (-1, -1), _SUBPIX_CRITERIA)
    else:
        corners = saddle_points(image_grey, corners.reshape(-1, 2), max(2, round(0.25 * _spacing(grid))))
    grid_rows, grid_cols = np.mgrid[0:rows, 0:cols]
    object_points = np.column_stack([grid_cols.ravel(), grid_rows.ravel(), np.zeros(rows * cols)]).astype(float)
    return object_points, corners.reshape(-1, 2)


def _spacing(grid: np.ndarray) -> float:
    """Median distance (px) of neighbouring (rows, cols, 2) corners along the denser axis."""
    return float(min(np.median(np.linalg.norm(np.diff(grid, axis=axis), axis=2)) for axis in (0, 1)
                     if grid.shape[axis] > 1))


def _subpix_half(grid: np.ndarray) -> int:
    """cornerSubPix half-window for (rows, cols, 2) corners: well inside one square, so the neighbours stay out."""
    return int(np.clip(0.3 * _spacing(grid), 2, 11))


def saddle_points(image_grey: np.ndarray, corners: np.ndarray, half: int, iterations: int = 3) -> np.ndarray:
    """Corners moved to the saddle point of a quadratic fitted to the smoothed image around each.

    Within about a quarter square of a checkerboard corner the blurred image
    is a saddle; a Gaussian-weighted least-squares quadratic uses every pixel
    of the window, so it averages JPEG blocking and worn ink better than the
    detector's own fit or ``cornerSubPix`` (lab held-out edge sd 0.038 vs
    0.042 and 0.097 mm; RMS 1.21 vs 1.23 and 1.30 px, on a flat board).

    Parameters
    ----------
    image_grey : (h, w) uint8 ndarray
    corners : (n, 2) ndarray
        Starting corners, px.
    half : int
        Half-width of the window, px; the blur's sigma is a quarter of it.
    iterations : int
        Re-centred fits.

    Returns
    -------
    (n, 2) float32 ndarray
        The corners, px. A corner stays where it was where its window leaves
        the image, the fit is not a saddle, or the step exceeds ``half / 2``.
    """
    points = np.asarray(corners, dtype=np.float64).reshape(-1, 2).copy()
    if len(points) == 0:
        return points.astype(np.float32)
    smooth = cv2.GaussianBlur(image_grey.astype(np.float32), (0, 0), half / 4)
    offsets = np.arange(-half, half + 1, dtype=np.float64)
    dx, dy = (grid.ravel() for grid in np.meshgrid(offsets, offsets))
    design = np.column_stack([np.ones_like(dx), dx, dy, dx * dx, dx * dy, dy * dy])
    weighted = design * np.exp(-(dx ** 2 + dy ** 2) / (2 * (half / 1.5) ** 2))[:, None]
    fit = np.linalg.solve(design.T @ weighted, weighted.T)
    size = np.array(image_grey.shape[::-1], float)
    for _ in range(iterations):
        inside = np.all((points - half >= 0) & (points + half <= size - 1), axis=1)
        values = cv2.remap(smooth, (points[:, :1] + dx).astype(np.float32), (points[:, 1:] + dy).astype(np.float32),
                           cv2.INTER_LINEAR)
        c = values.astype(np.float64) @ fit.T
        hessian = np.stack([np.stack([2 * c[:, 3], c[:, 4]], -1), np.stack([c[:, 4], 2 * c[:, 5]], -1)], -2)
        saddle = inside & (np.linalg.det(hessian) < 0)
        step = np.zeros_like(points)
        step[saddle] = -np.linalg.solve(hessian[saddle], c[saddle, 1:3, None])[..., 0]
        move = saddle & (np.linalg.norm(step, axis=1) < half / 2)
        points[move] += step[move]
    return points.astype(np.float32)


def _checker_score(image_grey: np.ndarray, grid: np.ndarray) -> float:
    """How clearly the cells between (rows, cols, 2) corners alternate dark and light, 0 to 1.

    A grid that skips every other line puts its cell centres on the edges
    between squares, where the image is neither dark nor light: near 0.
    """
    grid = grid.astype(np.float64)
    centres = ((grid[:-1, :-1] + grid[1:, :-1] + grid[:-1, 1:] + grid[1:, 1:]) / 4).astype(np.float32)
    box = 2 * max(1, int(0.15 * _spacing(grid))) + 1
    means = cv2.remap(cv2.blur(image_grey, (box, box)).astype(np.float32), centres[..., 0], centres[..., 1],
                      cv2.INTER_LINEAR)
    deviation = means - np.median(means)
    parity = (-1.0) ** np.add.outer(np.arange(means.shape[0]), np.arange(means.shape[1]))
    total = np.abs(deviation).sum()
    return float(abs((deviation * parity).sum()) / total) if total > 0 else 0.0


def _insert_skipped_lines(image_grey: np.ndarray, grid: np.ndarray, checker_min: float) -> np.ndarray | None:
    """(rows, cols, 2) corners with the lines skipped along one axis put back, or None.

    OpenCV has no way to ask the detector for every line, so the midpoints of
    neighbouring corners are refined with ``cornerSubPix``; the result must
    pass the checker test that the input failed.
    """
    for axis in (0, 1):
        along = np.moveaxis(grid, axis, 0)
        if len(along) < 2:
            continue
        dense = np.empty((2 * len(along) - 1,) + along.shape[1:], np.float32)
        dense[0::2] = along
        middle = ((along[:-1] + along[1:]) / 2).reshape(-1, 1, 2).astype(np.float32)
        half = _subpix_half(grid)
        dense[1::2] = cv2.cornerSubPix(image_grey, middle, (half, half), (-1, -1), _SUBPIX_CRITERIA).reshape(along[1:].shape)
        dense = np.moveaxis(dense, 0, axis)
        if _checker_score(image_grey, dense) >= checker_min:
            return np.ascontiguousarray(dense)
    return None


def _is_grid(corners: np.ndarray, tolerance: float) -> bool:
    """Whether (rows, cols, 2) corners lie on a homography of their grid within ``tolerance`` squares."""
    rows, cols = corners.shape[:2]
    grid = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), -1).reshape(-1, 2).astype(np.float64)
    pixels = corners.reshape(-1, 2).astype(np.float64)
    H, _ = cv2.findHomography(grid, pixels)
    if H is None:
        return False
    fitted = cv2.perspectiveTransform(grid.reshape(-1, 1, 2), H).reshape(-1, 2)
    spacing = np.median(np.linalg.norm(np.diff(corners, axis=1), axis=2))
    return bool(np.linalg.norm(fitted - pixels, axis=1).max() < tolerance * spacing)


def _grid_shape(object_points: np.ndarray) -> tuple[int, int]:
    """(cols, rows) of a grid found by :func:`find_board`."""
    return int(object_points[:, 0].max()) + 1, int(object_points[:, 1].max()) + 1


def pairs_in_folder(folder: str | os.PathLike) -> list[tuple[int, Path, Path]]:
    """The calibration pairs of a folder: ``(n, left_path, right_path)`` by frame number.

    Raises
    ------
    InputError
        When the folder has no calibration folders or they hold no images.
    """
    left_dir, right_dir = io.calibration_folders(folder)
    left, right = io.numbered_images(left_dir), io.numbered_images(right_dir)
    if not left and not right:
        raise io.InputError(f"{folder}: no calibration images in {left_dir.name}/ and {right_dir.name}/ "
                            f"(expected <n>.png/.jpg/... files)")
    return [(n, left.get(n), right.get(n)) for n in sorted(set(left) | set(right))]


def detect_pairs(
    pairs: list[tuple[int, Path | None, Path | None]],
    inner_corners: tuple[int, int],
    *,
    partial: bool = True,
    refine: bool = False,
) -> dict:
    """Find the board in every calibration pair.

    Parameters
    ----------
    pairs : list of (n, left_path, right_path)
        Explicit pairs (see :func:`pairs_in_folder`); a missing image is None.
    inner_corners : (int, int)
        Configured board (OpenCV ``patternSize``).
    partial : bool
        Accept partial boards.
    refine : bool
        Refine corners with ``cornerSubPix`` instead of the saddle-point fit
        (see :func:`find_board`).

    Returns
    -------
    dict
        ``views``: list of ``{"n", "left", "right", "partial"}`` with
        ``(object_points, image_points)`` per side (board units); ``skipped``: list of ``{"n",
        "reason"}``; ``image_size``: (w, h); ``inner_corners``.

    Raises
    ------
    InputError
        An unreadable image, left and right of different sizes, or a board
        of another size than configured in most views (the message names it).
    """
    inner_corners = tuple(int(v) for v in inner_corners)
    views, skipped, image_size, shapes = [], [], None, []
    for n, left_path, right_path in pairs:
        if left_path is None or right_path is None:
            skipped.append({"n": n, "reason": f"no {'left' if left_path is None else 'right'} image"})
            continue
        left_image, right_image = io.read_image(left_path, grey=True), io.read_image(right_path, grey=True)
        if left_image.shape != right_image.shape:
            raise io.InputError(f"{left_path} is {left_image.shape[1]}x{left_image.shape[0]} but {right_path} is "
                                f"{right_image.shape[1]}x{right_image.shape[0]}: left and right images must have the same size")
        size = (left_image.shape[1], left_image.shape[0])
        if image_size is not None and size != image_size:
            raise io.InputError(f"{left_path} is {size[0]}x{size[1]}, but earlier calibration images are "
                                f"{image_size[0]}x{image_size[1]}: all calibration images must have the same size")
        image_size = size
        found = {side: find_board(image, inner_corners, partial=partial, refine=refine)
                 for side, image in (("left", left_image), ("right", right_image))}
        shapes += [_grid_shape(f[0]) for f in found.values() if f is not None]
        missing = [side for side, f in found.items() if f is None]
        if missing:
            skipped.append({"n": n, "reason": f"board not found in the {' and '.join(missing)} image"})
        else:
            whole = all(len(f[0]) == inner_corners[0] * inner_corners[1] for f in found.values())
            views.append({"n": n, **found, "partial": not whole})
    _check_board_size(shapes, inner_corners, len(pairs), pairs)
    return {"views": views, "skipped": skipped, "image_size": image_size, "inner_corners": inner_corners}


def _check_board_size(shapes, inner_corners, n_pairs, pairs) -> None:
    if not pairs:
        return
    folder = os.path.commonpath([str(p) for pair in pairs for p in pair[1:] if p is not None])
    configured = {inner_corners, inner_corners[::-1]}
    larger = [s for s in shapes if s[0] * s[1] > inner_corners[0] * inner_corners[1]
              or max(s) > max(inner_corners)]
    full = [s for s in shapes if s in configured]
    if shapes and (len(larger) >= len(shapes) / 2 or len(full) < max(1, 2 * n_pairs) / 4):
        found, count = max(((s, shapes.count(s)) for s in set(shapes)), key=lambda sc: sc[1])
        if found not in configured and count >= len(shapes) / 2:
            raise io.InputError(
                f"{folder}: the checkerboard has {size_name(found)} inner corners in {count} of {2 * n_pairs} "
                f"images, not the configured {size_name(inner_corners)}; set checkerboard.inner_corners to "
                f"[{found[0]}, {found[1]}]")
