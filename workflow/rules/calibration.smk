# Stage 1: stereo calibration from the checkerboard pairs.


rule calibration:
    input:
        code=code("calibration", "validate"),
        validation=result("validation.json"),
        session_yaml=session_file("session.yaml"),
        calibration_images=calibration_images,
    output:
        result("calibration.h5"),
    params:
        session_defaults=config["session_defaults"],
        calibration=config["calibration"],
    log:
        log("calibration"),
    threads: 1
    cache: "omit-software"
    script:
        "../scripts/calibration.py"
