"""The ``tremor`` command (CONTRACT section 4): what a user sees, on good input and bad."""
import json

import numpy as np
import pytest

from tremor import cli, io


def run(capsys, *argv):
    """Exit code, stdout and stderr of ``tremor argv``."""
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli")
    code = cli.main(["simulate", str(out), "--session", "S09", "--seed", "3", "--frames", "20", "--json"])
    assert code == 0
    return out / "S09", io.load_yaml(out / "S09" / "session.yaml")


def test_simulate_writes_the_truth_beside_the_folder(session):
    folder, meta = session
    assert (folder / "left_video.avi").is_file() and (folder.parent / "S09.truth.h5").is_file()
    assert not any(path.name.endswith(".truth.h5") for path in folder.rglob("*"))
    assert meta["condition"] == "manual" and meta["checkerboard"]["inner_corners"] == [9, 6]


def test_simulate_with_an_exposure_says_it_in_the_session_yaml(capsys, tmp_path):
    code, _, _ = run(capsys, "simulate", tmp_path, "--session", "S10", "--frames", "4", "--exposure", "0.5")
    assert code == 0 and io.load_yaml(tmp_path / "S10" / "session.yaml")["exposure_ms"] == pytest.approx(1000 / 60)
    code, _, err = run(capsys, "simulate", tmp_path, "--session", "S11", "--frames", "4", "--exposure", "1.5")
    assert code == 1 and "exposure is the fraction of the frame interval" in err and "1.5" in err


def test_simulate_will_not_render_over_a_session(session, capsys):
    folder, _ = session
    before = {p: p.stat().st_mtime_ns for p in folder.rglob("*")}
    code, out, err = run(capsys, "simulate", folder.parent, "--session", "S09", "--seed", "4", "--frames", "20")
    assert code == 1 and out == "" and f"{folder} exists and is not empty" in err
    assert {p: p.stat().st_mtime_ns for p in folder.rglob("*")} == before


def test_validate_passes_a_whole_folder_and_names_what_is_missing(session, capsys, tmp_path):
    folder, _ = session
    code, out, _ = run(capsys, "validate", folder)
    assert code == 0 and "no problem found" in out
    broken = tmp_path / "S09"
    broken.mkdir()
    (broken / "session.yaml").write_text((folder / "session.yaml").read_text())
    code, out, _ = run(capsys, "validate", broken, "--json")
    problems = json.loads(out)["problems"]
    assert code == 1 and any("left_video" in str(problem) for problem in problems)


def test_validate_merges_the_study_defaults(session, capsys, tmp_path):
    """A session.yaml that leaves the board to the study's session_defaults passes with the study's config."""
    folder, meta = session
    lean = tmp_path / "S09"
    lean.mkdir()
    for item in folder.iterdir():
        (lean / item.name).symlink_to(item)
    (lean / "session.yaml").unlink()
    (lean / "session.yaml").write_text("condition: manual\nbackground: {marker_count: %d}\n"
                                       % meta["background"]["marker_count"])
    code, out, _ = run(capsys, "validate", lean)
    assert code == 1 and "checkerboard" in out
    config = tmp_path / "config.yaml"
    config.write_text(f"session_defaults: {{checkerboard: {json.dumps(meta['checkerboard'])}}}\n")
    code, out, _ = run(capsys, "validate", lean, "--config", config)
    assert code == 0 and "no problem found" in out, out
    config.write_text("results_dir: out\n")
    code, _, err = run(capsys, "validate", lean, "--config", config)
    assert code == 1 and f"{config}: expected a study config with a session_defaults mapping" in err


def test_calibrate_reports_and_writes_the_rig(session, capsys, tmp_path):
    folder, meta = session
    board = "x".join(str(n) for n in meta["checkerboard"]["inner_corners"])
    output = tmp_path / "calibration.h5"
    code, out, _ = run(capsys, "calibrate", folder / "Calibration", "--board", board,
                       "--square-mm", meta["checkerboard"]["square_mm"], "-o", output, "--json")
    report = json.loads(out)
    assert code == 0 and set(report) == {"rms_px", "pairs_used", "skipped"}
    assert report["rms_px"] < 0.5 and len(report["pairs_used"]) >= 10
    assert all(set(item) == {"n", "reason"} for item in report["skipped"])
    data, attrs = io.read_h5(output)
    assert data["K_left"].shape == (3, 3) and attrs["rms_px"] == pytest.approx(report["rms_px"])
    assert attrs["board_height_mm"] < 0.01  # the simulated board is flat


