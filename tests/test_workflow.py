"""The workflow end to end on a short demo study, in a scratch copy of the repository."""
from __future__ import annotations

import csv
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import NamedTuple

import h5py
import numpy as np
import pytest
import yaml

from tremor import io, rigid, spectrum

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = [sys.executable, "-m", "snakemake"]


def _workflow_copy(tmp_path: Path) -> Path:
    work = tmp_path / "repo"
    work.mkdir()
    for name in ("Snakefile", "workflow", "config", "profiles", "src"):
        source = REPO / name
        (shutil.copytree if source.is_dir() else shutil.copy)(source, work / name)
    (work / "experiments").mkdir()
    return work


def _first_demo_session(work: Path) -> tuple[Path, str]:
    """A config file in ``work`` restricting the demo to its first session (CI time), and that session's name."""
    first = yaml.safe_load((REPO / "config" / "config.yaml").read_text())["demo_sessions"][:1]
    configfile = work / "demo_subset.yaml"
    configfile.write_text(yaml.safe_dump({"demo_sessions": first}))
    return configfile, first[0]["session"]


def _run(work: Path, *args: str, cache: Path | None = None) -> subprocess.CompletedProcess:
    # A cache of the test's own, so that no test reads or fills the user's.
    env = {**os.environ, "SNAKEMAKE_OUTPUT_CACHE": str(cache or work / "output_cache")}
    return subprocess.run([*SNAKEMAKE, *args], cwd=work, env=env, capture_output=True, text=True, timeout=1200)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    work = _workflow_copy(tmp_path_factory.mktemp("workflow"))
    done = _run(work, "-j2", "--config", "demo_frames=90")
    assert done.returncode == 0, done.stderr[-4000:]
    return work


@pytest.mark.slow
def test_demo_study_runs_end_to_end(demo_run):
    results = demo_run / "results"
    sessions = sorted(p.name for p in (demo_run / "experiments" / "demo").iterdir() if p.is_dir())
    assert len(sessions) >= 4
    for session in sessions:
        assert (results / session / "calibration.h5").exists()
        truth = demo_run / "experiments" / "demo" / f"{session}.truth.h5"
        assert truth.exists() and not (demo_run / "experiments" / "demo" / session / truth.name).exists()


@pytest.mark.slow
def test_nothing_to_do_after_a_full_run(demo_run):
    dry = _run(demo_run, "-n", "--config", "demo_frames=90")
    assert dry.returncode == 0, dry.stderr[-4000:]
    assert "Nothing to be done" in dry.stdout + dry.stderr


def test_lint_reports_no_problem(tmp_path):
    work = _workflow_copy(tmp_path)
    lint = _run(work, "--lint")
    lints = [line.strip() for line in (lint.stdout + lint.stderr).splitlines() if line.startswith("    * ")]
    assert [line for line in lints if "conda environment" not in line] == []


def test_config_error_names_the_key(tmp_path):
    work = _workflow_copy(tmp_path)
    dry = _run(work, "-n", "--config", "demo=maybe")
    assert dry.returncode != 0
    assert "demo" in dry.stderr + dry.stdout


def _refused(tmp_path, name, session_yaml):
    """The dry run's output for a study of one session folder ``name`` holding ``session.yaml``; it must fail."""
    work = _workflow_copy(tmp_path)
    session = work / "experiments" / name
    session.mkdir()
    (session / "session.yaml").write_text(session_yaml)
    dry = _run(work, "-n", "--config", "demo=false")
    assert dry.returncode != 0
    return dry.stderr + dry.stdout


def test_bad_session_yaml_stops_before_any_job(tmp_path):
    output = _refused(tmp_path, "broken", "condition: manual\ncheckerboard: {inner_corners: [9, 6]}\nbogus: 1\n")
    assert "session.yaml" in output and "bogus" in output and "square_mm" in output


