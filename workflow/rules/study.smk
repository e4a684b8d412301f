# Stage 7: the study table, the comparison of conditions, figures and report.


rule study_table:
    input:
        code=code("study"),
        summaries=per_session("summary.json"),
    output:
        table=str(RESULTS / "study" / "tremor_summary.tsv"),
        comparison=str(RESULTS / "study" / "comparison.json"),
    log:
        str(RESULTS / "logs" / "study" / "study_table.log"),
    threads: 1
    script:
        "../scripts/study_table.py"
