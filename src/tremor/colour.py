"""Colour models of the markers: from annotated images to a per-pixel marker probability.

Per marker kind (background = blue, tool = green) a Gaussian mixture models the
(hue, saturation) of the annotated marker pixels and a smoothed histogram
models the other pixels of the same images, so that the value detection reads is the
posterior probability of "marker". Hue is an angle, so both mixtures live on
the hue-saturation disc, ``(s cos h, s sin h)``: red sits at one place, not at
both ends of an axis, and hue matters less as saturation drops, as it should.

Detection never evaluates a mixture per pixel: :func:`fit_colour_model` tabulates
the posterior for every OpenCV (hue, saturation) pair once, a (180, 256) lookup
table.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np
from scipy import ndimage
from scipy.stats import multivariate_normal
from sklearn.mixture import GaussianMixture

from tremor import io

log = logging.getLogger(__name__)

KIND_FOLDERS = {"background": "Background", "tool": "Tool"}
N_HUE, N_SAT = 180, 256


@dataclass
class ColourModel:
    """A marker kind's colour model and the blob limits learnt from its masks.

    Attributes
    ----------
    histogram : (180, 256) float64
        Counts of the annotated marker pixels per OpenCV (hue, saturation).
    gmm_means, gmm_covariances, gmm_weights : (k, 2), (k, 2, 2), (k,)
        The marker mixture on the hue-saturation disc (saturation scaled to 0..1).
    nonmarker_histogram : (180, 256) float64
        Smoothed counts of the non-marker pixels of the same images (those
        bright enough), per (hue, saturation).
    uniform_weight : float
        Weight of a uniform density on the disc mixed into the non-marker model,
        so that colours seen in no training image are not called markers.
    prior : float
        Fraction of marker pixels among the bright-enough training pixels.
    lut : (180, 256) float32
        Posterior probability of "marker" per (hue, saturation).
    value_min : float
        Pixels darker than this (HSV value, 0..255) are never markers.
    area_min, area_max : float
        Blob area limits in pixels, at the annotated images' resolution.
    max_elongation : float
        Largest ratio of a blob's principal axes.
    min_fill : float
        Smallest ratio of a blob's area to that of its moment ellipse.
    marker_area : float
        Median area of the annotated markers, px (NaN in a model stored
        before it was kept).
    n_components : int
        Number of marker mixture components used.
    bic_components, bic : (j,) int, (j,) float
        The component counts tried and their BIC (empty when forced).
    """

    histogram: np.ndarray
    gmm_means: np.ndarray
    gmm_covariances: np.ndarray
    gmm_weights: np.ndarray
    nonmarker_histogram: np.ndarray
    uniform_weight: float
    prior: float
    lut: np.ndarray
    value_min: float
    area_min: float
    area_max: float
    max_elongation: float
    min_fill: float
    n_components: int
    bic_components: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    bic: np.ndarray = field(default_factory=lambda: np.zeros(0))
    marker_area: float = float("nan")
    table: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # The lut re-ordered for :func:`hsv_index`: entry s * 256 + h.
        table = np.zeros((N_SAT, 256), np.float32)
        table[:, :N_HUE] = np.asarray(self.lut, np.float32).T
        self.table = table.ravel()

    def to_datasets(self) -> dict[str, Any]:
        """The model as datasets for one HDF5 group (``markers.h5`` background/ or tool/)."""
        return {name: np.asarray(getattr(self, name)) for name in _STORED}

    @classmethod
    def from_group(cls, group: Mapping[str, Any]) -> "ColourModel":
        """Rebuild a model from :meth:`to_datasets` output (or an HDF5 group read back)."""
        missing = [name for name in _STORED if name not in group and name not in _LATER]
        if missing:
            raise io.InputError(f"colour model group lacks {', '.join(missing)}")
        values = {name: np.asarray(group[name]) for name in _STORED if name in group}
        for name in ("uniform_weight", "prior", "value_min", "area_min", "area_max", "max_elongation", "min_fill",
                     *(name for name in _LATER if name in values)):
            values[name] = float(values[name])
        values["n_components"] = int(values["n_components"])
        values["lut"] = values["lut"].astype(np.float32)
        return cls(**values)


_STORED = [name for name in ColourModel.__dataclass_fields__ if name != "table"]
# Kept since a later version: a markers.h5 written before lacks them, and the model takes their defaults.
_LATER = ("marker_area",)


def load_annotations(
    color_markers_dir: str | Path, kind: str
) -> tuple[list[np.ndarray], list[np.ndarray], list[Path]]:
    """The annotated images of one marker kind.

    Parameters
    ----------
    color_markers_dir : path-like
        A ``Color_Markers`` folder holding ``Background/`` and ``Tool/``, each with
        ``images/<n>.<ext>`` and ``binary_masks/<n>.<ext>``.
    kind : {"background", "tool"}

    Returns
    -------
    images : list of (h, w, 3) uint8
        BGR images, in frame-number order.
    masks : list of (h, w) bool
        True on marker pixels.
    paths : list of Path
        The image files.

    Raises
    ------
    InputError
        No annotated image, an image without a mask, a mask without marker
        pixels or of another size than its image.
    """
    if kind not in KIND_FOLDERS:
        raise io.InputError(f"unknown marker kind {kind!r} (expected one of {', '.join(KIND_FOLDERS)})")
    folder = Path(color_markers_dir) / KIND_FOLDERS[kind]
    image_files = io.numbered_images(folder / "images")
    mask_files = io.numbered_images(folder / "binary_masks")
    if not image_files:
        raise io.InputError(f"{folder / 'images'}: no annotated {kind} images (expected <n>.png/.jpg ...)")
    images, masks, paths = [], [], []
    for number, image_path in image_files.items():
        if number not in mask_files:
            raise io.InputError(f"{image_path}: no mask {folder / 'binary_masks'}/{number}.<ext> for this image")
        image = io.read_image(image_path)
        mask = io.read_mask(mask_files[number])
        if mask.shape != image.shape[:2]:
            raise io.InputError(
                f"{mask_files[number]}: mask is {mask.shape[1]}x{mask.shape[0]} but its image "
                f"{image_path.name} is {image.shape[1]}x{image.shape[0]}"
            )
        if not mask.any():
            raise io.InputError(f"{mask_files[number]}: mask has no marker pixels (expected white > 127 on markers)")
        images.append(image)
        masks.append(mask)
        paths.append(image_path)
    return images, masks, paths


def annotated_masks(color_markers_dir: str | Path, kind: str) -> list[tuple[int, np.ndarray]]:
    """Frame number and (h, w) bool marker mask of each annotated frame of one kind, in frame order.

    The masks only (the images are the colour model's, checked by :func:`load_annotations`).
    """
    if kind not in KIND_FOLDERS:
        raise io.InputError(f"unknown marker kind {kind!r} (expected one of {', '.join(KIND_FOLDERS)})")
    masks = io.numbered_images(Path(color_markers_dir) / KIND_FOLDERS[kind] / "binary_masks")
    return [(number, io.read_mask(path)) for number, path in masks.items()]


def disc_features(hue: np.ndarray, saturation: np.ndarray) -> np.ndarray:
    """OpenCV hue (0..179) and saturation (0..255) as points on the unit disc, (n, 2)."""
    angle = np.asarray(hue, float) * (2 * np.pi / N_HUE)
    radius = np.asarray(saturation, float) / 255.0
    return np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])


def _fit_mixture(
    features: np.ndarray, n_components: int | None, max_components: int, seed: int
) -> tuple[GaussianMixture, np.ndarray, np.ndarray]:
    counts = [n_components] if n_components else list(range(1, max_components + 1))
    fits = [
        GaussianMixture(k, covariance_type="full", reg_covar=1e-5, n_init=1, random_state=seed).fit(features)
        for k in counts
    ]
    bic = np.array([fit.bic(features) for fit in fits])
    if n_components:
        return fits[0], np.zeros(0, int), np.zeros(0)
    return fits[int(np.argmin(bic))], np.array(counts), bic


def _mixture_density(means: np.ndarray, covariances: np.ndarray, weights: np.ndarray, features: np.ndarray) -> np.ndarray:
    return sum(w * multivariate_normal(m, c).pdf(features) for m, c, w in zip(means, covariances, weights))


def _cell_disc_area() -> np.ndarray:
    """Area on the hue-saturation disc of each OpenCV (hue, saturation) cell, (180, 256)."""
    radius = (np.arange(N_SAT) + 0.5) / 255.0
    return np.broadcast_to(radius * (1 / 255.0) * (2 * np.pi / N_HUE), (N_HUE, N_SAT))


def _marker_density(marker: GaussianMixture, spread: float) -> np.ndarray:
    """The marker mixture's density per OpenCV (hue, saturation) cell, components widened by ``spread``, (180, 256)."""
    hue, saturation = np.meshgrid(np.arange(N_HUE), np.arange(N_SAT), indexing="ij")
    covariances = marker.covariances_ + spread**2 * np.eye(2)
    features = disc_features(hue.ravel(), saturation.ravel())
    return _mixture_density(marker.means_, covariances, marker.weights_, features).reshape(N_HUE, N_SAT)


def _posterior_lut(
    marker_density: np.ndarray, nonmarker_histogram: np.ndarray, uniform_weight: float, prior: float
) -> np.ndarray:
    cell_area = _cell_disc_area()
    p_marker = marker_density * cell_area
    p_marker /= p_marker.sum()
    # The disc has area pi: the uniform floor gives each cell its share of it.
    p_other = (1 - uniform_weight) * nonmarker_histogram / nonmarker_histogram.sum() + uniform_weight * cell_area / np.pi
    posterior = prior * p_marker / (prior * p_marker + (1 - prior) * p_other)
    return posterior.astype(np.float32)


def _blob_shapes(mask: np.ndarray) -> np.ndarray:
    """Area, elongation and fill of each connected component of a mask, (n, 3)."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    shapes = []
    for label in range(1, n):
        ys, xs = np.nonzero(labels == label)
        shapes.append((stats[label, cv2.CC_STAT_AREA], *shape_measures(xs, ys)))
    return np.array(shapes, float).reshape(-1, 3)


def shape_measures(xs: np.ndarray, ys: np.ndarray) -> tuple[float, float]:
    """Elongation (ratio of principal axes) and fill (area over moment-ellipse area) of a pixel set."""
    if len(xs) < 3:
        return 1.0, 1.0
    # +1/12: a pixel is a unit square, not a point; keeps 1-pixel-wide blobs finite.
    cov = np.cov(np.vstack([xs, ys]).astype(float)) + np.eye(2) / 12.0
    low, high = np.linalg.eigvalsh(cov)
    return float(np.sqrt(high / low)), float(len(xs) / (4 * np.pi * np.sqrt(low * high)))


def _without_unannotated_markers(images, masks, density, marker_hsv, value_min, limits, kernel,
                                 typical_quantile=0.2, value_margin=0.8):
    """Non-marker HSV pixels of the annotated images, less the blobs that look like unannotated markers.

    An annotator marks the instrument being tracked; a second instrument's
    markers of the same colour, left unmasked, would teach the non-marker
    model the marker's colour and halve its posterior. A blob counts as such
    a marker when its pixels have a colour as typical of the marker mixture
    as 1 - ``typical_quantile`` of the annotated marker pixels, a median
    brightness (HSV value) at least ``value_margin`` times theirs, and an
    annotated marker's area and shape (``limits``: area_min, area_max,
    max_elongation, min_fill); tissue of a similar hue is diffuse, not a dot.

    Returns
    -------
    other_hsv : (n, 3) uint8
        The pixels the non-marker histogram is made of.
    unannotated : int
        Blobs left out.
    """
    bright = marker_hsv[marker_hsv[:, 2] >= value_min]
    typical = density >= np.quantile(density[bright[:, 0], bright[:, 1]], typical_quantile)
    # The posterior ignores brightness, this test does not: a shaded instrument of the marker's hue is no marker.
    value_typical = value_margin * float(np.median(marker_hsv[:, 2]))
    area_min, area_max, max_elongation, min_fill = limits
    other, unannotated = [], 0
    for image, mask in zip(images, masks):
        hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
        near = cv2.dilate(mask.astype(np.uint8), kernel) > 0
        candidate = typical[hsv[..., 0], hsv[..., 1]] & (hsv[..., 2] >= value_min) & ~near
        n, labels, stats, _ = cv2.connectedComponentsWithStats(candidate.astype(np.uint8), connectivity=8)
        left_out = np.zeros(n, bool)
        for label in range(1, n):
            if area_min <= stats[label, cv2.CC_STAT_AREA] <= area_max:
                ys, xs = np.nonzero(labels == label)
                elongation, fill = shape_measures(xs, ys)
                left_out[label] = (elongation <= max_elongation and fill >= min_fill
                                   and np.median(hsv[ys, xs, 2]) >= value_typical)
        unannotated += int(left_out.sum())
        near |= cv2.dilate(left_out[labels].astype(np.uint8), kernel) > 0
        other.append(hsv[~near])
    return np.concatenate(other), unannotated


def fit_colour_model(
    images: list[np.ndarray],
    masks: list[np.ndarray],
    *,
    n_components: int | None = None,
    max_components: int = 6,
    nonmarker_smoothing: tuple[float, float] = (1.5, 3.0),
    uniform_weight: float = 0.02,
    marker_spread: float = 0.03,
    value_quantile: float = 0.01,
    value_margin: float = 0.8,
    mask_margin_px: int = 3,
    area_margin_low: float = 0.25,
    area_margin_high: float = 6.0,
    elongation_margin: float = 2.0,
    fill_margin: float = 0.7,
    max_samples: int = 5000,
    seed: int = 0,
) -> ColourModel:
    """Learn a marker kind's colour model and blob limits from annotated images.

    Parameters
    ----------
    images : list of (h, w, 3) uint8
        BGR images.
    masks : list of (h, w) bool
        True on the marker pixels of each image.
    n_components : int, optional
        Marker mixture components; chosen by BIC over 1..max_components when None.
    nonmarker_smoothing : (float, float)
        Gaussian smoothing of the non-marker histogram, in hue and saturation
        bins (hue wraps around).
    uniform_weight : float
        Weight of the uniform floor in the non-marker density.
    marker_spread : float
        Standard deviation (on the unit hue-saturation disc) added to every
        marker component when tabulating the posterior: a few annotated
        frames under-sample the colour noise that JPEG chroma quantisation
        gives new frames, and a mixture fit tightly to them splits markers
        into stripes.
    value_quantile, value_margin : float
        ``value_min`` is ``value_margin`` times this quantile of the marker
        pixels' HSV value: darker pixels (shadows look blue) are never markers.
    mask_margin_px : int
        Non-marker pixels are taken this far from any mask, since hand-drawn
        masks are not exact at the marker's edge.
    area_margin_low, area_margin_high : float
        Blob area limits as multiples of the smallest and largest annotated
        marker; the low margin lets a half-hidden marker through, the high one
        a marker nearer the objective than any annotated one (the blob region
        also reaches past a hand-drawn mask into the blurred edge).
    elongation_margin, fill_margin : float
        Shape limits: the annotated markers' largest elongation times the first,
        their smallest fill times the second; a dot seen edge-on on the shaft
        is more elongated than the few annotated frames show.
    max_samples : int
        Pixels drawn (at random) for each mixture fit.
    seed : int
        Random seed of the pixel draw and the mixture fits.

    Returns
    -------
    ColourModel
    """
    rng = np.random.default_rng(seed)
    marker_hsv, shapes = [], []
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * mask_margin_px + 1,) * 2)
    for image, mask in zip(images, masks):
        marker_hsv.append(cv2.cvtColor(image, cv2.COLOR_BGR2HSV)[mask])
        shapes.append(_blob_shapes(mask))
    marker_hsv = np.concatenate(marker_hsv)
    shapes = np.concatenate(shapes)

    histogram = np.zeros((N_HUE, N_SAT))
    np.add.at(histogram, (marker_hsv[:, 0], marker_hsv[:, 1]), 1)
    value_min = value_margin * float(np.quantile(marker_hsv[:, 2], value_quantile))
    bright_marker = marker_hsv[marker_hsv[:, 2] >= value_min]

    def sample(hsv: np.ndarray) -> np.ndarray:
        pick = rng.choice(len(hsv), size=min(max_samples, len(hsv)), replace=False)
        # Dither by the quantisation step: integer-valued pixels would otherwise
        # reward mixtures that fit the grid of values, not the colour.
        jitter = rng.uniform(-0.5, 0.5, size=(len(pick), 2))
        return disc_features(hsv[pick, 0] + jitter[:, 0], np.clip(hsv[pick, 1] + jitter[:, 1], 0, 255))

    marker_gmm, bic_components, bic = _fit_mixture(sample(bright_marker), n_components, max_components, seed)
    limits = (area_margin_low * shapes[:, 0].min(), area_margin_high * shapes[:, 0].max(),
              elongation_margin * shapes[:, 1].max(), fill_margin * shapes[:, 2].min())
    density = _marker_density(marker_gmm, marker_spread)
    other_hsv, unannotated = _without_unannotated_markers(images, masks, density, marker_hsv, value_min, limits, kernel)
    bright_other = other_hsv[other_hsv[:, 2] >= value_min]
    prior = len(bright_marker) / (len(bright_marker) + len(bright_other))
    # The non-marker pixels (tissue, holder, shadows, instrument) are too many
    # and too varied for a few Gaussians: a smoothed histogram of all of them.
    nonmarker_histogram = np.zeros((N_HUE, N_SAT))
    np.add.at(nonmarker_histogram, (bright_other[:, 0], bright_other[:, 1]), 1)
    nonmarker_histogram = ndimage.gaussian_filter(nonmarker_histogram, nonmarker_smoothing, mode=("wrap", "nearest"))
    lut = _posterior_lut(density, nonmarker_histogram, uniform_weight, prior)
    model = ColourModel(
        histogram=histogram,
        gmm_means=marker_gmm.means_,
        gmm_covariances=marker_gmm.covariances_,
        gmm_weights=marker_gmm.weights_,
        nonmarker_histogram=nonmarker_histogram,
        uniform_weight=uniform_weight,
        prior=prior,
        lut=lut,
        value_min=value_min,
        area_min=limits[0],
        area_max=limits[1],
        max_elongation=limits[2],
        min_fill=limits[3],
        n_components=marker_gmm.n_components,
        bic_components=bic_components,
        bic=bic,
        marker_area=float(np.median(shapes[:, 0])),
    )
    log.info(
        "colour model: %d marker pixels in %d images, %d components%s, value_min %.0f, area %.0f..%.0f px; "
        "%d unannotated marker-coloured blobs left out of the non-marker pixels",
        len(marker_hsv), len(images), model.n_components,
        " (by BIC)" if len(bic) else " (forced)", value_min, model.area_min, model.area_max, unannotated,
    )
    return model


def probability_image(model: ColourModel, bgr: np.ndarray, *, hsv: np.ndarray | None = None) -> np.ndarray:
    """Per-pixel posterior probability of "marker".

    Parameters
    ----------
    model : ColourModel
    bgr : (h, w, 3) uint8
        The image (ignored when ``hsv`` is given).
    hsv : (h, w, 3) uint8, optional
        The image already converted with ``cv2.COLOR_BGR2HSV``, to convert once
        for both marker kinds.

    Returns
    -------
    (h, w) float32 in [0, 1]
    """
    if hsv is None:
        hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    return lut_lookup(model, hsv_index(hsv), hsv[..., 2])


def hsv_index(hsv: np.ndarray) -> np.ndarray:
    """Each pixel's index into :attr:`ColourModel.table`, ``s * 256 + h``, (h, w) uint16.

    The hue and saturation bytes of an HSV pixel read together as one
    little-endian uint16 are that index: a view, no arithmetic per pixel.
    """
    if hsv.dtype != np.uint8 or hsv.shape[-1] != 3:
        raise ValueError("expected an (h, w, 3) uint8 HSV image")
    if not hsv.flags.c_contiguous:
        hsv = np.ascontiguousarray(hsv)
    return hsv[..., :2].view("<u2")[..., 0]


def lut_lookup(model: ColourModel, index: np.ndarray, value: np.ndarray) -> np.ndarray:
    """Posterior per pixel from :func:`hsv_index` and the HSV value channel, (h, w) float32."""
    probability = np.take(model.table, index)
    probability[value < model.value_min] = 0.0
    return probability


def fit_marker_models(
    color_markers_dir: str | Path,
    *,
    background_n_components: int | None = None,
    tool_n_components: int | None = None,
    **params: Any,
) -> dict[str, ColourModel]:
    """The background and tool colour models of a ``Color_Markers`` folder.

    ``<kind>_n_components`` forces a kind's marker component count (None: BIC);
    other ``params`` go to :func:`fit_colour_model`.
    """
    forced = {"background": background_n_components, "tool": tool_n_components}
    models = {}
    for kind in KIND_FOLDERS:
        images, masks, _ = load_annotations(color_markers_dir, kind)
        models[kind] = fit_colour_model(images, masks, n_components=forced[kind], **params)
    return models


def write_markers(path: str | Path, models: Mapping[str, ColourModel], *, session: str, params: Mapping[str, Any]) -> Path:
    """Write ``markers.h5``: one group per marker kind, as :meth:`ColourModel.to_datasets`."""
    return io.write_h5(path, {kind: model.to_datasets() for kind, model in models.items()}, session=session, params=params)


def read_markers(path: str | Path) -> dict[str, ColourModel]:
    """Read the models written by :func:`write_markers`."""
    datasets, _ = io.read_h5(path)
    return {kind: ColourModel.from_group(datasets[kind]) for kind in KIND_FOLDERS if kind in datasets}
