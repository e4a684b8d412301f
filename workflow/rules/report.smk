# The study report: the tables as HTML pages, then report.html from every report() output.

report: "../report/workflow.rst"


SESSION_FIGURES = ("colour_models", "trajectory", "tremor_free", "background_compensation", "marker_distances", "spectrum")


rule report_tables:
    input:
        code=code("report", "study"),
        summaries=per_session("summary.json"),
        comparison=str(RESULTS / "study" / "comparison.json"),
    output:
        summary=report(
            str(RESULTS / "study" / "tremor_summary.html"),
            caption="../report/tremor_summary.rst",
            category="Study",
            subcategory="Tables",
        ),
        truth=report(
            str(RESULTS / "study" / "measured_vs_true.html"),
            caption="../report/measured_vs_true.rst",
            category="Study",
            subcategory="Tables",
        ),
    log:
        str(RESULTS / "logs" / "study" / "report_tables.log"),
    threads: 1
    script:
        "../scripts/report_tables.py"


rule report:
    input:
        *[figure for name in SESSION_FIGURES for figure in per_session(f"figures/{name}.png")],
        str(RESULTS / "study" / "figures" / "spectra.png"),
        str(RESULTS / "study" / "figures" / "measures.png"),
        str(RESULTS / "study" / "tremor_summary.html"),
        str(RESULTS / "study" / "measured_vs_true.html"),
    output:
        str(RESULTS / "study" / "report.html"),
    params:
        snakefile=workflow.main_snakefile,
        config=config,
    log:
        str(RESULTS / "logs" / "study" / "report.log"),
    threads: 1
    script:
        "../scripts/report.py"
