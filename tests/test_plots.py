"""Every figure function writes a readable PNG from small synthetic inputs and refuses bad shapes."""
import cv2
import numpy as np
import pytest

from tremor import io, plots, report, study
from tremor.calibration import StereoRig

FPS = 30.0
N = 90


def _png(path):
    assert path.exists() and path.stat().st_size > 5000
    image = cv2.imread(str(path))
    assert image is not None and image.shape[0] > 200 and image.std() > 5
    return image


@pytest.fixture
def paths():
    rng = np.random.default_rng(0)
    t = np.arange(N) / FPS
    lowpass = np.column_stack([2 * t, np.sin(t), 50 + 0 * t])
    tremor = 0.05 * np.column_stack([np.sin(2 * np.pi * 8 * t), np.cos(2 * np.pi * 8 * t), 0 * t])
    xyz = lowpass + tremor + rng.normal(0, 0.005, (N, 3))
    drift = np.column_stack([0.3 * t, 0 * t, 0 * t])
    return {"t": t, "xyz": xyz, "xyz_raw": xyz + drift, "lowpass": lowpass, "drift": drift}


def test_trajectory_and_tremor_free(tmp_path, paths):
    _png(plots.trajectory_figure(tmp_path / "a.png", paths["xyz_raw"], paths["xyz"], FPS, truth_xyz=paths["lowpass"],
                                 title="S01"))
    _png(plots.tremor_free_figure(tmp_path / "b.png", paths["xyz"], paths["lowpass"], FPS, cutoff_hz=2.0,
                                  truth_xyz=paths["lowpass"]))
    with pytest.raises(ValueError, match=r"xyz: expected shape \(n, 3\), got \(90, 2\)"):
        plots.trajectory_figure(tmp_path / "c.png", paths["xyz_raw"], paths["xyz"][:, :2], FPS)
    with pytest.raises(ValueError, match="same number of frames"):
        plots.tremor_free_figure(tmp_path / "d.png", paths["xyz"], paths["lowpass"][:-1], FPS)
    assert not (tmp_path / "c.png").exists()


def test_the_truth_is_drawn_at_the_measurement_s_mean_offset(paths):
    truth = paths["xyz"] - [1.2, -0.4, 0.05] + 0.01 * paths["t"][:, None]
    measured = paths["xyz"].copy()
    measured[10:20] = np.nan
    shifted, label = plots.truth_at_mean_offset(measured, truth)
    tracked = np.isfinite(measured).all(axis=1)
    np.testing.assert_allclose((measured - shifted)[tracked].mean(axis=0), 0, atol=1e-12)
    offset = np.array([1.2, -0.4, 0.05]) - 0.01 * paths["t"][tracked].mean()
    np.testing.assert_allclose(shifted - truth, np.broadcast_to(offset, truth.shape), atol=1e-12)
    assert label == "truth + mean offset ({:+.2f}, {:+.2f}, {:+.2f}) mm".format(*offset)
    unmoved, plain = plots.truth_at_mean_offset(np.full_like(truth, np.nan), truth)
    assert unmoved is truth and plain == "truth"


def _camera_motion(n):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = -0.01 * np.arange(n)  # frame i's camera moved +x: T_to_first shifts back
    return T


def test_background_compensation(tmp_path):
    rng = np.random.default_rng(1)
    markers = rng.uniform(-5, 5, (6, 3)) + [0, 0, 50]
    background = markers[None] + 0.01 * np.arange(N)[:, None, None] * [1, 0, 0]
    background[5, 2] = np.nan
    _png(plots.background_compensation_figure(tmp_path / "bg.png", background, _camera_motion(N), FPS))
    with pytest.raises(ValueError, match=r"T_to_first: expected shape \(n, 4, 4\)"):
        plots.background_compensation_figure(tmp_path / "x.png", background, np.eye(4), FPS)


