import json

from tremor import io, study

io.log_to(snakemake.log[0])
rows = study.read_summaries(snakemake.input.summaries)
study.write_table(snakemake.output.table, rows)
comparison = {measure: study.compare_conditions(rows, measure) for measure in study.MEASURES}
with open(snakemake.output.comparison, "w") as handle:
    json.dump(comparison, handle, indent=2)
