"""Shared test fixtures.

``make_session`` writes a tiny session folder that satisfies CONTRACT section 1
(in well under a second), so that a test can break one piece of it and check
what happens::

    def test_something(tmp_path, make_session):
        session_dir = make_session(tmp_path)                          # valid
        session_dir = make_session(tmp_path, metadata={"fps": 0})     # one key changed
        session_dir = make_session(tmp_path, right_video={"n_frames": 4})

The folder holds, at ``size`` (64x48 px by default):

- ``left_video.avi``, ``right_video.avi``: MJPG, ``n_frames`` frames at ``fps``;
  grey background, three still blue discs (background markers) and three
  green discs drifting right (tool markers), identical in both videos;
- ``Calibration/Left_Imgs``, ``Right_Imgs``: ``n_pairs`` pairs ``1..n`` of a
  drawn checkerboard of ``BOARD_INNER_CORNERS`` inner corners, shifted per
  pair; ``cv2.findChessboardCorners`` finds the board in every view, but the
  identical left and right views are no stereo rig to calibrate;
- ``Color_Markers/<kind>/images`` and ``binary_masks``: ``annotated[kind]``
  video frames with the masks of that kind's discs (255 inside, 0 outside);
- ``Color_Markers/Background/template.png``: a crop of frame 0 (see ``templates``);
- ``session.yaml``: :data:`SESSION_METADATA`, changed by ``metadata``.

Use ``build_session`` directly where a fixture cannot be requested.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np
import pytest
import yaml

BOARD_INNER_CORNERS = (4, 3)
SESSION_METADATA = {
    "condition": "manual",
    "subject": "S01",
    "checkerboard": {"inner_corners": list(BOARD_INNER_CORNERS), "square_mm": 2.0},
    "background": {"marker_count": 3},
    "tool": {"marker_count": 3},
}
BLUE, GREEN, GREY = (200, 60, 30), (40, 190, 40), (90, 90, 90)


def _changed(base: Mapping[str, Any], changes: Mapping[str, Any]) -> dict:
    out = dict(base)
    for key, value in changes.items():
        if value is None:
            out.pop(key, None)
        elif isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _changed(out[key], value)
        else:
            out[key] = value
    return out


def _disc_centres(kind: str, size: tuple[int, int], frame: int) -> list[tuple[int, int]]:
    width, height = size
    if kind == "Background":
        return [(width // 6, height // 5), (width // 2, height // 6), (5 * width // 6, height // 5)]
    return [(width // 4 + frame + 6 * i, 2 * height // 3 + (i % 2) * 4) for i in range(3)]


def render_frame(size: tuple[int, int] = (64, 48), frame: int = 0) -> np.ndarray:
    """The fixture's video frame ``frame``: (height, width, 3) BGR uint8."""
    image = np.full((size[1], size[0], 3), GREY, np.uint8)
    for kind, colour in (("Background", BLUE), ("Tool", GREEN)):
        for centre in _disc_centres(kind, size, frame):
            cv2.circle(image, centre, 3, colour, -1)
    return image


def render_mask(kind: str, size: tuple[int, int] = (64, 48), frame: int = 0) -> np.ndarray:
    """The annotation of one marker kind on :func:`render_frame`: (height, width) uint8, 255 on markers."""
    mask = np.zeros((size[1], size[0]), np.uint8)
    for centre in _disc_centres(kind, size, frame):
        cv2.circle(mask, centre, 3, 255, -1)
    return mask


def render_board(size: tuple[int, int] = (64, 48), shift: int = 0, square_px: int = 8) -> np.ndarray:
    """A checkerboard of :data:`BOARD_INNER_CORNERS` inner corners: (height, width, 3) BGR uint8."""
    image = np.full((size[1], size[0], 3), 255, np.uint8)
    cols, rows = BOARD_INNER_CORNERS[0] + 1, BOARD_INNER_CORNERS[1] + 1
    x0 = (size[0] - cols * square_px) // 2 + shift
    y0 = (size[1] - rows * square_px) // 2
    for r in range(rows):
        for c in range(cols):
            if (r + c) % 2 == 0:
                top_left = (x0 + c * square_px, y0 + r * square_px)
                bottom_right = (top_left[0] + square_px - 1, top_left[1] + square_px - 1)
                cv2.rectangle(image, top_left, bottom_right, (0, 0, 0), -1)
    return image


