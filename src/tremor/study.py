"""The study: one summary per session, the table, and the comparison of conditions."""
from __future__ import annotations

import csv
import json
import math
import os
from collections import Counter
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from scipy import stats

from tremor import spectrum

SUMMARY_FIELDS = (
    "session", "condition", "subject", "n_frames", "fps", "tracked_fraction", "calibration_rms_px",
    "stabilisation_residual_mm", "peak_freq_hz", "peak_amplitude_mm", "band_rms_mm",
)
MEASURES = ("band_rms_mm", "band_rms_above_floor_mm", "peak_amplitude_mm", "peak_freq_hz")


def _number(value: Any) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def write_summary(path: str | os.PathLike, summary: dict[str, Any]) -> None:
    """Write summary.json whole or not at all (NaN becomes null, as JSON has no NaN)."""
    clean = {key: (_number(value) if isinstance(value, (float, np.floating)) else value) for key, value in summary.items()}
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(clean, indent=2, default=lambda v: v.item() if isinstance(v, np.generic) else str(v)) + "\n")
    os.replace(tmp, path)


def read_summaries(paths: Iterable[str | os.PathLike]) -> list[dict[str, Any]]:
    """Load summary.json files, sorted by condition, subject and session."""
    rows = [json.loads(Path(p).read_text()) for p in paths]
    return sorted(rows, key=lambda r: (str(r.get("condition")), str(r.get("subject")), str(r.get("session"))))


def write_table(path: str | os.PathLike, rows: list[dict[str, Any]]) -> None:
    """tremor_summary.tsv: one row per session, the summary fields as columns (extra fields after)."""
    extra = sorted({key for row in rows for key in row} - set(SUMMARY_FIELDS))
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=[*SUMMARY_FIELDS, *extra], delimiter="\t", restval="")
        writer.writeheader()
        for row in rows:
            writer.writerow({key: ("" if value is None else value) for key, value in row.items()})
    os.replace(tmp, path)


def comparison_groups(rows: list[dict[str, Any]], preferred: tuple[str, str] = ("manual", "robot")) -> tuple[str, str]:
    """The two conditions a study compares, first the one the second is measured against.

    ``preferred`` (manual against robot) where the study has both; otherwise
    a study of exactly two conditions compares those two (a preferred one
    keeps its place: hand against robot, manual against assisted; others in
    alphabetical order), since the contract lets a study name its groups.
    Any other study keeps ``preferred`` and is reported as not compared.
    """
    present = sorted({str(r["condition"]) for r in rows if r.get("condition") is not None})
    if set(preferred) <= set(present) or len(present) != 2:
        return preferred
    if preferred[0] in present or preferred[1] in present:
        known = next(c for c in present if c in preferred)
        other = next(c for c in present if c != known)
        return (known, other) if known == preferred[0] else (other, known)
    return present[0], present[1]


def compare_conditions(
    rows: list[dict[str, Any]], measure: str, *, groups: tuple[str, str] | None = None, alpha: float = 0.05
) -> dict[str, Any]:
    """Compare one measure between two conditions with the test the design allows.

    Subjects who did both conditions are compared pairwise (Wilcoxon signed-rank,
    exact); otherwise the groups are compared as independent samples
    (Mann-Whitney U, exact). Sessions marked insufficient or with no value are
    left out. The effect size is the rank-biserial correlation (positive when
    the first group is larger).

    Parameters
    ----------
    groups : (2,) tuple of str, optional
        The conditions compared; :func:`comparison_groups` of the rows when
        None.

    Returns
    -------
    dict
        ``test``, ``n`` per group (and ``n_pairs``), ``medians``, ``statistic``,
        ``p_value``, ``effect_size``, ``min_possible_p`` (the smallest p the
        test can give at this n), ``left_out`` (sessions of the groups marked
        insufficient or without a value), ``conclusion`` (a sentence).
    """
    groups = comparison_groups(rows) if groups is None else tuple(groups)
    first, second = groups
    valid = [r for r in rows if r.get(measure) is not None and not r.get("insufficient")]
    values = {g: [float(r[measure]) for r in valid if r.get("condition") == g] for g in groups}
    by_subject: dict[str, dict[str, list[float]]] = {}
    for r in valid:
        if r.get("subject") and r.get("condition") in groups:
            by_subject.setdefault(r["subject"], {}).setdefault(r["condition"], []).append(float(r[measure]))
    pairs = [(np.mean(v[first]), np.mean(v[second])) for v in by_subject.values() if first in v and second in v]
    left_out = sorted(str(r.get("session")) for r in rows if r.get("condition") in groups and r not in valid)
    out: dict[str, Any] = {
        "measure": measure,
        "n": {g: len(values[g]) for g in groups},
        "medians": {g: (float(np.median(values[g])) if values[g] else None) for g in groups},
        "left_out": left_out,
    }
    dropped = (f" Left out (insufficient or no value): {', '.join(left_out)}." if left_out else "")
    if len(pairs) >= 2 and len(pairs) >= min(len(values[first]), len(values[second])):
        a, b = np.array(pairs).T
        diff = a - b
        out["test"] = "Wilcoxon signed-rank (paired by subject)"
        out["n_pairs"] = len(pairs)
        result = stats.wilcoxon(a, b, method="exact") if np.any(diff) else None
        ranks = stats.rankdata(np.abs(diff[diff != 0]))
        positive = ranks[diff[diff != 0] > 0].sum()
        total = ranks.sum()
        out["statistic"] = float(result.statistic) if result else 0.0
        out["p_value"] = float(result.pvalue) if result else 1.0
        out["effect_size"] = float((2 * positive - total) / total) if total else 0.0
        out["min_possible_p"] = float(2.0 ** (1 - len(pairs)))
    elif values[first] and values[second]:
        n1, n2 = len(values[first]), len(values[second])
        result = stats.mannwhitneyu(values[first], values[second], alternative="two-sided", method="exact")
        out["test"] = "Mann-Whitney U (independent groups)"
        out["statistic"] = float(result.statistic)
        out["p_value"] = float(result.pvalue)
        out["effect_size"] = float(2 * result.statistic / (n1 * n2) - 1)
        out["min_possible_p"] = float(2.0 / math.comb(n1 + n2, n1))
    else:
        out.update(test=None, statistic=None, p_value=None, effect_size=None, min_possible_p=None)
        found = Counter(str(r.get("condition")) for r in valid)
        have = ", ".join(f"{found[c]} {c}" for c in sorted({*groups, *found})) or "none"
        out["conclusion"] = (f"{measure}: not compared: {first} against {second} needs at least one session with a "
                             f"value in each; sessions with a value: {have}.{dropped}")
        return out
    out["conclusion"] = _conclusion(out, first, second, alpha) + dropped
    return out


