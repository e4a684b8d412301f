import json
from pathlib import Path

from tremor import io, validate

io.log_to(snakemake.log[0])
session_dir = Path(snakemake.params.session_dir)
problems = validate.validate_session(session_dir, snakemake.params.session_defaults)
if problems:
    raise io.InputError(validate.format_problems(session_dir, problems))
Path(snakemake.output[0]).write_text(json.dumps({"session_dir": str(session_dir), "problems": []}) + "\n")
