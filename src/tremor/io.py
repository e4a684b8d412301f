"""Reading and writing the files of a session: HDF5, numbered images, videos.

Every HDF5 output is written whole or not at all (:func:`write_h5`), so that a
killed job never leaves a half-written file where a later job could read it.
"""
from __future__ import annotations

import json
import os
import re
import uuid
from pathlib import Path
from typing import Any, Iterator, Mapping

import cv2
import h5py
import numpy as np
import yaml

from tremor import __version__

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class InputError(ValueError):
    """A problem with the user's data: the message names the file or key."""


def _write_group(group: h5py.Group, content: Mapping[str, Any]) -> None:
    for name, value in content.items():
        if isinstance(value, Mapping):
            _write_group(group.create_group(name), value)
        elif isinstance(value, str):
            group.create_dataset(name, data=value)
        else:
            array = np.asarray(value)
            kwargs = {"compression": "gzip", "compression_opts": 4} if array.size > 1024 else {}
            group.create_dataset(name, data=array, **kwargs)


def _attr_value(value: Any) -> Any:
    if isinstance(value, (Mapping, list, tuple)) and not _is_numeric_sequence(value):
        return json.dumps(value, sort_keys=True, default=_json_default)
    if value is None:
        return "null"
    return value


def _is_numeric_sequence(value: Any) -> bool:
    try:
        array = np.asarray(value)
    except (ValueError, TypeError):
        return False
    return array.dtype.kind in "biuf" and array.ndim >= 1


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot store {type(value).__name__} as a parameter")


def write_h5(
    path: str | os.PathLike,
    datasets: Mapping[str, Any],
    *,
    session: str,
    params: Mapping[str, Any],
    attrs: Mapping[str, Any] | None = None,
) -> Path:
    """Write an HDF5 file atomically.

    Parameters
    ----------
    path : path-like
        Destination. Its folder is created if needed.
    datasets : mapping
        Dataset name to array (or string). A nested mapping becomes a group.
    session : str
        The session id, stored as the attribute ``session``.
    params : mapping
        The parameters that made the file, stored as the JSON attribute
        ``params``.
    attrs : mapping, optional
        Further root attributes (scalars, numeric arrays, or JSON-able values).

    Returns
    -------
    Path
        The written file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Not mkstemp: its file is private (0600), and a result should be as readable as any file the user writes.
    tmp_name = path.parent / f".{path.name}.{uuid.uuid4().hex}.tmp"
    try:
        # track_order keeps the file's bytes independent of dict hashing.
        with h5py.File(tmp_name, "w-", track_order=True) as h5:
            _write_group(h5, datasets)
            h5.attrs["session"] = session
            h5.attrs["tremor_version"] = __version__
            h5.attrs["params"] = json.dumps(params, sort_keys=True, default=_json_default)
            for key, value in (attrs or {}).items():
                h5.attrs[key] = _attr_value(value)
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    return path


def read_h5(path: str | os.PathLike) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read a whole HDF5 file into memory.

    Opened read-only, so that files served from a shared cache (symlinks) are
    never modified.

    Returns
    -------
    datasets : dict
        Dataset name to array; groups become nested dicts; strings are str.
    attrs : dict
        Root attributes; ``params`` is decoded from JSON.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: file not found")

    def read_group(group: h5py.Group) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, item in group.items():
            if isinstance(item, h5py.Group):
                out[name] = read_group(item)
            elif item.dtype.kind in "SO":
                out[name] = item.asstr()[()]
            else:
                out[name] = item[()]
        return out

    with h5py.File(path, "r") as h5:
        datasets = read_group(h5)
        attrs = {key: _decode_attr(value) for key, value in h5.attrs.items()}
    if isinstance(attrs.get("params"), str):
        attrs["params"] = json.loads(attrs["params"])
    return datasets, attrs


def _decode_attr(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    return value


_MAX_FAILED_GRABS = 25

_NUMBER = re.compile(r"^(\d+)$")


def numbered_images(folder: str | os.PathLike) -> dict[int, Path]:
    """The images of a folder keyed by the frame number in their names.

    Parameters
    ----------
    folder : path-like
        A folder of ``<n>.<ext>`` files, ``ext`` one of :data:`IMAGE_EXTENSIONS`
        in any case.

    Returns
    -------
    dict
        Frame number to path, in increasing frame order. Other files are
        ignored.

    Raises
    ------
    InputError
        When two files carry the same number (``7.png`` and ``007.jpg``).
    """
    folder = Path(folder)
    images: dict[int, Path] = {}
    for path in sorted(folder.iterdir()) if folder.is_dir() else []:
        match = _NUMBER.match(path.stem)
        if path.is_file() and match and path.suffix.lower() in IMAGE_EXTENSIONS:
            number = int(match.group(1))
            if number in images:
                raise InputError(f"{folder}: {images[number].name} and {path.name} both number frame {number}")
            images[number] = path
    return dict(sorted(images.items()))


def read_image(path: str | os.PathLike, *, grey: bool = False) -> np.ndarray:
    """Read an image as BGR uint8 (or single-channel with ``grey``).

    Raises
    ------
    InputError
        When the file is missing or OpenCV cannot decode it (saying which).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"{path}: cannot read this file as an image")
    return image


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """Read an annotation mask: True where a pixel is a marker (value > 127)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise InputError(f"{path}: cannot read this file as a mask image")
    if mask.ndim == 3:
        mask = mask[..., :3].max(axis=2)
    return mask > 127


def video_info(path: str | os.PathLike) -> dict[str, Any]:
    """Frame count, rate and size of a video, as its container reports them.

    Returns
    -------
    dict
        ``n_frames`` (int), ``fps`` (float), ``width``, ``height`` (int).
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: video not found")
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise InputError(f"{path}: OpenCV cannot open this video (expected a codec FFmpeg reads: MJPG, FFV1, H.264)")
        info = {
            "n_frames": int(capture.get(cv2.CAP_PROP_FRAME_COUNT)),
            "fps": float(capture.get(cv2.CAP_PROP_FPS)),
            "width": int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)),
            "height": int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        }
    finally:
        capture.release()
    return info


