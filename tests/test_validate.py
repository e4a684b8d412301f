"""Session-folder validation against CONTRACT section 1: each broken piece is named."""
from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import render_board, render_frame
from tremor import io
from tremor.validate import SESSION_SCHEMA_PATH, format_problems, load_session, validate_session

LAB_SESSION = Path(__file__).resolve().parents[2] / "shared" / "data" / "lab_suturing_robot_05-04-17"


def only_problem(session_dir: Path, **kwargs) -> str:
    problems = validate_session(session_dir, **kwargs)
    assert len(problems) == 1, problems
    return problems[0]


def test_valid_fixture_has_no_problem(tmp_path, make_session):
    session_dir = make_session(tmp_path)
    assert validate_session(session_dir) == []
    metadata = load_session(session_dir)
    assert metadata["checkerboard"] == {"inner_corners": [4, 3], "square_mm": 2.0}
    assert metadata["background"]["marker_count"] == 3


def test_schema_is_package_data():
    assert SESSION_SCHEMA_PATH.is_file()
    assert SESSION_SCHEMA_PATH.name == "session.schema.yaml"


def test_missing_folder(tmp_path):
    assert "not found" in only_problem(tmp_path / "nowhere")


# session.yaml


def test_session_yaml_missing(tmp_path, make_session):
    session_dir = make_session(tmp_path)
    (session_dir / "session.yaml").unlink()
    problem = only_problem(session_dir)
    assert problem.startswith("session.yaml") and "not found" in problem


def test_bad_yaml_names_the_line(tmp_path, make_session):
    session_dir = make_session(tmp_path, metadata="condition: manual\ncheckerboard: {inner_corners: [9, 6]\nbackground: 3\n")
    problem = only_problem(session_dir)
    assert "session.yaml" in problem and "line 3" in problem and "YAML" in problem


def test_unknown_key(tmp_path, make_session):
    session_dir = make_session(tmp_path, metadata={"checkerboard": {"squares_mm": 2.0}})
    problem = only_problem(session_dir)
    assert "unknown key 'checkerboard.squares_mm'" in problem and "square_mm" in problem


def test_missing_required_key(tmp_path, make_session):
    session_dir = make_session(tmp_path, metadata={"condition": None})
    problem = only_problem(session_dir)
    assert "session.yaml" in problem and "missing required key 'condition'" in problem


@pytest.mark.parametrize(
    ("changes", "key", "expected"),
    [
        ({"checkerboard": {"inner_corners": [9]}}, "checkerboard.inner_corners", "two integers >= 3"),
        ({"checkerboard": {"inner_corners": [9, 1]}}, "checkerboard.inner_corners", "two integers >= 3"),
        ({"checkerboard": {"inner_corners": [2, 6]}}, "checkerboard.inner_corners", "two integers >= 3"),
        ({"checkerboard": {"inner_corners": [9.0, 6]}}, "checkerboard.inner_corners", "two integers >= 3"),
        ({"checkerboard": {"inner_corners": [9, 6, 4]}}, "checkerboard.inner_corners", "two integers >= 3"),
        ({"checkerboard": {"square_mm": 0}}, "checkerboard.square_mm", "a number > 0"),
        ({"checkerboard": {"square_mm": "2 mm"}}, "checkerboard.square_mm", "a number > 0"),
        ({"background": {"marker_count": 2}}, "background.marker_count", "an integer >= 3"),
        ({"background": {"marker_count": 15.5}}, "background.marker_count", "an integer >= 3"),
        ({"tool": {"marker_count": True}}, "tool.marker_count", "an integer >= 2"),
        ({"condition": ""}, "condition", "a non-empty string"),
        ({"condition": ["manual"]}, "condition", "a non-empty string"),
        ({"fps": 0}, "fps", "a number > 0"),
        ({"fps": -30}, "fps", "a number > 0"),
        ({"exposure_ms": -1}, "exposure_ms", "a number >= 0, the cameras' exposure time in milliseconds"),
    ],
)
def test_wrong_type(tmp_path, make_session, changes, key, expected):
    problem = only_problem(make_session(tmp_path, metadata=changes))
    assert problem.startswith("session.yaml") and f"'{key}'" in problem and expected in problem


def test_an_exposure_longer_than_a_frame_interval(tmp_path, make_session):
    assert validate_session(make_session(tmp_path / "a", metadata={"fps": 25, "exposure_ms": 40})) == []
    problem = only_problem(make_session(tmp_path / "b", metadata={"fps": 25, "exposure_ms": 41}))
    assert problem == ("session.yaml: key 'exposure_ms' is 41 ms, longer than a frame interval (40 ms at 25 fps; "
                       "expected the cameras' exposure time)")


