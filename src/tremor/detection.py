"""Marker blobs in every frame: sub-pixel centre, area and score per blob.

The detector is thresholded connected components of the posterior image, found
coarsely on a downsampled frame and refined in small full-resolution windows.
It was chosen over MSER by measurement (``benchmarks/bench_detection.py``,
simulated 640x480, loaded 2-core machine): MSER alone on the full-resolution
posterior costs 5-12 ms per frame, our whole detection of one kind (HSV,
lookup, blobs, refinement, centre) 2.8 ms; and on a posterior image (near 0
or 1) MSER's stable regions are the thresholded components anyway, so it
buys no accuracy. A frame pair's ~40 windows, of both cameras and both kinds,
are measured together (:func:`detect_many`): on windows this small the cost
is mostly per call, and one call for all four instead of one each took the
detection of a pair from 6.5 to 5.2 ms (``benchmarks/bench_detection.py``'s
frames, one thread, best of five rounds in one run). On the same frames,
with the windows laid side by side for OpenCV (its filters pay per image
row), both kinds' coarse candidates from one table lookup, the coarse
windows labelled instead of the whole coarse images, and per-window values
broadcast over flat windows, it went from 5.3-6.4 to 3.7-4.4 ms (a loaded
machine; the same blobs, centres within 5e-7 px). On the demo's S01_manual
(4 tool blobs a frame, and in a third of the pairs one blob 11-23 coarse
pixels wide that made every window its size) windows in two sizes
(:func:`_size_classes`), the windows' HSV conversion as one row and
labelling without stats took it from 4.7-4.9 to 4.0-4.3 ms (best of five,
one run each; tool centres against the truth 0.087/0.098 -> 0.085/0.097 px
median, left/right, background unchanged).

The centre is the centroid of each pixel's marker coverage, unmixed from its
colour, not of its posterior: the posterior of a mixed edge pixel depends on
what the marker mixes with (tissue, the instrument's grey or shaded side), so
a posterior-weighted centroid leans away from the tissue. On simulated
sessions (seeds 1-3) this took the median centre error from 0.20-0.25 to
0.10-0.14 px for tool dots and from 0.10-0.14 to 0.04 px for background
markers, at about a third more detection time.

JPEG keeps one chroma sample per 2x2 pixels, so the unmixed coverage is the
mean of each block, its mass at the block's centre; re-spreading it inside
each block along the interpolated, clipped coverage around
(:func:`_block_detail`) took the median tool centre error on simulated
seeds 1-6 (both conditions, 60 frames) from 0.09-0.14 to 0.08-0.12 px,
background markers unchanged, and the motionless instrument's depth noise
(seeds 1, 4, 5) down by 1-4 %, for ~5 % more detection time. Luma (full
resolution in JPEG) did not help: on the simulated shaft (then rendered,
by a bug, with black flanks and a bright stripe) the luma under a dot's
edge is only guessed from around it, and unmixing it moved tool centres by
-0.013..+0.010 px at best, 0.1-0.2 px worse when trusted.

The surround's colour under a blob's edge is only interpolated, and on a
shaded steel shaft beside tissue it is off by a few per cent of the
marker's chroma: small false coverage over the whole ring, on one side.
With the shaft rendered shaded across its width (the fix of that bug),
the median tool centre error on seeds 4-6 (both conditions, 60 frames)
was 0.10-0.16 px; subtracting a floor of 0.3 from every pixel's coverage
took it to 0.07-0.10 px (0.4: 0.08-0.11; 0.5: 0.10-0.13), background
markers unchanged at 0.04 px; the figures above are from before that fix.
It costs thin, isolated blobs on a flat surround: 2 x 5 px
ellipses on grey, 0.070 px largest error against 0.045 without.

Two dots painted close together merge into one blob under defocus (on a
harsher simulator, 1.3 px of blur, JPEG quality 50: two dots 1.3 mm apart
and 1 mm wide, facing the camera, merged in 43 of 90 frames, and the blob's
centre lay between them, on neither). A blob that narrows between two lobes
is split at its waist (:func:`_touching_halves`), each half's centre its
own coverage's centroid: there both dots were found in 75 of the 90 frames
(32 before). Each lobe must be at least 0.4 of an annotated marker's
median area: without that, slivers of half-hidden dots (12-71 px against
~150) were split in three of the four demo sessions. With it, in the demo
only S02_manual changes: two dots merged in 7 frames (the blob's centre
2.2-3.8 px from either) are found within 0.3 px each. The default
simulator's detections on seeds 1-6 (both conditions, 30 frames) are
unchanged, and no blob of the lab's images is split; the test costs 0.4 ms
of a frame pair's ~7 ms (cProfile, the benchmark's 300-frame session).
"""
from __future__ import annotations

import functools
import logging
import math
import time
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np

from tremor import io
from tremor.colour import ColourModel, fit_colour_model, hsv_index, load_annotations, lut_lookup

log = logging.getLogger(__name__)

BLOB_FIELDS = ("x", "y", "area", "score")
# A window pass's fixed cost in coarse cells' worth of window (see _size_classes):
# on a demo frame pair 0.59 ms a pass plus 0.18 us a cell, one thread.
_PASS_OVERHEAD_CELLS = 3200
CAMERAS = ("left", "right")
# Two touching markers (see _touching_halves): a blob at least this elongated, narrowing between its lobes to at
# most this fraction of the narrower lobe's width, each lobe at least this share of its area and this fraction of
# an annotated marker's (median) area.
_TOUCHING_MIN_ELONGATION = 1.6
_TOUCHING_WAIST = 0.6
_TOUCHING_MIN_SHARE = 0.3
_TOUCHING_MIN_LOBE = 0.4


def _empty_blobs() -> dict[str, np.ndarray]:
    return {name: np.zeros(0) for name in BLOB_FIELDS}


@functools.lru_cache(maxsize=8)
def _moment_basis(size: int) -> np.ndarray:
    """(size * size, 6) columns 1, x, y, x², y², xy of a patch's pixels, from its middle pixel ``size // 2``."""
    span = np.arange(size, dtype=float) - size // 2
    x, y = np.tile(span, size), np.repeat(span, size)
    return np.stack([np.ones_like(x), x, y, x * x, y * y, x * y], axis=1)


def _patch_moments(weights: np.ndarray, x0: np.ndarray, y0: np.ndarray) -> tuple[np.ndarray, ...]:
    """Zeroth, first and central second moments of each (n, P, P) patch whose corner pixel is (x0, y0).

    All sums are one matrix product with the pixel coordinates' powers
    (:func:`_moment_basis`), taken from the patch's middle so that they stay small.
    """
    n, size = weights.shape[:2]
    sums = weights.reshape(n, size * size).astype(float) @ _moment_basis(size)
    m0 = sums[:, 0]
    safe = np.where(m0 > 0, m0, 1)
    mx, my = sums[:, 1] / safe, sums[:, 2] / safe
    cxx = sums[:, 3] / safe - mx**2
    cyy = sums[:, 4] / safe - my**2
    cxy = sums[:, 5] / safe - mx * my
    return m0, x0 + size // 2 + mx, y0 + size // 2 + my, cxx, cyy, cxy


