# Session discovery, configuration checks and input functions.

import ast
import functools
import json
import os
from pathlib import Path

from snakemake.utils import validate

from tremor import io as tremor_io
from tremor import spectrum as tremor_spectrum
from tremor import validate as session_check


validate(config, workflow.source_path("../schemas/config.schema.yaml"))

# Snakemake compares params with their key order: the same settings written in
# another order must not rerun anything.
_sorted_config = json.loads(json.dumps(config, sort_keys=True))
config.clear()
config.update(_sorted_config)

EXPERIMENTS = Path(config["experiments_dir"])
RESULTS = Path(config["results_dir"])
REPOSITORY_EXPERIMENTS = Path(workflow.basedir) / "experiments"


def demo_enabled():
    demo = str(config["demo"]).lower()  # --config demo=false arrives as a string
    if demo == "auto":
        return EXPERIMENTS.resolve() == REPOSITORY_EXPERIMENTS.resolve()
    return demo == "true"


DEMO_DIR = EXPERIMENTS / "demo"
DEMO_SESSIONS = {entry["session"]: entry for entry in config["demo_sessions"]} if demo_enabled() else {}


# Result folders beside the sessions' own: a session may not take their names.
RESERVED_NAMES = {"study": "outputs", "logs": "logs"}


def discover_sessions(root):
    """Every folder below root with a session.yaml, keyed by folder name.

    Linked folders count (a study often links sessions kept elsewhere); a
    folder reached twice is taken once, so that a link back up the tree
    does not loop."""
    found, seen = {}, set()
    for folder, subfolders, files in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen:
            subfolders.clear()
            continue
        seen.add(real)
        if "session.yaml" in files:
            subfolders.clear()
            name = Path(folder).name
            if name in RESERVED_NAMES:
                raise WorkflowError(
                    f"session folder {folder}: {name!r} is where the workflow writes the study's own "
                    f"{RESERVED_NAMES[name]} ({RESULTS / name}); rename the folder"
                )
            if "{" in name or "}" in name:
                raise WorkflowError(
                    f"session folder {folder}: its name holds a brace, which Snakemake reads as a wildcard; "
                    "rename the folder (any other character may be used)"
                )
            if name in found:
                raise WorkflowError(
                    f"two session folders are both named {name!r}: {found[name]} and {folder}; "
                    "session folder names must be unique within experiments_dir"
                )
            found[name] = Path(folder)
    return found


SESSIONS = {name: DEMO_DIR / name for name in DEMO_SESSIONS}
for name, folder in discover_sessions(EXPERIMENTS).items():
    if name in SESSIONS and folder != SESSIONS[name]:
        raise WorkflowError(f"session folder {folder} has the name of a demo session; rename it or set demo: false")
    SESSIONS[name] = folder

if not SESSIONS:
    raise WorkflowError(
        f"no session folder found under {EXPERIMENTS} (a session folder holds a session.yaml); "
        "set experiments_dir, or demo: true for the simulated demo study"
    )


def _band_problems(folder, meta):
    """The study's tremor band against a session's Nyquist limit, here rather than at its spectrum, after its videos."""
    if meta.get("fps") is not None:
        own = "fps" in (tremor_io.load_yaml(folder / "session.yaml") or {})
        fps, source = meta["fps"], f"{'session.yaml' if own else 'config session_defaults'}: key 'fps'"
    else:
        try:
            fps, source = tremor_io.video_info(folder / "left_video.avi")["fps"], "left_video.avi: frame rate"
        except tremor_io.InputError:
            return []  # the validation job reports it by name
    problem = tremor_spectrum.band_problem(fps, config["spectrum"]["band_hz"], fps_source=source)
    if not problem:
        return []
    advice = ("; set spectrum.band_hz in the study config for every session, or fps in session.yaml if the "
              "video's rate is wrong")
    return [session_check.format_problems(folder, [problem + advice])]


# session.yaml is checked before any job runs; simulated sessions do not
# exist yet at this point and are checked by the first job that reads them.
SESSION_META = {}
_problems = []
for name, folder in SESSIONS.items():
    if name not in DEMO_SESSIONS:
        try:
            SESSION_META[name] = session_check.load_session(folder, config["session_defaults"])
        except tremor_io.InputError as error:
            _problems.append(str(error))
            continue
        _problems.extend(_band_problems(folder, SESSION_META[name]))
if _problems:
    raise WorkflowError("\n".join(_problems))


def _truth_path(session):
    """The simulator's truth file beside a session folder (CONTRACT: never inside it)."""
    folder = SESSIONS[session]
    return folder.parent / f"{folder.name}.truth.h5"


def session_file(relative):
    """Input function: a file inside the session's folder."""
    return lambda wildcards: SESSIONS[wildcards.session] / relative


def background_templates(wildcards):
    """Input function: the session's optional background template images (none for a simulated session)."""
    if wildcards.session in DEMO_SESSIONS:
        return []
    found = session_check.background_templates(SESSIONS[wildcards.session])
    return sorted({str(path) for path in found}) if found else []


def _files_below(folder):
    return sorted(str(path) for path in Path(folder).rglob("*") if path.is_file())


def calibration_images(wildcards):
    """Input function: every file of the session's calibration folders.

    Files, not the folder: Snakemake checksums and caches files, and a folder
    as input would not see an image replaced in place. A simulated session's
    files are made with its truth file, which stands for them (not its
    session.yaml: an edit of a key the stage does not read reruns nothing)."""
    folder = SESSIONS[wildcards.session]
    if wildcards.session in DEMO_SESSIONS:
        return [str(_truth_path(wildcards.session))]
    try:
        left, right = tremor_io.calibration_folders(folder)
    except tremor_io.InputError:
        return [str(folder / "Calibration")]  # reported missing by Snakemake
    return _files_below(left) + _files_below(right)