def test_a_session_named_like_the_study_outputs_is_refused(tmp_path):
    output = _refused(tmp_path, "study", "condition: manual\n")
    assert "'study' is where the workflow writes the study's own outputs" in output


def test_a_brace_in_a_session_folder_name_is_named(tmp_path):
    # It used to stop with Snakemake's "Wildcards in input files cannot be determined from output files: '2'".
    output = _refused(tmp_path, "S01{2}", "condition: manual\n")
    assert "S01{2}" in output and "brace" in output and "WildcardError" not in output


def test_a_frame_rate_below_the_band_stops_before_any_job(tmp_path):
    # At 20 fps the Nyquist limit (10 Hz) cuts the default 4-12 Hz band: it used to stop at the spectrum, videos done.
    output = _refused(tmp_path, "slow_camera", "condition: manual\nfps: 20\n"
                      "checkerboard: {inner_corners: [9, 6], square_mm: 2.0}\nbackground: {marker_count: 15}\n")
    assert "slow_camera" in output and "session.yaml: key 'fps' 20 fps" in output and "spectrum.band_hz" in output


# What each kind of change may rerun, in the rules' own names.
STUDY_RULES = {"study_table", "report_tables", "study_figures", "study_report", "all"}
SPECTRUM_AND_AFTER = {"spectrum", "session_figures", "summary"} | STUDY_RULES
UPSTREAM_OF_DETECTION = {"simulate_session", "validate_session", "calibration", "colour_models"}
CACHED_RULES = set(yaml.safe_load((REPO / "profiles" / "default" / "config.yaml").read_text())["cache"])
DEMO = ("--config", "demo_frames=90")
JOB_HEADER = re.compile(r"^(?:local)?rule (\w+):$")


class Job(NamedTuple):
    rule: str
    session: str | None
    outputs: tuple[str, ...]


def _planned(output: str) -> list[Job]:
    """The jobs a dry run lists; session is None for study-wide jobs."""
    jobs = []
    for line in output.splitlines():
        header = JOB_HEADER.match(line)
        field, _, value = line.strip().partition(": ")
        if header:
            jobs.append({"rule": header.group(1), "session": None, "outputs": ()})
        elif jobs and field == "wildcards":
            found = re.search(r"\bsession=([^,\s]+)", value)
            jobs[-1]["session"] = found.group(1) if found else None
        elif jobs and field == "output":
            jobs[-1]["outputs"] = tuple(value.split(", "))
    return [Job(**job) for job in jobs]


def _job_stats(output: str) -> Counter:
    """The "Job stats" table of a dry run, rule -> count (empty when nothing is planned)."""
    lines = output.splitlines()
    if "Job stats:" not in lines:
        return Counter()
    stats = Counter()
    for line in lines[lines.index("Job stats:") + 3:]:
        name, _, count = line.rpartition(" ")
        if not line.strip() or name.strip() == "total":
            break
        stats[name.strip()] = int(count)
    return stats


def _dry(work: Path, *args: str, cache: Path | None = None) -> tuple[subprocess.CompletedProcess, str, Counter]:
    dry = _run(work, "-n", *args, cache=cache)
    output = dry.stdout + dry.stderr
    return dry, output, _job_stats(output)


def _tail(output: str) -> str:
    return output[-3000:]


def _sessions(demo_run: Path) -> list[str]:
    return sorted(p.name for p in (demo_run / "experiments" / "demo").iterdir() if p.is_dir())


def _config_with(tmp_path: Path, section: str, key: str, value) -> Path:
    config = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    assert config[section][key] != value
    config[section][key] = value
    path = tmp_path / f"{section}_{key}.yaml"
    # The file's own key order: reordered keys are a change of their own (see the test below).
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


