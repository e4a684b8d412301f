# The demo study: simulated session folders with their truth beside them.


rule simulate_session:
    input:
        code=code("simulate"),
    output:
        session_yaml=str(DEMO_DIR / "{session}" / "session.yaml"),
        left_video=str(DEMO_DIR / "{session}" / "left_video.avi"),
        right_video=str(DEMO_DIR / "{session}" / "right_video.avi"),
        calibration=directory(str(DEMO_DIR / "{session}" / "Calibration")),
        color_markers=directory(str(DEMO_DIR / "{session}" / "Color_Markers")),
        truth=str(DEMO_DIR / "{session}.truth.h5"),
    params:
        scene=lambda wildcards: DEMO_SESSIONS[wildcards.session],
        n_frames=config["demo_frames"],
    log:
        log("simulate"),
    threads: 1
    script:
        "../scripts/simulate_session.py"
