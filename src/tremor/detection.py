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
frames, one thread, best of five rounds in one run).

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
"""
from __future__ import annotations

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
CAMERAS = ("left", "right")


def _empty_blobs() -> dict[str, np.ndarray]:
    return {name: np.zeros(0) for name in BLOB_FIELDS}


def _patch_moments(weights: np.ndarray, x0: np.ndarray, y0: np.ndarray) -> tuple[np.ndarray, ...]:
    """Zeroth, first and central second moments of each (n, P, P) patch whose corner pixel is (x0, y0).

    Sums over the patch are products with the pixel coordinates (row and
    column sums, then small matrix products): a few passes over the
    patches instead of one per moment.
    """
    span = np.arange(weights.shape[1], dtype=float)
    m0 = weights.sum(axis=(1, 2), dtype=float)
    safe = np.where(m0 > 0, m0, 1)
    by_column = weights.sum(axis=1, dtype=float)
    by_row = weights.sum(axis=2, dtype=float)
    mx, my = by_column @ span / safe, by_row @ span / safe
    cxx = by_column @ span**2 / safe - mx**2
    cyy = by_row @ span**2 / safe - my**2
    cxy = (weights @ span) @ span / safe - mx * my
    return m0, x0 + mx, y0 + my, cxx, cyy, cxy


def _strongest_component(candidate: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Keep, in each (n, P, P) window, the 8-connected component of ``candidate`` with most ``seed`` pixels.

    Colour fringes (JPEG chroma subsampling) leave specks next to a marker
    that would bias its shape and centre, and split a marker into stripes at
    a single threshold: growing from the seeds into the weaker candidate
    pixels rejoins them. The windows are labelled in one call, stacked with
    an empty row between them so that no component spans two.
    """
    n, size = candidate.shape[:2]
    stacked = np.zeros((n, size + 1, size), np.uint8)
    stacked[:, :size] = candidate
    count, labels, stats, _ = cv2.connectedComponentsWithStats(stacked.reshape(-1, size), connectivity=8)
    if count < 2:
        return np.zeros(candidate.shape, bool)
    labels = labels.reshape(n, size + 1, size)[:, :size]
    seeds = np.bincount(labels[seed & candidate], minlength=count)[1:]
    window = stats[1:, cv2.CC_STAT_TOP] // (size + 1)
    order = np.lexsort((-seeds, window))
    first = order[np.r_[True, window[order][1:] != window[order][:-1]]]
    best = np.zeros(n, np.int64)
    best[window[first]] = np.where(seeds[first] > 0, first + 1, 0)
    return (labels == best[:, None, None]) & (best[:, None, None] > 0)


def _stacked(windows: np.ndarray, gap: int) -> np.ndarray:
    """(n, P, P, ...) windows as one (n * (P + gap), P, ...) image, ``gap`` zero rows after each."""
    n, size = windows.shape[:2]
    stacked = np.zeros((n, size + gap) + windows.shape[2:], windows.dtype)
    stacked[:, :size] = windows
    return stacked.reshape((n * (size + gap),) + windows.shape[2:])