def test_session_yaml_not_text(tmp_path, make_session):
    session_dir = make_session(tmp_path)
    (session_dir / "session.yaml").write_bytes(b"condition: manual\nsubject: M\xfcller\n")
    problem = only_problem(session_dir)
    assert problem == "session.yaml: not UTF-8 text (byte 28 is not a character; expected a YAML file saved as UTF-8)"


def test_session_yaml_not_a_mapping(tmp_path, make_session):
    problem = only_problem(make_session(tmp_path, metadata="- manual\n- robot\n"))
    assert "session.yaml" in problem and "mapping" in problem


def test_defaults_merge_under_the_session(tmp_path, make_session):
    session_dir = make_session(tmp_path, metadata={"checkerboard": {"inner_corners": None}, "subject": None})
    defaults = {"checkerboard": {"inner_corners": [9, 6], "square_mm": 1.0}, "subject": "S07", "fps": 25}
    assert validate_session(session_dir) != []
    assert validate_session(session_dir, defaults=defaults) == []
    metadata = load_session(session_dir, defaults=defaults)
    assert metadata["checkerboard"] == {"inner_corners": [9, 6], "square_mm": 2.0}
    assert (metadata["subject"], metadata["fps"], metadata["condition"]) == ("S07", 25, "manual")


def test_bad_default_is_attributed_to_the_config(tmp_path, make_session):
    session_dir = make_session(tmp_path, metadata={"fps": None})
    problem = only_problem(session_dir, defaults={"fps": "thirty"})
    assert problem.startswith("config session_defaults") and "'fps'" in problem


def test_load_session_lists_every_problem(tmp_path, make_session):
    session_dir = make_session(tmp_path, metadata={"fps": 0, "background": {"marker_count": 1}, "colour": "blue"})
    with pytest.raises(io.InputError) as caught:
        load_session(session_dir)
    message = str(caught.value)
    assert str(session_dir) in message and "3 problems" in message
    for key in ("'fps'", "'background.marker_count'", "'colour'"):
        assert key in message


# Videos


def test_video_missing(tmp_path, make_session):
    session_dir = make_session(tmp_path)
    (session_dir / "right_video.avi").unlink()
    problem = only_problem(session_dir)
    assert problem.startswith("right_video.avi") and "not found" in problem


def test_video_cannot_be_opened(tmp_path, make_session):
    session_dir = make_session(tmp_path)
    (session_dir / "left_video.avi").write_bytes(b"not a video at all" * 50)
    problem = only_problem(session_dir)
    assert problem.startswith("left_video.avi") and "cannot open" in problem


def test_video_without_frames(tmp_path, make_session):
    session_dir = make_session(tmp_path, right_video={"n_frames": 0})
    problem = only_problem(session_dir)
    assert problem.startswith("right_video.avi") and "no frames" in problem


def test_first_frame_does_not_decode(tmp_path, make_session):
    session_dir = make_session(tmp_path)
    path = session_dir / "left_video.avi"
    data = bytearray(path.read_bytes())
    start = data.index(b"\xff\xd8\xff")
    end = data.index(b"\xff\xd9", start) + 2
    data[start:end] = bytes(end - start)  # wipe the first frame's JPEG, container intact
    path.write_bytes(bytes(data))
    assert io.video_info(path)["n_frames"] == 5
    problem = only_problem(session_dir)
    assert problem.startswith("left_video.avi") and "first frame does not decode" in problem


@pytest.mark.parametrize(
    ("right", "expected"),
    [({"n_frames": 4}, "frame count 4"), ({"fps": 25.0}, "frame rate 25 fps"), ({"size": (64, 40)}, "frame size 64x40")],
)
def test_videos_differ(tmp_path, make_session, right, expected):
    problems = validate_session(make_session(tmp_path, right_video=right, annotated={"Background": 1, "Tool": 1}))
    video = [p for p in problems if p.startswith("right_video.avi")]
    assert len(video) == 1 and expected in video[0] and "left_video.avi" in video[0], problems


# Calibration


def test_calibration_missing(tmp_path, make_session):
    session_dir = make_session(tmp_path)
    shutil.rmtree(session_dir / "Calibration")
    problem = only_problem(session_dir)
    assert problem.startswith("Calibration") and "Left_Imgs" in problem and "Left_Ims" in problem


def test_calibration_side_missing(tmp_path, make_session):
    session_dir = make_session(tmp_path)
    shutil.rmtree(session_dir / "Calibration" / "Right_Imgs")
    problem = only_problem(session_dir)
    assert problem.startswith("Calibration/Right_Imgs") and "missing" in problem


