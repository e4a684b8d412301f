from pathlib import Path

from tremor import io, simulate

io.log_to(snakemake.log[0])
scene = dict(snakemake.params.scene)
simulate.simulate_session(
    Path(snakemake.output.session_yaml).parent.parent,
    scene.pop("session"),
    n_frames=snakemake.params.n_frames,
    **scene,
)
