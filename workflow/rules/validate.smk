# Stage 0: the session folder against the data contract, before anything reads it.


rule validate_session:
    input:
        code=code("validate"),
        session_yaml=session_file("session.yaml"),
        left_video=session_file("left_video.avi"),
        right_video=session_file("right_video.avi"),
        calibration_images=calibration_images,
        marker_annotations=marker_annotations,
    output:
        result("validation.json"),
    params:
        session_defaults=config["session_defaults"],
    log:
        log("validate_session"),
    threads: 1
    script:
        "../scripts/validate_session.py"
