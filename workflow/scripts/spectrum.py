from tremor import io, spectrum

io.log_to(snakemake.log[0])
xyz, fps = spectrum.load_trajectory(snakemake.input.trajectory)
covariance = spectrum.load_covariance(snakemake.input.trajectory)
exposure_s = spectrum.load_exposure_s(snakemake.input.trajectory)
params = snakemake.params.spectrum
result = spectrum.tremor_spectrum(xyz, fps, exposure_s=exposure_s, **params)
floor = float("nan") if covariance is None else spectrum.noise_floor(covariance, fps, exposure_s=exposure_s, **params)
spectrum.write_spectrum(snakemake.output[0], result, session=snakemake.wildcards.session, params=params,
                        noise_floor_mm=floor)
