# Stage 0: the session folder against the data contract, before anything reads it.


rule validate_session:
    input:
        code=code("validate"),
        left_video=session_file("left_video.avi"),
        right_video=session_file("right_video.avi"),
        calibration_images=calibration_images,
        marker_annotations=marker_annotations,
    output:
        result("validation.json"),
    params:
        read_keys=session_keys("fps", "checkerboard", "background", "tool"),
        session_dir=session_dir,
        session_defaults=config["session_defaults"],
    log:
        log("validate_session"),
    threads: 1
    script:
        "../scripts/validate_session.py"
