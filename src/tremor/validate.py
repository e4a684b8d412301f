"""Checking a session folder against the data contract (CONTRACT section 1).

Every check runs and every problem is collected, so that a user fixes their
folder in one pass rather than one error per run. Messages name the file or
key (relative to the session folder) and what was expected. The checks are
cheap: video headers and one decoded frame, and the small annotation images.
"""
from __future__ import annotations

import difflib
import math
import os
from pathlib import Path
from typing import Any, Mapping

import cv2
import jsonschema
import yaml

from tremor import io

SESSION_SCHEMA_PATH = Path(__file__).resolve().parent / "schemas" / "session.schema.yaml"
SESSION_FILE = "session.yaml"
VIDEO_NAMES = {"left": "left_video.avi", "right": "right_video.avi"}
MARKER_KINDS = {"Background": "blue background", "Tool": "green tool"}
MIN_CALIBRATION_PAIRS = 3
DEFAULTS_SOURCE = "config session_defaults"
_MAX_NAMED = 10

# The contract wants integers where OpenCV does (patternSize, counts): 9.0 is not one.
_Validator = jsonschema.validators.extend(
    jsonschema.Draft202012Validator,
    type_checker=jsonschema.Draft202012Validator.TYPE_CHECKER.redefine(
        "integer", lambda _checker, value: isinstance(value, int) and not isinstance(value, bool)
    ),
)


def session_schema() -> dict:
    """The JSON Schema of ``session.yaml`` (read from :data:`SESSION_SCHEMA_PATH`)."""
    with open(SESSION_SCHEMA_PATH) as handle:
        return yaml.safe_load(handle)


def merge_defaults(defaults: Mapping[str, Any] | None, session: Mapping[str, Any]) -> dict:
    """Deep-merge a session's keys over the study-wide defaults.

    Nested mappings merge key by key; any other value of the session replaces
    the default's.
    """
    merged = dict(defaults or {})
    for key, value in session.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = merge_defaults(merged[key], value)
        else:
            merged[key] = value
    return merged


def check_metadata(
    session: Any, defaults: Mapping[str, Any] | None = None, *, source: str = SESSION_FILE
) -> list[str]:
    """Problems of a session's metadata against the session schema.

    Parameters
    ----------
    session : Any
        The parsed ``session.yaml`` (None for an empty file).
    defaults : mapping, optional
        Study-wide defaults merged under it (:func:`merge_defaults`).
    source : str
        How the session's own file is named in the messages.

    Returns
    -------
    list of str
        One message per offending key, naming where the key came from (the
        session's file or the config's defaults) and what was expected.
    """
    session = {} if session is None else session
    if not isinstance(session, Mapping):
        return [f"{source}: expected a mapping of keys (condition, checkerboard, background, ...), "
                f"got {type(session).__name__} {session!r}"]
    schema = session_schema()
    merged = merge_defaults(defaults, session)
    messages: dict[tuple, str] = {}
    for error in sorted(_Validator(schema).iter_errors(merged), key=lambda e: [str(p) for p in e.absolute_path]):
        for key, message in _describe(error, schema, merged, session, bool(defaults), source):
            messages.setdefault(key, message)
    return list(messages.values())


def _describe(error, schema: dict, merged: Mapping, session: Mapping, has_defaults: bool, source: str):
    keys = tuple(str(p) for p in error.absolute_path if isinstance(p, str))
    if error.validator == "required":
        for name in error.validator_value:
            if name not in error.instance:
                path = (*keys, name)
                where = f"{source} (nor {DEFAULTS_SOURCE})" if has_defaults else source
                yield path, f"{where}: missing required key '{_dotted(path)}' (expected {_expected(schema, path)})"
    elif error.validator == "additionalProperties":
        allowed = list(_schema_at(schema, keys).get("properties", {}))
        for name in map(str, error.instance):
            if name not in allowed:
                path = (*keys, name)
                hint = difflib.get_close_matches(name, allowed, n=1)
                hint = f"did you mean '{_dotted((*keys, hint[0]))}'? " if hint else ""
                yield path, (f"{_origin(session, path, source)}: unknown key '{_dotted(path)}' "
                             f"({hint}expected one of: {', '.join(allowed)})")
    else:
        where = _origin(session, keys, source)
        value = _value_at(merged, keys)
        yield keys, f"{where}: key '{_dotted(keys)}': expected {_expected(schema, keys)}, got {value!r}"


def _value_at(instance: Any, keys: tuple) -> Any:
    for key in keys:
        instance = instance[key]
    return instance


def _schema_at(schema: dict, keys: tuple) -> dict:
    node = schema
    for key in keys:
        node = node.get("properties", {}).get(key, {})
    return node