class _Restored:
    """Put back the times (and, for files given, the bytes) of paths a test touches or edits."""

    def __init__(self, paths, contents=()):
        self.times = {p: (p.stat().st_atime_ns, p.stat().st_mtime_ns) for p in paths}
        self.contents = {p: p.read_bytes() for p in contents}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for path, content in self.contents.items():
            path.write_bytes(content)
        for path, times in self.times.items():
            os.utime(path, ns=times)


@pytest.mark.slow
def test_touching_every_input_without_changing_it_plans_nothing(demo_run):
    touched = sorted(p for top in ("experiments", "config") for p in (demo_run / top).rglob("*") if p.is_file())
    with _Restored([*touched, *{p.parent for p in touched}]):
        for path in touched:
            path.touch()
        dry, output, stats = _dry(demo_run, *DEMO)
    assert dry.returncode == 0, _tail(output)
    causes = sorted({line.strip() for line in output.splitlines()
                     if line.strip().startswith("reason:") and "updated by another job" not in line})
    assert not stats, f"touching {len(touched)} unchanged files planned {dict(stats)}; because: {causes}"


@pytest.mark.slow
def test_renaming_a_subject_reruns_only_the_summaries(demo_run):
    # It used to rerun the session's whole chain, detection included: session.yaml was an input of every stage.
    # A user session with its results: a demo session and its results copied, times kept.
    experiments, results = demo_run / "experiments", demo_run / "results"
    source = _sessions(demo_run)[0]
    shutil.copytree(experiments / "demo" / source, experiments / "S09_added")
    shutil.copytree(results / source, results / "S09_added", symlinks=True)
    shutil.copytree(results / "logs" / source, results / "logs" / "S09_added")
    try:
        session_yaml = experiments / "S09_added" / "session.yaml"
        meta = yaml.safe_load(session_yaml.read_text())
        meta["subject"] = "S09_renamed"
        session_yaml.write_text(yaml.safe_dump(meta))
        dry, output, stats = _dry(demo_run, *DEMO)
    finally:
        for folder in (experiments / "S09_added", results / "S09_added", results / "logs" / "S09_added"):
            shutil.rmtree(folder)
    assert dry.returncode == 0, _tail(output)
    planned = {(job.rule, job.session) for job in _planned(output)}
    assert ("summary", "S09_added") in planned, f"planned {dict(stats)}"
    assert {rule for rule, session in planned if session is not None} == {"summary"}, f"planned {sorted(planned)}"
    assert set(stats) <= {"summary"} | STUDY_RULES, f"planned {dict(stats)}"


@pytest.mark.slow
def test_a_new_spectrum_band_reruns_only_spectrum_and_what_follows(demo_run, tmp_path):
    config = _config_with(tmp_path, "spectrum", "band_hz", [5.0, 12.0])
    dry, output, stats = _dry(demo_run, "--configfile", str(config), *DEMO)
    assert dry.returncode == 0, _tail(output)
    assert stats["spectrum"] == len(_sessions(demo_run)), f"planned {dict(stats)}"
    assert set(stats) <= SPECTRUM_AND_AFTER, f"planned {dict(stats)}; upstream: {set(stats) - SPECTRUM_AND_AFTER}"


@pytest.mark.slow
def test_an_equivalent_config_file_plans_nothing(demo_run, tmp_path):
    config = tmp_path / "sorted.yaml"
    config.write_text(yaml.safe_dump(yaml.safe_load((REPO / "config" / "config.yaml").read_text()), sort_keys=True))
    dry, output, stats = _dry(demo_run, "--configfile", str(config), *DEMO)
    assert dry.returncode == 0, _tail(output)
    assert not stats, f"the same configuration, keys in another order, planned {dict(stats)}"


@pytest.mark.slow
def test_a_new_detection_threshold_never_reruns_calibration_or_colour_models(demo_run, tmp_path):
    config = _config_with(tmp_path, "detection", "threshold", 0.55)
    dry, output, stats = _dry(demo_run, "--configfile", str(config), *DEMO)
    assert dry.returncode == 0, _tail(output)
    assert {"detections", "points3d", "transforms", "trajectory", "spectrum", "summary"} <= set(stats), (
        f"planned {dict(stats)}"
    )
    assert stats["detections"] == len(_sessions(demo_run)), f"planned {dict(stats)}"
    assert not set(stats) & UPSTREAM_OF_DETECTION, f"planned {dict(stats)}"


