# Settings for a plain `snakemake -j2` (Snakemake reads profiles/default/ by itself).
cores: 2
keep-going: true
rerun-incomplete: true
printshellcmds: true
latency-wait: 10
# Inputs up to this size are compared by checksum, so a copied or touched
# video that did not change reruns nothing.
max-checksum-file-size: 256MB
# Per-session steps served from the between-workflow cache
# ($SNAKEMAKE_OUTPUT_CACHE, default ~/.cache/tremor/snakemake).
cache:
  - calibration
  - colour_models
  - detection_chunk
  - detections
  - points3d
  - transforms
  - trajectory