def _expected(schema: dict, keys: tuple) -> str:
    return _schema_at(schema, keys).get("description", "a value the session schema accepts")


def _origin(session: Mapping, keys: tuple, source: str) -> str:
    node: Any = session
    for key in keys:
        if not isinstance(node, Mapping) or key not in node:
            return DEFAULTS_SOURCE
        node = node[key]
    return source


def _dotted(keys: tuple) -> str:
    return ".".join(keys)


def _read_session_yaml(session_dir: Path) -> tuple[Any, list[str]]:
    path = session_dir / SESSION_FILE
    if not path.is_file():
        return None, [f"{SESSION_FILE}: not found (expected the session's metadata: "
                      "condition, checkerboard.inner_corners, checkerboard.square_mm, background.marker_count)"]
    try:
        return io.load_yaml(path), []
    except io.InputError as error:
        return None, [_relative(error, session_dir)]


def load_session(session_dir: str | os.PathLike, defaults: Mapping[str, Any] | None = None) -> dict:
    """A session's metadata: its ``session.yaml`` merged over the study defaults.

    Parameters
    ----------
    session_dir : path-like
        The session folder.
    defaults : mapping, optional
        Study-wide defaults (``session_defaults`` of the config); the
        session's own keys win, nested mappings merge key by key.

    Returns
    -------
    dict
        The merged metadata, valid against :data:`SESSION_SCHEMA_PATH`.

    Raises
    ------
    io.InputError
        Listing every problem: file missing, bad YAML (with its line), unknown
        or missing keys, values of the wrong type.
    """
    session_dir = Path(session_dir)
    session, problems = _read_session_yaml(session_dir)
    if not problems:
        problems = check_metadata(session, defaults)
    if problems:
        raise io.InputError(format_problems(session_dir, problems))
    return merge_defaults(defaults, session or {})


def validate_session(session_dir: str | os.PathLike, defaults: Mapping[str, Any] | None = None) -> list[str]:
    """Every problem of a session folder against CONTRACT section 1.

    Parameters
    ----------
    session_dir : path-like
        The session folder.
    defaults : mapping, optional
        Study-wide defaults for the ``session.yaml`` keys.

    Returns
    -------
    list of str
        One message per problem, each naming the file or key (relative to
        the folder) and what was expected; empty when the folder is valid.
    """
    session_dir = Path(session_dir)
    if not session_dir.is_dir():
        return [f"{session_dir}: session folder not found"]
    session, problems = _read_session_yaml(session_dir)
    if not problems:
        problems = check_metadata(session, defaults)
    fps_given = isinstance(session, Mapping) and "fps" in merge_defaults(defaults, session)
    video_problems, video_size, video_fps = _check_videos(session_dir, fps_given=fps_given)
    if not problems and not video_problems:
        problems.extend(_check_exposure(merge_defaults(defaults, session), video_fps))
    return [
        *problems,
        *video_problems,
        *_check_calibration(session_dir, video_size),
        *_check_colour_markers(session_dir, video_size),
        *_check_templates(session_dir),
    ]


def format_problems(session_dir: str | os.PathLike, problems: list[str]) -> str:
    """A human message listing a folder's problems, one per line."""
    if not problems:
        return f"{session_dir}: valid session folder"
    header = f"{session_dir}: {len(problems)} problem{'s' if len(problems) > 1 else ''} (see CONTRACT section 1)"
    return "\n".join([header, *(f"  - {problem}" for problem in problems)])


def _check_exposure(session: Mapping[str, Any], video_fps: float) -> list[str]:
    exposure_ms = session.get("exposure_ms")
    if exposure_ms is None:
        return []
    fps = session.get("fps") or video_fps
    if exposure_ms > 1000.0 / fps * (1 + 1e-9):
        return [f"{SESSION_FILE}: key 'exposure_ms' is {exposure_ms:g} ms, longer than a frame interval "
                f"({1000.0 / fps:g} ms at {fps:g} fps; expected the cameras' exposure time)"]
    return []


