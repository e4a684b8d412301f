"""The tremor spectrum against sinusoids of known amplitude and real tremor recordings."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from tremor import io
from tremor.spectrum import (band_problem, band_rms_above_floor, load_trajectory, noise_floor,
                             tremor_spectrum, write_spectrum)

KIEL = Path(__file__).resolve().parents[2] / "shared" / "data" / "tremor_kiel_omc_imu"

# Short gaps (1-3 frames at 30 fps, interpolated) and long ones (split), 30 of 300 samples.
GAPS_30FPS = [(20, 1), (60, 2), (110, 3), (150, 9), (230, 15)]


def sinusoid(fps, *, freq_hz=7.0, amplitude_mm=0.1, seconds=10.0, axis=0, phase=0.3):
    t = np.arange(int(round(seconds * fps))) / fps
    xyz = np.zeros((len(t), 3))
    xyz[:, axis] = amplitude_mm * np.sin(2 * np.pi * freq_hz * t + phase)
    return t, xyz


@pytest.mark.parametrize("fps", [30.0, 100.0, 340.0])
def test_sinusoid_reads_its_amplitude_and_frequency(fps):
    _, xyz = sinusoid(fps)
    result = tremor_spectrum(xyz, fps)
    assert not result.insufficient
    assert result.peak_freq_hz == pytest.approx(7.0, rel=0.02)
    assert result.peak_amplitude_mm == pytest.approx(0.1, rel=0.02)
    assert result.amplitude_mm[:, 0].max() == pytest.approx(0.1, rel=0.02)
    assert result.amplitude_mm[:, 1:].max() < 1e-6
    assert result.freq_hz[0] == 0 and result.freq_hz[-1] == pytest.approx(fps / 2)
    assert result.amplitude_mm.shape == (len(result.freq_hz), 3)
    assert result.psd_mm2_per_hz.shape == (len(result.psd_freq_hz), 3)


def test_sinusoid_with_gaps_reads_its_amplitude_and_frequency():
    _, xyz = sinusoid(30.0)
    for start, length in GAPS_30FPS:
        xyz[start:start + length] = np.nan
    assert np.isnan(xyz[:, 0]).mean() == pytest.approx(0.10)
    result = tremor_spectrum(xyz, 30.0)
    assert result.n_segments == 3  # the two long gaps split, the three short ones are filled
    assert result.peak_freq_hz == pytest.approx(7.0, rel=0.02)
    assert result.peak_amplitude_mm == pytest.approx(0.1, rel=0.02)
    assert result.band_rms_mm == pytest.approx(0.1 / math.sqrt(2), rel=0.02)
    assert np.isnan(result.band_displacement_mm[~np.isfinite(xyz).all(1)]).all()
    assert np.isfinite(result.band_displacement_mm[np.isfinite(xyz).all(1)]).all()


def exposed_sinusoid(fps, exposure_s, *, freq_hz, amplitude_mm=0.1, seconds=10.0):
    """What a camera records of a sinusoid along x: each frame's mean position over its exposure."""
    t = np.arange(int(round(seconds * fps))) / fps
    within = np.linspace(-exposure_s / 2, exposure_s / 2, 201)
    xyz = np.zeros((len(t), 3))
    xyz[:, 0] = amplitude_mm * np.sin(2 * np.pi * freq_hz * (t[:, None] + within) + 0.3).mean(axis=1)
    return xyz


@pytest.mark.parametrize("freq_hz", [5.0, 9.0, 11.0])
def test_the_exposure_is_divided_out(freq_hz):
    fps, exposure_s = 30.0, 1 / 30.0
    xyz = exposed_sinusoid(fps, exposure_s, freq_hz=freq_hz)
    seen, corrected = (tremor_spectrum(xyz, fps, exposure_s=e) for e in (0.0, exposure_s))
    # A whole frame's exposure reads sinc(f / fps) of the motion: 11 Hz at 30 fps, 0.79.
    assert seen.peak_amplitude_mm == pytest.approx(0.1 * np.sinc(freq_hz / fps), rel=0.02)
    assert corrected.peak_amplitude_mm == pytest.approx(0.1, rel=0.02)
    assert corrected.band_rms_mm == pytest.approx(0.1 / math.sqrt(2), rel=0.02)
    assert corrected.exposure_s == exposure_s
    with pytest.raises(io.InputError, match="exposure 40 ms: expected 0 to one frame interval"):
        tremor_spectrum(xyz, fps, exposure_s=0.040)


