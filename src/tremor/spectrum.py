"""The tremor spectrum of a 3D trajectory with gaps.

The measured path is split into the intentional (voluntary) motion, a
zero-phase low-pass below ``voluntary_cutoff_hz``, and the involuntary rest,
which is what every spectrum here is taken of. Gaps are never fed to an FFT:
gaps of at most ``max_gap_s`` are filled by autoregressive interpolation,
longer ones split the path into segments, and segments shorter than
``min_cycles`` periods of the band's low edge are left out.

One spectrum from several segments: each segment is Hann-windowed, its
amplitude corrected by the window's coherent gain (``2 / sum(w)``, so that a
sinusoid of amplitude A reads A), zero-padded to one common FFT length
(``pad_factor`` times the longest segment, so that every segment lands on the
same frequency grid and the grid is fine enough to bound the scalloping loss
below 0.5 %), and the segments' amplitude spectra are averaged weighted by
their lengths. The Welch PSD is formed the same way (per segment, common
``nfft``, length-weighted mean).

A camera records each frame's mean position over its exposure, which scales
a motion at f Hz by sinc(f * exposure) (a 10 Hz tremor filmed at 1/60 s reads
5 % low, at 1/30 s 17 %). Given the exposure, each segment has that divided
out first, so that every figure here is the motion's own.

The tremor peak is the frequency in the band where the summed amplitude
spectrum rises most (in mm) above its own smooth background (a running median
``background_width_hz`` wide), not merely where it is largest: slow voluntary
motion leaks a broad, large hump into the band's low edge, which the running
median follows, while a tremor line is narrower than the median's window.
The peak is then moved to the local maximum of the amplitude spectrum itself,
so that ``peak_amplitude_mm`` is the amplitude at the reported peak.
"""
from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import h5py
import numpy as np
from scipy import fft, ndimage, signal

from tremor import io

DEFAULT_BAND_HZ = (4.0, 12.0)
"""Default tremor band for 30 fps video.

4 Hz: the low edge of physiological and pathological hand tremor, clear of
surgeons' voluntary motion (mostly below 2 Hz). 12 Hz: the upper end of
physiological tremor; it keeps the band-pass filter's roll-off below the
15 Hz Nyquist limit of 30 fps video (an edge at Nyquist cannot be designed),
and the 12-15 Hz range there is mostly tracking noise and aliased motion.
"""


@dataclass
class SpectrumResult:
    """The frequency analysis of one trajectory.

    Attributes
    ----------
    freq_hz : (m,) ndarray
        Frequency grid of the amplitude spectra, 0 to fps/2, Hz.
    amplitude_mm : (m, 3) ndarray
        Single-sided amplitude spectrum of x, y, z, mm (a sinusoid of
        amplitude A mm reads A); NaN when ``insufficient``.
    amplitude_sum_mm : (m,) ndarray
        Sum over the three axes, mm (the original's "maximum possible
        movement").
    psd_freq_hz : (m2,) ndarray
        Frequency grid of the Welch PSD, Hz.
    psd_mm2_per_hz : (m2, 3) ndarray
        Welch power spectral density of x, y, z, mm^2/Hz.
    band_hz : (2,) ndarray
        Tremor band used, Hz.
    peak_freq_hz, peak_amplitude_mm : float
        The tremor peak in the band and ``amplitude_sum_mm`` there; NaN when
        ``insufficient``.
    band_rms_mm : float
        RMS over the observed samples of the 3D displacement band-passed to
        ``band_hz``, mm; NaN when ``insufficient``.
    band_displacement_mm : (n, 3) ndarray
        The band-passed displacement per sample, mm; NaN in gaps and in
        segments too short to analyse.
    lowpass_xyz : (n, 3) ndarray
        The tremor-free (intentional) path: the trajectory low-passed below
        the voluntary cutoff, mm; NaN where ``band_displacement_mm`` is.
    fps : float
        Sampling rate, Hz.
    n_samples : int
        Observed (finite) samples in the input.
    n_segments : int
        Segments analysed.
    insufficient : bool
        True when no segment is long enough for the band.
    reason : str
        Why the result is insufficient; empty otherwise.
    exposure_s : float
        The camera exposure divided out of the trajectory, s (0: none).
    """

    freq_hz: np.ndarray
    amplitude_mm: np.ndarray
    amplitude_sum_mm: np.ndarray
    psd_freq_hz: np.ndarray
    psd_mm2_per_hz: np.ndarray
    band_hz: np.ndarray
    peak_freq_hz: float
    peak_amplitude_mm: float
    band_rms_mm: float
    band_displacement_mm: np.ndarray
    lowpass_xyz: np.ndarray
    fps: float
    n_samples: int
    n_segments: int
    insufficient: bool
    reason: str
    exposure_s: float = 0.0