def _check_videos(session_dir: Path, *, fps_given: bool) -> tuple[list[str], tuple[int, int] | None, float | None]:
    problems: list[str] = []
    infos: dict[str, dict] = {}
    for side, name in VIDEO_NAMES.items():
        path = session_dir / name
        if not path.is_file():
            problems.append(f"{name}: not found (expected the {side} camera recording)")
            continue
        try:
            info = io.video_info(path)
            if info["n_frames"] <= 0:
                problems.append(f"{name}: holds no frames (its container reports a frame count of {info['n_frames']})")
                continue
            _, first = next(io.iter_video(path, stop=1))
        except io.InputError as error:
            problems.append(_relative(error, session_dir))
            continue
        if first is None:
            problems.append(f"{name}: the first frame does not decode (expected a codec FFmpeg reads: MJPG, FFV1, H.264)")
            continue
        if info["fps"] <= 0 and not fps_given:
            problems.append(f"{name}: its container gives no frame rate (expected fps in {SESSION_FILE})")
        infos[name] = info
    if len(infos) == 2:
        left, right = (infos[name] for name in VIDEO_NAMES.values())
        lname, rname = VIDEO_NAMES.values()
        if (left["width"], left["height"]) != (right["width"], right["height"]):
            problems.append(f"{rname}: frame size {right['width']}x{right['height']} differs from {lname}'s "
                            f"{left['width']}x{left['height']} (expected the same size)")
        if left["n_frames"] != right["n_frames"]:
            problems.append(f"{rname}: frame count {right['n_frames']} differs from {lname}'s {left['n_frames']} "
                            "(expected videos synchronised frame by frame)")
        if not math.isclose(left["fps"], right["fps"], rel_tol=1e-3):
            problems.append(f"{rname}: frame rate {right['fps']:g} fps differs from {lname}'s {left['fps']:g} fps "
                            "(expected the same frame rate)")
    size = next(((info["width"], info["height"]) for info in infos.values()), None)
    fps = next((info["fps"] for info in infos.values()), None)
    return problems, size, fps


def _check_calibration(session_dir: Path, video_size: tuple[int, int] | None = None) -> list[str]:
    try:
        left_dir, right_dir = io.calibration_folders(session_dir)
    except io.InputError:
        return ["Calibration: folder missing (expected Calibration/Left_Imgs and Calibration/Right_Imgs "
                "of checkerboard views, or the older Left_Ims and Right_Ims)"]
    problems: list[str] = []
    images = {}
    for side, folder, other in (("left", left_dir, right_dir), ("right", right_dir, left_dir)):
        rel, rel_other = _rel(folder, session_dir), _rel(other, session_dir)
        if not folder.is_dir():
            problems.append(f"{rel}: folder missing (expected the {side} camera's checkerboard views, "
                            f"paired by number with {rel_other})")
            continue
        images[side], problem = _numbered(folder, session_dir)
        problems.extend(problem)
    if len(images) < 2:
        return problems
    left, right = images["left"], images["right"]
    for folder, mine, theirs, other in ((left_dir, left, right, right_dir), (right_dir, right, left, left_dir)):
        alone = [mine[n].name for n in mine if n not in theirs]
        if alone:
            problems.append(f"{_rel(folder, session_dir)}: {_names(alone)} without a partner of the same number "
                            f"in {_rel(other, session_dir)}")
    readable = []
    for n in sorted(left.keys() & right.keys()):
        # The reduced decode proves a file is an image at a fraction of the full decode's cost.
        unreadable = [p for p in (left[n], right[n]) if cv2.imread(str(p), cv2.IMREAD_REDUCED_GRAYSCALE_8) is None]
        problems.extend(f"{_rel(p, session_dir)}: cannot read this file as an image" for p in unreadable)
        if not unreadable:
            readable.append(n)
    pairs = len(readable)
    if readable and video_size is not None:
        # The camera matrices hold for the image size they were fitted at; a calibration at another size
        # used to stop at the background markers, blaming background.marker_count.
        for path in (left[readable[0]], right[readable[0]]):
            image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if image is not None and (image.shape[1], image.shape[0]) != video_size:
                problems.append(f"{_rel(path, session_dir)}: image size {image.shape[1]}x{image.shape[0]} differs "
                                f"from the videos' {_size(video_size)} (expected checkerboard views at the videos' "
                                "size: the calibration holds for the size it was made at)")
    if pairs < MIN_CALIBRATION_PAIRS:
        problems.append(f"{_rel(left_dir.parent, session_dir)}: {pairs} readable left/right calibration "
                        f"pair{'s' if pairs != 1 else ''} (expected at least {MIN_CALIBRATION_PAIRS} checkerboard "
                        f"views of the same number in {left_dir.name} and {right_dir.name})")
    return problems


