"""Fit, Cancel, Re-extract and the preset buttons.

Every operator turns bad input into one ``self.report({'ERROR'}, ...)`` line: UserError
carries that line from wherever the problem is found.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from ..core.cli import EXIT_USER
from ..core.device import check_threads
from ..core.errors import UserError
from ..core.fileutil import (
    FIT_OUTPUTS,
    LOCK_NAME,
    check_not_held,
    check_output_dir,
    check_writable,
    file_stamp,
    folder_busy,
    folder_content,
    folder_name,
    hold_folder,
    is_fit_output,
    mark_ended,
    remove_if_empty,
    remove_temporaries,
    write_json,
)
from ..core.mesh import Mesh
from ..core.ply import write_ply
from ..core.schedule import (
    MAX_RESOLUTION,
    Schedule,
    apply_overrides,
    check_resolution,
    check_scale_steps,
    replace_settings,
    same_folder,
    scaled_schedule,
    scaled_settings,
)
from . import deps, jobs, presets, properties, results
from .source import refusal, source_mesh

# The Fit operator's name for output_dir, in messages; run_fit.py puts its own option there.
OUTPUT_FOLDER = "Output Folder"
# The scene's setting that a fit without an Output Folder writes under (properties).
FITS_FOLDER = "Fits Folder"
# The scene's factor of every stage's steps, as the panel names it (properties).
STEPS_SCALE = "Steps ×"
# What names a factor the caller gives Fit (its steps_scale) in the warning of stages scaled
# too short: the operator's own name, the panel's; run_fit.py puts its option there.
steps_scale_option = STEPS_SCALE
# What the operators' threads of -1 and 0 mean (their description, and a refusal's advice).
THREADS_MEANING = "-1: the preference's Training Threads, 0: not limited"
_OVERRIDE_DEVICE = [("SETTINGS", "Settings", "Use the panel's device"), *properties.DEVICES]
# What a fit's job folder holds before its worker writes anything.
INPUT_MESH, WORKER_LOG = "input.ply", "worker.log"
# Which object the fit in a folder given to it is for (record_source): what tells two objects
# apart whose names make one Fits Folder subfolder, when each is fitted by a run of its own
# (a farm's tasks, each opening the same unsaved .blend), so that neither scene holds the
# other's results.
SOURCE_RECORD = "source.json"
# Everything a job folder of this add-on can hold: what the add-on and the worker write, a
# Re-extract's mesh and log, and the temporaries of a writer that was killed.
JOB_FILES = (INPUT_MESH, WORKER_LOG, SOURCE_RECORD, *FIT_OUTPUTS, "final_*.ply",
             "extract_*.log", LOCK_NAME, ".*.tmp")


def output_folder(output_dir: str, option: str = OUTPUT_FOLDER) -> Path | None:
    """The Fit operator's Output Folder (or another folder setting, ``option``) as an
    absolute path; None when none is given.

    The worker runs in the extension's folder, so a relative path would mean another place
    there: "//" is the .blend's folder, anything else relative is the working folder's.
    Spaces around it are dropped, as around the Python for training: a pasted " /x" is
    /x, not a folder " " in the working folder.
    """
    output_dir = output_dir.strip()
    if not output_dir:
        return None
    deps.check_blend_relative(option, output_dir, "folder")
    return Path(os.path.abspath(os.path.expanduser(bpy.path.abspath(output_dir))))


def fit_folder(context: bpy.types.Context, source: bpy.types.Object, output_dir: str
               ) -> tuple[Path | None, str]:
    """Where a fit of ``source`` writes, and the setting it came from (for messages): the
    Output Folder when given, else the subfolder named for ``source`` of the scene's Fits
    Folder, else None (a new job folder).

    One Fits Folder serves every object, and a refit of one finds its own earlier fit
    there, which check_output_folder lets it replace.
    """
    if output_dir.strip():
        return output_folder(output_dir), OUTPUT_FOLDER
    fits = output_folder(context.scene.curriculum_sdf.fits_folder, FITS_FOLDER)
    if fits is None:
        return None, OUTPUT_FOLDER
    return fits / folder_name(source.name), FITS_FOLDER


def check_fits_folder_names(context: bpy.types.Context,
                            sources: Sequence[bpy.types.Object]) -> None:
    """Refuse ``sources`` when two of them would fit into one subfolder of the scene's
    Fits Folder (``Rock a`` and ``Rock_a``, or names that differ only in case, which some
    disks do not tell apart). run_fit.py calls this before it fits the first of them.

    Checked one by one, each would pass while that folder is still empty, and the second
    would be refused only after the first had trained, as holding another object's fit.
    """
    taken: dict[str, bpy.types.Object] = {}
    for source in sources:
        folder, _option = fit_folder(context, source, "")
        if folder is None:
            return
        other = taken.setdefault(folder.name.casefold(), source)
        if other is not source:
            raise UserError(f"{other.name} and {source.name}: both would fit into {folder}, "
                            f"the {FITS_FOLDER}'s subfolder named for each (names that clean "
                            "up alike, or differ only in case, make one folder name); "
                            "rename one, or pass --out DIR, which gives each its own")


def check_output_folder(folder: Path, overwrite: bool, option: str = OUTPUT_FOLDER
                        ) -> frozenset[str]:
    """``folder`` can be made and written, and holds nothing the fit could replace unless
    it is an earlier job folder of this add-on's or ``overwrite`` says so. Returns the
    names it holds. ``option`` is the setting the folder came from.

    The worker writes there with --overwrite, which would silently replace a final.ply or
    model.pt of the user's own.
    """
    check_not_held(folder, option)  # first: its overwrite would be the wrong advice
    try:
        check_output_dir(folder, overwrite=True, option=option)
        names = frozenset(folder_content(folder))
    except OSError as exc:  # a folder that cannot be listed
        raise UserError(f"{folder}: cannot read it ({exc.strerror or exc})") from None
    ours = {INPUT_MESH, WORKER_LOG} <= names and all(is_fit_output(n, JOB_FILES) for n in names)
    if names and not ours and not overwrite:
        # The panel has no overwrite: there, the files are the user's to move.
        advice = ("move them elsewhere" if option == FITS_FOLDER else
                  "set the operator's overwrite (run_fit: --overwrite)")
        raise UserError(f"{folder}: already holds files and is not an earlier job folder of "
                        "this add-on (the fit would replace any final.ply, model.pt, "
                        f"report.json or stage_N.ply there); choose another {option}, "
                        f"or {advice}")
    return names


def jobs_root() -> Path:
    """Where a fit without an output folder gets its own job folder: the user folder's
    jobs/; UserError, with the way around it, when that cannot be made or written (a
    read-only home)."""
    try:
        root = deps.user_folder("jobs")
        check_writable(root)
    except UserError as exc:
        raise UserError(f"{exc}; set a {FITS_FOLDER} in the sidebar (run_fit: --out DIR)"
                        ) from None
    return root


def job_folder(source_name: str, folder: Path | None = None) -> Path:
    """``folder`` (made if missing) when given, else a fresh folder per fit under
    :func:`jobs_root`."""
    if folder is None:
        safe = folder_name(source_name, 40)
        # mkdtemp: unique even for two fits started within the same second.
        return Path(tempfile.mkdtemp(prefix=f"{safe}-{time.strftime('%Y%m%d-%H%M%S')}-",
                                     dir=jobs_root()))
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{folder}: cannot make it ({exc.strerror or exc})") from None
    return folder


def record_source(folder: Path, source: bpy.types.Object) -> Path:
    """Write into ``folder`` which object its fit is for (SOURCE_RECORD): its name, and the
    library file of a linked one (null for a local one). Returns the file's path."""
    path = folder / SOURCE_RECORD
    write_json(path, {"object": source.name, "library": results.library_of(source) or None})
    return path