@pytest.mark.slow
def test_editing_the_spectrum_module_reruns_only_spectrum_and_what_follows(demo_run):
    module = demo_run / "src" / "tremor" / "spectrum.py"
    with _Restored([module], contents=[module]):
        module.write_text(module.read_text() + "# an edit that changes the file's content\n")
        dry, output, stats = _dry(demo_run, *DEMO)
    assert dry.returncode == 0, _tail(output)
    assert stats["spectrum"] == len(_sessions(demo_run)), f"planned {dict(stats)}"
    assert set(stats) <= SPECTRUM_AND_AFTER, f"planned {dict(stats)}; upstream: {set(stats) - SPECTRUM_AND_AFTER}"


@pytest.mark.slow
def test_a_new_session_folder_plans_only_its_own_jobs_and_the_study(demo_run):
    experiments = demo_run / "experiments"
    source = _sessions(demo_run)[0]
    shutil.copytree(experiments / "demo" / source, experiments / "S09_added")
    shutil.copy2(experiments / "demo" / f"{source}.truth.h5", experiments / "S09_added.truth.h5")
    try:
        dry, output, stats = _dry(demo_run, *DEMO)
    finally:
        shutil.rmtree(experiments / "S09_added")
        (experiments / "S09_added.truth.h5").unlink()
    planned = _planned(output)
    foreign = sorted({(job.rule, job.session) for job in planned
                      if job.session not in (None, "S09_added") or (job.session is None and job.rule not in STUDY_RULES)})
    assert not foreign, f"jobs of other sessions planned: {foreign}; all: {dict(stats)}"
    assert set(stats.values()) == {1}, f"one job per rule expected, planned {dict(stats)}"
    assert {"calibration", "detections", "spectrum", "summary", "study_table", "study_report"} <= set(stats), (
        f"planned {dict(stats)}"
    )
    assert dry.returncode == 0, f"planned {dict(stats)}, then: {_tail(output)}"


PAIR_TARGETS = [f"results/{s}/{name}" for s in "AB" for name in ("calibration.h5", "markers.h5")]


def _computed_once(output: str, name: str) -> str | None:
    """None when exactly one of A, B computed results/<s>/name and the other was served from the cache."""
    computed = [s for s in "AB" if f"Moving output file results/{s}/{name} to cache." in output]
    fetched = [s for s in "AB" if f"output file results/{s}/{name} from cache." in output]
    if len(computed) == 1 and set(computed) | set(fetched) == {"A", "B"}:
        return None
    return f"{name}: computed for {computed}, served from the cache for {fetched}"


@pytest.fixture(scope="module")
def calibration_pair(tmp_path_factory, demo_run):
    """Calibration and colour models only, for two user sessions that are byte-identical copies of one demo session."""
    work = _workflow_copy(tmp_path_factory.mktemp("pair"))
    source = demo_run / "experiments" / "demo" / _sessions(demo_run)[0]
    for name in ("A", "B"):
        shutil.copytree(source, work / "experiments" / name)
    done = _run(work, *PAIR_TARGETS, "-j1", "--config", "demo=false")
    return work, done


@pytest.mark.slow
def test_identical_calibration_folders_are_calibrated_once(calibration_pair):
    work, done = calibration_pair
    output = done.stdout + done.stderr
    assert done.returncode == 0, _tail(output)
    assert _computed_once(output, "calibration.h5") is None, _computed_once(output, "calibration.h5")
    assert all((work / "results" / s / "calibration.h5").exists() for s in "AB")


