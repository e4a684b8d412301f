"""The workflow end to end on a short demo study, in a scratch copy of the repository."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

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


def _run(work: Path, *args: str) -> subprocess.CompletedProcess:
    # A cache of the test's own, so that no test reads or fills the user's.
    env = {**os.environ, "SNAKEMAKE_OUTPUT_CACHE": str(work / "output_cache")}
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


def test_bad_session_yaml_stops_before_any_job(tmp_path):
    work = _workflow_copy(tmp_path)
    session = work / "experiments" / "broken"
    session.mkdir()
    (session / "session.yaml").write_text("condition: manual\ncheckerboard: {inner_corners: [9, 6]}\nbogus: 1\n")
    dry = _run(work, "-n", "--config", "demo=false")
    assert dry.returncode != 0
    output = dry.stderr + dry.stdout
    assert "session.yaml" in output and "bogus" in output and "square_mm" in output