def recorded_source(folder: Path) -> tuple[str, str] | None:
    """(name, library; "" for a local object) of the object whose fit ``folder`` holds, as
    :func:`record_source` wrote it; None where there is no record (a folder of an earlier
    version of the add-on) or it is not one."""
    try:
        record = json.loads((folder / SOURCE_RECORD).read_text(encoding="utf-8"))
        name, library = record["object"], record["library"] or ""
    except (OSError, ValueError, TypeError, KeyError):
        return None
    return (name, library) if isinstance(name, str) and isinstance(library, str) else None


def owner_name(owner: tuple[str, str]) -> str:
    """The source ``owner`` (name, library) as refusals name it: a linked object may have the
    name of a local one, whose folder name it makes too."""
    name, library = owner[0], owner[1].removeprefix(results.DELETED_PREFIX)
    return f"{name} (linked from {library})" if library else name


def holds_fit_of(folder: Path, owner: tuple[str, str], option: str) -> UserError:
    """The refusal of ``folder``, which holds the fit of the source ``owner`` (name, library),
    not the one being fitted; ``option`` is the setting the folder came from."""
    return UserError(f"{folder}: holds the fit of {owner_name(owner)}; choose another {option}")


def check_folder_free(source: bpy.types.Object, folder: Path | None,
                      option: str = OUTPUT_FOLDER) -> None:
    """``folder`` (from the setting ``option``) holds no other source's fit, running or
    imported, nor, for a Fits Folder's subfolder, one that its record names as another
    object's (:func:`recorded_source`).

    The worker writes into it with --overwrite: another source's model.pt there would be
    replaced, and that source's Re-extract would then build this one's shape. The record
    speaks for fits this scene knows nothing of: another run's, of a .blend it never saved.
    """
    if folder is None:
        return
    folder = folder.resolve()
    key, ref = results.source_key(source), results.source_of(source)
    for job in jobs.running():
        if job.key != key and job.log_path.parent.resolve() == folder:
            raise folder_busy(folder, option)
    own = False  # whether this source's own results come from there
    for obj in bpy.data.objects:
        if not (results.is_result(obj) and _kept_in(obj, folder)):
            continue
        owner = results.source_of(obj)
        if owner != ref:
            raise holds_fit_of(folder, owner, option)
        own = True
    recorded = recorded_source(folder) if option == FITS_FOLDER else None
    # With results of its own there, the source is the one that fitted it, renamed since
    # to a name that makes the same folder name: as above, its results follow it.
    if recorded not in (None, ref) and not own:
        raise holds_fit_of(folder, recorded, option)


def _kept_in(obj: bpy.types.Object, folder: Path) -> bool:
    """Whether a file the result ``obj`` keeps the path of (its model, its report) is in
    ``folder`` (resolved)."""
    return any(path is not None and path.parent.resolve() == folder
               for path in (results.stored_path(obj, key) for key in results.PATH_KEYS))


