# Crash recovery. A run killed outright (SIGKILL, a machine going down) leaves
# Snakemake's directory locks behind, and the next plain `snakemake -j2` would
# refuse to start until someone ran --unlock. Each run records its process
# while it holds the locks; once every recorded run is gone, the locks are
# stale and are removed. Locks no run recorded are left to Snakemake's message.

import os
import shutil
import socket
from pathlib import Path

from snakemake.logging import logger

LOCKS_DIR = Path(".snakemake") / "locks"
RUNS_DIR = Path(".snakemake") / "tremor_runs"
RUN_RECORD = RUNS_DIR / f"{socket.gethostname()}-{os.getpid()}"


def _run_gone(record):
    host, _, pid = record.name.rpartition("-")
    if host != socket.gethostname():
        return False  # another machine's run: nothing to tell from here
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except (PermissionError, ValueError):
        return False
    return False


def remove_stale_locks():
    records = list(RUNS_DIR.iterdir()) if RUNS_DIR.is_dir() else []
    gone = [record for record in records if _run_gone(record)]
    for record in gone:
        record.unlink(missing_ok=True)
    if gone and len(gone) == len(records) and LOCKS_DIR.is_dir():
        shutil.rmtree(LOCKS_DIR, ignore_errors=True)
        logger.warning(f"removed the locks of a run that was killed (process {', '.join(r.name for r in gone)})")


def _forget_run():
    RUN_RECORD.unlink(missing_ok=True)


remove_stale_locks()


onstart:
    RUNS_DIR.mkdir(parents=True, exist_ok=True)
    RUN_RECORD.touch()


onsuccess:
    _forget_run()


onerror:
    _forget_run()