@pytest.mark.slow
def test_identical_color_markers_folders_are_modelled_once(calibration_pair):
    work, done = calibration_pair
    output = done.stdout + done.stderr
    assert done.returncode == 0, _tail(output)
    assert _computed_once(output, "markers.h5") is None, _computed_once(output, "markers.h5")


@pytest.mark.slow
def test_touching_a_user_session_reruns_nothing(calibration_pair):
    work, done = calibration_pair
    assert done.returncode == 0, _tail(done.stdout + done.stderr)
    touched = sorted(p for p in (work / "experiments" / "A").rglob("*") if p.is_file())
    with _Restored([*touched, *{p.parent for p in touched}]):
        for path in touched:
            path.touch()
        dry, output, stats = _dry(work, "results/A/calibration.h5", "--config", "demo=false")
    assert dry.returncode == 0, _tail(output)
    assert not stats, f"touching {len(touched)} unchanged files of a user session planned {dict(stats)}"


def _cache_plan(work: Path, cache: Path, targets) -> tuple[str, list, list]:
    dry, output, _ = _dry(work, *targets, "--config", "demo=false", cache=cache)
    assert dry.returncode == 0, _tail(output)
    planned = _planned(output)
    # What Snakemake 9 prints in a dry run for a job it will fetch instead of run.
    fetched = set(re.findall(r"Output file (\S+) will be obtained from global between-workflow cache", output))
    computed = [(job.rule, job.session) for job in planned if job.rule in CACHED_RULES and not set(job.outputs) <= fetched]
    return output, [(job.rule, job.session) for job in planned], computed


@pytest.mark.slow
def test_a_fresh_copy_on_a_filled_cache_recomputes_no_cached_step(calibration_pair, tmp_path):
    filled, done = calibration_pair
    assert done.returncode == 0, _tail(done.stdout + done.stderr)
    work = _workflow_copy(tmp_path)
    for name in ("A", "B"):
        shutil.copytree(filled / "experiments" / name, work / "experiments" / name)
    output, planned, computed = _cache_plan(work, filled / "output_cache", PAIR_TARGETS)
    assert not computed, f"recomputed despite the cache: {computed}; planned {planned}"
    assert {rule for rule, _ in planned} <= {"validate_session", "calibration", "colour_models"}, f"planned {planned}"


@pytest.mark.slow
def test_a_session_sharing_only_its_calibration_folder_gets_it_from_the_cache(calibration_pair, demo_run, tmp_path):
    filled, done = calibration_pair
    assert done.returncode == 0, _tail(done.stdout + done.stderr)
    # Another session recorded the same day: its own videos, markers and condition, the same board.
    work = _workflow_copy(tmp_path)
    other = work / "experiments" / "C"
    shutil.copytree(demo_run / "experiments" / "demo" / _sessions(demo_run)[-1], other)
    shutil.rmtree(other / "Calibration")
    shutil.copytree(filled / "experiments" / "A" / "Calibration", other / "Calibration")
    meta = yaml.safe_load((other / "session.yaml").read_text())
    meta["checkerboard"] = yaml.safe_load((filled / "experiments" / "A" / "session.yaml").read_text())["checkerboard"]
    (other / "session.yaml").write_text(yaml.safe_dump(meta))
    output, planned, computed = _cache_plan(work, filled / "output_cache", ["results/C/calibration.h5"])
    assert not computed, f"calibration recomputed for a Calibration folder already in the cache: {computed}"


@pytest.mark.slow
def test_a_moved_project_plans_nothing(demo_run, tmp_path):
    moved = tmp_path / "moved"
    # The cached results are links into the demo's cache, which stays where it is.
    shutil.copytree(demo_run, moved, symlinks=True, ignore=shutil.ignore_patterns("output_cache"))
    dry, output, stats = _dry(moved, *DEMO, cache=demo_run / "output_cache")
    assert dry.returncode == 0, _tail(output)
    assert not stats, f"a moved project planned {dict(stats)}"