def _check_colour_markers(session_dir: Path, video_size: tuple[int, int] | None) -> list[str]:
    problems: list[str] = []
    for kind, markers in MARKER_KINDS.items():
        base = session_dir / "Color_Markers" / kind
        expectation = (f"expected images/ and binary_masks/ with 1 to ~10 frames showing the {markers} markers, "
                       "each image with a mask of the same number")
        if not base.is_dir():
            problems.append(f"{_rel(base, session_dir)}: folder missing ({expectation})")
            continue
        found = {}
        for sub in ("images", "binary_masks"):
            if (base / sub).is_dir():
                found[sub], problem = _numbered(base / sub, session_dir)
                problems.extend(problem)
            else:
                problems.append(f"{_rel(base / sub, session_dir)}: folder missing ({expectation})")
        if len(found) < 2:
            continue
        images, masks = found["images"], found["binary_masks"]
        without_mask = [images[n].name for n in images if n not in masks]
        without_image = [masks[n].name for n in masks if n not in images]
        if without_mask:
            problems.append(f"{_rel(base / 'images', session_dir)}: {_names(without_mask)} without a mask of the "
                            f"same number in {_rel(base / 'binary_masks', session_dir)}")
        if without_image:
            problems.append(f"{_rel(base / 'binary_masks', session_dir)}: {_names(without_image)} without an image "
                            f"of the same number in {_rel(base / 'images', session_dir)}")
        annotated = sorted(images.keys() & masks.keys())
        if not annotated:
            problems.append(f"{_rel(base, session_dir)}: no annotated image ({expectation})")
        for n in annotated:
            problems.extend(_check_annotation(images[n], masks[n], session_dir, video_size, markers))
    return problems


def _check_annotation(image_path: Path, mask_path: Path, session_dir: Path,
                      video_size: tuple[int, int] | None, markers: str) -> list[str]:
    image_rel, mask_rel = _rel(image_path, session_dir), _rel(mask_path, session_dir)
    problems = []
    image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if image is None:
        problems.append(f"{image_rel}: cannot read this file as an image")
    try:
        mask = io.read_mask(mask_path)
    except io.InputError as error:
        return [*problems, _relative(error, session_dir)]
    if not mask.any():
        problems.append(f"{mask_rel}: empty mask (no pixel > 127; expected white where a pixel is one of the "
                        f"{markers} markers)")
    if image is None:
        return problems
    image_size = (image.shape[1], image.shape[0])
    if mask.shape != image.shape[:2]:
        problems.append(f"{mask_rel}: mask size {mask.shape[1]}x{mask.shape[0]} differs from its image's "
                        f"{_size(image_size)} (expected the same size as {image_rel})")
    if video_size is not None and image_size != video_size:
        problems.append(f"{image_rel}: image size {_size(image_size)} differs from the videos' {_size(video_size)} "
                        "(expected a frame of the video)")
    return problems


def background_templates(session_dir: str | os.PathLike) -> tuple[Path, Path] | None:
    """The optional background template images of a session, (left, right), or None.

    ``template_left.png`` and ``template_right.png`` where both are there;
    else ``template.png`` for both cameras.
    """
    base = Path(session_dir) / "Color_Markers" / "Background"
    left, right = base / "template_left.png", base / "template_right.png"
    if left.is_file() and right.is_file():
        return left, right
    single = base / "template.png"
    return (single, single) if single.is_file() else None


def _check_templates(session_dir: Path) -> list[str]:
    base = session_dir / "Color_Markers" / "Background"
    left, right = base / "template_left.png", base / "template_right.png"
    problems = []
    if left.is_file() != right.is_file():
        present, absent = (left, right) if left.is_file() else (right, left)
        problems.append(f"{_rel(present, session_dir)}: found without {absent.name} (expected both, or a single "
                        "template.png, or none: the workflow builds the template from the video)")
    for path in (base / "template.png", left, right):
        if path.is_file() and cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is None:
            problems.append(f"{_rel(path, session_dir)}: cannot read this file as an image")
    return problems


def _numbered(folder: Path, session_dir: Path) -> tuple[dict[int, Path], list[str]]:
    try:
        images = io.numbered_images(folder)
    except io.InputError as error:
        return {}, [_relative(error, session_dir)]
    others = sorted(p.name for p in folder.iterdir() if p.is_file())
    if images or not others:
        return images, []
    return {}, [f"{_rel(folder, session_dir)}: no image named <n>.<ext> (n a frame number, ext one of "
                f"{', '.join(e[1:] for e in io.IMAGE_EXTENSIONS)}); found {_names(others)}"]


def _rel(path: Path, session_dir: Path) -> str:
    try:
        return path.relative_to(session_dir).as_posix()
    except ValueError:
        return str(path)


def _relative(error: Exception, session_dir: Path) -> str:
    # io's messages carry full paths; inside one folder's report the relative name is the readable one.
    return str(error).replace(f"{session_dir}{os.sep}", "")


def _names(names: list[str]) -> str:
    shown = ", ".join(names[:_MAX_NAMED])
    return shown if len(names) <= _MAX_NAMED else f"{shown} and {len(names) - _MAX_NAMED} more"


def _size(size: tuple[int, int]) -> str:
    return f"{size[0]}x{size[1]}"