def test_calibrate_with_the_wrong_board_says_so(session, capsys, tmp_path):
    folder, meta = session
    code, out, err = run(capsys, "calibrate", folder / "Calibration", "--board", "7x5", "--square-mm", 1.5,
                         "-o", tmp_path / "calibration.h5")
    assert code == 1 and out == "" and err.startswith(f"tremor calibrate: {folder / 'Calibration'}: ")
    assert "has 7x5 inner corners (checkerboard.inner_corners in session.yaml, --board" in err
    assert "Traceback" not in err and err.count("partial board") == 1  # one line per reason, not per pair
    assert not (tmp_path / "calibration.h5").exists()
    with pytest.raises(SystemExit):
        cli.main(["calibrate", str(folder / "Calibration"), "--board", "nine-by-six", "--square-mm", "1.5"])
    assert "COLSxROWS" in capsys.readouterr().err


def test_detect_lists_the_blobs_of_an_annotated_image(session, capsys):
    folder, meta = session
    image = sorted((folder / "Color_Markers" / "Background" / "images").iterdir())[0]
    code, out, _ = run(capsys, "detect", folder / "Color_Markers", "--kind", "background", image, "--json")
    found = json.loads(out)["images"]
    assert code == 0 and len(found) == 1 and found[0]["path"] == str(image)
    assert abs(len(found[0]["blobs"]) - meta["background"]["marker_count"]) <= 1
    assert all(set(blob) == {"x", "y", "area", "score"} for blob in found[0]["blobs"])
    code, out, _ = run(capsys, "detect", folder / "Color_Markers", "--kind", "background", image)
    assert code == 0 and "background marker(s)" in out


def test_spectrum_of_a_csv_and_what_it_needs(capsys, tmp_path):
    t = np.arange(300) / 30.0
    trajectory = tmp_path / "mocap.csv"
    rows = [f"{0.1 * np.sin(2 * np.pi * 7 * s):.6f},0,0" for s in t]
    trajectory.write_text("x,y,z\n" + "\n".join(rows) + "\n")
    code, out, _ = run(capsys, "spectrum", trajectory, "--fps", 30, "--json")
    result = json.loads(out)
    assert code == 0 and result["peak_freq_hz"] == pytest.approx(7.0, abs=0.1)
    assert result["peak_amplitude_mm"] == pytest.approx(0.1, rel=0.02) and result["band_hz"] == [4.0, 12.0]
    code, out, err = run(capsys, "spectrum", trajectory)
    assert code == 1 and "--fps" in err and str(trajectory) in err
    code, _, err = run(capsys, "spectrum", tmp_path / "missing.csv", "--fps", 30)
    assert code == 1 and "missing.csv" in err


def test_spectrum_of_a_trajectory_with_its_covariance_gives_the_noise_floor(capsys, tmp_path):
    rng = np.random.default_rng(0)
    t = np.arange(300) / 30.0
    xyz = np.column_stack([0.02 * np.sin(2 * np.pi * 7 * t), np.zeros(300), 0.01 * rng.standard_normal(300)])
    covariance = np.tile(np.diag([1e-8, 1e-8, 1e-4]), (300, 1, 1))
    path = io.write_h5(tmp_path / "trajectory.h5", {"xyz": xyz, "xyz_covariance": covariance}, session="s", params={},
                       attrs={"fps": 30.0})
    code, out, _ = run(capsys, "spectrum", path, "--json")
    result = json.loads(out)
    floor, band = result["noise_floor_mm"], result["band_rms_mm"]
    assert code == 0 and 0 < floor < band
    assert result["band_rms_above_floor_mm"] == pytest.approx(np.sqrt(band**2 - floor**2))
    # Once the noise's power is taken out, what is left is the sinusoid's own band RMS; the raw one is well above.
    assert result["band_rms_above_floor_mm"] == pytest.approx(0.02 / np.sqrt(2), rel=0.05)
    assert band > 1.1 * 0.02 / np.sqrt(2)
    code, out, _ = run(capsys, "spectrum", path)
    assert "noise floor" in out and "less the floor" in out