def test_older_calibration_names_accepted(tmp_path, make_session):
    assert validate_session(make_session(tmp_path, calibration_names=("Left_Ims", "Right_Ims"))) == []


def test_calibration_image_without_partner(tmp_path, make_session):
    session_dir = make_session(tmp_path, n_pairs=4)
    (session_dir / "Calibration" / "Right_Imgs" / "2.png").unlink()
    problem = only_problem(session_dir)
    assert problem.startswith("Calibration/Left_Imgs") and "2.png" in problem and "Right_Imgs" in problem
    assert "1.png" not in problem


def test_calibration_views_of_another_size_than_the_video(tmp_path, make_session):
    # Views at 2x the video's size used to pass, then stop the points3d job blaming background.marker_count.
    session_dir = make_session(tmp_path)
    for path in (session_dir / "Calibration").glob("*/*.png"):
        cv2.imwrite(str(path), render_board((128, 96), square_px=16))
    problems = validate_session(session_dir)
    assert [p.split(":")[0] for p in problems] == ["Calibration/Left_Imgs/1.png", "Calibration/Right_Imgs/1.png"]
    assert "image size 128x96 differs from the videos' 64x48" in problems[0]


def test_fewer_than_three_pairs(tmp_path, make_session):
    problem = only_problem(make_session(tmp_path, n_pairs=2))
    assert "2 readable left/right calibration pairs" in problem and "at least 3" in problem


def test_unreadable_calibration_image(tmp_path, make_session):
    session_dir = make_session(tmp_path, n_pairs=4)
    (session_dir / "Calibration" / "Left_Imgs" / "3.png").write_bytes(b"garbage")
    problem = only_problem(session_dir)
    assert problem.startswith("Calibration/Left_Imgs/3.png") and "cannot read" in problem


def test_numbered_names_leading_zeros_and_any_case(tmp_path, make_session):
    session_dir = make_session(tmp_path, image_ext=".jpg")
    for folder in ("Calibration/Left_Imgs", "Calibration/Right_Imgs", "Color_Markers/Tool/images"):
        for path in (session_dir / folder).iterdir():
            path.rename(path.with_name(f"{int(path.stem):04d}.JPG"))
    assert validate_session(session_dir) == []


def test_badly_named_images_are_explained(tmp_path, make_session):
    session_dir = make_session(tmp_path)
    for path in (session_dir / "Calibration" / "Right_Imgs").iterdir():
        path.rename(path.with_name(f"right_{path.name}"))
    problems = validate_session(session_dir)
    assert any(p.startswith("Calibration/Right_Imgs") and "<n>.<ext>" in p and "right_1.png" in p for p in problems)


# Colour markers

KINDS = ["Background", "Tool"]


@pytest.mark.parametrize("kind", KINDS)
def test_image_without_mask(tmp_path, make_session, kind):
    session_dir = make_session(tmp_path, annotated={"Background": 2, "Tool": 2})
    (session_dir / "Color_Markers" / kind / "binary_masks" / "1.png").unlink()
    problem = only_problem(session_dir)
    assert problem.startswith(f"Color_Markers/{kind}/images") and "1.png" in problem and "without a mask" in problem


@pytest.mark.parametrize("kind", KINDS)
def test_mask_without_image(tmp_path, make_session, kind):
    session_dir = make_session(tmp_path, annotated={"Background": 2, "Tool": 2})
    (session_dir / "Color_Markers" / kind / "images" / "0.png").unlink()
    problem = only_problem(session_dir)
    assert problem.startswith(f"Color_Markers/{kind}/binary_masks") and "0.png" in problem
    assert "without an image" in problem


@pytest.mark.parametrize("kind", KINDS)
def test_mask_of_another_size(tmp_path, make_session, kind):
    session_dir = make_session(tmp_path)
    cv2.imwrite(str(session_dir / "Color_Markers" / kind / "binary_masks" / "0.png"), np.full((24, 32), 255, np.uint8))
    problem = only_problem(session_dir)
    assert problem.startswith(f"Color_Markers/{kind}/binary_masks/0.png") and "32x24" in problem
    assert "64x48" in problem


@pytest.mark.parametrize("kind", KINDS)
def test_image_of_another_size_than_the_video(tmp_path, make_session, kind):
    session_dir = make_session(tmp_path)
    folder = session_dir / "Color_Markers" / kind
    cv2.imwrite(str(folder / "images" / "0.png"), render_frame((80, 60)))
    cv2.imwrite(str(folder / "binary_masks" / "0.png"), np.full((60, 80), 255, np.uint8))
    problem = only_problem(session_dir)
    assert problem.startswith(f"Color_Markers/{kind}/images/0.png") and "80x60" in problem
    assert "videos' 64x48" in problem