def iter_video(
    path: str | os.PathLike, start: int = 0, stop: int | None = None
) -> Iterator[tuple[int, np.ndarray | None]]:
    """Stream the frames of a video, one at a time.

    Parameters
    ----------
    path : path-like
        The video.
    start, stop : int
        Frame range ``[start, stop)``; ``stop=None`` reads to the end.

    Yields
    ------
    index : int
        Frame index in the video.
    frame : ndarray or None
        BGR uint8 image, or None where this frame failed to decode (the
        caller records it as missing and goes on).
    """
    info = video_info(path)
    stop = info["n_frames"] if stop is None else min(stop, info["n_frames"])
    capture = cv2.VideoCapture(str(path))
    try:
        if start:
            capture.set(cv2.CAP_PROP_POS_FRAMES, start)
        failures_in_a_row = 0
        for index in range(start, stop):
            # A corrupt frame fails its grab and the next one reads again; only
            # a long run of failures means the container promised more frames
            # than it holds.
            if failures_in_a_row >= _MAX_FAILED_GRABS:
                yield index, None
                continue
            ok = capture.grab()
            frame = capture.retrieve()[1] if ok else None
            failures_in_a_row = 0 if frame is not None and frame.size else failures_in_a_row + 1
            yield index, frame if failures_in_a_row == 0 else None
    finally:
        capture.release()


def load_yaml(path: str | os.PathLike) -> Any:
    """Parse a YAML file; a syntax error names the file and line."""
    path = Path(path)
    try:
        # Bytes: YAML's own reader picks the encoding (UTF-8/16) whatever the locale, and names bad bytes.
        with open(path, "rb") as handle:
            return yaml.safe_load(handle)
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except yaml.reader.ReaderError as error:
        raise InputError(f"{path}: not UTF-8 text (byte {error.position} is not a character; expected a YAML "
                         "file saved as UTF-8)") from None
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise InputError(f"{path}:{where} is not valid YAML ({getattr(error, 'problem', error)})") from None


def calibration_folders(session_dir: str | os.PathLike) -> tuple[Path, Path]:
    """The left and right calibration folders of a session folder.

    Accepts the contract's ``Left_Imgs``/``Right_Imgs`` and the lab's older
    ``Left_Ims``/``Right_Ims``, under ``Calibration/`` or directly in the
    given folder.

    Raises
    ------
    InputError
        When neither pair of names is found.
    """
    base = Path(session_dir)
    for root in (base / "Calibration", base):
        for left, right in (("Left_Imgs", "Right_Imgs"), ("Left_Ims", "Right_Ims")):
            if (root / left).is_dir() or (root / right).is_dir():
                return root / left, root / right
    raise InputError(
        f"{base}: no calibration folders (expected Calibration/Left_Imgs and Calibration/Right_Imgs, "
        "or the older Left_Ims and Right_Ims)"
    )


def log_to(path: str | os.PathLike) -> None:
    """Send this process's log (and any error) to ``path`` and to stderr.

    Used by the workflow's scripts. An :class:`InputError` is reported as its
    message alone, since it already says what is wrong with the user's data;
    any other error keeps its traceback for the developers. Warnings (a
    marker never seen, an instrument not modelled) go to the log too, as
    their message alone.
    """
    import logging
    import sys
    import warnings

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        handlers=[logging.FileHandler(path), logging.StreamHandler(sys.stderr)],
        force=True,
    )

    def report(kind, error, trace):
        if issubclass(kind, InputError):
            logging.getLogger("tremor").error("%s", error)
        else:
            logging.getLogger("tremor").error("unexpected error", exc_info=(kind, error, trace))

    sys.excepthook = report

    def show(message, category, filename, lineno, file=None, line=None):
        logging.getLogger("tremor").warning("%s", message)

    # Without this a warning reached only Snakemake's console, interleaved across jobs, never the session's log.
    warnings.showwarning = show
