# Tremor analysis of stereo-microscope sessions.
#
#   snakemake -j2                       the demo study (simulated), end to end
#   snakemake -j2 --config experiments_dir=/data/study results_dir=/data/out
#
# Each stage is one rule file; session discovery and input functions live in
# workflow/rules/common.smk. The algorithms live in the tremor package.

import os
from pathlib import Path

from snakemake.utils import min_version

min_version("9.0")

# The between-workflow cache of the expensive per-session steps (rules with
# `cache:`, enabled by profiles/default). A lab shares one by pointing
# SNAKEMAKE_OUTPUT_CACHE at a common folder.
os.environ.setdefault(
    "SNAKEMAKE_OUTPUT_CACHE",
    str(Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "tremor" / "snakemake"),
)
if "://" not in os.environ["SNAKEMAKE_OUTPUT_CACHE"]:
    Path(os.environ["SNAKEMAKE_OUTPUT_CACHE"]).mkdir(parents=True, exist_ok=True)


envvars:
    "SNAKEMAKE_OUTPUT_CACHE",


configfile: "config/config.yaml"


include: "workflow/rules/locks.smk"
include: "workflow/rules/common.smk"


wildcard_constraints:
    session="[^/]+",
    chunk="[0-9]{4}",



include: "workflow/rules/simulate.smk"
include: "workflow/rules/validate.smk"
include: "workflow/rules/calibration.smk"
include: "workflow/rules/markers.smk"
include: "workflow/rules/motion.smk"
include: "workflow/rules/spectrum.smk"
include: "workflow/rules/study.smk"
include: "workflow/rules/figures.smk"
include: "workflow/rules/report.smk"


rule all:
    input:
        study_targets(),
    default_target: True
