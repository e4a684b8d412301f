"""The workflow scripts' logging: what a user finds in results/logs/<session>/."""
import subprocess
import sys


def test_a_warning_reaches_the_session_log(tmp_path):
    # A subprocess: log_to takes over the process's logging and warnings, as in a workflow script.
    log = tmp_path / "logs" / "trajectory.log"
    script = ("import warnings\nfrom tremor import io\n"
              f"io.log_to({str(log)!r})\n"
              "warnings.warn('no rigid set of two or more tool markers is seen together')\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    text = log.read_text()
    assert "WARNING tremor: no rigid set of two or more tool markers is seen together" in text
    assert "UserWarning" not in text
