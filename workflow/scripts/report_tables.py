import json

from tremor import io, report, study

io.log_to(snakemake.log[0])
rows = study.read_summaries(snakemake.input.summaries)
with open(snakemake.input.comparison) as handle:
    comparisons = json.load(handle)
report.write_page(snakemake.output.summary, report.summary_page(rows, comparisons))
report.write_page(snakemake.output.truth, report.truth_page(rows))
