# Stages 2-3: colour models of the annotated markers, then blobs in every frame.


rule colour_models:
    input:
        code=code("colour"),
        marker_annotations=marker_annotations,
    output:
        result("markers.h5"),
    params:
        colour=config["colour"],
    log:
        log("colour_models"),
    threads: 1
    cache: "omit-software"
    script:
        "../scripts/colour_models.py"


rule colour_figure:
    input:
        code=code("plots"),
        markers=result("markers.h5"),
        marker_annotations=marker_annotations,
    output:
        report(
            result("figures/colour_models.png"),
            caption="../report/colour_models.rst",
            category="Sessions",
            subcategory="{session}",
        ),
    params:
        color_markers=color_markers_dir,
        detection=config["detection"],
    log:
        log("colour_figure"),
    threads: 1
    script:
        "../scripts/colour_figure.py"


rule detection_chunk:
    input:
        code=code("detection"),
        validation=result("validation.json"),
        markers=result("markers.h5"),
        left_video=session_file("left_video.avi"),
        right_video=session_file("right_video.avi"),
    output:
        result("chunks/detections_{chunk}.h5"),
    params:
        frames=chunk_frames,
        detection=config["detection"],
    log:
        log("detections_{chunk}"),
    threads: 1
    cache: "omit-software"
    script:
        "../scripts/detection_chunk.py"


rule detections:
    input:
        code=code("detection"),
        chunks=detection_chunks,
        left_video=session_file("left_video.avi"),
        right_video=session_file("right_video.avi"),
    output:
        result("detections.h5"),
    params:
        detection=config["detection"],
    log:
        log("detections"),
    threads: 1
    cache: "omit-software"
    script:
        "../scripts/detections.py"


rule points3d:
    input:
        code=code("background", "validate"),
        detections=result("detections.h5"),
        calibration=result("calibration.h5"),
        templates=background_templates,
    output:
        result("points3d.h5"),
    params:
        read_keys=session_keys("background"),
        session_dir=session_dir,
        session_defaults=config["session_defaults"],
        stereo=config["stereo"],
        background=config["background"],
    log:
        log("points3d"),
    threads: 1
    cache: "omit-software"
    script:
        "../scripts/points3d.py"
