$schema: "https://json-schema.org/draft/2020-12/schema"
description: Study configuration (config/config.yaml and --config overrides)
type: object
additionalProperties: false
required: [experiments_dir, results_dir, demo, demo_sessions, demo_frames, session_defaults]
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
      - enum: [auto]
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
  session_defaults:
    type: object
    description: study-wide defaults for session.yaml keys; a session's own file wins
