from pathlib import Path

from tremor import io, spectrum, study, validate

io.log_to(snakemake.log[0])
session = snakemake.wildcards.session
meta = validate.load_session(Path(snakemake.input.session_yaml).parent, snakemake.params.session_defaults)
_, calibration_attrs = io.read_h5(snakemake.input.calibration)
transforms, _ = io.read_h5(snakemake.input.transforms)
trajectory, trajectory_attrs = io.read_h5(snakemake.input.trajectory)
_, spectrum_attrs = io.read_h5(snakemake.input.spectrum)
truth_spectrum = truth_attrs = None
if snakemake.input.truth:
    truth, truth_attrs = io.read_h5(snakemake.input.truth[0])
    truth_spectrum = spectrum.tremor_spectrum(truth["tool_centroid"], truth_attrs["fps"], **spectrum_attrs["params"])
summary = study.session_summary(
    session, meta, calibration_attrs=calibration_attrs, residual_mm=transforms["residual_mm"],
    trajectory=trajectory, fps=trajectory_attrs["fps"], spectrum_attrs=spectrum_attrs,
    truth_spectrum=truth_spectrum, truth_attrs=truth_attrs,
)
study.write_summary(snakemake.output[0], summary)
