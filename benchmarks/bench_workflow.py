"""Wall time of the demo study end to end with ``-j1`` against ``-j2`` (issue 5 asks for -j2 <= 0.6 of -j1).

Run: ``/work/venv/bin/python benchmarks/bench_workflow.py [--frames N] [--keep]``

Each run gets a fresh scratch copy of the repository (Snakefile, workflow,
config, profiles, src, an empty experiments/) and an empty cache folder of
its own as ``SNAKEMAKE_OUTPUT_CACHE``, so that neither run is served from the
other's cache or from the user's, and the user's is not filled. Both runs
simulate the demo study (``demo_frames=N``) and take it to the report, exactly
as a plain ``snakemake -jN`` does. The machine's load average is printed before
and after each run: on a shared machine the absolute times move with the
others' work, and the ratio of the two runs in one invocation is what counts.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
COPIED = ("Snakefile", "workflow", "config", "profiles", "src")


def workflow_copy(parent: Path) -> Path:
    """A scratch copy of the repository under ``parent``, as tests/test_workflow.py makes it."""
    work = parent / "repo"
    work.mkdir(parents=True)
    for name in COPIED:
        source = REPO / name
        (shutil.copytree if source.is_dir() else shutil.copy)(source, work / name)
    (work / "experiments").mkdir()
    return work


def run_workflow(work: Path, jobs: int, frames: int) -> dict:
    """Run the default target with ``-j jobs``; wall time, jobs run and load averages."""
    cache = work.parent / "output_cache"
    cache.mkdir()
    env = {**os.environ, "SNAKEMAKE_OUTPUT_CACHE": str(cache)}
    command = [sys.executable, "-m", "snakemake", "all", f"-j{jobs}", "--config", f"demo_frames={frames}"]
    load_before = os.getloadavg()
    began = time.perf_counter()
    done = subprocess.run(command, cwd=work, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - began
    load_after = os.getloadavg()
    log = done.stdout + done.stderr
    (work.parent / "snakemake.log").write_text(log)
    steps = re.findall(r"(\d+) of (\d+) steps", log)
    cores = re.search(r"Provided cores: (\d+)", log)
    return {
        "jobs": jobs, "returncode": done.returncode, "wall": wall, "load_before": load_before,
        "load_after": load_after, "steps": steps[-1] if steps else ("0", "?"),
        "cores": cores.group(1) if cores else "?", "command": " ".join(command[1:]), "log": log,
    }


def load(values: tuple[float, float, float]) -> str:
    return " ".join(f"{value:.2f}" for value in values)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300, help="demo_frames of the simulated study")
    parser.add_argument("--keep", action="store_true", help="keep the scratch copies (and their snakemake.log)")
    args = parser.parse_args()
    scratch = Path(tempfile.mkdtemp(prefix="bench_workflow_"))
    print(f"demo study, demo_frames={args.frames}; scratch: {scratch}; {os.cpu_count()} cores on this machine")
    runs = []
    try:
        for jobs in (1, 2):
            work = workflow_copy(scratch / f"j{jobs}")
            run = run_workflow(work, jobs, args.frames)
            runs.append(run)
            print(f"-j{jobs}: python {run['command']} (cwd {work})")
            if run["returncode"] != 0:
                print(f"  FAILED (exit {run['returncode']}); last lines of its log:")
                print("\n".join(run["log"].splitlines()[-30:]))
                return
        print(f"{'run':>4} {'wall s':>8} {'jobs run':>9} {'cores':>6}  {'load before (1/5/15 min)':>25}  "
              f"{'load after':>16}")
        for run in runs:
            done, total = run["steps"]
            print(f"{'-j' + str(run['jobs']):>4} {run['wall']:8.1f} {done + '/' + total:>9} {run['cores']:>6}  "
                  f"{load(run['load_before']):>25}  {load(run['load_after']):>16}")
        print(f"ratio -j2/-j1 wall: {runs[1]['wall'] / runs[0]['wall']:.2f} (goal <= 0.60)")
    finally:
        if args.keep:
            print(f"kept: {scratch}")
        else:
            shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()
