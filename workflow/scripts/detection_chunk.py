from tremor import colour, detection, io

io.log_to(snakemake.log[0])
models = colour.read_markers(snakemake.input.markers)
found = detection.detect_video(snakemake.input.left_video, snakemake.input.right_video, models, check_found=False,
                               **snakemake.params.frames, **snakemake.params.detection)
params = {**snakemake.params.frames, **snakemake.params.detection}
detection.write_detections(snakemake.output[0], found, session=snakemake.wildcards.session, params=params)