def worker_threads(threads: int = -1) -> int:
    """The CPU threads a worker is given (its --threads): ``threads``, or for -1 the
    preference's Training Threads; 0 leaves them unlimited (every CPU, unless the
    environment's OMP_NUM_THREADS says otherwise)."""
    check_threads(threads, "threads", -1, f"; {THREADS_MEANING}")
    if threads != -1:
        return threads
    prefs = deps.preferences()
    preferred = prefs.threads if prefs is not None else 0
    advice = (f"; pass {deps.threads_option}" if deps.threads_option else
              f"; set it in {deps.PREFERENCES} (0: all of them)")
    check_threads(preferred, "Training Threads", 0, advice)
    return preferred


def threads_argv(threads: int) -> list[str]:
    """The worker's --threads for :func:`worker_threads`' answer."""
    return [f"--threads={threads}"] if threads else []


def _ensure_idle(key: str, name: str) -> None:
    """A source runs one job at a time, a fit or a Re-extract of its final: say which."""
    busy = busy_with(key, name)
    if busy:
        raise UserError(busy)


def busy_with(key: str, name: str) -> str:
    """Why the source ``name`` (its job ``key``) can start no job now: "" where it can."""
    if jobs.get(key) is None:
        return ""
    item = properties.progress(key)
    doing = "re-extracting" if item is not None and item.kind == "extract" else "fitting"
    return f"{name}: already {doing} (cancel it first)"


def preset_in_use(preset: dict[str, Any]) -> str:
    """Why ``preset`` (one of presets.available()) is not to be deleted or replaced now: a
    running fit reads its file (its worker, a second or so after Fit, would find it gone or
    changed); "" where none does."""
    for job in jobs.running():
        given = [a.removeprefix("--preset=") for a in job.process.args
                 if isinstance(a, str) and a.startswith("--preset=")]
        # same_folder compares any two paths, however spelled (links, case).
        if given and same_folder(given[0], preset["path"]):
            return (f"a running fit reads preset {preset['name']}; let it end or cancel it "
                    "first")
    return ""


@dataclass(frozen=True)
class FitPlan:
    """A fit's settings resolved against the scene's, the checked mesh to fit and the
    output folder (None: a new job folder), from the setting ``option``. The worker trains
    the preset file ``preset`` with ``overrides``, its steps times ``steps_scale``."""

    preset: str
    steps_scale: float
    schedule: Schedule  # the preset's with the overrides, its steps times steps_scale
    stage_resolution: int
    resolution: int
    device: str
    seed: int
    mesh: Mesh
    folder: Path | None
    # What ``folder`` held when checked: anything new there when the fit takes it was
    # written by another fit meanwhile.
    content: frozenset[str] = frozenset()
    overwrite: bool = False
    option: str = OUTPUT_FOLDER
    threads: int = 0  # the worker's --threads; 0: not limited
    # The warning of the stages steps_scale leaves too short to train (None: none), naming
    # the setting or option it came from.
    short_steps: str | None = None
    # Settings of the preset changed for this fit (`--set` texts), handed to the worker as
    # its --set: report.json then names the preset file itself (null for a built-in).
    overrides: tuple[str, ...] = ()


def fit_schedule(context: bpy.types.Context, preset: str = "", steps_scale: float = 0.0,
                 overrides: Sequence[str] = ()) -> tuple[Schedule, Schedule, float, str | None]:
    """The schedule a fit trains: ``preset`` (else the scene's, with the scene's preview and
    final resolutions) with ``overrides`` (``section.key=value``, as ``python -m core fit
    --set``), then every stage's steps times ``steps_scale`` (0: the scene's Steps ×).

    Returns the preset as loaded, that schedule, the factor, and the warning of the stages
    it leaves too short to train (None: none). UserError for a preset that is not found or
    an override it refuses: run_fit.py asks this before it imports or makes anything.
    """
    settings = context.scene.curriculum_sdf
    loaded = presets.load(preset or settings.preset)
    scaled_by = steps_scale_option if steps_scale else STEPS_SCALE
    steps_scale = properties.as_typed(steps_scale or settings.steps_scale)
    check_scale_steps(STEPS_SCALE, steps_scale)
    # The scene's resolutions go with the scene's preset; an override of them wins.
    base = loaded if preset else replace_settings(
        loaded, "extraction", resolution=settings.stage_resolution,
        final_resolution=settings.resolution)
    # Scaled here, and the worker given the steps scaled (schedule_argv): a stage scaled
    # past the step limit is refused before anything is made.
    schedule, short_steps = scaled_schedule(base, list(overrides), steps_scale, scaled_by)
    return loaded, schedule, steps_scale, short_steps