def test_voluntary_motion_does_not_change_the_tremor_reading():
    t, xyz = sinusoid(30.0, axis=1)
    slow = 2.0 * np.sin(2 * np.pi * 0.3 * t) + 1.5 * t
    xyz[:, 0] += slow
    result = tremor_spectrum(xyz, 30.0)
    assert result.peak_freq_hz == pytest.approx(7.0, rel=0.02)
    assert result.peak_amplitude_mm == pytest.approx(0.1, rel=0.02)
    # The tremor-free path is the slow path, away from the filter's start-up at the ends.
    inner = slice(30, -30)
    assert np.abs(result.lowpass_xyz[inner, 0] - slow[inner]).max() < 0.02
    assert np.abs(result.lowpass_xyz[inner, 1]).max() < 0.005


@pytest.mark.parametrize("fps", [30.0, 100.0, 340.0])
def test_band_rms_of_a_sinusoid_in_and_out_of_the_band(fps):
    _, inside = sinusoid(fps, amplitude_mm=0.1)
    assert tremor_spectrum(inside, fps).band_rms_mm == pytest.approx(0.1 / math.sqrt(2), rel=0.02)
    _, outside = sinusoid(fps, freq_hz=1.0, amplitude_mm=2.0)
    assert tremor_spectrum(outside, fps).band_rms_mm < 0.01 * 2.0 / math.sqrt(2)


def test_a_tremor_near_the_band_edges_keeps_its_band_rms():
    """A Parkinsonian tremor at 4.5-5 Hz sits near the 4 Hz edge: the band-pass must not cut it (order 4 did: 0.81 at
    4.5 Hz, 0.95 at 5 Hz, 0.87 at 11.5 Hz); either edge itself halves a tone whatever the filter."""
    read = {}
    for freq in np.arange(4.5, 11.75, 0.5):
        _, xyz = sinusoid(30.0, freq_hz=freq)
        read[float(freq)] = tremor_spectrum(xyz, 30.0).band_rms_mm / (0.1 / np.sqrt(2))
    print(f"\nband RMS over the true one, by tone frequency: { {f: round(r, 3) for f, r in read.items()} }")
    assert all(abs(r - 1) <= 0.015 for f, r in read.items() if 5.0 <= f <= 11.0), read
    assert min(read.values()) >= 0.93, read


def test_noise_floor_is_what_noise_of_that_covariance_reads():
    """Per-frame covariance (depth noise growing, the axes turning, gaps) -> the band RMS noise alone shows."""
    fps, n = 30.0, 300
    rng = np.random.default_rng(4)
    sigma = np.column_stack([np.full(n, 0.002), np.full(n, 0.003), np.linspace(0.01, 0.03, n)])
    angle = np.linspace(0, np.pi / 3, n)
    turn = np.zeros((n, 3, 3))
    turn[:, 0, 0], turn[:, 0, 2], turn[:, 2, 0], turn[:, 2, 2], turn[:, 1, 1] = (
        np.cos(angle), -np.sin(angle), np.sin(angle), np.cos(angle), 1.0)
    covariance = np.einsum("nij,nj,nkj->nik", turn, sigma ** 2, turn)
    gaps = np.zeros(n, bool)
    for start, length in GAPS_30FPS:
        gaps[start:start + length] = True
    covariance[gaps] = np.nan
    _, tremor = sinusoid(fps, amplitude_mm=0.01, axis=2)
    tremor[gaps] = np.nan
    readings = []
    for _ in range(100):
        noise = np.einsum("nij,nj->ni", turn, sigma * rng.standard_normal((n, 3)))
        noise[gaps] = np.nan
        readings.append((tremor_spectrum(noise, fps).band_rms_mm, tremor_spectrum(tremor + noise, fps).band_rms_mm))
    noise_only, with_tremor = np.array(readings).T
    floor = noise_floor(covariance, fps)
    assert floor == pytest.approx(np.sqrt(np.mean(noise_only ** 2)), rel=0.1)
    # What it is for: the tremor's own band RMS is the measured one less the floor, in power.
    true = tremor_spectrum(tremor, fps).band_rms_mm
    assert np.sqrt(np.mean(with_tremor ** 2) - floor ** 2) == pytest.approx(true, rel=0.1)
    assert np.sqrt(np.mean(with_tremor ** 2)) > 1.5 * true
    # And per reading: a tremor half the floor is read within 0.0016 mm (median) instead of 0.0094.
    above = np.array([band_rms_above_floor(reading, floor) for reading in with_tremor])
    assert np.mean(above) == pytest.approx(true, rel=0.1)
    assert np.median(np.abs(above - true)) < np.median(np.abs(with_tremor - true)) / 3
    assert math.isnan(noise_floor(covariance[:15], fps))  # shorter than three periods of 4 Hz


def test_band_rms_above_floor_subtracts_in_power():
    assert band_rms_above_floor(0.05, 0.03) == pytest.approx(0.04)
    assert band_rms_above_floor(0.02, 0.03) == 0.0  # the floor above the reading: nothing resolved
    assert band_rms_above_floor(0.05, 0.0) == 0.05
    assert math.isnan(band_rms_above_floor(0.05, math.nan)) and math.isnan(band_rms_above_floor(math.nan, 0.01))


