"""A one-node SLURM cluster on 127.0.0.1 for tests: munged, slurmctld and slurmd in a scratch folder.

Debian's slurm-wlm and munge packages (``.ci/install_slurm.sh``) provide the daemons.
They run in the foreground as children of the test and are stopped by process id.
"""
from __future__ import annotations

import fcntl
import os
import secrets
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path

DEFAULT_CONF = Path("/etc/slurm/slurm.conf")
MARKER = "# written by tests/slurm_cluster.py"
NODE = "localhost"
REQUIRED = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "scontrol", "sinfo")


class ClusterUnavailable(RuntimeError):
    """The cluster cannot be started here; the message says why."""


def missing_requirement() -> str | None:
    """Why no cluster can be started on this machine, or None when it can."""
    if os.geteuid() != 0:
        return "the SLURM test cluster needs root (slurmd runs jobs as their user)"
    missing = [name for name in REQUIRED if shutil.which(name, path=f"{os.environ.get('PATH', '')}:/usr/sbin") is None]
    if missing:
        return f"{', '.join(missing)} not installed (run .ci/install_slurm.sh)"
    return None


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _real_memory_mb() -> int:
    """Most memory the node may hand out: 80 % of the machine's, as slurmd rejects a node claiming more than it has."""
    total_kb = next(int(line.split()[1]) for line in Path("/proc/meminfo").read_text().splitlines() if line.startswith("MemTotal"))
    return int(total_kb / 1024 * 0.8)


def slurm_conf(root: Path, *, controller_port: int, node_port: int, munge_socket: Path, cpus: int, memory_mb: int) -> str:
    """slurm.conf of a single node that is also the controller, every file below root."""
    return "\n".join([
        MARKER,
        "ClusterName=tremortest",
        f"SlurmctldHost={NODE}(127.0.0.1)",
        f"SlurmctldPort={controller_port}",
        f"SlurmdPort={node_port}",
        "SlurmUser=root",
        "AuthType=auth/munge",
        "CredType=cred/munge",
        f"AuthInfo=socket={munge_socket}",
        f"StateSaveLocation={root / 'state'}",
        f"SlurmdSpoolDir={root / 'spool'}",
        f"SlurmctldPidFile={root / 'slurmctld.pid'}",
        f"SlurmdPidFile={root / 'slurmd.pid'}",
        f"SlurmctldLogFile={root / 'slurmctld.log'}",
        f"SlurmdLogFile={root / 'slurmd.log'}",
        # No cgroups: these machines have no systemd to delegate them.
        "ProctrackType=proctrack/linuxproc",
        "TaskPlugin=task/none",
        "JobAcctGatherType=jobacct_gather/none",
        "AccountingStorageType=accounting_storage/none",
        "JobCompType=jobcomp/none",
        "MpiDefault=none",
        "SelectType=select/cons_tres",
        "SelectTypeParameters=CR_Core_Memory",
        "ReturnToService=2",
        "SchedulerType=sched/backfill",
        # The executor reads job states from squeue: finished jobs must stay listed.
        "MinJobAge=600",
        "SlurmctldTimeout=30",
        "SlurmdTimeout=30",
        f"NodeName={NODE} NodeAddr=127.0.0.1 NodeHostname={NODE} CPUs={cpus} RealMemory={memory_mb} State=UNKNOWN",
        f"PartitionName=debug Nodes={NODE} Default=YES MaxTime=INFINITE State=UP",
        "",
    ])


