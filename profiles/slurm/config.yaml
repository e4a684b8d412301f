# Settings for a SLURM cluster (snakemake-executor-plugin-slurm):
#   snakemake --workflow-profile profiles/slurm --config experiments_dir=/data/study results_dir=/data/out
# Run it on the login node; every job goes through sbatch. Add the cluster's own
# account/partition with --default-resources slurm_account=NAME slurm_partition=NAME
# (or a copy of this file) where the cluster has no defaults for them.
executor: slurm
jobs: 50
keep-going: true
rerun-incomplete: true
printshellcmds: true
# Network file systems show a job's outputs on the login node late.
latency-wait: 60
# As profiles/default: checksums for inputs up to 256 MB, and the cached steps
# (set SNAKEMAKE_OUTPUT_CACHE to a folder every node sees).
max-checksum-file-size: 256MB
cache:
  - calibration
  - colour_models
  - detection_chunk
  - detections
  - points3d
  - transforms
  - trajectory

# runtime in minutes, mem_mb in MB. Every stage is single-threaded (threads: 1).
# On the 300-frame demo no job's peak RSS exceeds 400 MB and none runs longer
# than 2 minutes on one core; the figures below leave room for sessions of
# about 30 minutes of video (54,000 frames), where the per-frame stages grow
# linearly in time and memory.
default-resources:
  mem_mb: 2000
  runtime: 30
  cpus_per_task: 1

set-resources:
  simulate_session:         # demo only: renders both videos and the checkerboards
    mem_mb: 2000
    runtime: 60
  validate_session:         # reads every file's header, decodes no video
    mem_mb: 1000
    runtime: 15
  calibration:              # checkerboard pairs, cv2.stereoCalibrate
    mem_mb: 2000
    runtime: 30
  colour_models:            # Gaussian mixtures of the annotated marker pixels
    mem_mb: 2000
    runtime: 30
  colour_figure:
    mem_mb: 2000
    runtime: 15
  detection_chunk:          # decodes chunk_frames frames of both videos
    mem_mb: 2000
    runtime: 60
  detections:               # joins a session's chunks
    mem_mb: 2000
    runtime: 15
  points3d:                 # stereo matching and the background fit, per frame
    mem_mb: 4000
    runtime: 120
  transforms:               # bundle adjustment, in windows of bundle.window frames
    mem_mb: 8000
    runtime: 240
  trajectory:               # decodes the left video again for the instrument
    mem_mb: 4000
    runtime: 240
  spectrum:
    mem_mb: 2000
    runtime: 30
  summary:
    mem_mb: 2000
    runtime: 15
  study_table:
    mem_mb: 1000
    runtime: 15
  session_figures:          # matplotlib figures of one session
    mem_mb: 2000
    runtime: 30
  study_figures:
    mem_mb: 2000
    runtime: 15
  qa_video:                 # decodes and re-encodes the left video with overlays
    mem_mb: 2000
    runtime: 120
  report_tables:
    mem_mb: 1000
    runtime: 15
  study_report:             # Snakemake's own report, made by a second Snakemake process
    mem_mb: 2000
    runtime: 30
