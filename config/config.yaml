# Study configuration. Any key can be overridden on the command line, e.g.
#   snakemake -j2 --config experiments_dir=/data/study results_dir=/data/out
# Snakemake reads a nested value given with --config as text (spectrum={band_hz: [4, 9]}
# arrives as ['4', '9'] and is refused), so stage settings go in a file:
#   snakemake -j2 --configfile my_study.yaml     (holding e.g. spectrum: {band_hz: [4.0, 9.0]})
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

# The per-frame stage runs in jobs of this many frames (1800: a minute at
# 30 fps), so that a long recording spreads over cores and cluster nodes.
# The joined detections are the same whatever the size.
chunk_frames: 1800

# Study-wide defaults for session.yaml keys; a session's own file wins.
session_defaults: {}

# Stage parameters. Each rule receives only its own section.
calibration:
  partial: true                   # use boards only partly in view (cut by the image edge, worn print)
  refine: false                   # true: cornerSubPix; false: the detector's corners polished to the image's saddle point (better on all three test sets)
  corner_factor: 3.0              # a corner further than this x RMS from the fit is dropped
  reject_factor: 4.0              # a view whose error exceeds this x the median view's is rejected (and reported)
  max_pp_offset: 0.15             # a principal point further from the image centre (fraction of size) is implausible
  board_shape: true               # fit the printed board's height (a print is not flat: the lab's rises 0.28 mm); false: flat

colour:
  background_n_components: null   # mixture components of the blue model; null: chosen by BIC
  tool_n_components: null         # the same for the green model
  max_components: 6               # most components BIC may choose
  marker_spread: 0.03             # colour spread added to the marker model: a few annotated frames under-sample JPEG colour noise

detection:
  threshold: 0.5                  # marker posterior that seeds a blob
  grow_threshold: 0.25            # posterior above which a pixel connected to a seed joins its blob
  coverage_floor: 0.3             # subtracted from each pixel's marker coverage before the centre (a shaded edge's colour is only interpolated)
  coarse_threshold: 0.3           # posterior that starts a candidate in the coarse search
  downsample: 2                   # coarse search on an image this many times smaller
  progress_every: 0.1             # fraction of the video between progress lines in the log

stereo:
  max_epipolar_px: 2.0            # largest distance of a right blob to the left blob's epipolar line
  depth_gate_mm: 12.0             # background pairs kept within this of the holder's depth
  refine_triangulation: false     # nonlinear refinement of triangulated points (measured: no gain)

background:
  template_frames: 40             # tracked frames, spread over the video, clustered into the background template
  gate_px: 25.0                   # search radius around each predicted marker, px
  min_markers: 3                  # fewer markers seen in both cameras: frame not fitted
  max_rms_px: 1.5                 # a fit with a larger reprojection RMS is rejected
  max_unseen: 2                   # markers of background.marker_count that may never be seen (hidden all session): NaN
  stray_ratio: 0.5                # a pile of blobs beyond marker_count seen in fewer than this x the least seen marker's frames is left out (else an error)

bundle:
  window: 500                     # frames solved together (memory only: with the shared structure fixed, frames are independent)
  structure_frames: 150           # frames spread over the video that estimate the background structure
  loss: soft_l1                   # robust loss of scipy.optimize.least_squares
  f_scale_px: 0.1                 # scale of the robust loss, px: about the detector's centre noise (0.04-0.14 px)
  outlier_px: 0.5                 # observations further than this from the fit are dropped, px (a partly hidden dot's centre)
  inlier_mm: 0.3                  # initial transforms: markers within this are inliers

trajectory:
  method: rigid_model             # rigid_model (whole instrument) or longest_track (the original's)
  gate_mm: 1.0                    # a tool blob must lie within this of its predicted marker
  max_gap: 3                      # gaps up to this many frames are filled (and flagged)
  turn_smoothness_deg: 0.3        # change of the instrument's turning rate between frames, deg/frame^2 (larger: a faster roll followed, frames of two dots helped less); null: none

spectrum:
  band_hz: [4.0, 12.0]            # tremor band; 4-12 Hz is physiological tremor, clear of 15 Hz Nyquist at 30 fps
  voluntary_cutoff_hz: 2.0        # motion below this is intentional and removed
  max_gap_s: 0.1                  # gaps up to this long are interpolated; longer ones split segments
  filter_order: 8                 # Butterworth order of the band-pass (run both ways): a tone 0.5 Hz inside an edge keeps 94-98 % of its band RMS (order 4: 81-87 %)

figures:
  marker_frame: null              # frame of the marker-distance figure; null: the first with the most markers placed
  min_freq_hz: 1.0                # lower edge of the study spectra figure, Hz
  qa_trail: 15                    # past frames of the instrument path drawn in the QA video
