import json

from tremor import io, plots, study

io.log_to(snakemake.log[0])
rows = study.read_summaries(snakemake.input.summaries)
condition = {row["session"]: row["condition"] for row in rows}
with open(snakemake.input.comparison) as handle:
    comparisons = json.load(handle)
spectra = []
for path in snakemake.input.spectra:
    data, attrs = io.read_h5(path)
    spectra.append({"session": attrs["session"], "condition": condition[attrs["session"]],
                    "freq_hz": data["freq_hz"], "amplitude_sum_mm": data["amplitude_sum_mm"]})
plots.study_spectra_figure(snakemake.output.spectra, spectra, attrs["band_hz"],
                           min_freq_hz=snakemake.params.figures["min_freq_hz"], title="Instrument spectra by condition")
plots.study_measures_figure(snakemake.output.measures, rows, comparisons, measures=study.MEASURES,
                            title="Tremor measures per condition (lines join a subject's sessions)")
