"""tremor.io: the files every stage reads and writes."""
import os
import stat

import numpy as np

from tremor import io


def test_written_results_are_as_readable_as_any_file_the_user_writes(tmp_path):
    previous = os.umask(0o022)
    try:
        path = io.write_h5(tmp_path / "spectrum.h5", {"freq_hz": np.arange(3.0)}, session="S01", params={})
    finally:
        os.umask(previous)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    data, attrs = io.read_h5(path)
    assert data["freq_hz"].tolist() == [0.0, 1.0, 2.0] and attrs["session"] == "S01"
