# Figures: per session (trajectory, motion compensation, triangulation, spectrum), per study, and the QA video.

FIGURES = config["figures"]


rule session_figures:
    input:
        code=code("plots", "spectrum"),
        trajectory=result("trajectory.h5"),
        spectrum=result("spectrum.h5"),
        points3d=result("points3d.h5"),
        transforms=result("transforms.h5"),
        truth=truth_file,
    output:
        trajectory=session_figure("trajectory"),
        tremor_free=session_figure("tremor_free"),
        background=session_figure("background_compensation"),
        distances=session_figure("marker_distances"),
        spectrum=session_figure("spectrum"),
    params:
        figures=FIGURES,
    log:
        log("session_figures"),
    threads: 1
    script:
        "../scripts/session_figures.py"


rule study_figures:
    input:
        code=code("plots", "study"),
        summaries=per_session("summary.json"),
        spectra=per_session("spectrum.h5"),
        comparison=str(RESULTS / "study" / "comparison.json"),
    output:
        spectra=report(
            str(RESULTS / "study" / "figures" / "spectra.png"),
            caption="../report/study_spectra.rst",
            category="Study",
            subcategory="Figures",
        ),
        measures=report(
            str(RESULTS / "study" / "figures" / "measures.png"),
            caption="../report/study_measures.rst",
            category="Study",
            subcategory="Figures",
        ),
    params:
        figures=FIGURES,
    log:
        str(RESULTS / "logs" / "study" / "study_figures.log"),
    threads: 1
    script:
        "../scripts/study_figures.py"


rule qa_video:
    input:
        code=code("plots", "background", "calibration"),
        left_video=session_file("left_video.avi"),
        detections=result("detections.h5"),
        points3d=result("points3d.h5"),
        trajectory=result("trajectory.h5"),
        calibration=result("calibration.h5"),
    output:
        result("qa_video.avi"),
    params:
        figures=FIGURES,
    log:
        log("qa_video"),
    threads: 1
    script:
        "../scripts/qa_video.py"
