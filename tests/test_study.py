"""The comparison of conditions on small studies of the shapes users run."""
import numpy as np
import pytest

from tremor import study


def _row(session, condition, subject, value, insufficient=False):
    return {"session": session, "condition": condition, "subject": subject, "insufficient": insufficient,
            "band_rms_mm": None if insufficient else value}


def test_the_summary_says_what_exposure_the_spectrum_divided_out():
    common = dict(calibration_attrs={"rms_px": 0.1}, residual_mm=np.zeros(3), trajectory={"xyz": np.zeros((3, 3))},
                  fps=30.0)
    attrs = {"peak_freq_hz": 9.0, "peak_amplitude_mm": 0.05, "band_rms_mm": 0.04, "insufficient": False}
    meta = {"condition": "manual"}
    assert study.session_summary("S01", meta, spectrum_attrs=attrs, **common)["exposure_ms"] == 0.0
    summary = study.session_summary("S01", meta, spectrum_attrs={**attrs, "exposure_ms": 10.0}, **common)
    assert summary["exposure_ms"] == 10.0


def test_a_study_naming_its_two_conditions_otherwise_is_compared():
    # The contract's condition is any group name (e.g. manual | robot): Hand and Robot used to read "not compared".
    rows = [_row(f"{s}_{c}", c, s, v) for s, c, v in
            [("S01", "Hand", 0.05), ("S01", "Robot", 0.01), ("S02", "Hand", 0.06), ("S02", "Robot", 0.02)]]
    result = study.compare_conditions(rows, "band_rms_mm")
    assert result["test"] == "Wilcoxon signed-rank (paired by subject)" and result["n_pairs"] == 2
    assert result["n"] == {"Hand": 2, "Robot": 2}
    assert result["conclusion"].startswith("Robot median 0.015 is lower than Hand median 0.055")


@pytest.mark.parametrize("conditions, groups", [
    ({"manual", "robot", "sham"}, ("manual", "robot")),
    ({"hand", "robot"}, ("hand", "robot")),
    ({"manual", "assisted"}, ("manual", "assisted")),
    ({"robot", "unassisted"}, ("unassisted", "robot")),
    ({"b", "a"}, ("a", "b")),
    ({"manual"}, ("manual", "robot")),
])
def test_comparison_groups(conditions, groups):
    assert study.comparison_groups([{"condition": c} for c in conditions]) == groups


def test_a_single_condition_study_says_what_it_lacks():
    rows = [_row("A_manual", "manual", "A", 0.05), _row("B_manual", "manual", "B", 0.08)]
    result = study.compare_conditions(rows, "band_rms_mm")
    assert result["test"] is None and result["n"] == {"manual": 2, "robot": 0}
    assert "sessions with a value: 2 manual, 0 robot" in result["conclusion"]


def test_insufficient_sessions_are_named_as_left_out():
    rows = [_row("A_manual", "manual", "A", 0.05), _row("B_manual", "manual", "B", 0.08),
            _row("C_robot", "robot", "C", 0.02), _row("D_short", "robot", "D", None, insufficient=True)]
    result = study.compare_conditions(rows, "band_rms_mm")
    assert result["test"] == "Mann-Whitney U (independent groups)" and result["n"] == {"manual": 2, "robot": 1}
    assert result["left_out"] == ["D_short"]
    assert result["conclusion"].endswith("Left out (insufficient or no value): D_short.")
