"""The demo study through profiles/slurm on a one-node SLURM cluster on 127.0.0.1.

Needs root and Debian's slurm-wlm and munge (.ci/install_slurm.sh); skips saying
why when they are missing or the daemons do not start.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
from collections import Counter

import h5py
import numpy as np
import pytest
import yaml

from slurm_cluster import ClusterUnavailable, LocalCluster, missing_requirement
from test_workflow import REPO, SNAKEMAKE, _first_demo_session, _workflow_copy

pytestmark = pytest.mark.slow

# 60 frames are too few for points3d of S01_manual (no rigid background layout found).
FRAMES = 90
# At least these run once per session; the workflow may have more rules.
PER_SESSION_RULES = {
    "simulate_session", "validate_session", "calibration", "colour_models", "colour_figure",
    "detections", "points3d", "transforms", "trajectory", "spectrum", "summary",
}
COMPARED = "S01_manual"


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    reason = missing_requirement()
    if reason:
        pytest.skip(reason)
    local = LocalCluster(tmp_path_factory.mktemp("slurm"))
    try:
        local.start()
    except ClusterUnavailable as error:
        local.stop()
        pytest.skip(f"the SLURM daemons did not start: {error}")
    yield local
    local.stop()


@pytest.fixture(scope="module")
def demo_subset(tmp_path_factory):
    """A scratch repository and a config file restricting the demo to its first session (CI time)."""
    work = _workflow_copy(tmp_path_factory.mktemp("slurm_workflow"))
    configfile, session = _first_demo_session(work)
    return work, configfile, [session]


@pytest.fixture(scope="module")
def slurm_run(cluster, demo_subset):
    work, configfile, sessions = demo_subset
    done = subprocess.run(
        [
            *SNAKEMAKE, "--workflow-profile", "profiles/slurm", "--executor", "slurm",
            "--configfile", str(configfile), "--config", f"demo_frames={FRAMES}",
            # No accounting database here: squeue keeps finished jobs for MinJobAge.
            "--slurm-status-command", "squeue",
            "--slurm-init-seconds-before-status-checks", "2",
            "--seconds-between-status-checks", "2",
            "--slurm-keep-successful-logs",
            "--latency-wait", "5",
        ],
        cwd=work, env={**cluster.env, "SNAKEMAKE_OUTPUT_CACHE": str(work / "slurm_cache")},
        capture_output=True, text=True, timeout=1500,
    )
    output = done.stdout + done.stderr
    assert done.returncode == 0, output[-4000:] + "\n" + cluster.log_tail()
    run_id = re.search(r"SLURM run ID: (\S+)", output)
    assert run_id, output[-4000:]
    jobs = cluster.run("squeue", "--states=all", "--noheader", "--name", run_id.group(1), "--format=%i|%T|%k|%m|%l|%C")
    assert jobs.returncode == 0, jobs.stderr
    return work, sessions, [line.split("|") for line in jobs.stdout.split()], _submitted_jobs(output)


def _submitted_jobs(output: str) -> Counter:
    """Jobs per rule from Snakemake's 'Job stats' table, less the rules it ran itself (localrule)."""
    table = output.split("Job stats:", 1)[1].splitlines()[3:]
    counts = Counter()
    for line in table:
        rule, count = line.split()
        if rule == "total":
            break
        counts[rule] = int(count)
    for rule in set(re.findall(r"^localrule (\w+):", output, re.MULTILINE)):
        del counts[rule]
    return counts


def _minutes(time_limit: str) -> int:
    """squeue's [days-]hours:minutes:seconds (or minutes:seconds) as whole minutes."""
    days, _, clock = time_limit.rpartition("-")
    parts = [int(part) for part in clock.split(":")]
    hours, minutes = (parts[0], parts[1]) if len(parts) == 3 else (0, parts[0])
    return int(days or 0) * 1440 + hours * 60 + minutes