def check_fit(context: bpy.types.Context, source: bpy.types.Object | None, *,
              preset: str = "", resolution: int = 0, device: str = "SETTINGS",
              seed: int = -1, steps_scale: float = 0.0, output_dir: str = "",
              overwrite: bool = False, threads: int = -1,
              overrides: Sequence[str] = ()) -> FitPlan:
    """Everything that can refuse a fit of ``source``, checked before anything is made.

    Empty/zero/"SETTINGS"/-1 arguments mean "the scene's settings" (for ``output_dir``,
    :func:`fit_folder`; for ``threads``, the preference's: :func:`worker_threads`); a
    ``preset`` given here also brings its own preview and final resolutions; ``overrides``
    change settings of the preset (:func:`fit_schedule`); ``overwrite`` allows an output
    folder holding files that are not an earlier fit's. run_fit.py calls this for every
    object before it fits the first one.
    """
    settings = context.scene.curriculum_sdf
    problem = refusal(source)
    if problem:
        raise UserError(problem)
    _ensure_idle(results.source_key(source), source.name)
    folder, option = fit_folder(context, source, output_dir)
    check_folder_free(source, folder, option)
    if folder is None:
        jobs_root()
        content = frozenset()
    else:
        content = check_output_folder(folder, overwrite, option)
    status = deps.status(wait=True)  # a script's call does not wait for a redraw
    if not status.ok:
        raise UserError(status.problem)
    loaded, schedule, steps_scale, short_steps = fit_schedule(context, preset, steps_scale,
                                                              overrides)
    stage_resolution = schedule.extraction.resolution
    resolution = resolution or schedule.extraction.final_resolution
    check_resolution("final resolution", resolution)
    check_resolution("preview resolution", stage_resolution)
    threads = worker_threads(threads)
    mesh = source_mesh(context, source)
    device = fit_device(context, device)
    # Last: the first answer takes seconds (the training Python imports torch), which a
    # Fit pressed in the interface waited for as a modal, and a script's call waits for
    # here. The worker would refuse it too, but after seconds, in its command line's
    # words, with a job folder.
    python = deps.training_python()
    if device == "CUDA" and not deps.has_cuda(python, wait=True):
        raise UserError(f"Device is CUDA, but the torch of {python.executable} sees no CUDA "
                        "device; set Device to CPU or Auto")
    return FitPlan(loaded.source, steps_scale, schedule, stage_resolution, resolution, device,
                   settings.seed if seed < 0 else seed, mesh, folder, content, overwrite,
                   option, threads, short_steps, tuple(overrides))


def schedule_argv(plan: FitPlan) -> list[str]:
    """The worker's --set options: ``plan``'s overrides, then its steps, scaled already.

    The steps as --set rather than its --scale-steps, which would warn of stages scaled too
    short in the command line's words: Fit says that itself, naming the setting
    (FitPlan.short_steps). After the overrides, as the steps they set scaled.
    """
    scaled = scaled_settings(plan.schedule) if plan.steps_scale != 1.0 else []
    return [f"--set={text}" for text in (*plan.overrides, *scaled)]


def fit_device(context: bpy.types.Context, device: str) -> str:
    """The device a fit uses: ``device``, or the scene's for "SETTINGS"."""
    return context.scene.curriculum_sdf.device if device == "SETTINGS" else device


def start_fit(context: bpy.types.Context, source: bpy.types.Object | None, *, preset: str = "",
              output_dir: str = "", resolution: int = 0, device: str = "SETTINGS",
              seed: int = -1, steps_scale: float = 0.0, overwrite: bool = False,
              threads: int = -1, overrides: Sequence[str] = ()) -> jobs.Job:
    """Check the fit (:func:`check_fit`), start its worker and return the job (not yet pumped)."""
    plan = check_fit(context, source, preset=preset, resolution=resolution, device=device,
                     seed=seed, steps_scale=steps_scale, output_dir=output_dir,
                     overwrite=overwrite, threads=threads, overrides=overrides)
    made = plan.folder is not None and not plan.folder.exists()
    folder = job_folder(source.name, plan.folder)
    mesh_path = folder / INPUT_MESH
    written: list[Path] = []  # what this fit wrote into the folder before its worker
    with contextlib.ExitStack() as held:
        try:
            # Held from here on: while the input is written, then by the worker it is handed
            # to (where the system can hand a lock over) for as long as it runs, so another
            # add-on or run_fit never finds it free in between and replaces the input.
            try:
                lock = held.enter_context(hold_folder(folder))
            except UserError:
                raise folder_busy(folder, plan.option) from None
            if plan.folder is not None and not plan.overwrite:
                # A fit that began after the check and already released the folder (its
                # worker done): this one would replace its files.
                if folder_content(folder) - plan.content:
                    raise folder_busy(folder, plan.option)
            write_ply(mesh_path, plan.mesh.vertices, plan.mesh.faces)
            written.append(mesh_path)
            if plan.folder is not None:
                # Only in a folder given to the fit: one of its own under jobs/ is no other
                # fit's to take.
                written.append(record_source(folder, source))
        except BaseException as exc:
            # Nothing of a fit that never started stays: our own job folder goes, a given
            # one made here if still empty once what this fit wrote went, while it held the
            # folder (not one that existed: another fit may have just made it).
            if made:
                for path in written:
                    path.unlink(missing_ok=True)
            held.close()  # let go first: Windows removes no folder with its lock file open
            if plan.folder is None:
                shutil.rmtree(folder, ignore_errors=True)
            elif made:
                remove_if_empty(folder)
            if isinstance(exc, OSError):
                raise UserError(f"cannot write {exc.filename or mesh_path}: "
                                f"{exc.strerror or exc}") from None
            raise

        python = deps.training_python()
        # Every value joined to its option: one the user names ("-dash", a folder or
        # preset starting with "-") would read as an option of its own.
        argv = [
            # --overwrite: the folder already holds the input mesh and the log written here
            # (and anything else check_output_folder let through).
            python.executable, "-m", "core", "fit", str(mesh_path), f"--out={folder}",
            "--events", "--overwrite", f"--mesh-name={source.name}",
            # Its advice to train longer names what this fit's caller scales the steps by.
            f"--scale-steps-name={steps_scale_option}",
            f"--preset={plan.preset}", *schedule_argv(plan),
            f"--device={plan.device.lower()}",
            f"--seed={plan.seed}", f"--resolution={plan.resolution}",
            f"--stage-resolution={plan.stage_resolution}", *threads_argv(plan.threads),
        ]
        # Side by Side spaces the stages by the mesh fitted (instances too); a job folder
        # made for this fit alone goes if nothing comes of it.
        run = results.FitRun(source, context.scene, context.scene.curriculum_sdf.layout,
                             plan.mesh.vertices, job_folder=folder if plan.folder is None else None)
        if plan.short_steps:  # as the worker's own warnings: shown while it trains, and after
            run.apply({"event": "warning", "message": plan.short_steps})
        return _spawn(run.key, argv, python, folder / WORKER_LOG, run, FIT_OUTPUTS, lock,
                      held.close)