def test_spectrum_divides_out_the_exposure_the_trajectory_records(capsys, tmp_path):
    t = np.arange(300) / 30.0
    # An 11 Hz motion of 0.1 mm filmed at a 1/30 s exposure reads sinc(11 / 30) of it, 0.79.
    xyz = np.column_stack([0.1 * np.sinc(11 / 30) * np.sin(2 * np.pi * 11 * t), np.zeros(300), np.zeros(300)])
    path = io.write_h5(tmp_path / "trajectory.h5", {"xyz": xyz}, session="s", params={},
                       attrs={"fps": 30.0, "exposure_ms": 1000 / 30})
    readings = {}
    for name, extra in (("recorded", []), ("none", ["--exposure-ms", "0"])):
        code, out, _ = run(capsys, "spectrum", path, "--json", *extra)
        assert code == 0
        readings[name] = json.loads(out)
    assert readings["recorded"]["peak_amplitude_mm"] == pytest.approx(0.1, rel=0.02)
    assert readings["recorded"]["exposure_ms"] == pytest.approx(1000 / 30)
    assert readings["none"]["peak_amplitude_mm"] == pytest.approx(0.1 * np.sinc(11 / 30), rel=0.02)
    code, out, _ = run(capsys, "spectrum", path)
    assert "exposure 33.3333 ms divided out" in out
    code, _, err = run(capsys, "spectrum", path, "--exposure-ms", "50")
    assert code == 1 and "exposure 50 ms" in err and "frame interval" in err


def test_json_output_is_json_where_a_value_is_missing(capsys, tmp_path):
    trajectory = tmp_path / "short.csv"
    trajectory.write_text("x,y,z\n1,2,3\n1,2,4\n")
    code, out, _ = run(capsys, "spectrum", trajectory, "--fps", 30, "--json")

    def no_nan(token):
        raise AssertionError(f"{token} is not JSON")

    result = json.loads(out, parse_constant=no_nan)
    assert code == 0 and "insufficient" in result
    assert result["peak_freq_hz"] is None and result["band_rms_mm"] is None and result["band_hz"] == [4.0, 12.0]


@pytest.mark.parametrize("bad", [["--board", "nine-by-six"], ["--board", "2x6"], ["--square-mm", "-1.5"],
                                 ["--square-mm", "0"], ["--square-mm", "nan"], []])
def test_a_bad_argument_exits_1_before_any_work(session, capsys, tmp_path, bad):
    folder, _ = session
    argv = {"--board": "9x6", "--square-mm": "1.5"}
    argv.update(zip(bad[::2], bad[1::2]))
    if not bad:
        argv.pop("--board")
    flat = [item for pair in argv.items() for item in pair]
    with pytest.raises(SystemExit) as raised:
        cli.main(["calibrate", str(folder / "Calibration"), *flat, "-o", str(tmp_path / "calibration.h5")])
    err = capsys.readouterr().err
    assert raised.value.code == 1 and "tremor calibrate: error: " in err and "Traceback" not in err
    assert not (tmp_path / "calibration.h5").exists()


def test_an_output_that_cannot_be_written_is_a_message_not_a_traceback(capsys, tmp_path):
    (tmp_path / "a_file").write_text("")
    code, out, err = run(capsys, "simulate", tmp_path / "a_file", "--session", "S01", "--frames", 2)
    assert code == 1 and out == "" and err.startswith("tremor simulate: ") and "a_file" in err


def test_a_band_above_the_nyquist_limit_names_the_option(capsys, tmp_path):
    trajectory = tmp_path / "slow.csv"
    trajectory.write_text("x,y,z\n" + "".join(f"{np.sin(i)},0,0\n" for i in range(200)))
    code, out, err = run(capsys, "spectrum", trajectory, "--fps", 20, "--band", 4, 12)
    assert code == 1 and out == ""
    assert err == (f"tremor spectrum: {trajectory}: 20 fps puts the Nyquist limit at 10 Hz, below the upper edge of "
                   "the tremor band --band 4-12 Hz (expected a band inside 0-10 Hz at this rate)\n")


def test_detect_names_a_missing_image(session, capsys, tmp_path):
    folder, _ = session
    code, out, err = run(capsys, "detect", folder / "Color_Markers", "--kind", "tool", tmp_path / "missing.png")
    assert code == 1 and out == "" and err == f"tremor detect: {tmp_path / 'missing.png'}: file not found\n"