def test_marker_distances(tmp_path):
    # A U-shaped chain like the lab's holder: 4 mm along the short sides, 5.5 mm along the long one.
    grid = np.array([[0, 8, 50], [0, 4, 50], [0, 0, 50], [5.5, 0, 50], [11, 0, 50], [11, 4, 50], [11, 8, 50.0]])
    pairs = plots.adjacent_pairs(grid)
    assert pairs == [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 6)]
    with_gap = grid.copy()
    with_gap[0] = np.nan
    assert all(0 not in pair for pair in plots.adjacent_pairs(with_gap))
    background = np.repeat(grid[None], 3, axis=0)
    background[0, 1] = np.nan
    assert plots.most_complete_frame(background) == 1
    _png(plots.marker_distances_figure(tmp_path / "d.png", grid + 0.01, true_markers=grid[::-1], title="frame 0"))
    with pytest.raises(ValueError, match="fewer than two finite markers"):
        plots.marker_distances_figure(tmp_path / "e.png", np.full((4, 3), np.nan))
    with pytest.raises(ValueError, match="markers: expected shape"):
        plots.marker_distances_figure(tmp_path / "e.png", grid[:, :2])


def _spectrum(peak_hz=8.0, amplitude=0.05):
    freq = np.linspace(0, FPS / 2, 46)
    per_axis = np.column_stack([amplitude * np.exp(-((freq - peak_hz) ** 2)), 0.01 / (1 + freq), 0.005 + 0 * freq])
    return freq, per_axis, per_axis.sum(axis=1)


def test_spectrum(tmp_path):
    freq, per_axis, total = _spectrum()
    peak = int(np.argmax(np.where((freq >= 4) & (freq <= 12), total, -1)))
    _png(plots.spectrum_figure(tmp_path / "s.png", freq, per_axis, total, (4.0, 12.0), peak_freq_hz=freq[peak],
                               peak_amplitude_mm=total[peak], truth_amplitude_sum_mm=total[::2], truth_freq_hz=freq[::2],
                               true_tremor_freq_hz=8.0))
    _png(plots.spectrum_figure(tmp_path / "n.png", freq, per_axis, total, (4.0, 12.0)))
    with pytest.raises(ValueError, match=r"amplitude_mm: expected shape \(46, 3\)"):
        plots.spectrum_figure(tmp_path / "x.png", freq, per_axis[:-1], total, (4.0, 12.0))
    with pytest.raises(ValueError, match="truth_amplitude_sum_mm"):
        plots.spectrum_figure(tmp_path / "x.png", freq, per_axis, total, (4.0, 12.0), truth_amplitude_sum_mm=total[:5])


def test_spectrum_of_an_insufficient_session(tmp_path):
    # A session too short for the band has an all-NaN spectrum (spectrum.tremor_spectrum's insufficient result).
    freq = np.linspace(0, FPS / 2, 11)
    empty = np.full((11, 3), np.nan)
    _png(plots.spectrum_figure(tmp_path / "s.png", freq, empty, empty[:, 0], (4.0, 12.0),
                               truth_amplitude_sum_mm=empty[:, 0], true_tremor_freq_hz=9.5))
    _png(plots.spectrum_figure(tmp_path / "n.png", freq, empty, empty[:, 0], (4.0, 12.0),
                               note="the longest stretch has 20 samples"))


def _rows():
    values = {("S01", "manual"): 0.05, ("S01", "robot"): 0.01, ("S02", "manual"): 0.04, ("S02", "robot"): 0.02,
              ("S03", "manual"): 0.06}
    rows = []
    for (subject, condition), value in values.items():
        rows.append({"session": f"{subject}_{condition}", "condition": condition, "subject": subject,
                     "band_rms_mm": value, "band_rms_above_floor_mm": 0.9 * value, "peak_amplitude_mm": 2 * value, "peak_freq_hz": 8.0 if condition == "manual" else 6.0,
                     "insufficient": False, "true_band_rms_mm": value * 1.1, "true_tremor_freq_hz": 8.0})
    return rows