def start_reextract(final: bpy.types.Object, resolution: int, threads: int = -1) -> jobs.Job:
    """Start ``python -m core extract`` on the final object's model at ``resolution``, on
    ``threads`` CPU threads (:func:`worker_threads`)."""
    # Here, not by the worker: a refused try must not leave an extract_N.log behind.
    check_resolution("resolution", resolution)
    threads = worker_threads(threads)
    key = results.job_key(final)
    _ensure_idle(key, results.source_of(final)[0])
    if final.mode == "EDIT":
        raise UserError(reextract_in_edit_mode(final))
    model = results.stored_path(final, results.MODEL_KEY)
    if model is None or not model.is_file():
        raise UserError(f"{final.name}: its model file is missing "
                        f"({model or 'no path stored'})")
    results.mesh_matrix(final)  # a damaged record is refused now, not once it has meshed
    if results.replaced_model(final, model):
        # A refit into the same folder, and then an undo or an older saved version of the
        # file: the folder's model.pt is that refit's, a field of another shape.
        raise UserError(f"{final.name}: its model {model.name} in {model.parent} is no "
                        "longer the one its fit wrote (a later fit into that folder replaced "
                        "it, or it was changed); fit again to re-extract")
    # Absolute: the worker runs in another folder, and a path starting with "-" would read
    # as an option.
    model = Path(os.path.abspath(model))
    out = model.parent / f"final_{resolution}.ply"
    python = deps.training_python()
    # The job folder's own file: Re-extract at a resolution again replaces it.
    argv = [python.executable, "-m", "core", "extract", str(model),
            f"--resolution={resolution}", f"--out={out}", "--overwrite",
            *threads_argv(threads)]
    run = results.ExtractRun(final, out, resolution)
    return _spawn(key, argv, python, model.parent / f"extract_{resolution}.log", run,
                  (out.name,))


def reextract_in_edit_mode(final: bpy.types.Object) -> str:
    """Why Re-extract refuses ``final`` in Edit Mode (its poll and its start)."""
    # Blender writes the edit data back over whatever mesh the object has when Edit Mode
    # ends: a mesh swapped in meanwhile would silently become the old one again.
    return f"{final.name} is in Edit Mode; leave Edit Mode first to re-extract it"


def _spawn(key: str, argv: list[str], python: deps.TrainingPython, log_path: Path,
           run: results.FitRun | results.ExtractRun, writes: tuple[str, ...],
           folder_lock: int | None = None,
           release_lock: Callable[[], None] = lambda: None) -> jobs.Job:
    """Start the worker for ``run``; a worker that cannot start still closes its progress.

    ``writes``: globs of the files the worker writes into its folder (the log's);
    ``folder_lock``: that folder's lock, held here, for the worker to take over;
    ``release_lock`` lets go of it where no worker started.
    """

    # The report already there is an earlier fit's: one left running by a Blender that
    # crashed is that fit's to explain, not this worker's to end.
    earlier_report = file_stamp(log_path.parent / "report.json")

    def on_exit(job: jobs.Job) -> None:
        clear_temporaries(log_path.parent, writes)
        error = run.error or job.error  # the panel's (run.close's) one line
        if not (error or job.cancelled or run.ended()):
            # Exit status 0 without an end: a Python for training that is not the engine
            # (a wrapper script that lost its arguments, say) must not pass for a success.
            error = (f"{job.label} ended (exit status {job.process.returncode}) without "
                     f"reporting a result; its log: {log_path}")
            if isinstance(run, results.FitRun):
                run.job_folder = None  # kept, with the log it names
        if "report.json" in writes and (
                earlier_report is None
                or file_stamp(log_path.parent / "report.json") != earlier_report):
            # A worker that ended without recording it (it died, or ignored a cancel until
            # jobs.Job.stop killed it) left its report running, or, one that died while
            # sampling, none yet: it gets the end the panel shows, in the status the worker
            # writes itself. (A fit cancelled before its report leaves nothing to keep.)
            if job.cancelled:
                mark_ended(log_path.parent, "cancelled")
            elif error:
                mark_ended(log_path.parent, "failed", error, unreported=True)
        if (isinstance(run, results.FitRun) and job.error and not job.cancelled
                and not run.error and job.process.returncode != EXIT_USER):
            # It crashed or was killed rather than refusing the input (its error event,
            # or the command line's exit status for a user's mistake): its own job folder
            # stays, whose log and report say why.
            run.job_folder = None
        try:
            run.close(error, job.cancelled)
        except UserError as exc:  # a record of the result's, edited in Custom Properties
            results.abandon(run, str(exc))
        except Exception as exc:  # a bug in applying it must cost this job only
            traceback.print_exc()
            results.abandon(run, f"internal error while applying the result: {exc}")

    try:
        return jobs.Job(key, argv, cwd=deps.EXTENSION_ROOT, env=python.env,
                        log_path=log_path, on_line=run.handle_line, on_exit=on_exit,
                        folder_lock=folder_lock)
    except UserError as exc:
        # First: the folder is to be removed, which this process's own lock would refuse.
        release_lock()
        run.close(str(exc), cancelled=False)
        raise


