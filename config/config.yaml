# Study configuration. Any key can be overridden on the command line, e.g.
#   snakemake -j2 --config experiments_dir=/data/study results_dir=/data/out
# Validated against workflow/schemas/config.schema.yaml before any job runs.

# Where session folders are found (every folder below with a session.yaml)
# and where results are written.
experiments_dir: experiments
results_dir: results

# The demo study: simulated sessions rendered into experiments/demo/ with
# their truth beside them. "auto" simulates it only when experiments_dir is
# this repository's experiments/ folder, so pointing the workflow at a real
# study never mixes simulated sessions into it.
demo: auto
demo_frames: 300
demo_sessions:
  - {session: S01_manual, condition: manual, subject: S01, seed: 11}
  - {session: S01_robot, condition: robot, subject: S01, seed: 12}
  - {session: S02_manual, condition: manual, subject: S02, seed: 21}
  - {session: S02_robot, condition: robot, subject: S02, seed: 22}

# Study-wide defaults for session.yaml keys; a session's own file wins.
session_defaults: {}
