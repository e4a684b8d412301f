# report.html is Snakemake's own report, made by a second Snakemake process on the
# finished figures (passed as targets, so this rule is not in its DAG); --nolock lets
# it read the metadata while this run holds the lock, which it only reads.
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

with tempfile.TemporaryDirectory() as folder:
    configfile = Path(folder) / "config.json"
    configfile.write_text(json.dumps(snakemake.params.config))
    command = [
        sys.executable, "-m", "snakemake", "--snakefile", str(snakemake.params.snakefile), "--directory", os.getcwd(),
        "--configfile", str(configfile), "--nolock", "--report", snakemake.output[0], *snakemake.input,
    ]
    with open(snakemake.log[0], "w") as log:
        log.write(" ".join(command) + "\n")
        log.flush()
        done = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
if done.returncode or not Path(snakemake.output[0]).exists():
    sys.exit(f"snakemake --report failed (exit {done.returncode}); see {snakemake.log[0]}")
