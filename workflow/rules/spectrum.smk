# Stage 6: the tremor spectrum and the per-session summary.


rule spectrum:
    input:
        code=code("spectrum"),
        trajectory=result("trajectory.h5"),
    output:
        result("spectrum.h5"),
    params:
        spectrum=config["spectrum"],
    log:
        log("spectrum"),
    threads: 1
    script:
        "../scripts/spectrum.py"


rule summary:
    input:
        code=code("study", "spectrum", "validate"),
        session_yaml=session_file("session.yaml"),
        calibration=result("calibration.h5"),
        transforms=result("transforms.h5"),
        trajectory=result("trajectory.h5"),
        spectrum=result("spectrum.h5"),
        truth=truth_file,
    output:
        result("summary.json"),
    params:
        session_defaults=config["session_defaults"],
    log:
        log("summary"),
    threads: 1
    script:
        "../scripts/summary.py"