class LocalCluster:
    """munged, slurmctld and slurmd on 127.0.0.1, configured below root.

    The configuration is also written to /etc/slurm/slurm.conf, because the job
    step plugin drops SLURM_CONF from the environment of srun inside a job; a file
    already there is kept aside and put back by stop().
    """

    def __init__(self, root: Path, *, cpus: int | None = None, memory_mb: int | None = None):
        self.root = Path(root)
        self.cpus = cpus or os.cpu_count() or 1
        self.memory_mb = memory_mb or _real_memory_mb()
        self.conf = self.root / "slurm.conf"
        self.munge_socket = self.root / "munge" / "munge.socket"
        self.env = {**os.environ, "SLURM_CONF": str(self.conf)}
        self._processes: dict[str, subprocess.Popen] = {}
        self._lock = None
        self._saved_conf: bytes | None = None

    def log_tail(self, lines: int = 12) -> str:
        """The last lines of every daemon's log file and console output, for a skip or failure message."""
        parts = []
        for name in ("munged", "slurmctld", "slurmd"):
            # A daemon that died before opening its log file said why on its console.
            log = next((path for path in (self.root / f"{name}.log", self.root / f"{name}.out") if path.exists() and path.stat().st_size), None)
            if log is not None:
                text = log.read_text(errors="replace").strip().splitlines()[-lines:]
                parts.append(f"--- {log.name}\n" + "\n".join(text))
        return "\n".join(parts) or f"(no daemon log in {self.root})"

    def start(self, timeout_s: float = 60.0) -> None:
        """Write the configuration, start the daemons and wait until the node is idle."""
        self._take_default_conf()
        for folder in ("state", "spool", "munge"):
            (self.root / folder).mkdir(parents=True, exist_ok=True)
        os.chmod(self.root / "munge", 0o700)
        key = self.root / "munge" / "munge.key"
        key.write_bytes(secrets.token_bytes(1024))
        os.chmod(key, 0o400)
        text = slurm_conf(
            self.root,
            controller_port=_free_port(),
            node_port=_free_port(),
            munge_socket=self.munge_socket,
            cpus=self.cpus,
            memory_mb=self.memory_mb,
        )
        self.conf.write_text(text)
        (self.root / "cgroup.conf").write_text(f"{MARKER}\nCgroupPlugin=autodetect\n")
        DEFAULT_CONF.write_text(text)

        self._launch("munged", [
            "munged", "--foreground", "--force",
            f"--socket={self.munge_socket}", f"--key-file={key}",
            f"--log-file={self.root / 'munged.log'}", f"--pid-file={self.root / 'munged.pid'}",
            f"--seed-file={self.root / 'munge' / 'munged.seed'}",
        ])
        self._wait(lambda: self.munge_socket.exists(), "munged to open its socket", 10)
        self._launch("slurmctld", ["slurmctld", "-D", "-f", str(self.conf)])
        self._wait(self._controller_answers, "slurmctld to answer", timeout_s / 2)
        self._launch("slurmd", ["slurmd", "-D", "-N", NODE, "-f", str(self.conf)])
        self._wait(self._node_idle, f"node {NODE} to become idle", timeout_s / 2)

    def stop(self) -> None:
        """Stop the daemons (newest first) and put /etc/slurm/slurm.conf back as it was."""
        for name, process in reversed(list(self._processes.items())):
            if process.poll() is None:
                process.terminate()
                try:
                    process.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait(timeout=5)
        self._processes.clear()
        self._give_back_default_conf()

    def run(self, *command: str, timeout: float = 30) -> subprocess.CompletedProcess:
        """A SLURM client command against this cluster."""
        return subprocess.run(command, env=self.env, capture_output=True, text=True, timeout=timeout)

    def _launch(self, name: str, command: list[str]) -> None:
        output = open(self.root / f"{name}.out", "w")
        self._processes[name] = subprocess.Popen(
            command, env=self.env, stdout=output, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )
        output.close()

    def _wait(self, ready, what: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            dead = [name for name, process in self._processes.items() if process.poll() is not None]
            if dead:
                raise ClusterUnavailable(f"{', '.join(dead)} exited while waiting for {what}\n{self.log_tail()}")
            if ready():
                return
            time.sleep(0.5)
        raise ClusterUnavailable(f"timed out after {timeout_s:.0f} s waiting for {what}\n{self.log_tail()}")

    def _controller_answers(self) -> bool:
        return self.run("scontrol", "ping").returncode == 0

    def _node_idle(self) -> bool:
        state = self.run("sinfo", "--noheader", "--nodes", NODE, "--format=%T")
        return state.returncode == 0 and state.stdout.strip().rstrip("*") == "idle"

    def _take_default_conf(self) -> None:
        DEFAULT_CONF.parent.mkdir(parents=True, exist_ok=True)
        # One test cluster at a time owns /etc/slurm/slurm.conf.
        self._lock = open(Path(tempfile.gettempdir()) / "tremor-test-slurm-cluster.lock", "w")
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            self._lock = None
            raise ClusterUnavailable("another test SLURM cluster is running on this machine") from None
        if DEFAULT_CONF.exists() and MARKER not in DEFAULT_CONF.read_text(errors="replace"):
            self._saved_conf = DEFAULT_CONF.read_bytes()

    def _give_back_default_conf(self) -> None:
        if self._lock is None:
            return
        if self._saved_conf is not None:
            DEFAULT_CONF.write_bytes(self._saved_conf)
        elif DEFAULT_CONF.exists() and MARKER in DEFAULT_CONF.read_text(errors="replace"):
            DEFAULT_CONF.unlink()
        fcntl.flock(self._lock, fcntl.LOCK_UN)
        self._lock.close()
        self._lock = None