def _strongest_component(candidate: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Keep, in each (n, P, P) window, the 8-connected component of ``candidate`` with most ``seed`` pixels.

    Colour fringes (JPEG chroma subsampling) leave specks next to a marker
    that would bias its shape and centre, and split a marker into stripes at
    a single threshold: growing from the seeds into the weaker candidate
    pixels rejoins them. The windows are labelled in one call, side by side
    with an empty column between them (:func:`_side_by_side`) so that no
    component spans two.
    """
    n, size = candidate.shape[:2]
    # Without stats: connectedComponentsWithStats costs four times as much here,
    # and a component's window is known from its seed pixels.
    count, labels = cv2.connectedComponents(_side_by_side(candidate.view(np.uint8), 1), connectivity=8)
    if count < 2:
        return np.zeros(candidate.shape, bool)
    labels = _unside(labels, n, 1).reshape(n, -1)
    seeded = np.flatnonzero(seed.reshape(n, -1) & candidate.reshape(n, -1))
    label = labels.reshape(-1)[seeded]
    seeds = np.bincount(label, minlength=count)
    window = np.zeros(count, np.int64)
    window[label] = seeded // (size * size)
    present = np.flatnonzero(seeds[1:]) + 1
    order = present[np.lexsort((-seeds[present], window[present]))]
    first = order[np.r_[True, window[order][1:] != window[order][:-1]]]
    best = np.zeros(n, np.int64)
    best[window[first]] = first
    return ((labels == best[:, None]) & (best[:, None] > 0)).reshape(candidate.shape)


def _side_by_side(windows: np.ndarray, gap: int) -> np.ndarray:
    """(n, P, P[, k]) windows as one (P, n * (P + gap)[, k]) image, side by side, ``gap`` zero columns after each.

    OpenCV's filters pay per image row: on windows stacked one above the
    other (P columns) that cost is most of a 3x3 dilation's (67 against
    7.5 us on 35 windows of 29 px).
    """
    n, size = windows.shape[:2]
    channels = windows.shape[3:]
    image = np.zeros((size, n, size + gap) + channels, windows.dtype)
    image[:, :, :size] = windows.transpose(1, 0, 2, *range(3, windows.ndim))
    return image.reshape((size, n * (size + gap)) + channels)


def _unside(image: np.ndarray, n: int, gap: int) -> np.ndarray:
    """The (n, P, P) windows of a :func:`_side_by_side` image."""
    size = image.shape[0]
    return np.ascontiguousarray(image.reshape(size, n, size + gap)[:, :, :size].transpose(1, 0, 2))


def _by_window(image: np.ndarray, n: int) -> np.ndarray:
    """(n,) float32 sums over each window of a :func:`_side_by_side` image."""
    return image.sum(axis=0, dtype=np.float32).reshape(n, -1).sum(axis=1)


def _dilated(mask: np.ndarray, width: int) -> np.ndarray:
    """Dilation of each (n, P, P) bool window by a ``width`` x ``width`` square, not beyond the window."""
    gap = width // 2
    grown = cv2.dilate(_side_by_side(mask.view(np.uint8), gap), np.ones((width, width), np.uint8))
    return _unside(grown, len(mask), gap).view(bool)


def _box_sums(windows: np.ndarray) -> np.ndarray:
    """Sum over the 3x3 neighbourhood of each pixel of (n, P, P) float32 windows, zero beyond each window."""
    sums = cv2.boxFilter(_side_by_side(windows, 1), -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
    return _unside(sums, len(windows), 1)


def _local_background(planes: list[np.ndarray], known: np.ndarray, n: int, steps: int) -> list[np.ndarray]:
    """Each pixel's background colour: the mean over its nearest ``known`` pixels, spread ``steps`` rings inwards.

    Pixels further than ``steps`` from any known pixel (the blob itself,
    whose colour is near the marker's, so that its background matters
    little) get the window's mean background.

    Parameters
    ----------
    planes : list of (P, n * (P + 1)) float32
        Colour channels of ``n`` windows side by side (:func:`_side_by_side`, one gap column).
    known : (P, n * (P + 1)) bool
        Background pixels, none in the gap columns.
    n : int
    steps : int

    Returns
    -------
    list of (P, n * (P + 1)) float32
        The background's channels.
    """
    size = known.shape[0]
    # The weight and the sums of colour times weight: a pixel reached at a
    # step takes the 3x3 sums of its neighbours, so no division until the end.
    weight = known.astype(np.float32)
    layers = [weight] + [plane * weight for plane in planes]
    counts = np.maximum(_by_window(weight, n), 1)
    means = [np.repeat(_by_window(layer, n) / counts, size + 1) for layer in layers[1:]]
    inside = np.ones((size, n, size + 1), np.uint8)
    inside[..., size] = 0
    inside = inside.reshape(size, -1)
    for _ in range(steps):
        reached = cv2.compare(layers[0], 0, cv2.CMP_EQ) & inside
        for layer in layers:
            cv2.add(layer, cv2.boxFilter(layer, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT),
                    dst=layer, mask=reached)
    # Arithmetic, not np.where (several times slower): where nothing spread the sums are 0.
    alone = layers[0] == 0
    weight = np.maximum(layers[0], np.float32(1e-6))
    return [layer / weight + mean * alone for layer, mean in zip(layers[1:], means)]


def _block_means(planes: np.ndarray) -> np.ndarray:
    """Mean over each aligned 2x2 block of (n, P, P) float32 windows (P even), repeated back to full size."""
    n, size = planes.shape[:2]
    means = cv2.resize(planes.reshape(n * size, size), (size // 2, n * size // 2), interpolation=cv2.INTER_AREA)
    return cv2.resize(means, (size, n * size), interpolation=cv2.INTER_NEAREST).reshape(planes.shape)


def _upsampled(blocks: np.ndarray) -> np.ndarray:
    """Bilinear 2x upsampling of (n, B, B) float32 values of 2x2 blocks to (n, 2B, 2B) pixels.

    One resize does all windows: side by side (OpenCV pays per image row),
    each transposed, with a zero column after each (their edges are
    background), so that a window's bottom edge meets zeros and its sides
    the image's edges, as they would with the windows stacked one above the
    other and a zero row after each.
    """
    n, count = blocks.shape[:2]
    image = np.zeros((count, n, count + 1), np.float32)
    image[:, :, :count] = blocks.transpose(2, 0, 1)
    up = cv2.resize(image.reshape(count, -1), (2 * n * (count + 1), 2 * count), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(up.reshape(2 * count, n, 2 * (count + 1))[:, :, :2 * count].transpose(1, 2, 0))


def _block_detail(coverage: np.ndarray) -> np.ndarray:
    """Coverage of (n, P, P) windows (P even, corners on even pixels) re-spread inside JPEG's 2x2 chroma blocks.

    Chroma gives each block's mean coverage only, its mass at the block's
    centre. Inside each block the coverage is given the shape of the
    bilinear interpolation of the blocks around, clipped to 0..1 of the
    blob's full coverage (a blurred marker edge neither overshoots its
    colour nor goes below its background): the clipping bends the ramp
    where a block is crossed by the edge, so the block's mass shifts towards
    the blob's side of it, while each block's mean stays what chroma
    measured.

    Parameters
    ----------
    coverage : (n, P, P) float32
        Unmixed coverage, constant (up to the background's own detail)
        inside each block.

    Returns
    -------
    (n, P, P) float32
        The same block means, re-spread inside the blocks.
    """
    n, size = coverage.shape[:2]
    means = _block_means(coverage)
    blocks = np.ascontiguousarray(means[:, ::2, ::2]).reshape(n, -1)
    # The blob's full coverage: the mean of its blocks above half the highest
    # (near 1, but the marker colour is the core's mean, edge pixels included).
    full = blocks > 0.5 * blocks.max(axis=1)[:, None]
    level = (blocks * full).sum(axis=1) / np.maximum(full.sum(axis=1, dtype=np.float32), 1)
    level = np.maximum(level, np.float32(1e-6))[:, None]
    shape = _upsampled((blocks / level).reshape(n, size // 2, size // 2))
    np.minimum(np.maximum(shape, 0, out=shape), 1, out=shape)
    return (means.reshape(n, -1) + level * (shape - _block_means(shape)).reshape(n, -1)).reshape(n, size, size)


def _coverage(colour: np.ndarray, core: np.ndarray, background: np.ndarray, steps: int, *,
              detail: np.ndarray | None = None) -> np.ndarray:
    """Fraction of each pixel that the marker covers, by unmixing its colour.

    A pixel on a marker's edge is a linear mix of the marker's colour and
    that of what lies beside it (the camera's blur and JPEG's chroma
    subsampling are linear too), so its coverage is where its colour falls
    on the segment from the local background to the marker. Unmixing is on
    chroma (colour minus its grey level): a grey or dark surround (the
    instrument, shadows) has none, so shading does not count as marker.
    Unlike the posterior, this weight is linear in coverage, so its centroid
    is the centroid of the visible marker. JPEG (4:2:0) keeps one chroma
    sample per 2x2 pixels, so chroma gives each block's mean coverage only;
    the windows marked in ``detail`` have it re-spread inside each block
    (:func:`_block_detail`).

    Parameters
    ----------
    colour : (n, P, P, 3) uint8
        BGR windows; with ``detail``, P even and the windows' corners on even
        pixel coordinates (JPEG's chroma blocks).
    core : (n, P, P) bool
        Pixels taken as pure marker (their mean is the marker's colour).
    background : (n, P, P) bool
        Pixels known not to be marker.
    steps : int
        Rings over which the background colour spreads into the blob.
    detail : (n,) bool, optional
        Windows whose coverage is re-spread inside the chroma blocks.

    Returns
    -------
    (n, P, P) float32, >= 0 (0 on ``background``)
    """
    n, size = colour.shape[:2]
    # The windows side by side (:func:`_side_by_side`): OpenCV's filters are
    # cheaper on them, and per-window values broadcast over whole rows.
    blue, green, red = (channel.astype(np.float32) for channel in cv2.split(_side_by_side(colour, 1)))
    # Coordinates in the colour plane normal to grey (orthogonal axes, both
    # scaled by sqrt(2)): a colour's chroma, its difference from its grey level.
    planes = [blue - green, (blue + green - 2 * red) / np.float32(np.sqrt(3))]
    core = _side_by_side(core.view(np.uint8), 1)
    counts = np.maximum(_by_window(core, n), 1)
    markers = [np.repeat(_by_window(plane * core, n) / counts, size + 1) for plane in planes]
    backs = _local_background(planes, _side_by_side(background.view(np.uint8), 1).view(bool), n, steps)
    span = [marker - back for back, marker in zip(backs, markers)]
    along = sum((plane - back) * d for plane, back, d in zip(planes, backs, span))
    length = sum(d * d for d in span)
    # Flat (n, P * P) windows, so that NumPy loops over whole windows, not rows.
    unknown = ~background.reshape(n, -1)
    coverage = _unside(along / np.maximum(length, np.float32(1e-6)), n, 1).reshape(n, -1) * unknown
    coverage = coverage.reshape(n, size, size)
    if detail is not None and detail.any():
        coverage[detail] = _block_detail(coverage[detail])
    return (np.maximum(coverage.reshape(n, -1), 0) * unknown).reshape(n, size, size)


def _windows(image: np.ndarray, x0: np.ndarray, y0: np.ndarray, size: int) -> np.ndarray:
    """The (n, size, size, ...) windows of ``image`` from corners (x0, y0) >= 0; beyond the image, its edge repeats."""
    height, width = image.shape[:2]
    if (x0 + size <= width).all() and (y0 + size <= height).all():
        # Every window of the image as a view, picked in one indexing call.
        every = np.lib.stride_tricks.as_strided(
            image, (height - size + 1, width - size + 1, size, size) + image.shape[2:],
            image.strides[:2] + image.strides, writeable=False)
        return every[y0, x0]
    span = np.arange(size)
    return image[np.minimum(y0[:, None, None] + span[None, :, None], height - 1),
                 np.minimum(x0[:, None, None] + span[None, None, :], width - 1)]


def _candidates(model: ColourModel, binary: np.ndarray, scale: int) -> tuple[np.ndarray, np.ndarray] | None:
    """One image's candidate blobs: coarse boxes (m, 4) (left, top, w, h) and a pixel (m, 2) (x, y) of each.

    ``binary`` is the thresholded coarse posterior (uint8, non-zero: candidate).
    None when there is none.
    """
    # Outer contours give the boxes far cheaper than connectedComponentsWithStats
    # (0.05 against 1 ms on 320x240).
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    boxes = np.array([cv2.boundingRect(contour) for contour in contours]).reshape(-1, 4)
    starts = np.array([contour[0, 0] for contour in contours]).reshape(-1, 2)
    _, _, w, h = boxes.T
    # Loose limits: a coarse box is larger than its blob and blurred by the downsampling.
    longest = 2 * np.sqrt(model.area_max * model.max_elongation / np.pi) + 2 * scale
    keep = (w * h * scale**2 >= 0.5 * model.area_min) & (np.maximum(w, h) * scale <= longest)
    if not keep.any():
        return None
    return boxes[keep], starts[keep]


def _owned(binaries: list[np.ndarray], job_of: np.ndarray, boxes: np.ndarray, starts: np.ndarray,
           bx: np.ndarray, by: np.ndarray, cells: int) -> np.ndarray:
    """Each (cells, cells) coarse window's pixels of its own candidate blob, (n, cells, cells) bool.

    A window holds its blob's whole box, so the blob's 8-connected component
    in the window alone is its component in the image: the windows are
    labelled together, side by side (:func:`_side_by_side`), not the images. Where a
    box is not inside its window (a coarse image larger than the image's
    downsampled size), the images are labelled.
    """
    left, top, w, h = boxes.T
    local = bool(((left >= bx) & (left + w <= bx + cells) & (top >= by) & (top + h <= by + cells)).all())
    blocks, ids = [], []
    for k in np.unique(job_of):
        mine = job_of == k
        labels = binaries[k] if local else cv2.connectedComponents(binaries[k], connectivity=8)[1]
        blocks.append(_windows(labels, bx[mine], by[mine], cells))
        if not local:
            ids.append(labels[starts[mine, 1], starts[mine, 0]])
    blocks = np.concatenate(blocks)
    if local:
        n = len(blocks)
        blocks = _unside(cv2.connectedComponents(_side_by_side(blocks, 1), connectivity=8)[1], n, 1)
        ids = [blocks[np.arange(n), starts[:, 1] - by, starts[:, 0] - bx]]
    return blocks == np.concatenate(ids)[:, None, None]


def detect_blobs(
    model: ColourModel,
    bgr_or_prob: np.ndarray,
    *,
    coarse: np.ndarray | None = None,
    **params: Any,
) -> dict[str, np.ndarray]:
    """The marker blobs of one image.

    Candidate blobs are the connected components of ``posterior >
    coarse_threshold`` on a downsampled image; each is then measured in a
    full-resolution window around it. The blob is the region connected to
    most seeds (``posterior > threshold``) of pixels that are seeds, or next
    to one with a 3x3 mean posterior above ``grow_threshold``; area and shape
    come from that region. The centre is the centroid of the region and a
    ring of ``centre_ring_px`` around it (the partly covered, chroma-blurred
    edge pixels, which carry the sub-pixel information), each pixel weighted
    by the fraction of it the marker covers, unmixed from its chroma and
    re-spread inside JPEG's 2x2 chroma blocks (:func:`_coverage`), less
    ``coverage_floor``; on a probability image, by the posterior.

    Parameters
    ----------
    model : ColourModel
    bgr_or_prob : (h, w, 3) uint8 or (h, w) float
        A BGR image, or a probability image from :func:`colour.probability_image`
        (then searched at full resolution, its values taken as they are).
    coarse : (h/d, w/d) float32, optional
        The coarse probability image, where the caller has it already.
    params
        The detector's settings, see :func:`detect_many`.

    Returns
    -------
    dict of (n,) float arrays
        ``x``, ``y`` (px, pixel centres at integers), ``area`` (px in the
        blob region), ``score`` (mean posterior inside the blob).
    """
    return detect_many([(model, bgr_or_prob, coarse)], **params)[0]


def detect_many(
    jobs: list[tuple[ColourModel, np.ndarray, np.ndarray | None]],
    *,
    threshold: float = 0.5,
    grow_threshold: float = 0.25,
    coarse_threshold: float = 0.3,
    downsample: int = 2,
    window_pad_px: int = 4,
    centre_ring_px: int = 2,
    min_area_px: float = 4.0,
    block_detail_min_px: float | None = 16.0,
    coverage_floor: float = 0.3,
) -> list[dict[str, np.ndarray]]:
    """The blobs of several (model, image) pairs, measured together, as :func:`detect_blobs` finds them.

    The windows of all the images' blobs (a frame pair's, of both marker
    kinds) are measured in one set of whole-array operations per window size
    (one or two, :func:`_size_classes`): on a frame pair's ~40 small windows
    the cost is mostly the per-call overhead of NumPy and OpenCV, so four
    calls' worth of windows cost little more than one.

    Parameters
    ----------
    jobs : list of (ColourModel, image, coarse)
        Each image a BGR (h, w, 3) uint8 image or an (h, w) probability image
        (all of one sort), with its coarse probability image under that
        model, or None to compute it.
    threshold : float
        Posterior above which a pixel seeds a blob.
    grow_threshold : float
        Mean posterior (over 3x3 pixels; on a probability image, the pixel's
        own) above which a pixel next to a seed belongs to its blob.
    coarse_threshold : float
        Posterior above which a downsampled pixel starts a candidate blob; lower
        than ``threshold`` since downsampling mixes a small marker's colour
        with its surround.
    downsample : int
        Factor of the coarse search (BGR input only); markers must stay a few
        pixels wide at this scale.
    window_pad_px : int
        Margin of the full-resolution window around a coarse blob.
    centre_ring_px : int
        Width of the ring of edge pixels around the blob that the centroid
        takes in (a square dilation of this radius).
    min_area_px : float
        Smallest blob region whatever the colour model's ``area_min``: JPEG
        keeps one chroma sample per 2x2 pixels, so a smaller blob's colour is
        not resolved (a model fit to annotations holding a tiny sliver has
        ``area_min`` of 2 px, and lets speckles through).
    block_detail_min_px : float, optional
        Blobs of at least this many pixels have their coverage re-spread
        inside JPEG's 2x2 chroma blocks (:func:`_block_detail`); smaller ones,
        and all with None, keep each block's mean: re-spreading every blob
        (down to ``min_area_px``) moved two slivers of 4 and 6 px on seed 6
        past 3 px from their dots' centres (false detections); none at 8 or
        16 px, and the larger blobs' centres the same.
    coverage_floor : float
        Subtracted from every pixel's unmixed coverage (clipped at 0) before
        the centroid. The surround's colour under the ring is only
        interpolated; on a shaded instrument beside tissue it is off by a
        few per cent of the marker's chroma, and that false coverage, one
        sided, summed over the ring's many pixels, pulls the centre. A floor
        leaves a symmetric blur edge's centroid where it is.

    Returns
    -------
    list of dict of (n,) float arrays
        Per job, as :func:`detect_blobs`.
    """
    is_prob = jobs[0][1].ndim == 2
    if any((image.ndim == 2) != is_prob for _, image, _ in jobs):
        raise ValueError("detect_many: mix of BGR and probability images")
    scale = 1 if is_prob else downsample
    binaries: list[np.ndarray] = [None] * len(jobs)
    shared: dict[int, list[int]] = {}
    for k, (model, image, coarse) in enumerate(jobs):
        if is_prob:
            coarse = np.asarray(image, np.float32)
        elif coarse is None:
            # Jobs on one image share its colour conversion and lookup.
            shared.setdefault(id(image), []).append(k)
            continue
        binaries[k] = (coarse > coarse_threshold).view(np.uint8)
    for ks in shared.values():
        found = _coarse_binaries([jobs[k][0] for k in ks], jobs[ks[0]][1], downsample, coarse_threshold)
        for k, binary in zip(ks, found):
            binaries[k] = binary
    found = [_candidates(model, binary, scale) for (model, _, _), binary in zip(jobs, binaries)]
    present = [k for k, candidates in enumerate(found) if candidates is not None]
    results = [_empty_blobs() for _ in jobs]
    if not present:
        return results
    boxes = np.concatenate([found[k][0] for k in present])
    starts = np.concatenate([found[k][1] for k in present])
    job_of = np.concatenate([np.full(len(found[k][0]), k) for k in present])
    cells = np.ceil((boxes[:, 2:].max(axis=1) * scale + 2 * window_pad_px) / scale).astype(int)
    x, y = np.empty(len(boxes)), np.empty(len(boxes))
    area, score, good = np.empty(len(boxes)), np.empty(len(boxes)), np.empty(len(boxes), bool)
    seconds = []
    for group, group_cells in _size_classes(cells):
        (x[group], y[group], area[group], score[group], good[group], (row, *second)) = _measure(
            jobs, binaries, boxes[group], starts[group], job_of[group], group_cells, scale, is_prob,
            threshold=threshold, grow_threshold=grow_threshold, centre_ring_px=centre_ring_px,
            min_area_px=min_area_px, block_detail_min_px=block_detail_min_px, coverage_floor=coverage_floor)
        seconds.append((job_of[group][row], *second))
    second_job, second_x, second_y, second_area, second_score = (np.concatenate(column) for column in zip(*seconds))
    for k in present:
        mine, theirs = good & (job_of == k), second_job == k
        results[k] = {"x": np.r_[x[mine], second_x[theirs]], "y": np.r_[y[mine], second_y[theirs]],
                      "area": np.r_[area[mine], second_area[theirs]], "score": np.r_[score[mine], second_score[theirs]]}
    return results


def _size_classes(cells: np.ndarray) -> list[tuple[np.ndarray, int]]:
    """The blobs' windows in at most two sizes: (blob indices, window cells) per size.

    All windows of one size are measured in a handful of whole-array
    operations (:func:`_measure`), not a Python loop; but one large blob (a
    marker run into the tinted shadow beside it, two markers touching) would
    make all ~40 windows of a frame pair its size. The split is where the
    pixels saved outweigh a second pass's overhead, counted as
    ``_PASS_OVERHEAD_CELLS`` coarse cells.
    """
    order = np.argsort(cells, kind="stable")
    ordered = cells[order]
    largest = int(ordered[-1])
    n = len(cells)
    # Cost of the first k blobs at their own largest size and the rest at the largest.
    k = np.arange(1, n)
    split = k * ordered[k - 1] ** 2 + (n - k) * largest**2 + _PASS_OVERHEAD_CELLS
    if n < 2 or split.min() >= n * largest**2:
        return [(np.arange(n), largest)]
    best = int(k[np.argmin(split)])
    return [(np.sort(order[:best]), int(ordered[best - 1])), (np.sort(order[best:]), largest)]


def _touching_halves(inside: np.ndarray, elongation: np.ndarray,
                     marker_area: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The windows whose blob is two markers touching, and the first marker's side of the waist between them.

    Defocus merges two dots painted close together (1.3 mm apart and 1 mm wide, under 1.3 px of blur) into one
    blob whose centroid lies between them, on neither. Such a blob is elongated and its width along its long
    axis narrows between two lobes; a single dot seen obliquely is an ellipse, widest in its middle. Each lobe
    must be most of a marker: a dot half hidden or wrapped round the shaft, a thin sliver, can narrow too (on
    the demo's sessions, slivers of 12-71 px against markers of ~150).

    Parameters
    ----------
    inside : (n, P, P) bool
        Each window's blob.
    elongation : (n,) float
        Each blob's ratio of its long to its short axis.
    marker_area : (n,) float
        The median area of an annotated marker of each window's kind, px (NaN: never split).

    Returns
    -------
    index : (p,) int
        The windows holding two touching markers.
    first : (p, P, P) bool
        Each one's pixels on the first marker's side of the waist (the rest are the second's).
    """
    size = inside.shape[1]
    index = np.flatnonzero(elongation >= _TOUCHING_MIN_ELONGATION)
    if not len(index):
        return index, np.zeros((0, size, size), bool)
    blobs = inside[index]
    area, cx, cy, sxx, syy, sxy = _patch_moments(blobs, np.zeros(len(index)), np.zeros(len(index)))
    turn = 0.5 * np.arctan2(2 * sxy, sxx - syy)
    yy, xx = np.mgrid[0:size, 0:size]
    along = ((xx - cx[:, None, None]) * np.cos(turn)[:, None, None]
             + (yy - cy[:, None, None]) * np.sin(turn)[:, None, None])
    # The blob's width at each whole pixel along its long axis (bin b at along = b - size), smoothed over three.
    bins = 2 * size + 1
    # floor, not round: round's halves go to the even neighbour, and along an axis through a pixel edge every
    # column would fall in every other bin.
    slot = np.floor(along + size + 0.5).astype(int) + bins * np.arange(len(index))[:, None, None]
    counts = np.bincount(slot[blobs], minlength=bins * len(index)).reshape(len(index), bins)
    padded = np.pad(counts.astype(float), ((0, 0), (1, 1)))
    width = (padded[:, :-2] + padded[:, 1:-1] + padded[:, 2:]) / 3
    # How far each point lies below the widest point on either side of it: 1 all along an ellipse.
    lobes = np.minimum(np.maximum.accumulate(width, axis=1), np.maximum.accumulate(width[:, ::-1], axis=1)[:, ::-1])
    depth = np.divide(width, lobes, out=np.ones_like(width), where=lobes > 0)
    waist = np.argmin(depth, axis=1)
    first = along < (waist - size)[:, None, None]
    share = (first & blobs).sum(axis=(1, 2)) / np.maximum(area, 1)
    lobe = np.minimum(share, 1 - share)
    touching = ((depth[np.arange(len(index)), waist] <= _TOUCHING_WAIST) & (lobe >= _TOUCHING_MIN_SHARE)
                & (lobe * area >= _TOUCHING_MIN_LOBE * marker_area[index]))
    return index[touching], first[touching]


def _measure(
    jobs: list[tuple[ColourModel, np.ndarray, np.ndarray | None]],
    binaries: list[np.ndarray],
    boxes: np.ndarray,
    starts: np.ndarray,
    job_of: np.ndarray,
    cells: int,
    scale: int,
    is_prob: bool,
    *,
    threshold: float,
    grow_threshold: float,
    centre_ring_px: int,
    min_area_px: float,
    block_detail_min_px: float | None,
    coverage_floor: float,
) -> tuple[np.ndarray, ...]:
    """Measure candidate blobs in (cells * scale)-pixel windows, as :func:`detect_many` describes.

    ``boxes`` (m, 4) and ``starts`` (m, 2) are coarse, ``job_of`` (m,) the
    job of each, sorted. Windows start on the coarse grid, so that each
    window's coarse pixels are a plain block of the coarse image, repeated
    to full resolution.

    Returns
    -------
    x, y, area, score : (m,) float
    good : (m,) bool
        Within the colour model's area and shape limits.
    second : tuple of (p,) arrays
        Blobs that are two markers touching (:func:`_touching_halves`) give
        their first marker in the rows above and their second here: the
        row it shares a window with, x, y, area, score.
    """
    present = np.unique(job_of)
    size = cells * scale
    span = np.arange(size)
    height, width = np.array([image.shape[:2] for _, image, _ in jobs])[job_of].T
    left, top, w, h = boxes.T
    # Windows moved inside the image (still on the coarse grid) are plain slices.
    x0 = np.clip((np.floor(left + w / 2 - cells / 2) * scale).astype(int), 0, np.maximum((width - size) // scale * scale, 0))
    y0 = np.clip((np.floor(top + h / 2 - cells / 2) * scale).astype(int), 0, np.maximum((height - size) // scale * scale, 0))
    valid = ((x0[:, None, None] + span[None, None, :] < width[:, None, None])
             & (y0[:, None, None] + span[None, :, None] < height[:, None, None]))
    own = _owned(binaries, job_of, boxes, starts, x0 // scale, y0 // scale, cells)
    ranges = {k: slice(*np.searchsorted(job_of, [k, k + 1])) for k in present}
    pixels = np.concatenate([_windows(jobs[k][1], x0[ranges[k]], y0[ranges[k]], size) for k in present])
    models = [model for model, _, _ in jobs]
    limits = {name: np.array([getattr(model, name) for model in models], float)[job_of]
              for name in ("area_min", "area_max", "max_elongation", "min_fill", "value_min", "marker_area")}
    if is_prob:
        probability = pixels.astype(np.float32)
        grow = probability
    else:
        # As one row: cvtColor pays per row, and on a stack of narrow windows
        # that was ten times the conversion itself.
        hsv = cv2.cvtColor(pixels.reshape(1, -1, 3), cv2.COLOR_BGR2HSV)
        # Too dark to be a marker: lut_lookup's rule, for all jobs' windows at once.
        value = cv2.extractChannel(hsv, 2).reshape(len(pixels), -1)
        dark = (value < limits["value_min"][:, None]).reshape(pixels.shape[:3])
        hsv = hsv.reshape(pixels.shape)
        index = hsv_index(hsv)
        probability = np.empty(pixels.shape[:3], np.float32)
        for k, mine in ranges.items():
            np.take(models[k].table, index[mine], out=probability[mine])
        probability *= ~dark
        # A decoded frame's chroma is subsampled and quantised: the posterior of
        # single pixels is speckled, that of 3x3 means is not.
        grow = _box_sums(probability) / 9
    near = _dilated(own, 3).repeat(scale, axis=1).repeat(scale, axis=2)
    seeds = probability > threshold
    # Growing bridges the one- or two-pixel gaps that chroma speckle leaves
    # between seeds; beyond a seed's neighbours it would creep into a faintly
    # tinted surround (a shaded holder face) and pull the centre.
    by_seed = _dilated(seeds, 3)
    candidate = ((grow > grow_threshold) & by_seed | seeds) & near & valid
    inside = _strongest_component(candidate, seeds)
    # Chroma subsampling blurs a marker's colour edge over about two pixels: the
    # centroid must take in all of that edge, not just the pixels next to the blob.
    ring = _dilated(inside, 2 * centre_ring_px + 1) & valid
    area, _, _, sxx, syy, sxy = _patch_moments(inside, x0, y0)
    # +1/12: a pixel is a unit square, not a point; keeps 1-pixel-wide blobs finite.
    sxx, syy = sxx + 1 / 12, syy + 1 / 12
    root = np.sqrt(((sxx - syy) / 2) ** 2 + sxy**2)
    high, low = (sxx + syy) / 2 + root, np.maximum((sxx + syy) / 2 - root, 1e-12)
    elongation = np.sqrt(high / low)
    fill = area / (4 * np.pi * np.sqrt(high * low))
    if is_prob:
        weights = probability * ring
    else:
        # Background: beyond the ring and not another blob, or too dark to be a
        # marker (the instrument's shaded side next to its dots).
        background = valid & ((~ring & (grow <= grow_threshold)) | (ring & dark))
        # Detail inside JPEG's 2x2 chroma blocks needs the windows on them (an
        # even downsample keeps them there); a blob of a few pixels is too
        # small for the interpolation between its blocks to mean anything.
        aligned = size % 2 == 0 and not (x0 % 2).any() and not (y0 % 2).any()
        detail = area >= block_detail_min_px if aligned and block_detail_min_px is not None else None
        coverage = _coverage(pixels, inside & seeds, background, centre_ring_px, detail=detail)
        weights = np.maximum(coverage - np.float32(coverage_floor), 0) * ring
    weight, x, y, *_ = _patch_moments(weights, x0, y0)
    score = (probability * inside).sum(axis=(1, 2)) / np.maximum(area, 1)
    smallest = np.maximum(limits["area_min"], min_area_px)
    good = (
        (area >= smallest) & (area <= limits["area_max"])
        & (elongation <= limits["max_elongation"]) & (fill >= limits["min_fill"]) & (weight > 0)
    )
    split, first = _touching_halves(inside, elongation, limits["marker_area"])
    second = (split[:0], np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0))
    if len(split):
        halves = []
        for side in (first, ~first):
            half_weight, half_x, half_y, *_ = _patch_moments(weights[split] * side, x0[split], y0[split])
            half_area = (inside[split] & side).sum(axis=(1, 2)).astype(float)
            half_good = (half_area >= smallest[split]) & (half_area <= limits["area_max"][split]) & (half_weight > 0)
            halves.append((half_x, half_y, half_area, half_good))
        (first_x, first_y, first_area, first_good), (second_x, second_y, second_area, second_good) = halves
        both = first_good & second_good  # else the blob stays as it was measured
        split = split[both]
        x[split], y[split], area[split], good[split] = first_x[both], first_y[both], first_area[both], True
        second = (split, second_x[both], second_y[both], second_area[both], score[split].astype(float))
    return x, y, area.astype(float), score.astype(float), good, second


def _coarse_hsv(bgr: np.ndarray, downsample: int) -> np.ndarray:
    """The frame downsampled by area averaging, in HSV."""
    small = cv2.resize(bgr, None, fx=1 / downsample, fy=1 / downsample, interpolation=cv2.INTER_AREA) if downsample > 1 else bgr
    return cv2.cvtColor(small, cv2.COLOR_BGR2HSV)


def coarse_probability(models: list[ColourModel], bgr: np.ndarray, downsample: int) -> list[np.ndarray]:
    """Posterior images of a downsampled frame for several models, converting the frame once."""
    hsv = _coarse_hsv(bgr, downsample)
    index = hsv_index(hsv)
    return [lut_lookup(model, index, hsv[..., 2]) for model in models]


_BIT_TABLES: dict[tuple, tuple] = {}


def _bit_tables(models: list[ColourModel], threshold: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Lookup tables giving ``lut_lookup(model_k, ...) > threshold`` as bit k of one uint8 per pixel.

    Returns
    -------
    by_colour : (65536,) uint8
        Per :func:`colour.hsv_index` entry, bit k set where model k's posterior is above ``threshold``.
    by_value : (256,) uint8
        Per HSV value, bit k set where model k does not take the pixel as too dark.
    None when bits cannot hold it: more than 8 models, or a threshold below
    the posterior of a dark pixel (0).
    """
    if len(models) > 8 or not threshold >= 0:
        return None
    key = (threshold,) + tuple(id(model.table) for model in models) + tuple(model.value_min for model in models)
    cached = _BIT_TABLES.get(key)
    # The tables are kept with the bits: an id is not reused while they live.
    if cached is None or any(table is not model.table for table, model in zip(cached[0], models)):
        if len(_BIT_TABLES) >= 16:
            _BIT_TABLES.clear()
        by_colour, by_value = np.zeros(65536, np.uint8), np.zeros(256, np.uint8)
        for k, model in enumerate(models):
            by_colour |= (model.table > threshold).view(np.uint8) << k
            by_value |= (np.arange(256) >= model.value_min).view(np.uint8) << k
        cached = _BIT_TABLES[key] = ([model.table for model in models], by_colour, by_value)
    return cached[1], cached[2]


def _coarse_binaries(models: list[ColourModel], bgr: np.ndarray, downsample: int, threshold: float) -> list[np.ndarray]:
    """``coarse_probability(...) > threshold`` of each model, (h/d, w/d) uint8 (non-zero: above).

    One table lookup gives all models' bits (:func:`_bit_tables`): a third of
    the time of the models' posteriors and thresholds.
    """
    tables = _bit_tables(models, threshold)
    if tables is None:
        return [(coarse > threshold).view(np.uint8) for coarse in coarse_probability(models, bgr, downsample)]
    hsv = _coarse_hsv(bgr, downsample)
    bits = np.take(tables[0], hsv_index(hsv))
    bits &= cv2.LUT(cv2.extractChannel(hsv, 2), tables[1])
    return [bits & np.uint8(1 << k) for k in range(len(models))]


def detect_frames(
    models: Mapping[str, ColourModel], frames: list[np.ndarray], *, downsample: int = 2, **params: Any
) -> list[dict[str, dict[str, np.ndarray]]]:
    """The blobs of every marker kind in each BGR frame (a stereo pair's), measured together.

    Each frame's colour conversion is shared by the kinds, and all the
    windows of all frames and kinds are measured at once (:func:`detect_many`).

    Returns
    -------
    list of dict
        Per frame, marker kind to blobs as :func:`detect_blobs` returns them.
    """
    kinds = list(models)
    jobs = [(models[kind], frame, None) for frame in frames for kind in kinds]
    blobs = iter(detect_many(jobs, downsample=downsample, **params))
    return [{kind: next(blobs) for kind in kinds} for _ in frames]


def detect_images(
    color_markers_dir: str | Path, kind: str, image_paths: list[str | Path], **params: Any
) -> list[tuple[Path, dict[str, np.ndarray]]]:
    """Fit one kind's colour model from a ``Color_Markers`` folder and detect its blobs in images.

    ``params`` starting with ``fit_`` go (without the prefix) to
    :func:`colour.fit_colour_model`, the others to :func:`detect_blobs`.

    Returns
    -------
    list of (path, blobs)
        ``blobs`` as :func:`detect_blobs` returns them.
    """
    fit_params = {k[4:]: v for k, v in params.items() if k.startswith("fit_")}
    detect_params = {k: v for k, v in params.items() if not k.startswith("fit_")}
    images, masks, _ = load_annotations(color_markers_dir, kind)
    model = fit_colour_model(images, masks, **fit_params)
    results = []
    for path in map(Path, image_paths):
        image = io.read_image(path)
        if image.shape[:2] != images[0].shape[:2]:
            log.warning(
                "%s is %dx%d, the annotated %s images %dx%d: blob area limits may not fit",
                path, image.shape[1], image.shape[0], kind, images[0].shape[1], images[0].shape[0],
            )
        results.append((path, detect_blobs(model, image, **detect_params)))
    return results


def _check_frame_size(model_name: str, video: Path, frame: np.ndarray, expected: tuple[int, int] | None) -> None:
    if expected is not None and frame.shape[:2] != expected:
        raise io.InputError(
            f"{video}: frames are {frame.shape[1]}x{frame.shape[0]} but the annotated {model_name} images "
            f"are {expected[1]}x{expected[0]} (the contract asks for colour-marker images at the video's size)"
        )


def detect_video(
    left_video: str | Path,
    right_video: str | Path,
    models: Mapping[str, ColourModel],
    *,
    start: int = 0,
    stop: int | None = None,
    image_size: tuple[int, int] | None = None,
    progress_every: float = 0.1,
    check_found: bool = True,
    **params: Any,
) -> dict[str, Any]:
    """Detect every marker kind in every frame of both videos, one frame at a time.

    Parameters
    ----------
    left_video, right_video : path-like
    models : mapping
        Marker kind ("background", "tool") to its ColourModel.
    start, stop : int
        Frame range ``[start, stop)`` (``stop=None``: to the end), to cut a long
        video into chunks.
    image_size : (width, height), optional
        The annotated images' size; frames of another size are an error.
    progress_every : float
        Fraction of the frames between progress lines in the log.
    check_found : bool
        Raise when no background marker is found (see Raises). A chunk of a
        long video passes False: :func:`merge_detections` checks the whole.
    params
        Passed to :func:`detect_blobs`.

    Returns
    -------
    dict
        ``left/<kind>`` and ``right/<kind>`` (nested dicts) of flat arrays
        ``frame`` (int64), ``x``, ``y``, ``area``, ``score``; ``n_frames`` (frames
        in the range), ``start``, ``failed_frames_left``, ``failed_frames_right``
        (int64 frame indices that failed to decode; they have no detections).

    Raises
    ------
    InputError
        Frames of another size than the annotated images, or no background
        marker in any frame of a video (nothing downstream could work).

    Notes
    -----
    When one video holds fewer frames than the other, the common part is
    processed and a warning names both videos and their frame counts: the
    videos are synchronised from their first frame, so a camera that stopped
    early only shortens the session.
    """
    videos = {"left": Path(left_video), "right": Path(right_video)}
    counts = {camera: io.video_info(path)["n_frames"] for camera, path in videos.items()}
    n_total = min(counts.values())
    if counts["left"] != counts["right"]:
        log.warning(
            "%s has %d frames but %s has %d: processing the first %d frames of both",
            videos["left"], counts["left"], videos["right"], counts["right"], n_total,
        )
    stop = n_total if stop is None else min(stop, n_total)
    start = min(max(start, 0), stop)
    n_frames = stop - start
    expected = None if image_size is None else (int(image_size[1]), int(image_size[0]))
    found: dict[str, dict[str, list]] = {camera: {kind: [] for kind in models} for camera in CAMERAS}
    failed: dict[str, list[int]] = {camera: [] for camera in CAMERAS}
    streams = {camera: io.iter_video(path, start, stop) for camera, path in videos.items()}
    step = max(1, int(np.ceil(progress_every * n_frames)))
    began = time.perf_counter()
    for done, ((index, left), (_, right)) in enumerate(zip(streams["left"], streams["right"]), start=1):
        decoded = {}
        for camera, frame in (("left", left), ("right", right)):
            if frame is None:
                log.warning("%s: frame %d failed to decode; no detections for it", videos[camera], index)
                failed[camera].append(index)
                continue
            _check_frame_size("colour-marker", videos[camera], frame, expected)
            decoded[camera] = frame
        for camera, blobs_by_kind in zip(decoded, detect_frames(models, list(decoded.values()), **params)):
            for kind, blobs in blobs_by_kind.items():
                found[camera][kind].append((index, blobs))
        if done % step == 0 or done == n_frames:
            elapsed = time.perf_counter() - began
            log.info("detection: %d/%d frames (%.0f %%), %.1f frame pairs/s", done, n_frames, 100 * done / n_frames, done / elapsed)

    result: dict[str, Any] = {}
    for camera in CAMERAS:
        result[camera] = {}
        for kind in models:
            frames = [np.full(len(blobs["x"]), index, np.int64) for index, blobs in found[camera][kind]]
            group = {"frame": np.concatenate(frames) if frames else np.zeros(0, np.int64)}
            for name in BLOB_FIELDS:
                parts = [blobs[name] for _, blobs in found[camera][kind]]
                group[name] = np.concatenate(parts) if parts else np.zeros(0)
            result[camera][kind] = group
        result[f"failed_frames_{camera}"] = np.array(failed[camera], np.int64)
    result["n_frames"] = n_frames
    result["start"] = start
    result["n_frames_video_left"] = counts["left"]
    result["n_frames_video_right"] = counts["right"]
    if check_found:
        _check_found(result, videos)
    return result


def _check_found(detections: Mapping[str, Any], videos: Mapping[str, Path]) -> None:
    first, last = detections["start"], detections["start"] + detections["n_frames"] - 1
    if not detections["n_frames"]:
        return
    for camera in CAMERAS:
        for kind, group in detections[camera].items():
            if not len(group["frame"]):
                message = f"{videos[camera]}: no {kind} marker found in any of frames {first}..{last}"
                if kind == "background":
                    raise io.InputError(message + " (check the Background colour annotations)")
                log.warning(message)


def chunk_ranges(n_frames: int | None, chunk_frames: int) -> list[dict[str, int | None]]:
    """The frame ranges of the per-frame stage's jobs.

    Parameters
    ----------
    n_frames : int or None
        Frames in the videos; None when not known yet (one job, to the end).
    chunk_frames : int
        Frames per job.

    Returns
    -------
    list of dict
        ``{"start", "stop"}`` per job, ``[start, stop)``; the last one's
        ``stop`` is None, so that it reads to the videos' end.
    """
    count = 1 if n_frames is None else max(1, math.ceil(n_frames / chunk_frames))
    return [{"start": index * chunk_frames, "stop": None if index == count - 1 else (index + 1) * chunk_frames}
            for index in range(count)]


def merge_detections(chunks: list[Mapping[str, Any]], left_video: str | Path, right_video: str | Path) -> dict[str, Any]:
    """Join the detections of consecutive frame ranges into those of the whole range.

    Parameters
    ----------
    chunks : list of mapping
        :func:`detect_video` results (with ``check_found=False``) of
        consecutive ranges, in any order.
    left_video, right_video : path-like
        The videos, named in the messages.

    Returns
    -------
    dict
        As :func:`detect_video` over the union of the ranges: the same arrays,
        bit for bit, as one call over the whole range.

    Raises
    ------
    InputError
        The ranges leave a gap or overlap, or no background marker is found in
        any frame of a video.
    """
    videos = {"left": Path(left_video), "right": Path(right_video)}
    chunks = sorted(chunks, key=lambda chunk: int(chunk["start"]))
    for before, after in zip(chunks, chunks[1:]):
        if int(before["start"]) + int(before["n_frames"]) != int(after["start"]):
            raise io.InputError(
                f"{videos['left']}: detection chunks do not join: one ends at frame "
                f"{int(before['start']) + int(before['n_frames'])}, the next starts at {int(after['start'])}"
            )
    merged: dict[str, Any] = {}
    for camera in CAMERAS:
        merged[camera] = {
            kind: {field: np.concatenate([chunk[camera][kind][field] for chunk in chunks])
                   for field in ("frame", *BLOB_FIELDS)}
            for kind in chunks[0][camera]
        }
        merged[f"failed_frames_{camera}"] = np.concatenate(
            [np.asarray(chunk[f"failed_frames_{camera}"], np.int64) for chunk in chunks])
    merged["n_frames"] = sum(int(chunk["n_frames"]) for chunk in chunks)
    merged["start"] = int(chunks[0]["start"])
    merged["n_frames_video_left"] = chunks[0]["n_frames_video_left"]
    merged["n_frames_video_right"] = chunks[0]["n_frames_video_right"]
    _check_found(merged, videos)
    return merged


def write_detections(path: str | Path, detections: Mapping[str, Any], *, session: str, params: Mapping[str, Any]) -> Path:
    """Write ``detections.h5`` from :func:`detect_video` output."""
    return io.write_h5(path, detections, session=session, params=params)