def _conclusion(out: dict[str, Any], first: str, second: str, alpha: float) -> str:
    med = out["medians"]
    direction = "lower" if med[second] < med[first] else "higher"
    sizes = f"n = {out['n'][first]} {first}, {out['n'][second]} {second}"
    if out["min_possible_p"] > alpha:
        return (
            f"{second} median {med[second]:.4g} is {direction} than {first} median {med[first]:.4g} "
            f"(effect size {out['effect_size']:+.2f}), but with {sizes} the {out['test']} cannot reach "
            f"p < {alpha} (smallest possible p = {out['min_possible_p']:.3g}): too few sessions to conclude."
        )
    verdict = "a significant difference" if out["p_value"] < alpha else "no significant difference"
    return (
        f"{second} median {med[second]:.4g} vs {first} median {med[first]:.4g} "
        f"(effect size {out['effect_size']:+.2f}, {sizes}): {out['test']} p = {out['p_value']:.3g}, {verdict} at {alpha}."
    )


def session_summary(
    session: str,
    meta: dict[str, Any],
    *,
    calibration_attrs: dict[str, Any],
    residual_mm: np.ndarray,
    trajectory: dict[str, Any],
    fps: float,
    spectrum_attrs: dict[str, Any],
    truth_spectrum: Any = None,
    truth_attrs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """summary.json of one session (CONTRACT section 3), with the truth beside it when known.

    Parameters
    ----------
    meta : dict
        The session's validated metadata (session.yaml over the study defaults).
    calibration_attrs : dict
        Attributes of calibration.h5 (``rms_px``).
    residual_mm : (n_frames,) ndarray
        transforms.h5 ``residual_mm``.
    trajectory : dict
        trajectory.h5 datasets (``xyz``).
    spectrum_attrs : dict
        Attributes of spectrum.h5 (peak, band RMS, ``insufficient``,
        ``reason``, ``noise_floor_mm``: the band RMS measurement noise alone
        gives; ``band_rms_above_floor_mm`` is the band RMS less it, in power;
        ``exposure_ms``, the exposure the spectrum divided out).
    truth_spectrum : SpectrumResult, optional
        The same analysis of the simulator's true instrument centroid
        (simulated sessions only).
    truth_attrs : dict, optional
        Attributes of the simulator's truth file.
    """
    xyz = np.asarray(trajectory["xyz"], dtype=float)
    tracked = np.isfinite(xyz).all(axis=1)
    summary: dict[str, Any] = {
        "session": session,
        "condition": meta["condition"],
        "subject": meta.get("subject"),
        "n_frames": int(len(xyz)),
        "fps": float(fps),
        "tracked_fraction": float(tracked.mean()) if len(xyz) else 0.0,
        "calibration_rms_px": float(calibration_attrs["rms_px"]),
        "stabilisation_residual_mm": float(np.nanmedian(residual_mm)) if np.isfinite(residual_mm).any() else float("nan"),
        "peak_freq_hz": float(spectrum_attrs["peak_freq_hz"]),
        "peak_amplitude_mm": float(spectrum_attrs["peak_amplitude_mm"]),
        "band_rms_mm": float(spectrum_attrs["band_rms_mm"]),
        "insufficient": bool(spectrum_attrs["insufficient"]),
        "insufficient_reason": str(spectrum_attrs.get("reason") or ""),
        "noise_floor_mm": float(spectrum_attrs.get("noise_floor_mm", float("nan"))),
    }
    summary["band_rms_above_floor_mm"] = spectrum.band_rms_above_floor(summary["band_rms_mm"], summary["noise_floor_mm"])
    summary["exposure_ms"] = float(spectrum_attrs.get("exposure_ms", 0.0))
    if truth_spectrum is not None:
        summary.update(
            true_peak_freq_hz=float(truth_spectrum.peak_freq_hz),
            true_peak_amplitude_mm=float(truth_spectrum.peak_amplitude_mm),
            true_band_rms_mm=float(truth_spectrum.band_rms_mm),
            true_tremor_freq_hz=float((truth_attrs or {}).get("tremor_freq_hz", float("nan"))),
        )
    return summary
