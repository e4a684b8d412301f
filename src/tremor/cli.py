"""The ``tremor`` command: each stage by hand, on one piece of data."""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

from tremor import __version__, io


def _board(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--board takes COLSxROWS inner corners, e.g. 9x6, not {text!r}") from None
    # OpenCV's board detectors need more than two inner corners each way.
    if min(cols, rows) < 3:
        raise argparse.ArgumentTypeError(f"--board takes at least 3 inner corners each way (COLSxROWS, e.g. 9x6), "
                                         f"not {text!r}")
    return cols, rows


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a number > 0, not {text!r}")
    return value


def _null_nan(value):
    # JSON has no NaN: a value the analysis could not give is null, as in summary.json.
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {key: _null_nan(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_null_nan(item) for item in value]
    return value


def _print(args: argparse.Namespace, payload: dict, lines: list[str]) -> None:
    if args.json:
        payload = json.loads(json.dumps(payload, default=io._json_default))
        print(json.dumps(_null_nan(payload), indent=2, allow_nan=False))
    else:
        print("\n".join(lines))


def cmd_validate(args: argparse.Namespace) -> int:
    from tremor import validate

    defaults = None
    if args.config is not None:
        study = io.load_yaml(args.config)
        defaults = study.get("session_defaults") if isinstance(study, dict) else None
        if not isinstance(defaults, dict):
            raise io.InputError(f"{args.config}: expected a study config with a session_defaults mapping (as in "
                                "config/config.yaml)")
    problems = validate.validate_session(args.session_dir, defaults)
    if args.json:
        print(json.dumps({"session_dir": str(args.session_dir), "problems": problems}, indent=2))
    elif problems:
        print(validate.format_problems(args.session_dir, problems))
    else:
        print(f"{args.session_dir}: no problem found")
    return 1 if problems else 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from tremor import simulate

    overrides = {}
    for key in ("tremor_freq_hz", "tremor_amplitude_mm", "exposure"):
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    if args.second_instrument:
        overrides["second_instrument"] = True
    if args.static_tool:
        overrides["static_tool"] = True
    session_dir, truth = simulate.simulate_session(
        args.out_dir, args.session, condition=args.condition, subject=args.subject, seed=args.seed,
        n_frames=args.frames, fps=args.fps, image_size=tuple(args.size), **overrides,
    )
    payload = {"session_dir": str(session_dir), "truth": str(truth)}
    _print(args, payload, [f"session folder: {session_dir}", f"truth:          {truth}"])
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from tremor import calibration

    params = {"inner_corners": list(args.board), "square_mm": args.square_mm, "refine": args.subpix,
              "board_shape": not args.flat_board}
    rig, report = calibration.calibrate_folder(args.calibration_dir, args.board, args.square_mm, refine=params["refine"],
                                               board_shape=params["board_shape"])
    calibration.write_calibration(args.output, rig, report, session=Path(args.calibration_dir).name, params=params)
    payload = {"rms_px": report["rms_px"], "pairs_used": report["pairs_used"], "skipped": report["skipped"]}
    lines = [
        f"stereo RMS {report['rms_px']:.3f} px, epipolar error {report['epipolar_px']:.3f} px",
        f"pairs used ({len(report['pairs_used'])}): {', '.join(str(n) for n in report['pairs_used'])}",
        f"baseline |T| = {float((rig.T ** 2).sum() ** 0.5):.3f} mm",
        f"board height fitted up to {report['board_height_mm']:.3f} mm" if params["board_shape"] else "board taken as flat",
    ]
    lines += [f"skipped pair {item['n']}: {item['reason']}" for item in report["skipped"]]
    lines.append(f"written: {args.output}")
    _print(args, payload, lines)
    return 0


def cmd_detect(args: argparse.Namespace) -> int:
    from tremor import detection

    found = detection.detect_images(args.color_markers_dir, args.kind, args.images)
    payload = {
        "images": [
            {"path": str(path), "blobs": [
                {"x": float(x), "y": float(y), "area": float(a), "score": float(s)}
                for x, y, a, s in zip(blobs["x"], blobs["y"], blobs["area"], blobs["score"])
            ]}
            for path, blobs in found
        ]
    }
    lines = []
    for image in payload["images"]:
        lines.append(f"{image['path']}: {len(image['blobs'])} {args.kind} marker(s)")
        lines += [f"  x {b['x']:8.2f}  y {b['y']:8.2f}  area {b['area']:7.1f}  score {b['score']:.2f}" for b in image["blobs"]]
    _print(args, payload, lines)
    return 0


def cmd_spectrum(args: argparse.Namespace) -> int:
    from tremor import spectrum

    trajectory = spectrum.load_trajectory(args.trajectory)
    fps = args.fps or trajectory.fps
    if not fps:
        raise io.InputError(f"{args.trajectory}: no frame rate stored in the file; give --fps HZ")
    band_hz = tuple(args.band or spectrum.DEFAULT_BAND_HZ)
    problem = spectrum.band_problem(fps, band_hz, fps_source=f"{args.trajectory}:", band_source="--band")
    if problem:
        raise io.InputError(problem)
    exposure_s = trajectory.exposure_s if args.exposure_ms is None else args.exposure_ms / 1000.0
    result = spectrum.tremor_spectrum(trajectory.xyz, fps, band_hz=band_hz, exposure_s=exposure_s)
    payload = {
        "peak_freq_hz": result.peak_freq_hz,
        "peak_amplitude_mm": result.peak_amplitude_mm,
        "band_rms_mm": result.band_rms_mm,
        "band_hz": list(result.band_hz),
        "exposure_ms": 1000.0 * exposure_s,
    }
    if result.insufficient:
        payload["insufficient"] = result.reason
    lines = [
        f"band {result.band_hz[0]:g}-{result.band_hz[1]:g} Hz at {fps:g} samples/s"
        + (f", exposure {1000 * exposure_s:g} ms divided out" if exposure_s else ""),
        f"peak {result.peak_freq_hz:.2f} Hz, amplitude {result.peak_amplitude_mm:.4f} mm",
        f"band RMS {result.band_rms_mm:.4f} mm",
    ]
    if trajectory.covariance is not None and not result.insufficient:
        payload["noise_floor_mm"] = spectrum.noise_floor(trajectory.covariance, fps, band_hz=band_hz, exposure_s=exposure_s)
        lines.append(f"noise floor {payload['noise_floor_mm']:.4f} mm (the band RMS of the measurement's own noise)")
        payload["band_rms_above_floor_mm"] = spectrum.band_rms_above_floor(result.band_rms_mm, payload["noise_floor_mm"])
        lines.append(f"band RMS less the floor {payload['band_rms_above_floor_mm']:.4f} mm (in power: the tremor's own)")
    if result.insufficient:
        lines.append(f"insufficient: {result.reason}")
    _print(args, payload, lines)
    return 0


class _Parser(argparse.ArgumentParser):
    """Exits 1 on a bad argument, as on bad data (CONTRACT section 4), not argparse's 2."""

    def error(self, message: str):
        self.print_usage(sys.stderr)
        self.exit(1, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="tremor", description=__doc__)
    parser.add_argument("--version", action="version", version=f"tremor {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("validate", help="check a session folder against the data contract")
    p.add_argument("session_dir", type=Path)
    p.add_argument("--config", type=Path, help="the study's config file, whose session_defaults the folder's "
                   "session.yaml is merged over (as the workflow does)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=cmd_validate)

    p = sub.add_parser("simulate", help="render a synthetic session folder, its truth beside it")
    p.add_argument("out_dir", type=Path)
    p.add_argument("--session", required=True)
    p.add_argument("--condition", choices=["manual", "robot"], default="manual")
    p.add_argument("--subject")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--size", type=int, nargs=2, default=[640, 480], metavar=("WIDTH", "HEIGHT"))
    p.add_argument("--tremor-freq-hz", dest="tremor_freq_hz", type=float)
    p.add_argument("--tremor-amplitude-mm", dest="tremor_amplitude_mm", type=float)
    p.add_argument("--exposure", type=float, metavar="FRACTION",
                   help="shutter open for this fraction of each frame interval: moving dots smear (default 0, sharp)")
    p.add_argument("--second-instrument", action="store_true", help="add a hand-held second green instrument")
    p.add_argument("--static-tool", action="store_true", help="instrument motionless (noise-floor check)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=cmd_simulate)

    p = sub.add_parser("calibrate", help="stereo calibration from checkerboard pairs")
    p.add_argument("calibration_dir", type=Path, help="folder with Left_Imgs/ and Right_Imgs/ (or Left_Ims/, Right_Ims/)")
    p.add_argument("--board", type=_board, required=True, help="inner corners COLSxROWS, e.g. 9x6")
    p.add_argument("--square-mm", dest="square_mm", type=_positive, required=True)
    p.add_argument("-o", "--output", type=Path, default=Path("calibration.h5"))
    p.add_argument("--subpix", action="store_true",
                   help="refine corners with cornerSubPix instead of a saddle-point fit to the detector's corners "
                        "(which measured better on worn, compressed prints, the OpenCV sample and simulated views)")
    p.add_argument("--flat-board", dest="flat_board", action="store_true",
                   help="take the board as flat instead of fitting the print's height (a rigid glass or metal board)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=cmd_calibrate)

    p = sub.add_parser("detect", help="colour-marker blobs in single images")
    p.add_argument("color_markers_dir", type=Path, help="a Color_Markers folder with Tool/ and Background/")
    p.add_argument("--kind", choices=["tool", "background"], required=True)
    p.add_argument("images", type=Path, nargs="+")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=cmd_detect)

    p = sub.add_parser("spectrum", help="tremor spectrum of a 3D trajectory (trajectory.h5, CSV or TSV)")
    p.add_argument("trajectory", type=Path)
    p.add_argument("--fps", type=float, help="sampling rate in Hz (read from trajectory.h5 when absent)")
    p.add_argument("--band", type=float, nargs=2, default=None, metavar=("LO", "HI"))
    p.add_argument("--exposure-ms", type=float, default=None, metavar="MS",
                   help="the cameras' exposure, divided out of the motion (read from trajectory.h5 when absent)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(run=cmd_spectrum)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    try:
        return args.run(args)
    except io.InputError as error:
        print(f"tremor {args.command}: {error}", file=sys.stderr)
        return 1
    except OSError as error:  # a file the command cannot write or read: the user's, not a bug
        print(f"tremor {args.command}: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