@pytest.mark.parametrize("kind", KINDS)
def test_empty_mask(tmp_path, make_session, kind):
    session_dir = make_session(tmp_path)
    # 127 is still background: a marker pixel is > 127.
    cv2.imwrite(str(session_dir / "Color_Markers" / kind / "binary_masks" / "0.png"), np.full((48, 64), 127, np.uint8))
    problem = only_problem(session_dir)
    assert problem.startswith(f"Color_Markers/{kind}/binary_masks/0.png") and "empty mask" in problem


def test_three_channel_mask_accepted(tmp_path, make_session):
    session_dir = make_session(tmp_path)
    mask = np.zeros((48, 64, 3), np.uint8)
    mask[10:14, 20:24] = 200
    cv2.imwrite(str(session_dir / "Color_Markers" / "Tool" / "binary_masks" / "0.png"), mask)
    assert validate_session(session_dir) == []


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("sub", ["images", "binary_masks"])
def test_unreadable_image_or_mask(tmp_path, make_session, kind, sub):
    session_dir = make_session(tmp_path)
    (session_dir / "Color_Markers" / kind / sub / "0.png").write_bytes(b"\x89PNG broken")
    problem = only_problem(session_dir)
    assert problem.startswith(f"Color_Markers/{kind}/{sub}/0.png") and "cannot read" in problem


@pytest.mark.parametrize("kind", KINDS)
def test_no_annotated_image(tmp_path, make_session, kind):
    session_dir = make_session(tmp_path, annotated={"Background": 1, "Tool": 1})
    for sub in ("images", "binary_masks"):
        (session_dir / "Color_Markers" / kind / sub / "0.png").unlink()
    problem = only_problem(session_dir)
    assert problem.startswith(f"Color_Markers/{kind}") and "no annotated image" in problem


@pytest.mark.parametrize("kind", KINDS)
def test_marker_folder_missing(tmp_path, make_session, kind):
    session_dir = make_session(tmp_path, annotated={other: 1 for other in KINDS if other != kind},
                               templates=() if kind == "Background" else ("template.png",))
    problem = only_problem(session_dir)
    assert problem.startswith(f"Color_Markers/{kind}") and "missing" in problem


# Templates


@pytest.mark.parametrize("templates", [(), ("template.png",), ("template_left.png", "template_right.png")])
def test_templates_accepted(tmp_path, make_session, templates):
    assert validate_session(make_session(tmp_path, templates=templates)) == []


@pytest.mark.parametrize(("present", "absent"), [("template_left.png", "template_right.png"),
                                                  ("template_right.png", "template_left.png")])
def test_template_without_its_partner(tmp_path, make_session, present, absent):
    problem = only_problem(make_session(tmp_path, templates=(present,)))
    assert problem.startswith(f"Color_Markers/Background/{present}") and absent in problem


def test_unreadable_template(tmp_path, make_session):
    session_dir = make_session(tmp_path)
    (session_dir / "Color_Markers" / "Background" / "template.png").write_bytes(b"not a png")
    problem = only_problem(session_dir)
    assert problem.startswith("Color_Markers/Background/template.png") and "cannot read" in problem


# Reporting


def test_every_problem_is_listed_together(tmp_path, make_session):
    session_dir = make_session(tmp_path, metadata={"fps": 0}, right_video={"n_frames": 4}, n_pairs=2)
    (session_dir / "Color_Markers" / "Tool" / "binary_masks" / "1.png").unlink()
    problems = validate_session(session_dir)
    assert len(problems) == 4, problems
    message = format_problems(session_dir, problems)
    assert message.splitlines()[0] == f"{session_dir}: 4 problems (see CONTRACT section 1)"
    assert [line[4:] for line in message.splitlines()[1:]] == problems
    assert "valid" in format_problems(session_dir, [])


def test_lab_folder_lists_exactly_its_missing_pieces():
    if not LAB_SESSION.is_dir():
        pytest.skip(f"the lab's real session folder is absent: {LAB_SESSION}")
    problems = validate_session(LAB_SESSION)
    assert len(problems) == 3, problems
    assert problems[0].startswith("session.yaml") and "not found" in problems[0]
    assert problems[1].startswith("left_video.avi") and "not found" in problems[1]
    assert problems[2].startswith("right_video.avi") and "not found" in problems[2]
