"""HTML tables for the study report: the sessions, the comparison of conditions, measured against true."""
from __future__ import annotations

import html
import os
from pathlib import Path
from typing import Any, Iterable, Mapping

TABLE_FIELDS = (
    "session", "condition", "subject", "n_frames", "fps", "tracked_fraction", "calibration_rms_px",
    "stabilisation_residual_mm", "peak_freq_hz", "peak_amplitude_mm", "band_rms_mm", "noise_floor_mm",
    "band_rms_above_floor_mm", "insufficient",
)
# (measured field, true field, unit) for simulated sessions.
TRUTH_PAIRS = (
    ("band_rms_mm", "true_band_rms_mm", "mm"),
    ("band_rms_above_floor_mm", "true_band_rms_mm", "mm"),
    ("peak_amplitude_mm", "true_peak_amplitude_mm", "mm"),
    ("peak_freq_hz", "true_peak_freq_hz", "Hz"),
    ("peak_freq_hz", "true_tremor_freq_hz", "Hz"),
)
STYLE = (
    "body{font-family:sans-serif;font-size:13px}table{border-collapse:collapse;margin-bottom:1.5em}"
    "th,td{border:1px solid #bbb;padding:3px 8px;text-align:right}th{background:#eee}"
    "td:first-child,th:first-child{text-align:left}caption{text-align:left;font-weight:bold;padding:4px 0}"
)


def _cell(value: Any) -> str:
    if value is None or value == "":
        return "&ndash;"
    if isinstance(value, float):
        return f"{value:.4g}"
    return html.escape(str(value))


def html_table(rows: Iterable[Mapping[str, Any]], columns: Iterable[str], *, caption: str = "") -> str:
    """An HTML ``<table>`` of ``rows`` (mappings), one column per key in ``columns``."""
    columns = list(columns)
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join("<tr>" + "".join(f"<td>{_cell(row.get(c))}</td>" for c in columns) + "</tr>" for row in rows)
    title = f"<caption>{html.escape(caption)}</caption>" if caption else ""
    return f"<table>{title}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def comparison_rows(comparisons: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per measure of comparison.json: test, n per group, medians, p, effect size, conclusion."""
    rows = []
    for measure, c in comparisons.items():
        rows.append({
            "measure": measure,
            "test": c.get("test") or "not compared",
            "n": ", ".join(f"{g} {k}" for g, k in (c.get("n") or {}).items())
            + (f" ({c['n_pairs']} pairs)" if c.get("n_pairs") else ""),
            "medians": ", ".join(f"{g} {_cell(m)}" for g, m in (c.get("medians") or {}).items()),
            "p": c.get("p_value"),
            "smallest possible p": c.get("min_possible_p"),
            "effect size": c.get("effect_size"),
            "conclusion": c.get("conclusion", ""),
        })
    return rows


def truth_rows(rows: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Measured against true values, one row per simulated session and measure (sessions without truth left out)."""
    out = []
    for row in rows:
        for measured, true, unit in TRUTH_PAIRS:
            if true not in row:
                continue
            value, truth = row.get(measured), row.get(true)
            error = value - truth if value is not None and truth is not None else None
            out.append({
                "session": row.get("session"), "condition": row.get("condition"), "measure": measured, "unit": unit,
                "measured": value, "true": truth, "true from": true, "error": error,
                "relative error": error / truth if error is not None and truth else None,
            })
    return out


def summary_page(rows: list[Mapping[str, Any]], comparisons: Mapping[str, Mapping[str, Any]]) -> str:
    """The study table and the comparison of conditions, as one HTML page."""
    return _page(
        "Tremor study",
        html_table(rows, TABLE_FIELDS, caption="Sessions (tremor_summary.tsv)")
        + "<p>noise_floor_mm: the band RMS that the measurement's own noise gives (from the instrument fit's "
          "per-frame uncertainty). A band RMS not well above it is noise, not tremor the video resolves. "
          "band_rms_above_floor_mm: the band RMS less the floor, in power, an estimate of the tremor's own "
          "(rough where the two are close).</p>"
        + html_table(comparison_rows(comparisons),
                     ("measure", "test", "n", "medians", "p", "smallest possible p", "effect size", "conclusion"),
                     caption="Comparison of conditions (comparison.json)"),
    )


def truth_page(rows: list[Mapping[str, Any]]) -> str:
    """Measured against true values of the simulated sessions, as one HTML page."""
    found = truth_rows(rows)
    columns = ("session", "condition", "measure", "unit", "measured", "true", "true from", "error", "relative error")
    body = (html_table(found, columns,
                       caption="Simulated sessions: measured against the simulator's truth")
            if found else "<p>No simulated session in this study: there is no truth to compare with.</p>")
    return _page("Measured against true", body)


def _page(title: str, body: str) -> str:
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{STYLE}</style></head><body>{body}</body></html>\n")


def write_page(path: str | os.PathLike, page: str) -> Path:
    """Write an HTML page whole or not at all."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(page)
    os.replace(tmp, path)
    return path
