# Stage 1: stereo calibration from the checkerboard pairs.


rule calibration:
    input:
        code=code("calibration", "validate"),
        calibration_images=calibration_images,
    output:
        result("calibration.h5"),
    params:
        board=session_board,
        calibration=config["calibration"],
    log:
        log("calibration"),
    threads: 1
    cache: "omit-software"
    script:
        "../scripts/calibration.py"