def marker_annotations(wildcards):
    """Input function: every file under the session's Color_Markers folder (see calibration_images)."""
    folder = SESSIONS[wildcards.session] / "Color_Markers"
    if wildcards.session in DEMO_SESSIONS:
        return [str(_truth_path(wildcards.session))]
    return _files_below(folder) or [str(folder)]


def session_keys(*keys):
    """Param: the session.yaml keys a rule's script reads (study defaults merged in).

    Rules whose scripts read session.yaml take these keys as a param instead
    of the file as an input, so that they rerun when one of them changes and
    not when another does (a subject renamed reran the whole chain). The
    file itself is checked before any job runs. None for a simulated
    session, whose session.yaml comes from the config with its videos."""

    def read_keys(wildcards):
        meta = SESSION_META.get(wildcards.session)
        return None if meta is None else {key: meta.get(key) for key in keys}

    return read_keys


def session_dir(wildcards):
    """Param: the session folder, for scripts that read its session.yaml (see session_keys)."""
    return str(SESSIONS[wildcards.session])


def session_board(wildcards):
    """Param: the session's checkerboard, or None for a simulated one (its session.yaml says)."""
    meta = SESSION_META.get(wildcards.session)
    return None if meta is None else meta["checkerboard"]


def color_markers_dir(wildcards):
    return str(SESSIONS[wildcards.session] / "Color_Markers")


@functools.cache
def session_frames(session):
    """Frames in a session's videos (the shorter one), or None when a video cannot be read yet."""
    if session in DEMO_SESSIONS:
        return config["demo_frames"]
    try:
        return min(tremor_io.video_info(SESSIONS[session] / name)["n_frames"]
                   for name in ("left_video.avi", "right_video.avi"))
    except tremor_io.InputError:
        return None  # the validation job reports it by name


def _chunks(session):
    # Imported here, not above: detection pulls in scikit-learn and scipy.stats,
    # a second of the workflow's parse, which a cluster job repeats twice over.
    from tremor import detection as tremor_detection

    return tremor_detection.chunk_ranges(session_frames(session), config["chunk_frames"])


def detection_chunks(wildcards):
    """Input function: the per-frame stage of a session in chunks of chunk_frames frames."""
    pattern = result("chunks/detections_{chunk}.h5")
    return [pattern.format(session=wildcards.session, chunk=f"{index:04d}")
            for index in range(len(_chunks(wildcards.session)))]


def chunk_frames(wildcards):
    """Param: the frame range [start, stop) of one chunk; the last one reads to the video's end."""
    return _chunks(wildcards.session)[int(wildcards.chunk)]


def result(name):
    """Path pattern of a per-session result file."""
    return str(RESULTS / "{session}" / name)


def log(name):
    return str(RESULTS / "logs" / "{session}" / f"{name}.log")


def per_session(name):
    return [str(RESULTS / session / name) for session in SESSIONS]


SESSION_FIGURES = ("colour_models", "trajectory", "tremor_free", "background_compensation", "marker_distances", "spectrum")
REPORT = str(RESULTS / "study" / "report.html")



def session_figure(name):
    """A per-session figure, shown in the report under its session."""
    return report(
        result(f"figures/{name}.png"),
        caption=f"../report/{name}.rst",
        category="Sessions",
        subcategory="{session}",
    )


def report_items():
    """Everything the report shows: the study's other targets and every figure and table marked report()."""
    items = [target for target in study_targets() if target != REPORT]
    items += [figure for name in SESSION_FIGURES for figure in per_session(f"figures/{name}.png")]
    items += [str(RESULTS / "study" / name) for name in
              ("figures/spectra.png", "figures/measures.png", "tremor_summary.html", "measured_vs_true.html")]
    return list(dict.fromkeys(items))


def study_targets():
    """The default target: the study table and the report (which pulls in every figure)."""
    return [str(RESULTS / "study" / "tremor_summary.tsv"), REPORT]


def truth_file(wildcards):
    """The simulator's truth beside a session folder, when there is one."""
    truth = _truth_path(wildcards.session)
    return [str(truth)] if wildcards.session in DEMO_SESSIONS or truth.exists() else []


PACKAGE = Path(workflow.basedir) / "src" / "tremor"


@functools.cache
def _imported_modules(name):
    tree = ast.parse((PACKAGE / f"{name}.py").read_text())
    found = set()
    for node in ast.walk(tree):
        # getattr: Snakemake's parser reserves the word after the dot.
        source = getattr(node, "module", None) if isinstance(node, ast.ImportFrom) else None
        if source and source.split(".")[0] == "tremor":
            parts = source.split(".")
            if len(parts) > 1:
                found.add(parts[1])
            else:
                found.update(alias.name for alias in node.names if (PACKAGE / f"{alias.name}.py").exists())
    return frozenset(found)


def code(*modules):
    """Input function: the package modules a job runs, with all they import.

    Snakemake cannot see code imported from src/tremor otherwise, so an edit
    there would not rerun the jobs it changes (and should rerun no others)."""
    needed, todo = set(), list(modules)
    while todo:
        name = todo.pop()
        if name not in needed:
            needed.add(name)
            todo.extend(_imported_modules(name))
    # Relative, so that a moved or re-cloned project plans nothing new.
    return sorted(os.path.relpath(PACKAGE / f"{name}.py") for name in needed)