def test_band_limits_the_peak_search():
    t, xyz = sinusoid(30.0, amplitude_mm=0.1)
    xyz[:, 2] = 0.3 * np.sin(2 * np.pi * 13.0 * t)
    assert tremor_spectrum(xyz, 30.0, band_hz=(4, 12)).peak_freq_hz == pytest.approx(7.0, rel=0.02)
    wide = tremor_spectrum(xyz, 30.0, band_hz=(5, 15))  # the original's band: up to Nyquist
    assert wide.peak_freq_hz == pytest.approx(13.0, rel=0.02)
    assert wide.peak_amplitude_mm == pytest.approx(0.3, rel=0.02)


def test_a_line_just_below_the_band_reports_a_peak_inside_it():
    # A 3.9 Hz line's flank is the largest thing in a 4-9 Hz band; climbing it must not leave the band
    # (a 90-frame 20 fps session of the simulator read 3.92 Hz).
    t, xyz = sinusoid(20.0, freq_hz=3.9, amplitude_mm=0.1, seconds=4.5)
    xyz += np.random.default_rng(1).normal(scale=0.002, size=xyz.shape)
    result = tremor_spectrum(xyz, 20.0, band_hz=(4, 9))
    assert 4.0 <= result.peak_freq_hz <= 9.0
    assert result.peak_amplitude_mm == pytest.approx(np.interp(result.peak_freq_hz, result.freq_hz,
                                                               result.amplitude_sum_mm))


def test_band_problem_names_the_rate_the_limit_and_the_setting():
    assert band_problem(30.0, (4, 12), fps_source="left_video.avi: frame rate") == ""
    message = band_problem(20.0, (4, 12), fps_source="left_video.avi: frame rate")
    assert "left_video.avi: frame rate 20 fps" in message and "10 Hz" in message and "spectrum.band_hz" in message
    assert band_problem(30.0, (12, 4), fps_source="x") == "spectrum.band_hz 12-4 Hz: expected a band 0 < low < high"


def test_too_short_segments_are_insufficient_not_an_error():
    xyz = np.random.default_rng(0).normal(scale=0.1, size=(300, 3))
    xyz[np.arange(300) % 20 >= 10] = np.nan  # 10-sample stretches: 1.3 periods of 4 Hz
    result = tremor_spectrum(xyz, 30.0)
    assert result.insufficient and "periods" in result.reason
    assert math.isnan(result.peak_freq_hz) and math.isnan(result.peak_amplitude_mm)
    assert math.isnan(result.band_rms_mm)
    assert result.n_segments == 0 and result.n_samples == 150
    empty = tremor_spectrum(np.full((40, 3), np.nan), 30.0)
    assert empty.insufficient and math.isnan(empty.band_rms_mm)


@pytest.mark.parametrize("band", [(4.0, 16.0), (0.0, 10.0), (8.0, 4.0)])
def test_a_band_outside_the_sampling_rate_is_an_input_error(band):
    with pytest.raises(io.InputError, match="band_hz"):
        tremor_spectrum(np.zeros((300, 3)), 30.0, band_hz=band)


def test_kiel_real_tremor_peak_frequencies():
    if not KIEL.is_dir():
        pytest.skip(f"real tremor data not found at {KIEL}")
    with open(KIEL / "human_peaks_table.csv") as handle:
        authors = {row["id"]: float(row["mocap_raw_freq"]) for row in csv.DictReader(handle)}
    errors = {}
    for subject, expected in authors.items():
        with np.load(KIEL / "mocap" / f"{subject}.npz") as recording:
            xyz = recording["raw"][6:9].T  # marker 9 (middle-finger MCP) x, y, z
            fps = float(recording["srate"])
        result = tremor_spectrum(xyz, fps, band_hz=(3.0, 12.0))
        errors[subject] = abs(result.peak_freq_hz - expected)
    assert len(errors) == 20
    assert all(error <= 0.5 for error in errors.values()), errors
    assert errors["003"] <= 0.5  # slow voluntary motion near 3 Hz outweighs this subject's tremor


@pytest.mark.xfail(
    strict=True,
    reason="the authors' frequencies are on a time base ~3 % slower than the recordings' own clocks: "
    "for the 10 subjects whose OMC (340 Hz) and wrist-IMU (200 Hz) spectra peak on one line "
    "(002 005 006 007 011 012 013 016 017 018, |OMC - IMU| <= 0.034 Hz) the table lists both "
    "mocap_raw_freq and imu_raw_freq ~3 % lower (median ratio 1.034 OMC, 1.031 IMU over all 20); "
    "a shift common to two independent clocks is no windowing or peak-picking effect, and the "
    "script that wrote human_peaks_table.csv is not in JuliusWelzel/TremorComputerVision",
)
def test_kiel_within_0_2_hz_for_17_subjects():
    if not KIEL.is_dir():
        pytest.skip(f"real tremor data not found at {KIEL}")
    with open(KIEL / "human_peaks_table.csv") as handle:
        authors = {row["id"]: float(row["mocap_raw_freq"]) for row in csv.DictReader(handle)}
    close = 0
    for subject, expected in authors.items():
        with np.load(KIEL / "mocap" / f"{subject}.npz") as recording:
            result = tremor_spectrum(recording["raw"][6:9].T, float(recording["srate"]), band_hz=(3.0, 12.0))
        close += abs(result.peak_freq_hz - expected) <= 0.2
    assert close >= 17


