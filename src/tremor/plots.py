"""Figures, one function per figure, written as PNG with matplotlib's Agg backend."""
from __future__ import annotations

import textwrap
import warnings
from pathlib import Path
from typing import Mapping

import matplotlib

matplotlib.use("Agg")
import cv2  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.sparse.csgraph import minimum_spanning_tree  # noqa: E402
from scipy.spatial import distance_matrix  # noqa: E402

from tremor import io  # noqa: E402
from tremor.bundle import apply_per_frame  # noqa: E402
from tremor.colour import ColourModel, probability_image  # noqa: E402
from tremor.detection import detect_blobs  # noqa: E402

KIND_COLOURS = {"background": "tab:blue", "tool": "tab:green"}


def colour_model_figure(
    path: str | Path,
    image: np.ndarray,
    models: Mapping[str, ColourModel],
    *,
    masks: Mapping[str, np.ndarray] | None = None,
    title: str = "",
    **detect_params,
) -> Path:
    """An annotated frame, each kind's probability image, the detections and each model's decision.

    Parameters
    ----------
    path : path-like
        The PNG to write.
    image : (h, w, 3) uint8
        A BGR frame (e.g. an annotated colour-marker image).
    models : mapping
        Marker kind to ColourModel.
    masks : mapping, optional
        Marker kind to (h, w) bool annotation, outlined on the frame.
    title : str
        Figure title (e.g. the session id).
    detect_params
        Passed to :func:`detection.detect_blobs`.

    Returns
    -------
    Path
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    kinds = list(models)
    rgb = image[..., ::-1]
    fig, axes = plt.subplots(2, 1 + len(kinds), figsize=(5 * (1 + len(kinds)), 8), squeeze=False)
    ax = axes[0, 0]
    ax.imshow(rgb)
    for kind, mask in (masks or {}).items():
        ax.contour(mask.astype(float), levels=[0.5], colors=KIND_COLOURS.get(kind, "red"), linewidths=0.8)
    ax.set_title("annotated frame" if masks else "frame")
    ax = axes[1, 0]
    ax.imshow(rgb)
    for kind in kinds:
        blobs = detect_blobs(models[kind], image, **detect_params)
        ax.scatter(blobs["x"], blobs["y"], s=60, facecolors="none", edgecolors="red" if kind == "tool" else "yellow",
                   linewidths=1.2, label=f"{kind}: {len(blobs['x'])} blobs")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("detections")
    for column, kind in enumerate(kinds, start=1):
        model = models[kind]
        shown = axes[0, column].imshow(probability_image(model, image), vmin=0, vmax=1, cmap="gray")
        axes[0, column].set_title(f"P({kind} marker)")
        fig.colorbar(shown, ax=axes[0, column], fraction=0.035)
        ax = axes[1, column]
        ax.imshow(np.log1p(model.histogram).T, origin="lower", aspect="auto", cmap="magma", extent=(0, 180, 0, 256))
        ax.contour(np.arange(180) + 0.5, np.arange(256) + 0.5, model.lut.T, levels=[0.5], colors="cyan", linewidths=1)
        choice = (f"{model.n_components} components by BIC over {int(model.bic_components.min())}.."
                  f"{int(model.bic_components.max())}" if len(model.bic) else f"{model.n_components} components (forced)")
        ax.set_title(f"{kind}: marker hue-saturation histogram\n{choice}; cyan: posterior 0.5", fontsize=9)
        ax.set_xlabel("hue (OpenCV, 0..179)")
        ax.set_ylabel("saturation")
        ax.text(2, 5, f"value >= {model.value_min:.0f}, area {model.area_min:.0f}..{model.area_max:.0f} px",
                color="white", fontsize=8)
    for ax in axes[:, 0].tolist() + axes[0, 1:].tolist():
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


AXES = ("x", "y", "z")
MEASURE_LABELS = {
    "band_rms_mm": "tremor band RMS displacement (mm)",
    "band_rms_above_floor_mm": "band RMS less the noise floor (mm)",
    "peak_amplitude_mm": "peak amplitude, x + y + z (mm)",
    "peak_freq_hz": "peak frequency (Hz)",
}
CONDITION_COLOURS = ("tab:red", "tab:blue", "tab:orange", "tab:purple", "tab:brown")


def _array(name: str, value, shape: tuple) -> np.ndarray:
    """``value`` as float array with ``shape`` (None: any length); a clear error otherwise."""
    array = np.asarray(value, dtype=float)
    if array.ndim != len(shape) or any(want is not None and got != want for got, want in zip(array.shape, shape)):
        expected = "(" + ", ".join("n" if want is None else str(want) for want in shape) + ")"
        raise ValueError(f"{name}: expected shape {expected}, got {array.shape}")
    return array


def _save(fig, path: str | Path, title: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _same_length(**arrays: np.ndarray) -> None:
    lengths = {name: len(array) for name, array in arrays.items() if array is not None}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"these must have the same number of frames: {lengths}")


def _path3d(ax, xyz: np.ndarray, **style) -> None:
    ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], **style)


def _label3d(ax) -> None:
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")


def truth_at_mean_offset(xyz: np.ndarray, truth_xyz: np.ndarray) -> tuple[np.ndarray, str]:
    """The truth moved onto the measurement by their mean difference, and a legend saying by how much.

    The measured path lies in the calibrated cameras' coordinates: a principal point 40 px off (a
    near-telecentric microscope barely shows it) moves the whole scene 2.4 mm across at 185 mm, which would
    hide the path's shape (a dot never seen moves the model's centroid too).

    Parameters
    ----------
    xyz, truth_xyz : (n_frames, 3) ndarray
        Measured and true paths, mm; NaN where not tracked.

    Returns
    -------
    shifted : (n_frames, 3) ndarray
        ``truth_xyz`` plus the mean of ``xyz - truth_xyz`` over the frames where both are finite (unmoved when
        there are none).
    label : str
    """
    difference = xyz - truth_xyz
    both = np.isfinite(difference).all(axis=1)
    if not both.any():
        return truth_xyz, "truth"
    offset = difference[both].mean(axis=0)
    return truth_xyz + offset, "truth + mean offset ({:+.2f}, {:+.2f}, {:+.2f}) mm".format(*offset)


def trajectory_figure(
    path: str | Path,
    xyz_raw: np.ndarray,
    xyz: np.ndarray,
    fps: float,
    *,
    truth_xyz: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """The instrument's path before and after motion compensation, in 3D and against time.

    Parameters
    ----------
    path : path-like
        The PNG to write.
    xyz_raw, xyz : (n_frames, 3) ndarray
        trajectory.h5 ``xyz_raw`` (each frame's camera) and ``xyz``
        (stabilised, frame 0's coordinates), mm; NaN where not tracked.
    fps : float
        Frame rate, Hz.
    truth_xyz : (n_frames, 3) ndarray, optional
        The simulator's true instrument centroid (frame 0's coordinates), mm.
    title : str
        Figure title (e.g. the session id).
    """
    xyz_raw = _array("xyz_raw", xyz_raw, (None, 3))
    xyz = _array("xyz", xyz, (None, 3))
    truth_xyz = None if truth_xyz is None else _array("truth_xyz", truth_xyz, (None, 3))
    _same_length(xyz_raw=xyz_raw, xyz=xyz, truth_xyz=truth_xyz)
    t = np.arange(len(xyz)) / fps
    fig = plt.figure(figsize=(12, 6))
    grid = fig.add_gridspec(3, 2, width_ratios=(1.1, 1))
    ax = fig.add_subplot(grid[:, 0], projection="3d")
    _path3d(ax, xyz_raw, color="0.6", lw=0.8, label="raw (camera moves)")
    _path3d(ax, xyz, color="tab:green", lw=1.0, label="stabilised")
    if truth_xyz is not None:
        truth_xyz, truth_label = truth_at_mean_offset(xyz, truth_xyz)
        _path3d(ax, truth_xyz, color="k", lw=0.8, ls="--", label=truth_label)
    _label3d(ax)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("instrument centroid, frame 0's left-camera coordinates")
    for row, axis in enumerate(AXES):
        ax = fig.add_subplot(grid[row, 1])
        ax.plot(t, xyz_raw[:, row], color="0.6", lw=0.8, label="raw")
        ax.plot(t, xyz[:, row], color="tab:green", lw=1.0, label="stabilised")
        if truth_xyz is not None:
            ax.plot(t, truth_xyz[:, row], color="k", lw=0.8, ls="--", label="truth")
        ax.set_ylabel(f"{axis} (mm)")
        if row == 0:
            ax.legend(loc="best", fontsize=8, ncol=3)
    ax.set_xlabel("time (s)")
    return _save(fig, path, title)


def tremor_free_figure(
    path: str | Path,
    xyz: np.ndarray,
    lowpass_xyz: np.ndarray,
    fps: float,
    *,
    cutoff_hz: float | None = None,
    truth_xyz: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """The measured path against its tremor-free (low-passed) path, like the original's Fig. 8.

    Parameters
    ----------
    path : path-like
        The PNG to write.
    xyz : (n_frames, 3) ndarray
        Stabilised trajectory, mm.
    lowpass_xyz : (n_frames, 3) ndarray
        spectrum.h5 ``lowpass_xyz``: the intentional motion, mm.
    fps : float
        Frame rate, Hz.
    cutoff_hz : float, optional
        The voluntary cutoff that made ``lowpass_xyz``, for the legend.
    truth_xyz : (n_frames, 3) ndarray, optional
        The simulator's true instrument centroid, mm.
    title : str
        Figure title.
    """
    xyz = _array("xyz", xyz, (None, 3))
    lowpass_xyz = _array("lowpass_xyz", lowpass_xyz, (None, 3))
    truth_xyz = None if truth_xyz is None else _array("truth_xyz", truth_xyz, (None, 3))
    _same_length(xyz=xyz, lowpass_xyz=lowpass_xyz, truth_xyz=truth_xyz)
    t = np.arange(len(xyz)) / fps
    smooth = "tremor-free (low-passed" + (f" < {cutoff_hz:g} Hz)" if cutoff_hz else ")")
    fig = plt.figure(figsize=(12, 6))
    grid = fig.add_gridspec(4, 2, width_ratios=(1.1, 1))
    ax = fig.add_subplot(grid[:, 0], projection="3d")
    _path3d(ax, xyz, color="tab:green", lw=0.8, label="measured")
    _path3d(ax, lowpass_xyz, color="tab:purple", lw=2.0, label=smooth)
    if truth_xyz is not None:
        truth_xyz, truth_label = truth_at_mean_offset(xyz, truth_xyz)
        _path3d(ax, truth_xyz, color="k", lw=0.8, ls="--", label=truth_label)
    _label3d(ax)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("stabilised instrument path")
    for row, axis in enumerate(AXES):
        ax = fig.add_subplot(grid[row, 1])
        ax.plot(t, xyz[:, row], color="tab:green", lw=0.8, label="measured")
        ax.plot(t, lowpass_xyz[:, row], color="tab:purple", lw=1.6, label="tremor-free")
        ax.set_ylabel(f"{axis} (mm)")
        if row == 0:
            ax.legend(loc="best", fontsize=8, ncol=2)
    ax = fig.add_subplot(grid[3, 1])
    ax.plot(t, np.linalg.norm(xyz - lowpass_xyz, axis=1), color="tab:red", lw=0.8)
    ax.set_ylabel("|tremor| (mm)")
    ax.set_xlabel("time (s)")
    return _save(fig, path, title)


def background_compensation_figure(
    path: str | Path,
    background: np.ndarray,
    T_to_first: np.ndarray,
    fps: float,
    *,
    title: str = "",
) -> Path:
    """The background markers of every frame before and after motion compensation.

    Before compensation they smear along the microscope's motion; after it
    they should sit on frame 0's markers.

    Parameters
    ----------
    path : path-like
        The PNG to write.
    background : (n_frames, n_markers, 3) ndarray
        points3d.h5 ``background``, each frame's left-camera coordinates, mm; NaN where not recovered.
    T_to_first : (n_frames, 4, 4) ndarray
        transforms.h5 ``T``.
    fps : float
        Frame rate, Hz.
    title : str
        Figure title.
    """
    background = _array("background", background, (None, None, 3))
    T_to_first = _array("T_to_first", T_to_first, (None, 4, 4))
    _same_length(background=background, T_to_first=T_to_first)
    stabilised = apply_per_frame(T_to_first, background)
    t = np.arange(len(background)) / fps
    fig = plt.figure(figsize=(13, 5))
    for column, (points, name) in enumerate(((background, "before compensation"), (stabilised, "after compensation"))):
        ax = fig.add_subplot(1, 3, column + 1, projection="3d")
        flat = points.reshape(-1, 3)
        ax.scatter(flat[:, 0], flat[:, 1], flat[:, 2], s=2, c=np.repeat(t, points.shape[1]), cmap="viridis")
        ax.scatter(*background[0].T, s=30, facecolors="none", edgecolors="red", label="frame 0")
        _label3d(ax)
        ax.legend(loc="upper left", fontsize=8)
        ax.set_title(f"background markers, all frames,\n{name} (colour: time)", fontsize=10)
    ax = fig.add_subplot(1, 3, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # frames with no marker in common with frame 0 are NaN
        for points, name, colour in ((background, "before", "0.5"), (stabilised, "after", "tab:green")):
            drift = np.sqrt(np.nanmean(np.sum((points - background[0]) ** 2, axis=2), axis=1))
            ax.plot(t, drift, color=colour, label=name)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("RMS distance to frame 0's markers (mm)")
    ax.set_title("apparent background motion", fontsize=10)
    ax.legend(fontsize=8)
    return _save(fig, path, title)


def adjacent_pairs(markers: np.ndarray) -> list[tuple[int, int]]:
    """Adjacent markers: the edges of the markers' Euclidean minimum spanning tree, sorted.

    On a marker chain (the lab's holder) this joins each marker to its
    neighbours along the chain, and never across it.

    Parameters
    ----------
    markers : (n, 3) ndarray
        Marker positions, mm; rows with NaN are left out.
    """
    markers = _array("markers", markers, (None, 3))
    valid = np.flatnonzero(np.isfinite(markers).all(axis=1))
    if len(valid) < 2:
        return []
    tree = minimum_spanning_tree(distance_matrix(markers[valid], markers[valid])).tocoo()
    return sorted(tuple(sorted((int(valid[i]), int(valid[j])))) for i, j in zip(tree.row, tree.col))


def _equal_aspect(ax, points: np.ndarray) -> None:
    finite = points[np.isfinite(points).all(axis=1)]
    if len(finite):
        # a flat holder would otherwise squash its thin axis to nothing
        ax.set_box_aspect(np.maximum(np.ptp(finite, axis=0), 0.25 * np.ptp(finite, axis=0).max() + 1e-9))
        ax.locator_params(axis="z", nbins=4)


def most_complete_frame(background: np.ndarray) -> int:
    """The first frame with the most recovered markers of a (n_frames, n_markers, 3) array."""
    background = _array("background", background, (None, None, 3))
    if len(background) == 0:
        raise ValueError("background: no frame")
    return int(np.argmax(np.isfinite(background).all(axis=2).sum(axis=1)))


def marker_distances_figure(
    path: str | Path,
    markers: np.ndarray,
    *,
    true_markers: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """One frame's background markers in 3D with the distances between adjacent markers, like the original's Fig. 5.

    Parameters
    ----------
    path : path-like
        The PNG to write.
    markers : (n_markers, 3) ndarray
        Triangulated markers of one frame, mm; NaN rows are not drawn.
    true_markers : (k, 3) ndarray, optional
        The true markers (simulated sessions, any order); their own adjacent
        distances are drawn beside the measured ones.
    title : str
        Figure title.
    """
    markers = _array("markers", markers, (None, 3))
    true_markers = None if true_markers is None else _array("true_markers", true_markers, (None, 3))
    pairs = adjacent_pairs(markers)
    if not pairs:
        raise ValueError("markers: fewer than two finite markers, no distance to draw")
    distances = np.array([np.linalg.norm(markers[i] - markers[j]) for i, j in pairs])
    fig = plt.figure(figsize=(13, 6))
    grid = fig.add_gridspec(1, 2, width_ratios=(1.7, 1))
    ax = fig.add_subplot(grid[0], projection="3d")
    ax.scatter(*markers.T, s=30, color="tab:blue")
    for (i, j), d in zip(pairs, distances):
        ax.plot(*markers[[i, j]].T, color="0.5", lw=0.8)
        ax.text(*(markers[i] + markers[j]) / 2, f"{d:.2f}", fontsize=7)
    for index, point in enumerate(markers):
        if np.isfinite(point).all():
            ax.text(*point, f" {index}", color="tab:blue", fontsize=8)
    _label3d(ax)
    _equal_aspect(ax, markers)
    placed = int(np.isfinite(markers).all(axis=1).sum())
    missing = f" ({placed} of {len(markers)} placed)" if placed < len(markers) else ""
    ax.set_title(f"triangulated background markers and adjacent distances (mm){missing}", fontsize=10)
    ax = fig.add_subplot(grid[1])
    true = None if true_markers is None else np.array(
        [np.linalg.norm(true_markers[i] - true_markers[j]) for i, j in adjacent_pairs(true_markers)])
    every = distances if true is None else np.concatenate([distances, true])
    bins = np.linspace(every.min() - 0.05, every.max() + 0.05, 40)
    ax.hist(distances, bins=bins, color="tab:blue", alpha=0.7, label="triangulated")
    if true is not None:
        ax.hist(true, bins=bins, histtype="step", color="k", lw=1.5, label="true")
    summary = f"triangulated {np.mean(distances):.3f} ± {np.std(distances):.3f} mm"
    if true_markers is not None:
        summary += f"\ntrue {np.mean(true):.3f} ± {np.std(true):.3f} mm"
    ax.set_title(f"adjacent distances (mean ± sd)\n{summary}", fontsize=10)
    ax.set_xlabel("distance between adjacent markers (mm)")
    ax.set_ylabel("marker pairs")
    ax.legend(fontsize=8)
    return _save(fig, path, title)


def spectrum_figure(
    path: str | Path,
    freq_hz: np.ndarray,
    amplitude_mm: np.ndarray,
    amplitude_sum_mm: np.ndarray,
    band_hz: tuple[float, float],
    *,
    peak_freq_hz: float = float("nan"),
    peak_amplitude_mm: float = float("nan"),
    truth_amplitude_sum_mm: np.ndarray | None = None,
    truth_freq_hz: np.ndarray | None = None,
    true_tremor_freq_hz: float | None = None,
    note: str = "",
    title: str = "",
) -> Path:
    """The amplitude spectrum per axis and summed, the tremor band shaded and the peak marked.

    Parameters
    ----------
    path : path-like
        The PNG to write.
    freq_hz : (m,) ndarray
        Frequencies, Hz.
    amplitude_mm : (m, 3) ndarray
        Single-sided amplitude of x, y, z, mm.
    amplitude_sum_mm : (m,) ndarray
        Sum over the axes, mm.
    band_hz : (2,) sequence
        Tremor band, Hz.
    peak_freq_hz, peak_amplitude_mm : float
        The peak found in the band (NaN: none).
    truth_amplitude_sum_mm : (m2,) ndarray, optional
        The same analysis of the true instrument path, mm.
    truth_freq_hz : (m2,) ndarray, optional
        Its frequencies, Hz; ``freq_hz`` when None.
    true_tremor_freq_hz : float, optional
        The simulated tremor frequency, Hz.
    note : str
        Written across the plots when there is no spectrum to draw (an
        insufficient session's reason).
    title : str
        Figure title.
    """
    freq_hz = _array("freq_hz", freq_hz, (None,))
    amplitude_mm = _array("amplitude_mm", amplitude_mm, (len(freq_hz), 3))
    amplitude_sum_mm = _array("amplitude_sum_mm", amplitude_sum_mm, (len(freq_hz),))
    truth_freq_hz = freq_hz if truth_freq_hz is None else _array("truth_freq_hz", truth_freq_hz, (None,))
    truth = None if truth_amplitude_sum_mm is None else _array("truth_amplitude_sum_mm", truth_amplitude_sum_mm,
                                                                  (len(truth_freq_hz),))
    low, high = (float(v) for v in np.ravel(band_hz)[:2])
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, lower in zip(axes, (freq_hz[1] if len(freq_hz) > 1 else 0.0, low)):
        shown = freq_hz >= lower
        ax.axvspan(low, high, color="gold", alpha=0.25, label=f"tremor band {low:g}-{high:g} Hz")
        for column, axis in enumerate(AXES):
            ax.plot(freq_hz[shown], amplitude_mm[shown, column], lw=0.8, label=axis)
        ax.plot(freq_hz[shown], amplitude_sum_mm[shown], color="k", lw=1.4, label="x + y + z")
        if truth is not None:
            true_shown = truth_freq_hz >= lower
            ax.plot(truth_freq_hz[true_shown], truth[true_shown], color="k", lw=1.0, ls="--", label="truth, x + y + z")
        if np.isfinite(peak_freq_hz):
            ax.plot([peak_freq_hz], [peak_amplitude_mm], "v", color="tab:red", ms=9,
                    label=f"peak {peak_freq_hz:.2f} Hz, {peak_amplitude_mm:.3g} mm")
        if true_tremor_freq_hz is not None and np.isfinite(true_tremor_freq_hz):
            ax.axvline(true_tremor_freq_hz, color="tab:red", ls=":", label=f"true tremor {true_tremor_freq_hz:.2f} Hz")
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylabel("amplitude (mm)")
    drawn = [amplitude_mm, amplitude_sum_mm] + ([] if truth is None else [truth])
    # An insufficient session's spectrum is all NaN: a log axis has nothing to scale to.
    if any(np.any(np.isfinite(values) & (values > 0)) for values in drawn):
        axes[0].set_yscale("log")
        axes[0].set_title("whole spectrum (log scale)", fontsize=10)
    else:
        for ax in axes:
            ax.text(0.5, 0.5, _wrap(f"no spectrum: {note}" if note else "no spectrum", 50), transform=ax.transAxes,
                    ha="center", va="center", fontsize=9)
        axes[0].set_title("whole spectrum", fontsize=10)
    axes[1].set_xlim(low, freq_hz[-1] if len(freq_hz) else high)
    axes[1].set_title("from the band's lower edge (linear scale)", fontsize=10)
    axes[1].legend(fontsize=7, loc="upper right")
    return _save(fig, path, title)


def _condition_colours(conditions) -> dict[str, str]:
    return {c: CONDITION_COLOURS[i % len(CONDITION_COLOURS)] for i, c in enumerate(sorted(set(conditions)))}


def study_spectra_figure(
    path: str | Path,
    spectra: list[Mapping],
    band_hz: tuple[float, float],
    *,
    min_freq_hz: float = 1.0,
    title: str = "",
) -> Path:
    """Every session's summed amplitude spectrum, coloured by condition, like the original's Fig. 6 and 7.

    Parameters
    ----------
    path : path-like
        The PNG to write.
    spectra : list of mapping
        One per session: ``session``, ``condition``, ``freq_hz`` (m,) Hz,
        ``amplitude_sum_mm`` (m,) mm.
    band_hz : (2,) sequence
        Tremor band, Hz (the right panel).
    min_freq_hz : float
        Lower edge of the left panel, Hz (the original's Fig. 6 starts at 1 Hz).
    title : str
        Figure title.
    """
    if not spectra:
        raise ValueError("spectra: no session to plot")
    low, high = (float(v) for v in np.ravel(band_hz)[:2])
    colours = _condition_colours(s["condition"] for s in spectra)
    styles = ("-", "--", "-.", ":")
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    seen: dict[str, int] = {}
    for spectrum in spectra:
        freq = _array(f"{spectrum['session']}: freq_hz", spectrum["freq_hz"], (None,))
        amplitude = _array(f"{spectrum['session']}: amplitude_sum_mm", spectrum["amplitude_sum_mm"], (len(freq),))
        condition = spectrum["condition"]
        style = styles[seen.get(condition, 0) % len(styles)]
        seen[condition] = seen.get(condition, 0) + 1
        for ax, (lo, hi) in zip(axes, ((min_freq_hz, freq[-1]), (low, high))):
            shown = (freq >= lo) & (freq <= hi)
            ax.plot(freq[shown], amplitude[shown], color=colours[condition], ls=style, lw=1.0,
                    label=f"{spectrum['session']} ({condition})")
    axes[0].axvspan(low, high, color="gold", alpha=0.2, label="tremor band")
    axes[0].set_title(f"instrument motion from {min_freq_hz:g} Hz", fontsize=10)
    axes[1].set_title(f"tremor band {low:g}-{high:g} Hz", fontsize=10)
    for ax in axes:
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylabel("amplitude, x + y + z (mm)")
    axes[0].legend(fontsize=7)
    return _save(fig, path, title)


def _comparison_line(comparison: Mapping | None) -> str:
    if not comparison or not comparison.get("test"):
        return "not compared"  # why is the conclusion, written under the plot
    n = ", ".join(f"{g} {k}" for g, k in comparison["n"].items())
    pairs = f", {comparison['n_pairs']} pairs" if comparison.get("n_pairs") else ""
    return (f"{comparison['test']}: n = {n}{pairs}; p = {comparison['p_value']:.3g}, "
            f"effect size {comparison['effect_size']:+.2f}")


def study_measures_figure(
    path: str | Path,
    rows: list[Mapping],
    comparisons: Mapping[str, Mapping],
    *,
    measures: tuple[str, ...],
    title: str = "",
) -> Path:
    """Each tremor measure per condition, one point per session, subjects who did both joined.

    Parameters
    ----------
    path : path-like
        The PNG to write.
    rows : list of mapping
        The sessions' summaries (``condition``, ``subject``, the measures).
    comparisons : mapping
        Measure to :func:`tremor.study.compare_conditions` result (comparison.json).
    measures : tuple of str
        Summary fields to plot (the workflow's: ``tremor.study.MEASURES``;
        not a default, so that the plots import no analysis module and a
        change to one reruns no figure of another stage).
    title : str
        Figure title.
    """
    if not rows:
        raise ValueError("rows: no session to plot")
    missing = [m for m in measures if not any(m in r for r in rows)]
    if missing:
        raise ValueError(f"rows: no session has the measure(s) {', '.join(missing)}")
    conditions = sorted({str(r["condition"]) for r in rows})
    colours = _condition_colours(conditions)
    fig, axes = plt.subplots(1, len(measures), figsize=(5.2 * len(measures), 5.2), squeeze=False)
    for ax, measure in zip(axes[0], measures):
        by_subject: dict[str, dict[str, float]] = {}
        for r in rows:
            value = r.get(measure)
            if value is None or r.get("insufficient"):
                continue
            x = conditions.index(str(r["condition"]))
            ax.scatter([x], [value], color=colours[str(r["condition"])], s=40, zorder=3)
            ax.annotate(str(r.get("subject") or r.get("session")), (x, value), xytext=(6, 0),
                        textcoords="offset points", fontsize=7, va="center")
            if r.get("subject"):
                by_subject.setdefault(str(r["subject"]), {})[str(r["condition"])] = float(value)
        for values in by_subject.values():
            if len(values) > 1:
                xs = sorted(conditions.index(c) for c in values)
                ax.plot(xs, [values[conditions[x]] for x in xs], color="0.6", lw=0.8, zorder=2)
        comparison = comparisons.get(measure)
        for condition, median in ((comparison or {}).get("medians") or {}).items():
            if median is not None and condition in conditions:
                x = conditions.index(condition)
                ax.hlines(median, x - 0.2, x + 0.2, color="k", lw=2)
        ax.set_xticks(range(len(conditions)), conditions)
        ax.set_xlim(-0.5, len(conditions) - 0.5)
        ax.set_ylabel(MEASURE_LABELS.get(measure, measure))
        ax.set_xlabel("condition")
        ax.set_title(_wrap(_comparison_line(comparison), 48), fontsize=8)
        conclusion = (comparison or {}).get("conclusion", "")
        ax.text(0.5, -0.16, _wrap(conclusion, 60), transform=ax.transAxes, ha="center", va="top", fontsize=7)
    return _save(fig, path, title)


def _wrap(text: str, width: int) -> str:
    return "\n".join(textwrap.wrap(text, width))


QA_LEGEND = (
    ("instrument (trajectory reprojected)", (255, 0, 255)),
    ("+ background fit", (0, 0, 255)),
    ("o background blobs", (0, 220, 255)),
    ("o tool blobs", (0, 220, 0)),
)


def _frame_index(frames: np.ndarray, n_frames: int) -> np.ndarray:
    """Start offsets of each frame's rows in a frame-sorted column, (n_frames + 1,)."""
    return np.searchsorted(frames, np.arange(n_frames + 1))


def qa_video(
    path: str | Path,
    left_video: str | Path,
    *,
    tool_blobs: Mapping[str, np.ndarray],
    background_blobs: Mapping[str, np.ndarray],
    background_px: np.ndarray,
    instrument_px: np.ndarray,
    fps: float | None = None,
    trail: int = 15,
    codec: str = "MJPG",
) -> Path:
    """The left video annotated with the detections, the background fit and the instrument.

    Frames are streamed one at a time, never held together in memory.

    Parameters
    ----------
    path : path-like
        The video to write (``.avi``).
    left_video : path-like
        The session's left video.
    tool_blobs, background_blobs : mapping
        ``frame`` (k,) int sorted and ``xy`` (k, 2) px: detections.h5's left
        blobs (see :func:`tremor.background.blobs`); drawn as green and yellow circles.
    background_px : (n_frames, n_markers, 2) ndarray
        The background template fitted in each frame (points3d.h5
        ``background_px_left``), px; drawn as red crosses.
    instrument_px : (n_frames, 2) ndarray
        The instrument's centroid projected into the left image, px; drawn as
        a magenta dot with its last ``trail`` positions.
    fps : float, optional
        Frame rate of the output; the input's when None.
    trail : int
        Frames of the instrument's path drawn behind it.
    codec : str
        FourCC of the output.
    """
    info = io.video_info(left_video)
    n_frames = info["n_frames"]
    background_px = _array("background_px", background_px, (None, None, 2))
    instrument_px = _array("instrument_px", instrument_px, (None, 2))
    blobs = {}
    for name, found, colour in (("tool_blobs", tool_blobs, (0, 220, 0)), ("background_blobs", background_blobs, (0, 220, 255))):
        frames = np.asarray(found["frame"], dtype=int)
        if np.any(np.diff(frames) < 0):
            raise ValueError(f"{name}: 'frame' must be sorted")
        blobs[name] = (_frame_index(frames, n_frames), _array(f"{name} xy", found["xy"], (len(frames), 2)), colour)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    size = (info["width"], info["height"])
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), float(fps or info["fps"] or 30.0), size)
    if not writer.isOpened():
        raise io.InputError(f"{path}: cannot open a {codec} video writer")

    def point(xy):
        return int(round(xy[0])), int(round(xy[1]))

    try:
        for index, frame in io.iter_video(left_video):
            image = np.zeros((size[1], size[0], 3), np.uint8) if frame is None else frame.copy()
            for starts, xy, colour in blobs.values():
                for p in xy[starts[index]:starts[index + 1]]:
                    cv2.circle(image, point(p), 7, colour, 1, cv2.LINE_AA)
            if index < len(background_px):
                for p in background_px[index]:
                    if np.isfinite(p).all():
                        cv2.drawMarker(image, point(p), (0, 0, 255), cv2.MARKER_CROSS, 14, 1, cv2.LINE_AA)
            recent = [p for p in instrument_px[max(0, index - trail):index + 1] if np.isfinite(p).all()]
            for a, b in zip(recent, recent[1:]):
                cv2.line(image, point(a), point(b), (255, 0, 255), 1, cv2.LINE_AA)
            if index < len(instrument_px) and np.isfinite(instrument_px[index]).all():
                cv2.circle(image, point(instrument_px[index]), 4, (255, 0, 255), -1, cv2.LINE_AA)
            cv2.putText(image, f"frame {index}", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
            for row, (text, colour) in enumerate(QA_LEGEND):
                cv2.putText(image, text, (8, size[1] - 10 - 16 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
            writer.write(image)
    finally:
        writer.release()
    return path


def project_path(rig, xyz: np.ndarray, side: str = "left") -> np.ndarray:
    """Project a (n_frames, 3) path in each frame's camera coordinates to (n_frames, 2) px, NaN kept.

    Parameters
    ----------
    rig : StereoRig
        The calibration.
    xyz : (n_frames, 3) ndarray
        E.g. trajectory.h5 ``xyz_raw``, mm.
    side : {"left", "right"}
        The camera.
    """
    xyz = _array("xyz", xyz, (None, 3))
    pixels = np.full((len(xyz), 2), np.nan)
    finite = np.isfinite(xyz).all(axis=1)
    pixels[finite] = rig.project(xyz[finite], side)
    return pixels
