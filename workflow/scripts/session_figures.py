from tremor import io, plots, spectrum

io.log_to(snakemake.log[0])
session = snakemake.wildcards.session
params = snakemake.params.figures
trajectory, trajectory_attrs = io.read_h5(snakemake.input.trajectory)
analysis, analysis_attrs = io.read_h5(snakemake.input.spectrum)
points, _ = io.read_h5(snakemake.input.points3d)
transforms, _ = io.read_h5(snakemake.input.transforms)
fps = trajectory_attrs["fps"]
truth = truth_attrs = truth_spectrum = None
if snakemake.input.truth:
    truth, truth_attrs = io.read_h5(snakemake.input.truth[0])
    truth_spectrum = spectrum.tremor_spectrum(truth["tool_centroid"], truth_attrs["fps"], **analysis_attrs["params"])
truth_xyz = None if truth is None else truth["tool_centroid"]

plots.trajectory_figure(snakemake.output.trajectory, trajectory["xyz_raw"], trajectory["xyz"], fps,
                        truth_xyz=truth_xyz, title=f"{session}: instrument trajectory")
plots.tremor_free_figure(snakemake.output.tremor_free, trajectory["xyz"], analysis["lowpass_xyz"], fps,
                         cutoff_hz=analysis_attrs["params"].get("voluntary_cutoff_hz"), truth_xyz=truth_xyz,
                         title=f"{session}: measured and tremor-free path")
plots.background_compensation_figure(snakemake.output.background, points["background"], transforms["T"], fps,
                                     title=f"{session}: microscope motion compensation")
frame = params["marker_frame"]
frame = plots.most_complete_frame(points["background"]) if frame is None else int(frame)
plots.marker_distances_figure(snakemake.output.distances, points["background"][frame],
                              true_markers=None if truth is None else truth["background_camera"][frame],
                              title=f"{session}: triangulated background markers, frame {frame}")
plots.spectrum_figure(
    snakemake.output.spectrum, analysis["freq_hz"], analysis["amplitude_mm"], analysis["amplitude_sum_mm"],
    analysis_attrs["band_hz"], peak_freq_hz=analysis_attrs["peak_freq_hz"],
    peak_amplitude_mm=analysis_attrs["peak_amplitude_mm"],
    truth_amplitude_sum_mm=None if truth_spectrum is None else truth_spectrum.amplitude_sum_mm,
    truth_freq_hz=None if truth_spectrum is None else truth_spectrum.freq_hz,
    true_tremor_freq_hz=None if truth_attrs is None else truth_attrs["tremor_freq_hz"],
    note=str(analysis_attrs.get("reason") or ""),
    title=f"{session}: tremor spectrum",
)
