# The study report: the tables as HTML pages, then report.html from every report() output.

report: "../report/workflow.rst"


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


# The report's own process takes report_items() as its targets, so every job that made
# them is in its DAG, this rule is not, and their report() outputs are all shown.
rule study_report:
    input:
        report_items(),
    output:
        REPORT,
    params:
        snakefile=os.path.relpath(workflow.main_snakefile),
        config=config,
    log:
        str(RESULTS / "logs" / "study" / "report.log"),
    threads: 1
    script:
        "../scripts/report.py"