def _datasets(path: Path) -> dict[str, tuple]:
    """Every dataset of an HDF5 file: name -> (dtype, shape, bytes)."""
    found = {}
    with h5py.File(path, "r") as h5:
        h5.visititems(lambda name, item: found.__setitem__(name, (item.dtype.str, item.shape, item[()].tobytes()))
                      if isinstance(item, h5py.Dataset) else None)
    return found


def _h5_results(work: Path) -> dict[str, Path]:
    return {str(p.relative_to(work)): p for p in (work / "results").rglob("*.h5") if "chunks" not in p.parts}


@pytest.mark.slow
def test_a_run_killed_in_the_per_frame_stage_resumes_to_bit_identical_results(demo_run, tmp_path):
    # Smaller chunks than the reference run's single one: the resumed, chunked run must agree bit for bit with an
    # independent unchunked run (determinism, and chunking that changes nothing). The demo's first session only
    # (CI time).
    work = _workflow_copy(tmp_path)
    subset, session = _first_demo_session(work)
    args = ["-j2", "--configfile", str(subset), "--config", "demo_frames=90", "chunk_frames=30"]
    env = {**os.environ, "SNAKEMAKE_OUTPUT_CACHE": str(work / "output_cache")}
    run = subprocess.Popen([*SNAKEMAKE, *args], cwd=work, env=env, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, start_new_session=True)
    chunks = work / "results"
    try:
        while run.poll() is None and not any(chunks.glob("*/chunks/detections_*.h5")):
            time.sleep(0.2)
    finally:
        # Like a machine going down: Snakemake and every job it started, at once.
        os.killpg(run.pid, signal.SIGKILL)
        run.wait()
    assert run.returncode == -signal.SIGKILL, "the run ended before the per-frame stage: nothing was killed"
    assert not (work / "results" / session / "detections.h5").exists()
    for path in _h5_results(work).values():
        _datasets(path)  # every HDF5 file a later job could read opens whole
    resumed = _run(work, *args)
    assert resumed.returncode == 0, _tail(resumed.stdout + resumed.stderr)
    expected = {name: path for name, path in _h5_results(demo_run).items() if name.startswith(f"results/{session}/")}
    got = _h5_results(work)
    assert expected
    assert sorted(got) == sorted(expected)
    differing = [name for name in expected if _datasets(expected[name]) != _datasets(got[name])]
    assert not differing, f"datasets differ from the uninterrupted run in {differing}"


def _demo_table(demo_run: Path) -> list[dict]:
    with open(demo_run / "results" / "study" / "tremor_summary.tsv") as handle:
        return list(csv.DictReader(handle, delimiter="\t"))


@pytest.mark.slow
def test_demo_peaks_are_within_one_bin_of_the_true_tremor(demo_run):
    rows = _demo_table(demo_run)
    assert len(rows) >= 4
    for row in rows:
        bin_hz = float(row["fps"]) / int(row["n_frames"])
        print(f"\n{row['session']}: peak {float(row['peak_freq_hz']):.3f} Hz, true {float(row['true_tremor_freq_hz']):.3f}")
        assert abs(float(row["peak_freq_hz"]) - float(row["true_tremor_freq_hz"])) <= bin_hz, row["session"]


def _band_rms_errors(demo_run: Path, condition: str) -> dict[str, float]:
    return {row["session"]: float(row["band_rms_mm"]) / float(row["true_band_rms_mm"]) - 1
            for row in _demo_table(demo_run) if row["condition"] == condition}


@pytest.mark.slow
def test_demo_manual_band_rms_within_10_percent_of_the_truth(demo_run):
    errors = _band_rms_errors(demo_run, "manual")
    print(f"\nmanual band RMS, measured against true: {errors}")
    assert errors and all(abs(error) <= 0.10 for error in errors.values()), errors


