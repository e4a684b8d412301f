from tremor import io, spectrum

io.log_to(snakemake.log[0])
trajectory = spectrum.load_trajectory(snakemake.input.trajectory)
params = snakemake.params.spectrum
result = spectrum.tremor_spectrum(trajectory.xyz, trajectory.fps, exposure_s=trajectory.exposure_s, **params)
floor = (float("nan") if trajectory.covariance is None
         else spectrum.noise_floor(trajectory.covariance, trajectory.fps, exposure_s=trajectory.exposure_s, **params))
spectrum.write_spectrum(snakemake.output[0], result, session=snakemake.wildcards.session, params=params,
                        noise_floor_mm=floor)