def write_video(path: Path, *, size: tuple[int, int] = (64, 48), n_frames: int = 5, fps: float = 30.0) -> Path:
    """Write an MJPG AVI of :func:`render_frame` frames."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert writer.isOpened(), f"OpenCV cannot write MJPG to {path}"
    for frame in range(n_frames):
        writer.write(render_frame(size, frame))
    writer.release()
    return path


def build_session(
    tmp_path: Path,
    *,
    name: str = "S01_manual",
    metadata: Mapping[str, Any] | str | None = None,
    size: tuple[int, int] = (64, 48),
    n_frames: int = 5,
    fps: float = 30.0,
    right_video: Mapping[str, Any] | None = None,
    calibration_names: tuple[str, str] = ("Left_Imgs", "Right_Imgs"),
    n_pairs: int = 3,
    annotated: Mapping[str, int] | None = None,
    templates: tuple[str, ...] = ("template.png",),
    image_ext: str = ".png",
) -> Path:
    """Write a valid session folder ``tmp_path / name`` and return its path.

    Parameters
    ----------
    metadata : mapping or str, optional
        Changes deep-merged into :data:`SESSION_METADATA` (a value of None
        removes that key), or the whole text of ``session.yaml``.
    size : (int, int)
        Width, height of the videos and colour-marker images, px.
    n_frames, fps : int, float
        Frames and frame rate of both videos.
    right_video : mapping, optional
        ``size``, ``n_frames`` or ``fps`` of the right video where they
        should differ from the left's.
    calibration_names : (str, str)
        The calibration folder names (the lab's older ``("Left_Ims", "Right_Ims")``).
    n_pairs : int
        Calibration pairs ``1.<ext> .. n.<ext>``.
    annotated : mapping, optional
        Annotated images per marker kind; default ``{"Background": 1, "Tool": 2}``.
    templates : tuple of str
        Background template files to write, e.g. ``()`` or
        ``("template_left.png", "template_right.png")``.
    image_ext : str
        Extension of the calibration and colour-marker images.
    """
    session_dir = tmp_path / name
    session_dir.mkdir(parents=True)
    if isinstance(metadata, str):
        (session_dir / "session.yaml").write_text(metadata)
    else:
        (session_dir / "session.yaml").write_text(yaml.safe_dump(_changed(SESSION_METADATA, metadata or {})))

    write_video(session_dir / "left_video.avi", size=size, n_frames=n_frames, fps=fps)
    right = {"size": size, "n_frames": n_frames, "fps": fps, **(right_video or {})}
    write_video(session_dir / "right_video.avi", **right)

    for folder in calibration_names:
        (session_dir / "Calibration" / folder).mkdir(parents=True)
    for n in range(1, n_pairs + 1):
        for folder in calibration_names:
            cv2.imwrite(str(session_dir / "Calibration" / folder / f"{n}{image_ext}"), render_board(size, shift=n))

    for kind, count in (annotated or {"Background": 1, "Tool": 2}).items():
        base = session_dir / "Color_Markers" / kind
        (base / "images").mkdir(parents=True)
        (base / "binary_masks").mkdir()
        for frame in range(count):
            cv2.imwrite(str(base / "images" / f"{frame}{image_ext}"), render_frame(size, frame))
            cv2.imwrite(str(base / "binary_masks" / f"{frame}{image_ext}"), render_mask(kind, size, frame))

    background = session_dir / "Color_Markers" / "Background"
    for template in templates:
        background.mkdir(parents=True, exist_ok=True)
        patch = render_frame(size)[: size[1] // 3, :]
        cv2.imwrite(str(background / template), patch)
    return session_dir


@pytest.fixture
def make_session():
    """The factory :func:`build_session`: ``make_session(tmp_path, **changes) -> Path``."""
    return build_session


def pytest_collection_modifyitems(items):
    # The end-to-end files first: with two workers each takes one of the two longest
    # (the SLURM run, mostly waiting, and the demo study) while the rest fill in beside.
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