class TrajectoryFile(NamedTuple):
    """A trajectory as read from a file.

    Attributes
    ----------
    xyz : (n, 3) ndarray
        Positions, mm, NaN in gaps.
    fps : float or None
        The file's sampling rate where it records one.
    covariance : (n, 3, 3) ndarray or None
        trajectory.h5's ``xyz_covariance``, mm^2; None where the file has none
        (CSV, older files).
    exposure_s : float
        trajectory.h5's camera exposure (attribute ``exposure_ms``), s; 0 where
        the file records none.
    """

    xyz: np.ndarray
    fps: float | None
    covariance: np.ndarray | None = None
    exposure_s: float = 0.0


def load_trajectory(path: str | os.PathLike) -> TrajectoryFile:
    """Read a 3D trajectory from a trajectory.h5 or a CSV/TSV file.

    Parameters
    ----------
    path : path-like
        ``.h5``/``.hdf5``: dataset ``xyz`` (n, 3) mm, optional attributes
        ``fps`` and ``exposure_ms``, optional dataset ``xyz_covariance``
        (n, 3, 3) mm^2. Otherwise a delimited text file (comma, tab or
        semicolon) whose header row names columns ``x``, ``y``, ``z`` (any
        case, other columns ignored), one row per sample in mm; empty or NaN
        cells are gaps.

    Returns
    -------
    TrajectoryFile

    Raises
    ------
    io.InputError
        When the file is missing or unreadable, or the columns or datasets
        are not there or not of their shapes.
    """
    path = Path(path)
    if not path.is_file():
        raise io.InputError(f"{path}: file not found")
    if path.suffix.lower() in (".h5", ".hdf5"):
        return _load_h5(path)
    return TrajectoryFile(_load_table(path), None)


def _load_h5(path: Path) -> TrajectoryFile:
    try:
        with h5py.File(path, "r") as h5:
            if "xyz" not in h5:
                raise io.InputError(f"{path}: no dataset 'xyz' (expected the (n, 3) trajectory in mm)")
            xyz = np.asarray(h5["xyz"][()], dtype=float)
            fps = h5.attrs.get("fps")
            exposure_s = float(h5.attrs.get("exposure_ms", 0.0)) / 1000.0
            covariance = (np.asarray(h5["xyz_covariance"][()], dtype=float) if "xyz_covariance" in h5 else None)
    except OSError as error:
        raise io.InputError(f"{path}: cannot read this file as HDF5 ({error})") from None
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise io.InputError(f"{path}: dataset 'xyz' has shape {xyz.shape}, expected (n, 3)")
    if covariance is not None and (covariance.ndim != 3 or covariance.shape[1:] != (3, 3)):
        raise io.InputError(f"{path}: dataset 'xyz_covariance' has shape {covariance.shape}, expected (n, 3, 3)")
    return TrajectoryFile(xyz, None if fps is None else float(fps), covariance, exposure_s)


def _load_table(path: Path) -> np.ndarray:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as error:
        raise io.InputError(f"{path}: cannot read this file as text ({error})") from None
    lines = [line for line in text.splitlines() if line.strip()]
    if not lines:
        raise io.InputError(f"{path}: the file is empty (expected a header row naming columns x, y, z)")
    delimiter = max("\t,;", key=lines[0].count)
    rows = list(csv.reader(lines, delimiter=delimiter))
    header = [name.strip().lower() for name in rows[0]]
    missing = [axis for axis in "xyz" if axis not in header]
    if missing:
        raise io.InputError(
            f"{path}: missing column(s) {', '.join(missing)} in the header row "
            f"(found {', '.join(repr(name) for name in rows[0])}; expected columns named x, y, z in mm)"
        )
    columns = [header.index(axis) for axis in "xyz"]
    xyz = np.full((len(rows) - 1, 3), np.nan)
    for i, row in enumerate(rows[1:]):
        for j, column in enumerate(columns):
            cell = row[column].strip() if column < len(row) else ""
            if cell:
                try:
                    xyz[i, j] = float(cell)
                except ValueError:
                    raise io.InputError(
                        f"{path}: line {i + 2}, column {'xyz'[j]}: {cell!r} is not a number"
                    ) from None
    return xyz


