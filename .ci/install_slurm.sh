#!/usr/bin/env bash
# Debian's SLURM daemons and munge for tests/test_slurm.py (a one-node cluster on 127.0.0.1).
# Idempotent; never fails CI: where they cannot be installed the test skips and says why.
set -u

needed=(munged slurmctld slurmd sbatch squeue scontrol sinfo)
missing=()
for program in "${needed[@]}"; do
    PATH="$PATH:/usr/sbin:/sbin" command -v "$program" >/dev/null 2>&1 || missing+=("$program")
done
if [ ${#missing[@]} -eq 0 ]; then
    echo "install_slurm: SLURM and munge already installed"
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "install_slurm: no apt-get here; the SLURM test will be skipped (missing: ${missing[*]})"
    exit 0
fi
if [ "$(id -u)" -ne 0 ]; then
    echo "install_slurm: not root; the SLURM test will be skipped (missing: ${missing[*]})"
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
if apt-get update -qq >/dev/null 2>&1 &&
    apt-get install -y -qq --no-install-recommends slurmctld slurmd slurm-client munge >/dev/null 2>&1; then
    echo "install_slurm: installed slurmctld slurmd slurm-client munge"
else
    echo "install_slurm: apt-get could not install SLURM; the SLURM test will be skipped"
fi
exit 0