def _box_sums(windows: np.ndarray) -> np.ndarray:
    """Sum over the 3x3 neighbourhood of each pixel of (n, P, P[, k]) float32 windows, zero beyond each window."""
    n, size = windows.shape[:2]
    sums = cv2.boxFilter(_stacked(windows, 1), -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
    return sums.reshape((n, size + 1) + windows.shape[2:])[:, :size]


def _local_background(planes: list[np.ndarray], known: np.ndarray, steps: int) -> list[np.ndarray]:
    """Each pixel's background colour: the mean over its nearest ``known`` pixels, spread ``steps`` rings inwards.

    Pixels further than ``steps`` from any known pixel (the blob itself,
    whose colour is near the marker's, so that its background matters
    little) get the window's mean background.

    Parameters
    ----------
    planes : list of (n, P, P) float32
        Colour channels.
    known : (n, P, P) bool
        Background pixels.
    steps : int

    Returns
    -------
    list of (n, P, P) float32
        The background's channels.
    """
    n, size = known.shape[:2]
    # Stacked windows with a zero row between them, as the weight and the sums
    # of colour times weight: a pixel reached at a step takes the 3x3 sums of
    # its neighbours, so no division until the end.
    sums = np.zeros((n, size + 1, size, 1 + len(planes)), np.float32)
    sums[:, :size, :, 0] = known
    for k, plane in enumerate(planes):
        np.multiply(plane, known, out=sums[:, :size, :, 1 + k])
    counts = np.maximum(known.reshape(n, -1).sum(axis=1, dtype=np.float32), 1)
    means = [(sums[:, :size, :, 1 + k].reshape(n, -1).sum(axis=1) / counts)[:, None, None] for k in range(len(planes))]
    flat = sums.reshape(n * (size + 1), size, -1)
    for _ in range(steps):
        reached = (sums[..., 0] == 0).view(np.uint8)
        reached[:, size] = 0
        cv2.add(flat, cv2.boxFilter(flat, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT),
                dst=flat, mask=reached.reshape(n * (size + 1), size))
    sums = sums[:, :size]
    weight = sums[..., 0]
    spread = weight > 0
    weight = np.maximum(weight, np.float32(1e-6))
    return [np.where(spread, sums[..., 1 + k] / weight, mean) for k, mean in enumerate(means)]


def _block_means(planes: np.ndarray) -> np.ndarray:
    """Mean over each aligned 2x2 block of (n, P, P) float32 windows (P even), repeated back to full size."""
    n, size = planes.shape[:2]
    means = cv2.resize(planes.reshape(n * size, size), (size // 2, n * size // 2), interpolation=cv2.INTER_AREA)
    return cv2.resize(means, (size, n * size), interpolation=cv2.INTER_NEAREST).reshape(planes.shape)


def _upsampled(blocks: np.ndarray) -> np.ndarray:
    """Bilinear 2x upsampling of (n, B, B) float32 values of 2x2 blocks to (n, 2B, 2B) pixels.

    The windows are stacked with a zero block row between them (their edges
    are background), so that one resize does them all.
    """
    n, count = blocks.shape[:2]
    up = cv2.resize(_stacked(blocks, 1), (2 * count, 2 * n * (count + 1)), interpolation=cv2.INTER_LINEAR)
    return up.reshape(n, 2 * (count + 1), 2 * count)[:, :2 * count]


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
    blocks = means[:, ::2, ::2]
    # The blob's full coverage: the mean of its blocks above half the highest
    # (near 1, but the marker colour is the core's mean, edge pixels included).
    top = blocks.reshape(n, -1).max(axis=1)[:, None, None]
    full = blocks > 0.5 * top
    level = ((blocks * full).reshape(n, -1).sum(axis=1)
             / np.maximum(full.reshape(n, -1).sum(axis=1, dtype=np.float32), 1))[:, None, None]
    level = np.maximum(level, np.float32(1e-6))
    shape = np.clip(_upsampled(blocks / level), 0, 1)
    return means + level * (shape - _block_means(shape))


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
    n = colour.shape[0]
    blue, green, red = (colour[..., channel].astype(np.float32) for channel in range(3))
    # Coordinates in the colour plane normal to grey (orthogonal axes, both
    # scaled by sqrt(2)): a colour's chroma, its difference from its grey level.
    planes = [blue - green, (blue + green - 2 * red) / np.float32(np.sqrt(3))]
    counts = np.maximum(core.reshape(n, -1).sum(axis=1, dtype=np.float32), 1)
    markers = [(plane * core).reshape(n, -1).sum(axis=1)[:, None, None] / counts[:, None, None] for plane in planes]
    backs = _local_background(planes, background, steps)
    along = sum((plane - back) * (marker - back) for plane, back, marker in zip(planes, backs, markers))
    length = sum((marker - back) ** 2 for back, marker in zip(backs, markers))
    coverage = np.where(background, np.float32(0), along / np.maximum(length, np.float32(1e-6)))
    if detail is not None and detail.any():
        coverage[detail] = _block_detail(coverage[detail])
    return np.where(background, np.float32(0), np.maximum(coverage, 0))


def _windows(image: np.ndarray, x0: np.ndarray, y0: np.ndarray, size: int) -> np.ndarray:
    """The (n, size, size, ...) windows of ``image`` from corners (x0, y0) >= 0; beyond the image, its edge repeats."""
    height, width = image.shape[:2]
    if (x0 + size <= width).all() and (y0 + size <= height).all():
        return np.stack([image[y:y + size, x:x + size] for x, y in zip(x0, y0)])
    span = np.arange(size)
    return image[np.minimum(y0[:, None, None] + span[None, :, None], height - 1),
                 np.minimum(x0[:, None, None] + span[None, None, :], width - 1)]


def _candidates(model: ColourModel, coarse: np.ndarray, scale: int, coarse_threshold: float):
    """One image's candidate blobs: coarse boxes (m, 4) (left, top, w, h), their ids in the label image, the labels.

    None when there is none.
    """
    binary = (coarse > coarse_threshold).astype(np.uint8)
    # Outer contours give the boxes far cheaper than connectedComponentsWithStats
    # (0.05 against 1 ms on 320x240); the plain labelling tells the blobs apart.
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    _, labels = cv2.connectedComponents(binary, connectivity=8)
    boxes = np.array([cv2.boundingRect(contour) for contour in contours]).reshape(-1, 4)
    starts = np.array([contour[0, 0] for contour in contours]).reshape(-1, 2)
    _, _, w, h = boxes.T
    # Loose limits: a coarse box is larger than its blob and blurred by the downsampling.
    longest = 2 * np.sqrt(model.area_max * model.max_elongation / np.pi) + 2 * scale
    keep = (w * h * scale**2 >= 0.5 * model.area_min) & (np.maximum(w, h) * scale <= longest)
    if not keep.any():
        return None
    return boxes[keep], labels[starts[keep, 1], starts[keep, 0]], labels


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
    kinds) are measured in one set of whole-array operations: on a frame
    pair's ~40 small windows the cost is mostly the per-call overhead of
    NumPy and OpenCV, so four calls' worth of windows cost little more than one.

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
    found = []
    for model, image, coarse in jobs:
        if is_prob:
            coarse = np.asarray(image, np.float32)
        elif coarse is None:
            coarse = coarse_probability([model], image, downsample)[0]
        found.append(_candidates(model, coarse, scale, coarse_threshold))
    present = [k for k, candidates in enumerate(found) if candidates is not None]
    results = [_empty_blobs() for _ in jobs]
    if not present:
        return results
    # One window size for all blobs, so that all windows are measured in a
    # handful of whole-array operations, not a Python loop. Windows start on
    # the coarse grid, so that each window's coarse labels are a plain block of
    # the label image, repeated to full resolution.
    widest = max(int(found[k][0][:, 2:].max()) for k in present)
    cells = int(np.ceil((widest * scale + 2 * window_pad_px) / scale))
    size = cells * scale
    span, cell = np.arange(size), np.arange(cells)
    job_of, x0s, y0s, valids, owns, windows = [], [], [], [], [], []
    for k in present:
        (left, top, w, h), ids, labels = found[k][0].T, found[k][1], found[k][2]
        image = jobs[k][1]
        height, width = image.shape[:2]
        # Windows moved inside the image (still on the coarse grid) are plain slices.
        x0 = np.clip((np.floor(left + w / 2 - cells / 2) * scale).astype(int), 0, max((width - size) // scale * scale, 0))
        y0 = np.clip((np.floor(top + h / 2 - cells / 2) * scale).astype(int), 0, max((height - size) // scale * scale, 0))
        valids.append((x0[:, None, None] + span[None, None, :] < width) & (y0[:, None, None] + span[None, :, None] < height))
        block = labels[np.clip(y0[:, None, None] // scale + cell[None, :, None], 0, labels.shape[0] - 1),
                       np.clip(x0[:, None, None] // scale + cell[None, None, :], 0, labels.shape[1] - 1)]
        owns.append(block == ids[:, None, None])
        windows.append(_windows(image, x0, y0, size))
        job_of.append(np.full(len(x0), k))
        x0s.append(x0)
        y0s.append(y0)
    job_of, x0, y0 = np.concatenate(job_of), np.concatenate(x0s), np.concatenate(y0s)
    valid, own, pixels = np.concatenate(valids), np.concatenate(owns), np.concatenate(windows)
    models = [model for model, _, _ in jobs]
    limits = {name: np.array([getattr(model, name) for model in models], float)[job_of]
              for name in ("area_min", "area_max", "max_elongation", "min_fill", "value_min")}
    if is_prob:
        probability = pixels.astype(np.float32)
        grow = probability
    else:
        hsv = cv2.cvtColor(pixels.reshape(-1, size, 3), cv2.COLOR_BGR2HSV).reshape(pixels.shape)
        index = hsv_index(hsv)
        probability = np.empty(pixels.shape[:3], np.float32)
        for k in present:
            mine = job_of == k
            probability[mine] = lut_lookup(models[k], index[mine], hsv[mine][..., 2])
        # A decoded frame's chroma is subsampled and quantised: the posterior of
        # single pixels is speckled, that of 3x3 means is not.
        grow = _box_sums(probability) / 9
    near = cv2.dilate(own.astype(np.uint8).reshape(-1, cells), np.ones((3, 3), np.uint8)).reshape(-1, cells, cells) > 0
    near = near.repeat(scale, axis=1).repeat(scale, axis=2)
    seeds = probability > threshold
    # Growing bridges the one- or two-pixel gaps that chroma speckle leaves
    # between seeds; beyond a seed's neighbours it would creep into a faintly
    # tinted surround (a shaded holder face) and pull the centre.
    by_seed = cv2.dilate(seeds.astype(np.uint8).reshape(-1, size), np.ones((3, 3), np.uint8)).reshape(seeds.shape) > 0
    candidate = ((grow > grow_threshold) & by_seed | seeds) & near & valid
    inside = _strongest_component(candidate, seeds)
    # Chroma subsampling blurs a marker's colour edge over about two pixels: the
    # centroid must take in all of that edge, not just the pixels next to the blob.
    ring_kernel = np.ones((2 * centre_ring_px + 1,) * 2, np.uint8)
    ring = (cv2.dilate(inside.astype(np.uint8).reshape(-1, size), ring_kernel).reshape(-1, size, size) > 0) & valid
    area, _, _, sxx, syy, sxy = _patch_moments(inside.astype(np.float32), x0, y0)
    # +1/12: a pixel is a unit square, not a point; keeps 1-pixel-wide blobs finite.
    sxx, syy = sxx + 1 / 12, syy + 1 / 12
    root = np.sqrt(((sxx - syy) / 2) ** 2 + sxy**2)
    high, low = (sxx + syy) / 2 + root, np.maximum((sxx + syy) / 2 - root, 1e-12)
    elongation = np.sqrt(high / low)
    fill = area / (4 * np.pi * np.sqrt(high * low))
    if is_prob:
        weights = np.where(ring, probability, 0)
    else:
        # Background: beyond the ring and not another blob, or too dark to be a
        # marker (the instrument's shaded side next to its dots).
        dark = hsv[..., 2] < limits["value_min"][:, None, None]
        background = valid & ((~ring & (grow <= grow_threshold)) | (ring & dark))
        # Detail inside JPEG's 2x2 chroma blocks needs the windows on them (an
        # even downsample keeps them there); a blob of a few pixels is too
        # small for the interpolation between its blocks to mean anything.
        aligned = size % 2 == 0 and not (x0 % 2).any() and not (y0 % 2).any()
        detail = area >= block_detail_min_px if aligned and block_detail_min_px is not None else None
        coverage = _coverage(pixels, inside & seeds, background, centre_ring_px, detail=detail)
        weights = np.where(ring, np.maximum(coverage - np.float32(coverage_floor), 0), 0)
    weight, x, y, *_ = _patch_moments(weights, x0, y0)
    score = (probability * inside).sum(axis=(1, 2)) / np.maximum(area, 1)
    good = (
        (area >= np.maximum(limits["area_min"], min_area_px)) & (area <= limits["area_max"])
        & (elongation <= limits["max_elongation"]) & (fill >= limits["min_fill"]) & (weight > 0)
    )
    for k in present:
        mine = good & (job_of == k)
        results[k] = {"x": x[mine], "y": y[mine], "area": area[mine].astype(float), "score": score[mine].astype(float)}
    return results


def coarse_probability(models: list[ColourModel], bgr: np.ndarray, downsample: int) -> list[np.ndarray]:
    """Posterior images of a downsampled frame for several models, converting the frame once."""
    small = cv2.resize(bgr, None, fx=1 / downsample, fy=1 / downsample, interpolation=cv2.INTER_AREA) if downsample > 1 else bgr
    hsv = cv2.cvtColor(small, cv2.COLOR_BGR2HSV)
    index = hsv_index(hsv)
    return [lut_lookup(model, index, hsv[..., 2]) for model in models]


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
    jobs = [(models[kind], frame, coarse) for frame in frames
            for kind, coarse in zip(kinds, coarse_probability([models[k] for k in kinds], frame, downsample))]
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