def gap_segments(valid: np.ndarray, *, fps: float, max_gap_s: float = 0.1) -> list[tuple[int, int]]:
    """Split a sample mask into segments, bridging short gaps.

    Parameters
    ----------
    valid : (n,) bool ndarray
        True where a sample was observed.
    fps : float
        Sampling rate, Hz.
    max_gap_s : float
        Longest gap (s) kept inside a segment, to be interpolated.

    Returns
    -------
    list of (start, stop)
        Half-open sample ranges that begin and end on observed samples.
    """
    index = np.flatnonzero(valid)
    if index.size == 0:
        return []
    max_missing = int(math.floor(max_gap_s * fps + 1e-9))
    breaks = np.flatnonzero(np.diff(index) - 1 > max_missing)
    starts = np.r_[index[0], index[breaks + 1]]
    stops = np.r_[index[breaks], index[-1]] + 1
    return list(zip(starts.tolist(), stops.tolist()))


def fill_gaps(segment: np.ndarray, *, ar_order: int = 8) -> np.ndarray:
    """Fill the short gaps inside one segment by autoregressive interpolation.

    The missing samples are those that minimise the squared prediction error
    of an AR model fitted to the segment's own gap-free stretches (Janssen's
    least-squares interpolation). Hand-written because SciPy has none, and
    splines miss badly at 30 fps, where 7 Hz tremor has barely four samples
    per period.

    Parameters
    ----------
    segment : (L, 3) ndarray
        Positions, mm, NaN rows in gaps; first and last rows observed.
    ar_order : int
        Order of the AR model (past samples used to predict the next).

    Returns
    -------
    (L, 3) ndarray
        The segment with its gaps filled (linear interpolation where the
        segment is too short to fit the model).
    """
    missing = ~np.isfinite(segment).all(axis=1)
    if not missing.any():
        return segment
    t = np.arange(len(segment))
    lags = np.lib.stride_tricks.sliding_window_view(t, ar_order + 1)
    touched = missing[lags]
    complete = lags[~touched.any(axis=1)]
    if len(complete) < 2 * ar_order:
        return np.column_stack([np.interp(t, t[~missing], segment[~missing, k]) for k in range(3)])
    rows = lags[touched.any(axis=1)]
    unknown = np.flatnonzero(missing)
    column = np.full(len(segment), -1)
    column[unknown] = np.arange(len(unknown))
    filled = segment.copy()
    for k in range(3):
        x = segment[:, k] - segment[~missing, k].mean()
        coef, *_ = np.linalg.lstsq(x[complete[:, :-1]], x[complete[:, -1]], rcond=None)
        error_filter = np.r_[-coef, 1.0]
        design = np.zeros((len(rows), len(unknown)))
        row_index = np.broadcast_to(np.arange(len(rows))[:, None], rows.shape)
        is_unknown = missing[rows]
        np.add.at(design, (row_index[is_unknown], column[rows[is_unknown]]),
                  np.broadcast_to(error_filter, rows.shape)[is_unknown])
        target = -np.where(is_unknown, 0.0, error_filter * np.nan_to_num(x[rows])).sum(axis=1)
        solution, *_ = np.linalg.lstsq(design, target, rcond=None)
        filled[unknown, k] = solution + segment[~missing, k].mean()
    return filled


def _zero_phase(sos: np.ndarray, segment: np.ndarray, padlen: int) -> np.ndarray:
    return signal.sosfiltfilt(sos, segment, axis=0, padtype="odd", padlen=min(padlen, len(segment) - 1))


def _even_fft_length(n: int) -> int:
    return 2 * fft.next_fast_len(int(math.ceil(n / 2)))


