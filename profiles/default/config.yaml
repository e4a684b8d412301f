# Settings for a plain `snakemake -j2` (Snakemake reads profiles/default/ by itself).
cores: 2
keep-going: true
rerun-incomplete: true
printshellcmds: true
latency-wait: 10
