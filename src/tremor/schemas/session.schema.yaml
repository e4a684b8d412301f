$schema: "https://json-schema.org/draft/2020-12/schema"
title: session.yaml
description: >-
  The metadata of one session folder (CONTRACT section 1), after the study-wide
  session_defaults of config/config.yaml are merged under it. Each key's
  "description" is the expectation quoted in error messages.
type: object
additionalProperties: false
required: [condition, checkerboard, background]
properties:
  condition:
    type: string
    minLength: 1
    description: a non-empty string, the group this session belongs to, e.g. manual or robot
  subject:
    type: string
    minLength: 1
    description: a non-empty string naming who operated (quote it if it looks like a number, e.g. "01")
  fps:
    type: number
    exclusiveMinimum: 0
    description: a number > 0, the frame rate in frames per second (overrides the videos' own)
  exposure_ms:
    type: number
    minimum: 0
    description: >-
      a number >= 0, the cameras' exposure time in milliseconds, at most one frame interval (the spectrum
      divides out the motion it averages; 0 or absent: none)
  checkerboard:
    type: object
    additionalProperties: false
    required: [inner_corners, square_mm]
    description: a mapping with inner_corners and square_mm
    properties:
      inner_corners:
        type: array
        minItems: 2
        maxItems: 2
        # OpenCV's board detectors need more than two inner corners each way.
        items: {type: integer, minimum: 3}
        description: two integers >= 3, inner corners per row and per column (OpenCV patternSize), e.g. [9, 6]
      square_mm:
        type: number
        exclusiveMinimum: 0
        description: a number > 0, the edge of one checkerboard square in mm
  background:
    type: object
    additionalProperties: false
    required: [marker_count]
    description: a mapping with marker_count
    properties:
      marker_count:
        $ref: "#/$defs/marker_count"
        description: an integer >= 3, the number of background markers on the rigid object
  tool:
    type: object
    additionalProperties: false
    description: a mapping with the optional key marker_count
    properties:
      marker_count:
        type: integer
        minimum: 2
        description: an integer >= 2, the number of markers on the instrument
$defs:
  marker_count:
    type: integer
    minimum: 3