def test_study_figures(tmp_path):
    rows = _rows()
    comparisons = {m: study.compare_conditions(rows, m) for m in study.MEASURES}
    spectra = []
    for row in rows:
        freq, _, total = _spectrum(row["peak_freq_hz"], row["band_rms_mm"])
        spectra.append({"session": row["session"], "condition": row["condition"], "freq_hz": freq, "amplitude_sum_mm": total})
    _png(plots.study_spectra_figure(tmp_path / "spectra.png", spectra, (4.0, 12.0)))
    _png(plots.study_measures_figure(tmp_path / "measures.png", rows, comparisons, measures=study.MEASURES,
                                    title="study"))
    line = plots._comparison_line(comparisons["band_rms_mm"])
    assert line.startswith("Wilcoxon") and f"p = {comparisons['band_rms_mm']['p_value']:.3g}" in line
    assert "manual 3, robot 2" in line
    with pytest.raises(ValueError, match="no session"):
        plots.study_spectra_figure(tmp_path / "x.png", [], (4.0, 12.0))
    with pytest.raises(ValueError, match="no session has the measure"):
        plots.study_measures_figure(tmp_path / "x.png", rows, comparisons, measures=("tremor_index",))
    spectra[0]["amplitude_sum_mm"] = spectra[0]["amplitude_sum_mm"][:3]
    with pytest.raises(ValueError, match="S01_manual: amplitude_sum_mm"):
        plots.study_spectra_figure(tmp_path / "x.png", spectra, (4.0, 12.0))


def test_report_tables(tmp_path):
    rows = _rows()
    comparisons = {m: study.compare_conditions(rows, m) for m in study.MEASURES}
    page = report.summary_page(rows, comparisons)
    assert page.count("<tr>") == len(rows) + 1 + len(comparisons) + 1
    assert "Wilcoxon" in page and comparisons["band_rms_mm"]["conclusion"].split(" (")[0] in page
    truth = report.truth_rows(rows)
    band = [r for r in truth if r["session"] == "S01_manual" and r["measure"] == "band_rms_mm"][0]
    assert band["measured"] == 0.05 and band["true"] == pytest.approx(0.055) and band["true from"] == "true_band_rms_mm"
    assert band["error"] == pytest.approx(0.05 - 0.055)
    assert band["relative error"] == pytest.approx(-0.005 / 0.055)
    assert "No simulated session" in report.truth_page([{"session": "a", "band_rms_mm": 0.1}])
    assert report.write_page(tmp_path / "t.html", page).read_text() == page


def test_qa_video(tmp_path):
    width, height, n = 160, 120, 6
    video = tmp_path / "left.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (width, height))
    for _ in range(n):
        writer.write(np.full((height, width, 3), 90, np.uint8))
    writer.release()
    rig = StereoRig(np.array([[200.0, 0, 80], [0, 200, 60], [0, 0, 1]]), np.zeros(5),
                    np.array([[200.0, 0, 80], [0, 200, 60], [0, 0, 1]]), np.zeros(5), np.eye(3),
                    np.array([-10.0, 0, 0]), (width, height))
    xyz = np.array([[0.0, 0, 100]] * n)
    xyz[2] = np.nan
    instrument_px = plots.project_path(rig, xyz)
    assert np.allclose(instrument_px[0], [80, 60]) and np.isnan(instrument_px[2]).all()
    blobs = {"frame": np.array([0, 1, 1, 4]), "xy": np.array([[20.0, 20], [30, 30], [40, 40], [50, 50]])}
    out = plots.qa_video(tmp_path / "qa.avi", video, tool_blobs=blobs, background_blobs=blobs,
                         background_px=np.full((n, 3, 2), 100.0), instrument_px=instrument_px)
    info = io.video_info(out)
    assert info["n_frames"] == n and (info["width"], info["height"]) == (width, height)
    frames = [frame for _, frame in io.iter_video(out)]
    # the instrument's dot (magenta) is drawn in frame 0 at the image centre, absent in frame 2
    assert frames[0][60, 80, 0] > 180 and frames[0][60, 80, 1] < 100
    assert frames[2][60, 80, 1] > 60
    with pytest.raises(ValueError, match="must be sorted"):
        plots.qa_video(tmp_path / "x.avi", video, tool_blobs={"frame": np.array([3, 1]), "xy": np.zeros((2, 2))},
                       background_blobs=blobs, background_px=np.full((n, 3, 2), 100.0), instrument_px=instrument_px)