def clear_temporaries(folder: Path, writes: tuple[str, ...]) -> None:
    """After a worker exited: the temporaries it left (killed mid-write by the out-of-memory
    killer or kill -9) of the files it writes, ``writes``.

    Only those: the folder may be the user's, with temporary files of their own. And only
    while no other process holds the folder: a command-line fit writing there (into the
    model's folder after a Re-extract, say) would lose the file it is writing.
    """
    try:
        with hold_folder(folder):
            remove_temporaries(folder, writes)
    except (UserError, OSError):
        pass  # held by another writer (or gone): its temporaries are not litter


class _JobOperator:
    """Shared by Fit and Re-extract: background runs wait, interactive ones go modal."""

    _key = ""  # the job's, once started
    _timer: bpy.types.Timer | None = None  # set while modal

    def launch(self, context: bpy.types.Context, job: jobs.Job) -> set[str]:
        self._key = job.key
        if bpy.app.background:
            job.run()
            return self.outcome(job.key)
        jobs.start(job)
        if context.window is None:
            return {"FINISHED"}
        if self._timer is None:  # not modal yet (a Fit that waited for the check is)
            # Only to notice the end and report it; the work is done by jobs.tick.
            self.begin_modal(context, 0.5)
        return {"RUNNING_MODAL"}

    def outcome(self, key: str) -> set[str]:
        """FINISHED, or CANCELLED: with an error report when it failed, without one when the
        user stopped it (what run_fit.py reads as Ctrl+C)."""
        item = properties.progress(key)
        if item is None:
            return {"FINISHED"}
        if item.error:
            self.report({"ERROR"}, item.error)
            return {"CANCELLED"}
        # Both: the status carries notes of its own ("Finished; replaced 3 earlier results").
        # Blender's status bar shows the last report, the Info editor every one.
        self.report({"INFO"}, f"{item.label}: {item.status}")
        if item.warning:
            self.report({"WARNING"}, item.warning)
        run = results.ended_run(key)
        cancelled = run is not None and run.outcome is results.Outcome.CANCELLED
        return {"CANCELLED"} if cancelled else {"FINISHED"}

    def modal(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        job = jobs.get(self._key)
        # The press only: the release of an Esc that cancelled a grab or closed a menu
        # reaches this handler too.
        if job is not None and event.type == "ESC" and event.value == "PRESS":
            job.cancel()
        elif job is not None:
            return {"PASS_THROUGH"}
        self.end_modal(context)
        return self.outcome(self._key)

    def cancel(self, context: bpy.types.Context) -> None:
        """Blender ends the modal itself (a file loaded, the window closed)."""
        self.end_modal(context)

    def begin_modal(self, context: bpy.types.Context, seconds: float) -> None:
        """Go modal, woken by a timer every ``seconds``."""
        wm = context.window_manager
        self._timer = wm.event_timer_add(seconds, window=context.window)
        wm.modal_handler_add(self)

    def end_modal(self, context: bpy.types.Context) -> None:
        context.window_manager.event_timer_remove(self._timer)
        self._timer = None


# How often a Fit pressed while the training Python is being checked looks for the answer.
CHECK_WAIT_SECONDS = 0.1
# The sources (session_uid) that a Fit pressed waits to fit until a check answers: a second
# press is refused (poll) rather than waiting too and then failing as "already fitting".
waiting_fits: set[int] = set()


def awaited_check(context: bpy.types.Context, device: str) -> str:
    """What Fit, pressed now to fit on ``device`` ("SETTINGS": the scene's), waits for as a
    modal: deps.CHECKING (the training Python) or deps.CHECKING_CUDA (whether its torch sees
    CUDA, which imports torch: seconds), or "" when it can fit or refuse at once.

    In execute it would freeze Blender until the answer, up to deps.PROBE_SECONDS for a
    Python that hangs and deps.TORCH_PROBE_SECONDS for its torch. Only the interface
    (invoke, with a window) waits so: a script's call (execute) and background Blender wait
    in execute, since their next line expects the fit to be running, and they have nothing
    to draw meanwhile.
    """
    if context.window is None:
        return ""
    status = deps.status()
    if status.checking:
        return deps.CHECKING
    # Only a Python that runs is asked about CUDA: of one that does not, Fit says so at once.
    if (status.ok and fit_device(context, device) == "CUDA"
            and deps.checking_cuda(deps.training_python())):
        return deps.CHECKING_CUDA
    return ""


# The operators' override of the preference's Training Threads.
THREADS_DESCRIPTION = f"CPU threads the worker may use ({THREADS_MEANING})"


def waiting_line(awaited: str) -> str:
    """The status bar's line while Fit waits for ``awaited`` (see :func:`awaited_check`)."""
    return f"{awaited} Fit starts once it answers (Esc cancels)"


class OBJECT_OT_curriculum_sdf_fit(_JobOperator, bpy.types.Operator):
    """Fit a neural SDF to the active mesh, one new object per curriculum stage"""

    bl_idname = "object.curriculum_sdf_fit"
    bl_label = "Fit"
    bl_options = {"REGISTER"}

    preset: StringProperty(name="Preset", description="Preset name or TOML path ('' = panel)")
    output_dir: StringProperty(name=OUTPUT_FOLDER, subtype="DIR_PATH",
                               description="Where the worker writes ('' = a new job folder)",
                               options=deps.BLEND_RELATIVE)
    # Soft limits only, here and in Re-extract (resolution, threads): a script's 5000 is
    # refused with the range like its 4, not clamped into a 1024³ run.
    resolution: IntProperty(name="Final Resolution", default=0, soft_min=0,
                            soft_max=MAX_RESOLUTION, description="Final mesh grid (0 = settings)")
    device: EnumProperty(name="Device", items=_OVERRIDE_DEVICE, default="SETTINGS")
    seed: IntProperty(name="Seed", default=-1, min=-1, description="-1 = settings")
    steps_scale: FloatProperty(name="Steps ×", default=0.0, soft_min=0.0, soft_max=10.0,
                               description="Multiplies every stage's steps (0 = settings)")
    threads: IntProperty(name="Threads", default=-1, soft_min=-1,
                         description=THREADS_DESCRIPTION)
    # SKIP_SAVE: a script's overrides must not come back in a later press of the panel's Fit.
    overrides: StringProperty(
        name="Overrides", options={"SKIP_SAVE"},
        description="Settings of the preset changed for this fit, one SECTION.KEY=VALUE a "
                    "line, as python -m core fit --set (e.g. network.width=128)")
    overwrite: BoolProperty(
        name="Overwrite", default=False,
        description="Let the fit write into an Output Folder that holds other files, "
                    "replacing any final.ply, model.pt, report.json and stage meshes there")

    _source_uid = 0  # what a Fit that waits for the check fits: the object active at the press

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        status = deps.status()
        # Still checking: a script's call must not fail for that, and execute() waits for
        # the answer (the panel says it is checking meanwhile).
        if not status.ok and not status.checking:
            cls.poll_message_set(status.problem)
            return False
        # What execute() would refuse without reading the mesh: no object, a camera, a
        # result (fitting a fit is almost surely a slip), a result in Edit Mode.
        active = context.active_object
        problem = refusal(active)
        if problem:
            cls.poll_message_set(problem)
            return False
        if active.session_uid in waiting_fits:
            cls.poll_message_set(f"Fit of {active.name} is waiting for the check of the Python "
                                 "for training and starts once it answers (Esc cancels it)")
            return False
        busy = busy_with(results.job_key(active), active.name)
        if busy:
            cls.poll_message_set(busy)
            return False
        return True

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        awaited = awaited_check(context, self.device)
        if not awaited:
            return self.execute(context)
        self._source_uid = context.active_object.session_uid
        waiting_fits.add(self._source_uid)
        self.begin_modal(context, CHECK_WAIT_SECONDS)
        context.workspace.status_text_set(waiting_line(awaited))
        return {"RUNNING_MODAL"}

    def modal(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        if self._key:  # fitting
            return super().modal(context, event)
        if event.type == "ESC" and event.value == "PRESS":  # as the running fit's modal
            self.end_modal(context)
            self.report({"INFO"}, "Fit cancelled: the Python for training was still being "
                                  "checked")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}  # the fit starts on a tick, never on the user's input
        awaited = awaited_check(context, self.device)
        if awaited:  # the Python's check may have answered, and CUDA's begun
            context.workspace.status_text_set(waiting_line(awaited))
            return {"PASS_THROUGH"}
        self.end_wait(context)
        # The object active when Fit was pressed (gone: Fit says to select one).
        outcome = self.fit(context, results.find_by_uid(self._source_uid))
        if "RUNNING_MODAL" not in outcome:
            self.end_modal(context)
        return outcome

    def end_wait(self, context: bpy.types.Context) -> None:
        """The check answered, or the wait ends: its line goes, Fit may be pressed again."""
        context.workspace.status_text_set(None)
        waiting_fits.discard(self._source_uid)

    def end_modal(self, context: bpy.types.Context) -> None:
        if not self._key:  # still waiting for the check
            self.end_wait(context)
        super().end_modal(context)

    def execute(self, context: bpy.types.Context) -> set[str]:
        return self.fit(context, context.active_object)

    def fit(self, context: bpy.types.Context, source: bpy.types.Object | None) -> set[str]:
        try:
            job = start_fit(
                context, source, preset=self.preset, output_dir=self.output_dir,
                resolution=self.resolution, device=self.device, seed=self.seed,
                steps_scale=self.steps_scale, overwrite=self.overwrite, threads=self.threads,
                # Blank lines skipped: a script's triple-quoted text has them at its ends.
                overrides=[line for line in self.overrides.splitlines() if line.strip()],
            )
        except UserError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report_others(context, source)
        return self.launch(context, job)

    def report_others(self, context: bpy.types.Context, source: bpy.types.Object) -> None:
        """Say that other selected objects that could be fitted are not.

        One fit per press, of the active object, as Cancel, Re-extract and the panel's
        progress follow the active object: several workers at once would share the CPU or
        the GPU's memory, and an Output Folder holds one fit.
        """
        others = sum(1 for obj in context.selected_objects
                     if obj != source and not refusal(obj))
        if others:
            some = (f"{others} other selected objects are" if others > 1
                    else "1 other selected object is")
            self.report({"WARNING"}, f"Fitting {source.name} (the active object; {some} not "
                                     "fitted: make each active and Fit it)")


class OBJECT_OT_curriculum_sdf_reextract(_JobOperator, bpy.types.Operator):
    """Build the final mesh again from the trained model at another resolution"""

    bl_idname = "object.curriculum_sdf_reextract"
    bl_label = "Re-extract"
    bl_options = {"REGISTER"}

    resolution: IntProperty(name="Resolution", default=0, soft_min=0, soft_max=MAX_RESOLUTION,
                            description="Marching-cubes grid (0 = the panel's final resolution)")
    threads: IntProperty(name="Threads", default=-1, soft_min=-1,
                         description=THREADS_DESCRIPTION)

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        final = results.final_for(context.active_object)
        if final is None:
            cls.poll_message_set("Fit the active object first (no final result with a model)")
            return False
        if final.mode == "EDIT":
            cls.poll_message_set(reextract_in_edit_mode(final))
            return False
        busy = busy_with(results.job_key(final), results.source_of(final)[0])
        if busy:
            cls.poll_message_set(busy)
            return False
        return True

    def execute(self, context: bpy.types.Context) -> set[str]:
        final = results.final_for(context.active_object)
        resolution = self.resolution or context.scene.curriculum_sdf.resolution
        try:
            job = start_reextract(final, resolution, self.threads)
        except UserError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        if results.redo_available():
            # Pressed back in the undo history: a change, like any other made there, so the
            # redo steps end here, and the new mesh can be a step of its own when it comes.
            results.push_undo(f"Re-extract of {final.name}")
        return self.launch(context, job)


class OBJECT_OT_curriculum_sdf_cancel(bpy.types.Operator):
    """Stop the active object's fit; the stages already imported stay"""

    bl_idname = "object.curriculum_sdf_cancel"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return jobs.get(results.job_key(context.active_object)) is not None

    def execute(self, context: bpy.types.Context) -> set[str]:
        jobs.get(results.job_key(context.active_object)).cancel()
        return {"FINISHED"}


class SCENE_OT_curriculum_sdf_preset_save(bpy.types.Operator):
    """Save the current schedule (its steps times Steps ×) and resolutions as a preset of your
    own"""

    bl_idname = "scene.curriculum_sdf_preset_save"
    bl_label = "Save Preset"

    name: StringProperty(name="Name")

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        self.name = f"{context.scene.curriculum_sdf.preset}_custom"
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context: bpy.types.Context) -> set[str]:
        settings = context.scene.curriculum_sdf
        scale = properties.as_typed(settings.steps_scale)
        try:
            presets.check_save_name(self.name)  # before a chosen preset that does not load
            # The steps as a fit would train them: choosing the preset gives what ran.
            base = presets.load(settings.preset)
            schedule = apply_overrides(base, [], scale)
            schedule = replace_settings(
                schedule, "extraction", resolution=settings.stage_resolution,
                final_resolution=settings.resolution,
            )
            if scale != 1.0:  # the base's words would tell of steps it no longer has
                schedule = replace(
                    schedule, description=f"{base.name} with its steps × {scale:g} "
                                          f"({schedule.total_steps:,} steps)")
            taken = presets.find(self.name)
            busy = preset_in_use(taken) if taken is not None else ""
            if busy:
                raise UserError(busy)
            path, replaced = presets.save(schedule, self.name)
        except UserError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        settings.preset = path.stem
        message = f"{'Replaced' if replaced else 'Saved'} preset {path.stem} ({path})"
        if scale != 1.0:
            # The preset now holds the scaled steps: left as it was, the factor would scale
            # them twice.
            settings.steps_scale = 1.0
            message += f" with its steps × {scale:g}; Steps × is back to 1"
        self.report({"INFO"}, message)
        return {"FINISHED"}


