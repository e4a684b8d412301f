# Stages 4-6: microscope motion compensation and the instrument's trajectory.


rule transforms:
    input:
        code=code("bundle"),
        points3d=result("points3d.h5"),
        calibration=result("calibration.h5"),
    output:
        result("transforms.h5"),
    params:
        bundle=config["bundle"],
    log:
        log("transforms"),
    threads: 1
    cache: "omit-software"
    script:
        "../scripts/transforms.py"


rule trajectory:
    input:
        code=code("tool", "validate", "colour"),
        points3d=result("points3d.h5"),
        transforms=result("transforms.h5"),
        calibration=result("calibration.h5"),
        left_video=session_file("left_video.avi"),
        marker_annotations=marker_annotations,
    output:
        result("trajectory.h5"),
    params:
        read_keys=session_keys("tool", "fps", "exposure_ms"),
        session_defaults=config["session_defaults"],
        trajectory=config["trajectory"],
        color_markers=color_markers_dir,
    log:
        log("trajectory"),
    threads: 1
    cache: "omit-software"
    script:
        "../scripts/trajectory.py"