def undo_exposure(segment: np.ndarray, fps: float, exposure_s: float) -> np.ndarray:
    """A segment as an instantaneous shutter would have sampled it: the exposure's average divided out.

    Averaging over an exposure of e seconds multiplies a motion at f Hz by sinc(f e), which is 0.64 at
    the Nyquist frequency for an exposure of the whole frame interval: dividing by it in the frequency
    domain, exact for that model, amplifies by at most 1.57. The segment is mirrored first so that the
    FFT sees no jump at its ends.

    Parameters
    ----------
    segment : (L, 3) ndarray
        Positions without gaps, mm.
    fps : float
        Sampling rate, Hz.
    exposure_s : float
        Exposure time, s (0 returns the segment as it is).

    Returns
    -------
    (L, 3) ndarray
        The positions with the exposure's averaging undone, mm.
    """
    if exposure_s <= 0:
        return segment
    mirrored = np.concatenate([segment, segment[::-1]])
    gain = np.sinc(fft.rfftfreq(len(mirrored), 1 / fps) * exposure_s)
    return fft.irfft(fft.rfft(mirrored, axis=0) / gain[:, None], n=len(mirrored), axis=0)[:len(segment)]


def _amplitude_spectrum(segments: list[np.ndarray], nfft: int) -> np.ndarray:
    total = np.zeros((nfft // 2 + 1, 3))
    weight = 0
    for segment in segments:
        window = signal.windows.hann(len(segment), sym=False)
        spectrum = np.abs(fft.rfft(segment * window[:, None], n=nfft, axis=0)) * (2.0 / window.sum())
        spectrum[0] /= 2
        spectrum[-1] /= 2
        total += len(segment) * spectrum
        weight += len(segment)
    return total / weight


def _welch(segments: list[np.ndarray], fps: float, nperseg: int) -> tuple[np.ndarray, np.ndarray]:
    nfft = _even_fft_length(nperseg)
    total = np.zeros((nfft // 2 + 1, 3))
    weight = 0
    for segment in segments:
        freq, psd = signal.welch(segment, fs=fps, nperseg=min(nperseg, len(segment)), nfft=nfft, axis=0)
        total += len(segment) * psd
        weight += len(segment)
    return freq, total / weight


def band_problem(fps: float, band_hz, *, fps_source: str, band_source: str = "spectrum.band_hz") -> str:
    """Why a tremor band cannot be analysed at a frame rate ('' when it can).

    The band must lie inside (0, fps / 2]. The workflow checks it before a
    study runs, so that a session whose Nyquist limit lies below the band
    stops before its videos are processed rather than at its spectrum.

    Parameters
    ----------
    fps : float
        Frame rate, Hz (a rate that is not positive is its own problem: '').
    band_hz : (2,) sequence
        Tremor band, Hz.
    fps_source, band_source : str
        Where the frame rate and the band were set, as the message names them.
    """
    low, high = (float(edge) for edge in band_hz)
    if not fps > 0 or 0 < low < high <= fps / 2:
        return ""
    if not 0 < low < high:
        return f"{band_source} {low:g}-{high:g} Hz: expected a band 0 < low < high"
    return (f"{fps_source} {fps:g} fps puts the Nyquist limit at {fps / 2:g} Hz, below the upper edge of the tremor "
            f"band {band_source} {low:g}-{high:g} Hz (expected a band inside 0-{fps / 2:g} Hz at this rate)")


def tremor_peak(
    freq_hz: np.ndarray,
    amplitude_sum_mm: np.ndarray,
    band_hz: tuple[float, float],
    *,
    background_width_hz: float = 2.0,
) -> tuple[float, float]:
    """The spectral line in the band that stands out of the smooth background.

    Parameters
    ----------
    freq_hz : (m,) ndarray
        Uniform frequency grid, Hz.
    amplitude_sum_mm : (m,) ndarray
        Amplitude spectrum, mm.
    band_hz : (2,) sequence
        Band searched, Hz.
    background_width_hz : float
        Width of the running median taken as the smooth background, Hz; much
        wider than a tremor line, narrower than the band.

    Returns
    -------
    peak_freq_hz, peak_amplitude_mm : float
        The frequency where ``amplitude_sum_mm`` rises most above its
        background (in mm) in the band, moved to the local maximum of
        ``amplitude_sum_mm`` (not beyond the band's edges), and the
        amplitude there.
    """
    step = freq_hz[1] - freq_hz[0]
    size = max(3, int(round(background_width_hz / step)) | 1)
    background = ndimage.median_filter(amplitude_sum_mm, size=size, mode="reflect")
    in_band = np.flatnonzero((freq_hz >= band_hz[0]) & (freq_hz <= band_hz[1]))
    if in_band.size == 0:
        in_band = np.array([np.argmin(np.abs(freq_hz - np.mean(band_hz)))])
    best = in_band[np.argmax(amplitude_sum_mm[in_band] - background[in_band])]
    # Climb to the top of the line, so the amplitude reported is the amplitude at the peak; a line
    # topping out beyond the band's edge stops there (the peak is the band's, CONTRACT section 3).
    first, last = in_band[0], in_band[-1]
    while best < last and amplitude_sum_mm[best + 1] > amplitude_sum_mm[best]:
        best += 1
    while best > first and amplitude_sum_mm[best - 1] > amplitude_sum_mm[best]:
        best -= 1
    return float(freq_hz[best]), float(amplitude_sum_mm[best])


def tremor_spectrum(
    xyz: np.ndarray,
    fps: float,
    *,
    band_hz: tuple[float, float] = DEFAULT_BAND_HZ,
    voluntary_cutoff_hz: float = 2.0,
    max_gap_s: float = 0.1,
    min_cycles: float = 3.0,
    pad_factor: int = 8,
    welch_segment_s: float = 4.0,
    background_width_hz: float = 2.0,
    filter_order: int = 8,
    ar_order: int = 8,
    exposure_s: float = 0.0,
) -> SpectrumResult:
    """Amplitude spectra, PSD, tremor peak and band RMS of a 3D trajectory.

    Parameters
    ----------
    xyz : (n, 3) ndarray
        Positions, mm, NaN in gaps (a row with any NaN is a gap).
    fps : float
        Sampling rate, Hz.
    band_hz : (2,) sequence
        Tremor band, Hz; the upper edge at most fps/2 (at fps/2 the band is
        a high-pass).
    voluntary_cutoff_hz : float
        Intentional motion is what lies below this (Hz); it is lowered to
        half the band's low edge when the band reaches down that far.
    max_gap_s : float
        Gaps up to this long (s) are interpolated; longer ones split segments.
    min_cycles : float
        Shortest usable segment, in periods of the band's low edge.
    pad_factor : int
        Zero-padding of the longest segment (sets the common frequency grid).
    welch_segment_s : float
        Welch sub-segment length, s.
    background_width_hz : float
        Running-median width of the smooth background for the peak search, Hz.
    filter_order : int
        Butterworth order of the low-pass and band-pass (applied forward and
        backward, so the effective order is doubled and the phase is zero).
        Each edge halves a tone's amplitude whatever the order; 8 keeps a
        tone half a hertz inside the 4-12 Hz band at 94-98 % of its band
        RMS and one a hertz inside at 99-100 %, where 4 kept 81-87 % and
        95-98 % (a 4.5 Hz Parkinsonian tremor read 19 % low).
    ar_order : int
        Order of the autoregressive model that fills the short gaps.
    exposure_s : float
        The cameras' exposure time, s, at most one frame interval: the
        motion each frame averages over, divided out of every segment
        (0: taken as instantaneous).

    Returns
    -------
    SpectrumResult
        See its attributes. When no segment is long enough the result has
        ``insufficient=True`` with a reason, NaN spectra, peak and RMS.

    Raises
    ------
    io.InputError
        When ``xyz`` is not (n, 3), ``fps`` is not positive, the band is
        not inside (0, fps/2], or the exposure is not within one frame interval.
    """
    xyz = np.asarray(xyz, dtype=float)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise io.InputError(f"trajectory has shape {xyz.shape}, expected (n, 3)")
    if not fps > 0:
        raise io.InputError(f"fps must be positive, got {fps}")
    problem = band_problem(fps, band_hz, fps_source="the sampling rate", band_source="band_hz")
    if problem:
        raise io.InputError(problem)
    if not 0 <= exposure_s <= 1 / fps * (1 + 1e-9):
        raise io.InputError(f"exposure {exposure_s * 1000:g} ms: expected 0 to one frame interval "
                            f"({1000 / fps:g} ms at {fps:g} fps)")
    low, high = (float(edge) for edge in band_hz)
    valid = np.isfinite(xyz).all(axis=1)
    min_length = int(math.ceil(min_cycles * fps / low))
    segments = [
        (start, stop)
        for start, stop in gap_segments(valid, fps=fps, max_gap_s=max_gap_s)
        if stop - start >= min_length
    ]
    n = len(xyz)
    band_displacement = np.full((n, 3), np.nan)
    lowpass_xyz = np.full((n, 3), np.nan)
    band = np.array([low, high])
    if not segments:
        longest = max((stop - start for start, stop in gap_segments(valid, fps=fps, max_gap_s=max_gap_s)), default=0)
        nfft = _even_fft_length(max(2, longest))
        psd_freq = fft.rfftfreq(_even_fft_length(max(2, int(welch_segment_s * fps))), 1 / fps)
        return SpectrumResult(
            freq_hz=fft.rfftfreq(nfft, 1 / fps),
            amplitude_mm=np.full((nfft // 2 + 1, 3), np.nan),
            amplitude_sum_mm=np.full(nfft // 2 + 1, np.nan),
            psd_freq_hz=psd_freq,
            psd_mm2_per_hz=np.full((len(psd_freq), 3), np.nan),
            band_hz=band,
            peak_freq_hz=math.nan,
            peak_amplitude_mm=math.nan,
            band_rms_mm=math.nan,
            band_displacement_mm=band_displacement,
            lowpass_xyz=lowpass_xyz,
            fps=float(fps),
            n_samples=int(valid.sum()),
            n_segments=0,
            insufficient=True,
            exposure_s=float(exposure_s),
            reason=(
                f"no stretch without a gap longer than {max_gap_s:g} s lasts {min_cycles:g} periods of "
                f"{low:g} Hz ({min_length} samples at {fps:g} Hz); the longest has {longest} samples"
            ),
        )

    cutoff = min(voluntary_cutoff_hz, low / 2)
    lowpass_sos = signal.butter(filter_order, cutoff, "lowpass", fs=fps, output="sos")
    band_sos = (
        signal.butter(filter_order, low, "highpass", fs=fps, output="sos")
        if high >= fps / 2
        else signal.butter(filter_order, [low, high], "bandpass", fs=fps, output="sos")
    )
    # Padding by a few periods of the slowest filter keeps its start-up transient off the data.
    padlen = int(3 * fps / cutoff)
    involuntary = []
    for start, stop in segments:
        filled = undo_exposure(fill_gaps(xyz[start:stop], ar_order=ar_order), fps, exposure_s)
        lowpass = _zero_phase(lowpass_sos, filled, padlen)
        lowpass_xyz[start:stop] = lowpass
        band_displacement[start:stop] = _zero_phase(band_sos, filled, padlen)
        involuntary.append(filled - lowpass)
    observed = valid & np.isfinite(band_displacement).all(axis=1)
    band_displacement[~observed] = np.nan
    lowpass_xyz[~observed] = np.nan

    nfft = _even_fft_length(pad_factor * max(len(segment) for segment in involuntary))
    freq = fft.rfftfreq(nfft, 1 / fps)
    amplitude = _amplitude_spectrum(involuntary, nfft)
    amplitude_sum = amplitude.sum(axis=1)
    psd_freq, psd = _welch(involuntary, fps, max(2, int(round(welch_segment_s * fps))))
    peak_freq, peak_amplitude = tremor_peak(freq, amplitude_sum, (low, high), background_width_hz=background_width_hz)
    band_rms = float(np.sqrt(np.mean(np.sum(band_displacement[observed] ** 2, axis=1))))
    return SpectrumResult(
        freq_hz=freq,
        amplitude_mm=amplitude,
        amplitude_sum_mm=amplitude_sum,
        psd_freq_hz=psd_freq,
        psd_mm2_per_hz=psd,
        band_hz=band,
        peak_freq_hz=peak_freq,
        peak_amplitude_mm=peak_amplitude,
        band_rms_mm=band_rms,
        band_displacement_mm=band_displacement,
        lowpass_xyz=lowpass_xyz,
        fps=float(fps),
        n_samples=int(valid.sum()),
        n_segments=len(segments),
        insufficient=False,
        reason="",
        exposure_s=float(exposure_s),
    )


def noise_floor(
    covariance: np.ndarray,
    fps: float,
    *,
    draws: int = 64,
    seed: int = 0,
    **params: Any,
) -> float:
    """Band RMS that measurement noise alone gives, from each sample's covariance.

    The trajectory's own uncertainty (e.g. the instrument fit's, per frame)
    says how much of a measured band RMS is noise: a session whose band RMS
    is near this floor has no tremor the measurement can resolve. White
    Gaussian noise with each sample's covariance, gaps where it is NaN, goes
    through :func:`tremor_spectrum` exactly as a trajectory would (gap
    filling, segments, the band-pass), so nothing about the filters'
    bandwidth is assumed.

    Parameters
    ----------
    covariance : (n, 3, 3) ndarray
        Per-sample covariance of the positions, mm^2; NaN in gaps.
    fps : float
        Sampling rate, Hz.
    draws : int
        Noise realisations averaged (in power).
    seed : int
        Random seed of the realisations.
    **params
        Passed to :func:`tremor_spectrum` (``band_hz`` ...).

    Returns
    -------
    float
        Expected band RMS of the noise, mm (root of the mean power over the
        draws); NaN when the trajectory is insufficient for the band.
    """
    covariance = np.asarray(covariance, dtype=float)
    if covariance.ndim != 3 or covariance.shape[1:] != (3, 3):
        raise io.InputError(f"covariance has shape {covariance.shape}, expected (n, 3, 3)")
    valid = np.isfinite(covariance).all(axis=(1, 2))
    # A covariance is symmetric positive semi-definite: its eigen-decomposition is its square root.
    values, vectors = np.linalg.eigh(np.where(valid[:, None, None], covariance, 0.0))
    root = vectors * np.sqrt(np.clip(values, 0.0, None))[:, None, :]
    rng = np.random.default_rng(seed)
    power = []
    for _ in range(draws):
        noise = np.einsum("nij,nj->ni", root, rng.standard_normal((len(covariance), 3)))
        noise[~valid] = np.nan
        result = tremor_spectrum(noise, fps, **params)
        if result.insufficient:
            return math.nan
        power.append(result.band_rms_mm ** 2)
    return float(np.sqrt(np.mean(power)))


def band_rms_above_floor(band_rms_mm: float, noise_floor_mm: float) -> float:
    """The tremor's own band RMS: the measured one less the noise floor, in power, mm.

    Measurement noise independent of the motion adds to the band's power, so
    ``sqrt(band_rms_mm**2 - noise_floor_mm**2)`` estimates what the motion
    alone gives (0 where the floor is the larger: nothing resolved). Where
    the floor nears the measured value the estimate rests on their difference
    and is rough; the raw band RMS and the floor stay beside it.

    Parameters
    ----------
    band_rms_mm : float
        Measured band RMS (:func:`tremor_spectrum`), mm.
    noise_floor_mm : float
        The band RMS that the measurement's noise alone gives (:func:`noise_floor`), mm.

    Returns
    -------
    float
        mm; NaN when either is NaN.
    """
    if not (math.isfinite(band_rms_mm) and math.isfinite(noise_floor_mm)):
        return math.nan
    return math.sqrt(max(band_rms_mm**2 - noise_floor_mm**2, 0.0))


def write_spectrum(
    path: str | os.PathLike, result: SpectrumResult, *, session: str, params: Mapping[str, Any],
    noise_floor_mm: float = math.nan,
) -> Path:
    """Write spectrum.h5 (the contract's datasets and attributes, and more).

    Datasets: ``freq_hz``, ``amplitude_mm``, ``amplitude_sum_mm``,
    ``psd_freq_hz``, ``psd_mm2_per_hz``, ``band_displacement_mm``,
    ``lowpass_xyz``. Attributes: ``band_hz``, ``peak_freq_hz``,
    ``peak_amplitude_mm``, ``band_rms_mm``, ``fps``, ``n_samples``,
    ``n_segments``, ``insufficient``, ``reason``, ``noise_floor_mm``
    (:func:`noise_floor`; NaN where the trajectory carries no covariance),
    ``exposure_ms`` (the exposure divided out; 0 for none).
    """
    datasets = {
        "freq_hz": result.freq_hz,
        "amplitude_mm": result.amplitude_mm,
        "amplitude_sum_mm": result.amplitude_sum_mm,
        "psd_freq_hz": result.psd_freq_hz,
        "psd_mm2_per_hz": result.psd_mm2_per_hz,
        "band_displacement_mm": result.band_displacement_mm,
        "lowpass_xyz": result.lowpass_xyz,
    }
    attrs = {
        "band_hz": np.asarray(result.band_hz, dtype=float),
        "peak_freq_hz": float(result.peak_freq_hz),
        "peak_amplitude_mm": float(result.peak_amplitude_mm),
        "band_rms_mm": float(result.band_rms_mm),
        "fps": float(result.fps),
        "n_samples": int(result.n_samples),
        "n_segments": int(result.n_segments),
        "insufficient": bool(result.insufficient),
        "reason": result.reason,
        "noise_floor_mm": float(noise_floor_mm),
        "exposure_ms": 1000.0 * float(result.exposure_s),
    }
    return io.write_h5(path, datasets, session=session, params=params, attrs=attrs)