class SCENE_OT_curriculum_sdf_preset_delete(bpy.types.Operator):
    """Delete the selected preset (only your own, saved by Save Preset; built-ins stay)"""

    bl_idname = "scene.curriculum_sdf_preset_delete"
    bl_label = "Delete Preset"

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        preset = presets.find(context.scene.curriculum_sdf.preset)
        if preset is None:
            cls.poll_message_set("The chosen preset is not there")
            return False
        problem = presets.undeletable(preset) or preset_in_use(preset)
        if problem:
            cls.poll_message_set(problem)
            return False
        return True

    def execute(self, context: bpy.types.Context) -> set[str]:
        settings = context.scene.curriculum_sdf
        name = settings.preset
        try:
            presets.delete(name)
        except UserError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        # Choosing a preset sets its resolutions; the user's stay.
        resolutions = settings.stage_resolution, settings.resolution
        settings.preset = presets.DEFAULT
        settings.stage_resolution, settings.resolution = resolutions
        self.report({"INFO"}, f"Deleted preset {name}")
        return {"FINISHED"}


CLASSES = [
    OBJECT_OT_curriculum_sdf_fit,
    OBJECT_OT_curriculum_sdf_reextract,
    OBJECT_OT_curriculum_sdf_cancel,
    SCENE_OT_curriculum_sdf_preset_save,
    SCENE_OT_curriculum_sdf_preset_delete,
]