def _assert_same_datasets(first, second):
    with h5py.File(first) as one, h5py.File(second) as other:
        assert sorted(one) == sorted(other), first.name
        for name in one:
            a, b = one[name][()], other[name][()]
            if np.issubdtype(a.dtype, np.floating):
                np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, equal_nan=True, err_msg=f"{first.name}/{name}")
            else:
                np.testing.assert_array_equal(a, b, err_msg=f"{first.name}/{name}")


def _rule(comment: str) -> str:
    """The rule of a job from the comment the executor gives it: rule_<rule>[_wildcards_<wildcards>]."""
    return comment.removeprefix("rule_").split("_wildcards_")[0]


def test_every_job_ran_through_sbatch(slurm_run):
    work, sessions, jobs, submitted = slurm_run
    assert Counter(_rule(comment) for _, _, comment, *_ in jobs) == submitted
    assert all(submitted[rule] == len(sessions) for rule in PER_SESSION_RULES), submitted
    assert submitted["study_table"] == 1
    assert {state for _, state, *_ in jobs} == {"COMPLETED"}
    for job_id, _, comment, *_ in jobs:
        wildcards = comment.split("_wildcards_")[1:]
        log = work / ".snakemake" / "slurm_logs" / f"rule_{_rule(comment)}" / "".join(wildcards) / f"{job_id}.log"
        assert log.exists(), log


def test_jobs_got_the_profile_resources(slurm_run):
    _, _, jobs, _ = slurm_run
    profile = yaml.safe_load((REPO / "profiles" / "slurm" / "config.yaml").read_text())
    for _, _, comment, memory, time_limit, cpus in jobs:
        wanted = {**profile["default-resources"], **profile["set-resources"].get(_rule(comment), {})}
        assert memory == f"{wanted['mem_mb']}M", comment
        assert _minutes(time_limit) == wanted["runtime"], comment
        assert int(cpus) == wanted["cpus_per_task"], comment


def test_outputs_are_those_of_a_local_run(slurm_run):
    work, sessions, _, _ = slurm_run
    results = work / "results"
    for session in sessions:
        for name in ("calibration.h5", "trajectory.h5", "spectrum.h5", "summary.json", "figures/colour_models.png"):
            assert (results / session / name).exists(), f"{session}/{name}"
    table = (results / "study" / "tremor_summary.tsv").read_text().splitlines()
    assert sorted(line.split("\t")[0] for line in table[1:]) == sorted(sessions)

    # The same session on this machine without SLURM, from the simulated folders already there.
    left_video = work / "experiments" / "demo" / COMPARED / "left_video.avi"
    simulated_at = left_video.stat().st_mtime_ns
    local = subprocess.run(
        [
            *SNAKEMAKE, f"results_local/{COMPARED}/summary.json", "-j2",
            "--configfile", str(work / "demo_subset.yaml"), "--config", f"demo_frames={FRAMES}", "results_dir=results_local",
        ],
        # A cache of its own: the comparison must compute, not fetch.
        cwd=work, env={**os.environ, "SNAKEMAKE_OUTPUT_CACHE": str(work / "local_cache")},
        capture_output=True, text=True, timeout=600,
    )
    assert local.returncode == 0, local.stderr[-4000:]
    assert left_video.stat().st_mtime_ns == simulated_at, "the local run simulated the session again"
    for name in ("calibration.h5", "transforms.h5", "trajectory.h5", "spectrum.h5"):
        _assert_same_datasets(results / COMPARED / name, work / "results_local" / COMPARED / name)
    on_cluster = json.loads((results / COMPARED / "summary.json").read_text())
    on_host = json.loads((work / "results_local" / COMPARED / "summary.json").read_text())
    assert on_cluster.keys() == on_host.keys()
    for key, value in on_cluster.items():
        if isinstance(value, float):
            assert value == pytest.approx(on_host[key], rel=1e-9, nan_ok=True), key
        else:
            assert value == on_host[key], key
