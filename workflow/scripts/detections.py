from tremor import detection, io

io.log_to(snakemake.log[0])
chunks = [io.read_h5(path)[0] for path in snakemake.input.chunks]
found = detection.merge_detections(chunks, snakemake.input.left_video, snakemake.input.right_video)
detection.write_detections(snakemake.output[0], found, session=snakemake.wildcards.session, params=snakemake.params.detection)