def test_load_trajectory_csv_tsv_and_h5(tmp_path):
    csv_path = tmp_path / "mocap.csv"
    csv_path.write_text("time, X ,y,z,label\n0,1.0,2.0,3.0,a\n0.01,,2.5,3.5,b\n0.02,NaN,2.0,3.0,c\n0.03,1.5,2.0,3.0,d\n")
    table = load_trajectory(csv_path)
    assert table.fps is None and table.covariance is None and table.exposure_s == 0 and table.xyz.shape == (4, 3)
    assert np.isnan(table.xyz[1:3, 0]).all() and table.xyz[3].tolist() == [1.5, 2.0, 3.0]
    tsv_path = tmp_path / "mocap.tsv"
    tsv_path.write_text("x\ty\tz\n1\t2\t3\n4\t5\t6\n")
    assert load_trajectory(tsv_path).xyz.tolist() == [[1, 2, 3], [4, 5, 6]]
    h5_path = tmp_path / "trajectory.h5"
    xyz = np.arange(12.0).reshape(4, 3)
    io.write_h5(h5_path, {"xyz": xyz}, session="s", params={}, attrs={"fps": 30.0})
    plain = load_trajectory(h5_path)
    assert plain.fps == 30.0 and plain.xyz[-1].tolist() == [9, 10, 11]
    assert plain.covariance is None and plain.exposure_s == 0
    covariance = np.tile(np.eye(3), (4, 1, 1))
    io.write_h5(h5_path, {"xyz": xyz, "xyz_covariance": covariance}, session="s", params={},
                attrs={"fps": 30.0, "exposure_ms": 16.0})
    full = load_trajectory(h5_path)
    assert np.array_equal(full.covariance, covariance) and full.exposure_s == pytest.approx(0.016)
    io.write_h5(h5_path, {"xyz": xyz, "xyz_covariance": covariance[:, 0]}, session="s", params={}, attrs={"fps": 30.0})
    with pytest.raises(io.InputError, match=r"trajectory.h5: dataset 'xyz_covariance' has shape \(4, 3\), expected"):
        load_trajectory(h5_path)


def test_load_trajectory_names_what_is_wrong(tmp_path):
    missing = tmp_path / "missing_z.csv"
    missing.write_text("x,y,w\n1,2,3\n")
    with pytest.raises(io.InputError, match=r"missing column\(s\) z"):
        load_trajectory(missing)
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y,z\n1,2,3\n1,two,3\n")
    with pytest.raises(io.InputError, match="line 3, column y"):
        load_trajectory(bad)
    with pytest.raises(io.InputError, match="not found"):
        load_trajectory(tmp_path / "absent.csv")
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"\x00\xff not hdf5")
    with pytest.raises(io.InputError, match="HDF5"):
        load_trajectory(garbage)
    no_xyz = tmp_path / "no_xyz.h5"
    io.write_h5(no_xyz, {"xyz_raw": np.zeros((3, 3))}, session="s", params={})
    with pytest.raises(io.InputError, match="'xyz'"):
        load_trajectory(no_xyz)


def test_write_spectrum_follows_the_contract(tmp_path):
    _, xyz = sinusoid(30.0)
    result = tremor_spectrum(xyz, 30.0)
    path = write_spectrum(tmp_path / "spectrum.h5", result, session="S01", params={"band_hz": [4, 12]})
    datasets, attrs = io.read_h5(path)
    assert datasets["amplitude_mm"].shape == (len(datasets["freq_hz"]), 3)
    assert datasets["amplitude_sum_mm"].shape == datasets["freq_hz"].shape
    assert attrs["band_hz"].tolist() == [4.0, 12.0]
    assert attrs["peak_freq_hz"] == pytest.approx(7.0, rel=0.02)
    assert attrs["band_rms_mm"] == pytest.approx(result.band_rms_mm)
    assert attrs["session"] == "S01" and attrs["n_segments"] == 1 and not attrs["insufficient"]
    assert attrs["n_samples"] == 300 and attrs["reason"] == "" and attrs["exposure_ms"] == 0
    with h5py.File(path) as h5:
        assert h5.attrs["params"]