@pytest.mark.slow
def test_demo_sessions_report_their_noise_floor(demo_run):
    """Each session's noise floor, from its trajectory's own covariance, in the table: above zero, finite."""
    for row in _demo_table(demo_run):
        floor, band = float(row["noise_floor_mm"]), float(row["band_rms_mm"])
        print(f"\n{row['session']}: band RMS {band:.4f} mm, noise floor {floor:.4f} mm, true {row['true_band_rms_mm']}")
        assert 0 < floor < 2 * band, row["session"]


@pytest.mark.slow
def test_demo_noise_floor_is_what_the_measurement_error_reads(demo_run):
    """The floor, predicted from the trajectory's own covariance, against the band RMS of its actual error."""
    for row in _demo_table(demo_run):
        trajectory, _ = io.read_h5(demo_run / "results" / row["session"] / "trajectory.h5")
        truth, _ = io.read_h5(demo_run / "experiments" / "demo" / f"{row['session']}.truth.h5")
        xyz, true = trajectory["xyz"], truth["tool_centroid"]
        tracked = np.isfinite(xyz).all(1)
        error = rigid.apply(rigid.fit_rigid(xyz[tracked], true[tracked]), xyz) - true
        ratio = float(row["noise_floor_mm"]) / spectrum.tremor_spectrum(error, float(row["fps"])).band_rms_mm
        print(f"\n{row['session']}: noise floor / band RMS of the error against truth {ratio:.2f}")
        assert 0.75 <= ratio <= 1.33, row["session"]


@pytest.mark.slow
def test_demo_band_rms_above_the_floor_is_nearer_the_truth(demo_run):
    """The band RMS less the session's own noise floor, in power, against the raw band RMS: nearer the truth."""
    for row in _demo_table(demo_run):
        raw, above, true = (float(row[k]) for k in ("band_rms_mm", "band_rms_above_floor_mm", "true_band_rms_mm"))
        print(f"\n{row['session']}: band RMS {raw:.4f} mm ({raw / true - 1:+.1%}), above the floor {above:.4f} "
              f"({above / true - 1:+.1%}), true {true:.4f}")
        assert abs(above - true) < abs(raw - true), row["session"]


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "the tool markers' depth noise: measured +71 % and +170 % on this 90-frame demo (+93 % and +156 % on the "
    "300-frame one: 0.0190 against 0.0099 mm, 0.0201 against 0.0079 mm), the error being 0.013-0.019 mm in z "
    "and 0.0015-0.0019 mm across, against a robot's true band RMS of ~0.01 mm; the sessions' own noise floors say "
    "so (0.016 and 0.021 mm here, 0.015 and 0.020 mm at 300 frames; test_motion_e2e: a motionless instrument "
    "reads 0.016 mm z); the band RMS less the floor, in power, reads -39 % and -46 % here, +22 % and -42 % at "
    "300 frames"))
def test_demo_robot_band_rms_within_20_percent_of_the_truth(demo_run):
    errors = _band_rms_errors(demo_run, "robot")
    print(f"\nrobot band RMS, measured against true: {errors}")
    assert errors and all(abs(error) <= 0.20 for error in errors.values()), errors


def test_a_linked_session_folder_is_processed(tmp_path, make_session):
    work = _workflow_copy(tmp_path)
    make_session(work / "experiments", name="S01_manual")
    elsewhere = make_session(tmp_path / "elsewhere", name="S02_robot")
    (work / "experiments" / "S02_robot").symlink_to(elsewhere, target_is_directory=True)
    (elsewhere.parent / "loop").symlink_to(work / "experiments", target_is_directory=True)
    (work / "experiments" / "elsewhere").symlink_to(elsewhere.parent, target_is_directory=True)
    dry, output, _ = _dry(work, "--config", "demo=false")
    assert dry.returncode == 0, _tail(output)
    assert {job.session for job in _planned(output) if job.rule == "summary"} == {"S01_manual", "S02_robot"}
