$schema: "https://json-schema.org/draft/2020-12/schema"
description: Study configuration (config/config.yaml and --config overrides)
type: object
additionalProperties: false
required: [experiments_dir, results_dir, demo, demo_sessions, demo_frames, chunk_frames, session_defaults,
  calibration, colour, detection, stereo, background, bundle, trajectory, spectrum, figures]
properties:
  experiments_dir:
    type: string
    description: folder searched for session folders (each holds a session.yaml)
  results_dir:
    type: string
    description: folder the results are written to
  demo:
    description: simulate the demo study (auto = only when experiments_dir is the repository's experiments/)
    oneOf:
      - type: boolean
      - enum: [auto, "true", "false"]
  demo_frames:
    type: integer
    minimum: 30
  demo_sessions:
    type: array
    items:
      type: object
      additionalProperties: false
      required: [session, condition, seed]
      properties:
        session: {type: string, pattern: "^[A-Za-z0-9_.-]+$"}
        condition: {enum: [manual, robot]}
        subject: {type: string}
        seed: {type: integer, minimum: 0}
        exposure:
          type: number
          minimum: 0
          maximum: 1
          description: the cameras' shutter open for this fraction of each frame interval (motion blur; default 0)
  chunk_frames:
    type: integer
    minimum: 30
    description: frames per job of the per-frame stage (detection); a long video becomes several jobs
  session_defaults:
    type: object
    description: study-wide defaults for session.yaml keys; a session's own file wins
  calibration:
    type: object
    additionalProperties: false
    properties:
      partial: {type: boolean}
      refine: {type: boolean}
      corner_factor: {type: number, exclusiveMinimum: 1}
      reject_factor: {type: number, exclusiveMinimum: 1}
      max_pp_offset: {type: number, exclusiveMinimum: 0, maximum: 0.5}
      board_shape: {type: boolean}
  colour:
    type: object
    additionalProperties: false
    properties:
      background_n_components: {type: [integer, "null"], minimum: 1}
      tool_n_components: {type: [integer, "null"], minimum: 1}
      max_components: {type: integer, minimum: 1}
      marker_spread: {type: number, minimum: 0}
  detection:
    type: object
    additionalProperties: false
    properties:
      threshold: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1}
      grow_threshold: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1}
      coverage_floor: {type: number, minimum: 0, exclusiveMaximum: 1}
      coarse_threshold: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 1}
      downsample: {type: integer, minimum: 1, maximum: 4}
      progress_every: {type: number, exclusiveMinimum: 0, maximum: 1}
  stereo:
    type: object
    additionalProperties: false
    properties:
      max_epipolar_px: {type: number, exclusiveMinimum: 0}
      depth_gate_mm: {type: number, exclusiveMinimum: 0}
      refine_triangulation: {type: boolean}
  background:
    type: object
    additionalProperties: false
    properties:
      template_frames: {type: integer, minimum: 1}
      gate_px: {type: number, exclusiveMinimum: 0}
      min_markers: {type: integer, minimum: 3}
      max_rms_px: {type: number, exclusiveMinimum: 0}
      max_unseen: {type: integer, minimum: 0}
      stray_ratio: {type: number, exclusiveMinimum: 0, maximum: 1}
  bundle:
    type: object
    additionalProperties: false
    properties:
      window: {type: integer, minimum: 1}
      structure_frames: {type: integer, minimum: 2}
      loss: {enum: [linear, soft_l1, huber, cauchy, arctan]}
      f_scale_px: {type: number, exclusiveMinimum: 0}
      outlier_px: {type: number, exclusiveMinimum: 0}
      inlier_mm: {type: number, exclusiveMinimum: 0}
  trajectory:
    type: object
    additionalProperties: false
    properties:
      method: {enum: [rigid_model, longest_track]}
      gate_mm: {type: number, exclusiveMinimum: 0}
      max_gap: {type: integer, minimum: 0}
      turn_smoothness_deg: {type: [number, "null"], exclusiveMinimum: 0}
  spectrum:
    type: object
    additionalProperties: false
    properties:
      band_hz:
        type: array
        items: {type: number, exclusiveMinimum: 0}
        minItems: 2
        maxItems: 2
      voluntary_cutoff_hz: {type: number, exclusiveMinimum: 0}
      max_gap_s: {type: number, minimum: 0}
      filter_order: {type: integer, minimum: 1, maximum: 12}
  figures:
    type: object
    additionalProperties: false
    properties:
      marker_frame: {type: [integer, "null"], minimum: 0}
      min_freq_hz: {type: number, minimum: 0}
      qa_trail: {type: integer, minimum: 0}
