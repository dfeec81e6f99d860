"""Fit Curriculum SDF headless with the extension's own operator, then save, export, render.

    blender -b [FILE.blend] --python run_fit.py -- [options]
    python run_fit.py [FILE.blend] [options]          (where bpy is importable as a module)

Both take the same options and behave the same. Fits every --object (default: the selected
mesh objects, else the active one), every mesh of --mesh FILE, or Suzanne (--demo), through
``object.curriculum_sdf_fit``: the objects, names and custom properties are the add-on's.
One line per stage goes to stdout, a step progress bar too when it is a terminal; warnings
and errors go to stderr. User errors print one line ``error: ...`` and exit 2, before any
folder is made or any training starts; a fit that fails, or a result that cannot be written
where asked, exits 1; Ctrl+C, SIGTERM or SIGHUP prints ``cancelled`` and exits 130; a reader of
stdout that goes away (``| head``) stops the run as a cancel, exit 141.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import io
import itertools
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # bpy is imported lazily: `run_fit.py --help` must not need it
    import bpy

ROOT = Path(__file__).resolve().parent
# The name Blender gives an add-on installed from a folder (an extension gets bl_ext.<repo>.…).
PACKAGE = "curriculum_sdf"
EXIT_OK, EXIT_FAILED, EXIT_USER = 0, 1, 2
EXIT_CANCELLED = 130  # 128 + SIGINT, as `python -m core fit` and shells report Ctrl+C
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, as `python -m core` and a tool killed by the pipe

# Blender's own importers, by file extension: (operator module, operator name).
IMPORTERS = {
    ".obj": ("wm", "obj_import"),
    ".ply": ("wm", "ply_import"),
    ".stl": ("wm", "stl_import"),
    ".glb": ("import_scene", "gltf"),
    ".gltf": ("import_scene", "gltf"),
}
# glTF keeps vertices in single precision itself (Blender loses nothing of them), and the
# engine's reading applies its node transforms, which Blender keeps apart in object matrices.
SINGLE_PRECISION_FILES = (".glb", ".gltf")

# How far Blender's single-precision vertices (rounding grows with the distance from the
# origin) lie from a mesh file's own, relative to the mesh's bounding-box diagonal. A cell of
# the finest grid a fit extracts (1024³) is 0.6 to 1e-3 of it, so from 1e-3 on the fit is of
# a visibly different shape: refused. From a tenth of that on it is said. A mesh near the
# origin is ~1e-7 off: only one about a thousand times its size away is warned about.
FLOAT32_WARN, FLOAT32_REFUSE = 1e-4, 1e-3
# The sizes single precision holds a mesh at: beyond its largest number, or so small that
# its vertices run into its smallest (1.2e-38, with 7 digits), no move toward the origin
# helps; the mesh needs scaling.
FLOAT32_SIZES = (1e-30, 3.4e38)

# In the Python that trains (Blender's own may lack trimesh): reads each mesh file named
# after the engine's folder as `python -m core fit` does, and prints a JSON list, per file
# up to the first refused one, of its one-line refusal or how far single precision moves
# its vertices ("moved"), its size ("size": the diagonal) and its farthest coordinate.
ENGINE_READ = """\
import json, sys
sys.path.insert(0, sys.argv[1])
import numpy as np
from core.errors import UserError, one_line
from core.mesh import load_mesh
answers = []
for path in sys.argv[2:]:
    try:
        mesh = load_mesh(path)
        v = mesh.vertices
    except UserError as exc:
        answers.append({"error": one_line(exc)})
        break
    answers.append({"moved": float(np.linalg.norm(v - v.astype(np.float32), axis=1).max()),
                    "size": float(np.linalg.norm(np.ptp(v, axis=0))),
                    "far": float(np.abs(v).max()), "faces": len(mesh.faces)})
print(json.dumps(answers))
"""


class ScriptError(Exception):
    """A one-line problem with the command line, the scene or a file (exit 2)."""


class FitFailed(Exception):
    """A fit that started and did not finish, or its results that could not be written
    (exit 1, not a usage problem: the checks before any fit passed)."""


class FitCancelled(Exception):
    """The user stopped the run (Ctrl+C) and the worker with it (exit 130)."""


class StdoutClosed(FitCancelled):
    """Whoever read stdout went away (``run_fit.py … | head -2``, a farm's log collector
    that died): the run stops as a cancel, as a tool killed by SIGPIPE would (exit 141)."""


class Log:
    """The run's lines on stdout, which may lose its reader at any write.

    A write that finds the pipe closed points stdout at the null device, so that no later
    write, nor Python's flush at exit, fails again, and the run stops (StdoutClosed).
    """

    def __init__(self) -> None:
        self.closed = False

    def say(self, text: str) -> None:
        """One line on stdout; StdoutClosed where nobody reads it any more."""
        if not self.closed:
            try:
                print(text, flush=True)
                return
            except BrokenPipeError:
                self.lost()
            except OSError as exc:
                self.unwritable(exc)
                return
        raise StdoutClosed

    def unwritable(self, exc: OSError) -> None:
        """stdout is a file that takes no more (a full disk), or a terminal gone (a hang-up):
        the run goes on without it, saying so once on stderr, as its outputs are what it is
        for."""
        to_null(1)
        to_stderr(f"warning: stdout cannot be written ({exc.strerror or exc}); the run goes "
                  "on without it")

    def tell(self, text: str) -> None:
        """One line on stdout, or where that has no reader, on stderr: for what must reach
        someone whatever happened (a cancelled fit's folder)."""
        try:
            self.say(text)
        except StdoutClosed:
            to_stderr(text)

    def lost(self) -> None:
        """stdout's reader went away: from now on it writes to the null device."""
        self.closed = True
        to_null(1)


LOG = Log()


def to_stderr(text: str) -> None:
    """One line on stderr, where it can go: a closed stderr (``2>&-``), or one whose reader
    went away with stdout's (``2>&1 | head``), must not turn the run's end into a traceback
    or another exit status. (With no stderr, Python's print would write to stdout.)"""
    if sys.stderr is None:
        return
    try:
        print(text, file=sys.stderr, flush=True)
    except (OSError, ValueError):
        to_null(2)  # nor at Python's flush at exit


def to_null(fd: int) -> None:
    """Point the descriptor ``fd`` at the null device: what is written there goes nowhere,
    and fails no more."""
    with contextlib.suppress(OSError):
        null = os.open(os.devnull, os.O_RDWR)
        if null != fd:
            os.dup2(null, fd)
            os.close(null)


def open_standard_descriptors() -> None:
    """Give a closed stdin, stdout or stderr (``2>&-``) the null device: else the next file
    opened takes its number, and a copy made of another for a while (os.dup) lands there,
    sending stdout into a temporary file, or Blender's messages into a report."""
    for fd in (0, 1, 2):
        try:
            os.fstat(fd)
        except OSError:
            to_null(fd)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not the usage block
        raise ScriptError(message)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="run_fit.py",
        description="Fit a neural SDF to mesh objects with Curriculum DeepSDF (headless).",
        epilog="In Blender: blender -b [FILE.blend] --python run_fit.py -- [options]. "
               "Exit status: 0 all done; 1 a fit failed, or a result could not be written "
               "where asked; 2 a mistake, found before anything was made; 130 cancelled "
               "(Ctrl+C, SIGTERM, SIGHUP); 141 stdout was closed (| head), a cancel too.",
    )
    parser.add_argument("blend", nargs="?", help=".blend file to open first")
    parser.add_argument("--scene", metavar="NAME",
                        help="the scene to fit in, and the one --save saves as active "
                             "(default: the one the .blend opens with)")
    parser.add_argument("--object", action="append", default=[], metavar="NAME",
                        help="object to fit: a mesh, or a curve, surface, text or metaball "
                             "(repeatable; default: the selected meshes, else the active "
                             "object); a linked one also as 'NAME [LIBRARY]', Blender's full "
                             "name, e.g. 'Rock [lib.blend]', where a local one has its name")
    parser.add_argument("--mesh", action="append", default=[], metavar="PATH",
                        help="import OBJ, PLY, STL or GLB/glTF and fit its meshes (repeatable; "
                             "an empty scene when no .blend is open)")
    parser.add_argument("--demo", action="store_true",
                        help="add Blender's Suzanne and fit it (an empty scene when no "
                             ".blend is open, so the default cube stays out of it)")
    parser.add_argument("--preset", default="", metavar="NAME|FILE",
                        help="preset name or TOML file (default: the scene's setting)")
    parser.add_argument("--resolution", type=int, metavar="N",
                        help="final mesh grid (default: --preset's, else the scene's Final "
                             "Resolution)")
    parser.add_argument("--scale-steps", type=float, metavar="X",
                        help="multiply every stage's steps (default: the scene's Steps ×)")
    parser.add_argument("--set", action="append", default=[], dest="overrides",
                        metavar="SECTION.KEY=V",
                        help="override a setting of the preset, e.g. training.batch=4096 or "
                             "stages.lambda=0.2 for every stage (repeatable; as `python -m "
                             "core fit --set`)")
    parser.add_argument("--stage-resolution", type=int, metavar="N",
                        help="each stage's mesh grid (default: --preset's, else the scene's "
                             "Preview Resolution)")
    parser.add_argument("--precision", choices=("auto", "fp32", "bf16"),
                        help="number format for training (default: the preset's)")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--seed", type=int, metavar="N")
    parser.add_argument("--threads", type=int, metavar="N",
                        help="CPU threads for the worker's torch, numba and BLAS, 1 up to the "
                             "CPUs this process may use (as `python -m core fit --threads`; "
                             "default: the add-on preference Training Threads)")
    parser.add_argument("--python", metavar="PATH",
                        help="the Python with torch that trains (sets the add-on preference "
                             "for this run; default: the preference, else this Python)")
    parser.add_argument("--layout", choices=("overlay", "side-by-side"),
                        help="where stage objects go (default: the scene's setting)")
    parser.add_argument("--save", metavar="OUT.blend",
                        help="save the scene when all fits succeed; where another run wrote "
                             "the file meanwhile, beside it instead (OUT.OBJECT.blend, exit 1)")
    parser.add_argument("--export-dir", metavar="DIR",
                        help="the worker's job folder: stage PLYs, final.ply, model.pt, "
                             "report.json (one subfolder per object when fitting several)")
    parser.add_argument("--render", metavar="FILE.png",
                        help="render a contact sheet of the source and every stage")
    parser.add_argument("--out", metavar="DIR",
                        help="all of it: DIR/scene.blend, DIR/meshes/, DIR/contact_sheet.png")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace existing --save/--render files and write into a "
                             "non-empty --out/--export-dir")
    return parser


def script_args(argv: Sequence[str], inside_blender: bool) -> list[str]:
    """Blender passes a script its own arguments after ``--``; plain Python after argv[0]."""
    if "--" in argv:
        return list(argv[argv.index("--") + 1:])
    return [] if inside_blender else list(argv[1:])


FileStamp = tuple[int, int, int, int]


def file_stamp(path: Path) -> FileStamp | None:
    """What tells one version of the file ``path`` from another (device, inode, size,
    modification time); None where there is none. Blender, and run_fit's --save, write a new
    file over the old one by renaming it, which makes a new inode each time."""
    try:
        found = path.stat()
    except OSError:  # none there, or a path the system refuses: nothing to compare
        return None
    return found.st_dev, found.st_ino, found.st_size, found.st_mtime_ns


@dataclass(frozen=True)
class Outputs:
    save: Path | None
    export_dir: Path | None
    render: Path | None
    new_folders: tuple[Path, ...] = ()  # output folders this run would create
    out: Path | None = None
    folder_option: str = "--out"  # the option export_dir comes from, for messages
    # The --save file as this run found it before it opened anything (file_stamp; None:
    # none there): a file that differs when the scene is saved was written by another run.
    save_found: FileStamp | None = None

    def remove_empty_new_folders(self, session: Session) -> None:
        """After a failed run: no empty folder of ours is left behind."""
        for folder in self.new_folders:  # innermost first
            session.fileutil.remove_if_empty(folder)

    @property
    def folders(self) -> list[tuple[Path, str]]:
        """(folder, option) of the output folders given, --out before the folder of the
        fit's files (--export-dir, or --out's meshes/)."""
        return [(folder, option) for folder, option in ((self.out, "--out"),
                                                        (self.export_dir, self.folder_option))
                if folder is not None]

    @property
    def files(self) -> list[tuple[Path, str]]:
        """(file, option) of the output files given."""
        return [(file, option) for file, option in ((self.save, "--save"),
                                                    (self.render, "--render"))
                if file is not None]

    def check_existing(self, session: Session, overwrite: bool) -> None:
        """Every output can be written, and what exists is only replaced when asked to
        (--overwrite): a non-empty folder, a file (the .blend that was opened, say).

        By the engine's own checks, not copies: its idea of "empty" (a lock file a fit
        leaves on Windows is no content) must be run_fit's too. They need the extension's
        modules, hence after from_args; still before any folder is made.
        """
        # First whether each can be made and written, --out first (a file given as --out is
        # named as given), and whether another fit holds it, where the advice of --overwrite
        # would be no help; then what each holds, the folder of the fit's files first, so
        # that its refusal names the state of the fit there (a cancelled one, say), also
        # where that is --out's meshes/.
        passes = [(folder, option, True) for folder, option in self.folders]
        if not overwrite:
            passes += [(folder, option, False) for folder, option in reversed(self.folders)]
        for folder, option, any_content in passes:
            try:
                if any_content:
                    session.fileutil.check_not_held(folder, option)
                session.fileutil.check_output_dir(folder, any_content, option)
            except session.errors.UserError as exc:
                refusal = str(exc) if any_content else held_fits(session, folder, exc)
                raise ScriptError(f"{option} {refusal}") from None
        for file, option in self.files:
            if file.exists() and not overwrite:
                raise ScriptError(f"{option} {file}: already exists; "
                                  "choose another file or pass --overwrite")
            # A folder that cannot take the file fails now, not after the fit.
            try:
                session.fileutil.check_writable(file, file.parent)
            except session.errors.UserError as exc:
                raise ScriptError(f"{option} {exc}") from None

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> Outputs:
        """--out fills in what --save/--export-dir/--render leave out."""
        out = Path(args.out).resolve() if args.out else None

        def pick(given: str | None, default: str) -> Path | None:
            return Path(given).resolve() if given else (out / default if out else None)

        export_dir = pick(args.export_dir, "meshes")
        # With the folders above them that are not there either (--out a/b in an empty
        # folder makes a too), deepest first.
        missing = {f for folder in (export_dir, out) if folder is not None
                   for f in (folder, *folder.parents) if not f.exists()}
        new_folders = tuple(sorted(missing, key=lambda f: len(f.parts), reverse=True))
        save = pick(args.save, "scene.blend")
        outputs = cls(save, export_dir, pick(args.render, "contact_sheet.png"), new_folders,
                      out, "--export-dir" if args.export_dir else "--out",
                      file_stamp(save) if save is not None else None)
        if outputs.save is not None and outputs.save.suffix.lower() != ".blend":
            raise ScriptError(f"--save {outputs.save}: the file name must end in .blend")
        if outputs.render is not None and outputs.render.suffix.lower() != ".png":
            # The sheet is always PNG: a .jpg name would hold PNG data.
            raise ScriptError(f"--render {outputs.render}: the file name must end in .png")
        named = {"--save": "the scene (--save)" if args.save else "--out's scene.blend",
                 "--render": ("the contact sheet (--render)" if args.render
                              else "--out's contact_sheet.png")}
        for file, option in outputs.files:
            for folder, folder_option in outputs.folders:
                # Found only after the fit, when the file cannot be saved.
                if file == folder or file in folder.parents:
                    where = "is also" if file == folder else "lies inside"
                    raise ScriptError(f"{folder_option} {folder}: {where} the path of "
                                      f"{named[option]}; give each output a path of its own")
            if file.is_dir():
                raise ScriptError(f"{option} {file}: is a folder")
        return outputs


def held_fits(session: Session, folder: Path, refusal: Exception) -> str:
    """The engine's ``refusal`` of the non-empty ``folder``, naming the object whose fit it
    holds where its ``source.json`` says (``already holds files (a complete fit of Box)``),
    or where it holds none of its own, the state of the fits in its subfolders: one per
    object of a run that fitted several (``(Ball: a cancelled fit; Box: a complete fit)``),
    which the engine, looking at ``folder`` alone, can only call "an earlier fit?"."""
    fileutil, message = session.fileutil, str(refusal)
    said = f"({fileutil.folder_holds(folder)})"
    if said not in message:  # refused for something else: not a folder, not writable
        return message
    if fileutil.fit_status(folder) is not None:
        owner = session.operators.recorded_source(folder)
        if owner is None:
            return message
        # "a complete fit of Box", "a fit of Box that was interrupted: …"
        whose = f"fit of {session.operators.owner_name(owner)}"
        better = re.sub(r"\bfit\b", lambda _: whose, said, count=1)
    else:
        states = [f"{sub.name}: {fileutil.folder_holds(sub)}"
                  for sub in sorted(p for p in folder.iterdir() if p.is_dir())
                  if fileutil.fit_status(sub) is not None]
        if not states:
            return message
        better = f"({'; '.join(states)})"
    return message.replace(said, better, 1)


class _RepoFinder(importlib.abc.MetaPathFinder):
    """Imports this checkout as package ``curriculum_sdf``, as Blender imports an add-on."""

    def find_spec(self, name: str, path: object = None,
                  target: object = None) -> importlib.machinery.ModuleSpec | None:
        if name != PACKAGE:
            return None
        return importlib.util.spec_from_file_location(
            name, ROOT / "__init__.py", submodule_search_locations=[str(ROOT)])


def extension_package() -> str:
    """The package of the enabled extension, enabling this checkout when none is.

    An installed and enabled Curriculum SDF extension (``bl_ext.<repo>.curriculum_sdf``)
    is used as it is; otherwise the checkout is enabled with ``addon_utils`` like any
    add-on, so it gets its preferences and registers exactly as in the interactive case.
    """
    import addon_utils
    import bpy

    operator = getattr(bpy.types, "OBJECT_OT_curriculum_sdf_fit", None)
    if operator is not None:
        return operator.__module__.rpartition(".addon.")[0]
    if not any(isinstance(f, _RepoFinder) for f in sys.meta_path):
        sys.meta_path.append(_RepoFinder())

    def fail(exc: BaseException) -> None:
        raise exc

    addon_utils.enable(PACKAGE, default_set=True, handle_error=fail)
    return PACKAGE


def check_mesh_files(session: Session, paths: Sequence[str]) -> dict[str, int]:
    """Refuse what ``python -m core fit`` refuses of each --mesh file, in its words, before
    Blender imports any: Blender's importers take a NaN for 0 and keep single precision.
    The triangles the engine reads in each file, by path.

    One subprocess for all of them: its start and the engine's imports are most of the cost.
    """
    for path in paths:
        if Path(path).suffix.lower() == ".off":
            raise ScriptError(f"--mesh {path}: an OFF file, which Blender cannot import; fit "
                              f"it with `python -m core fit {shlex.quote(path)}`")
        if Path(path).suffix.lower() not in IMPORTERS:
            raise ScriptError(f"--mesh {path}: unsupported file type "
                              f"(use {', '.join(sorted(IMPORTERS))})")
        session.fileutil.check_input_file(path, "--mesh")
    if not paths:
        return {}
    python = session.deps.training_python()
    # From our working folder, so that a relative path is named as the user gave it.
    result = subprocess.run(
        [python.executable, "-c", ENGINE_READ, str(session.deps.EXTENSION_ROOT), *paths],
        env=python.env, capture_output=True, text=True, creationflags=session.deps.popen_flags())
    try:
        answers = json.loads(result.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        last = (result.stderr.strip().splitlines() or [f"exit status {result.returncode}"])[-1]
        raise FitFailed(f"--mesh: the engine could not read the files ({last})") from None
    for path, answer in zip(paths, answers, strict=False):
        if "error" in answer:
            raise ScriptError(answer["error"])
        if Path(path).suffix.lower() not in SINGLE_PRECISION_FILES:
            check_precision(path, answer["moved"], answer["size"], answer["far"])
    return {path: answer["faces"] for path, answer in zip(paths, answers, strict=True)}


def check_precision(path: str, moved: float, size: float, far: float) -> None:
    """Refuse a mesh that Blender's single precision would distort, warn of a slight change.

    ``moved``: the largest distance between a vertex and its single-precision copy; ``size``:
    the mesh's bounding-box diagonal; ``far``: its largest coordinate.
    """
    share = moved / size
    if share <= FLOAT32_WARN:
        return
    low, high = FLOAT32_SIZES
    if not (far <= high and size >= low):
        raise ScriptError(f"--mesh {path}: its size ({size:.3g} across, coordinates up to "
                          f"{far:.3g}) is beyond what Blender's single-precision vertices hold "
                          f"({low:g} to {high:g}); fit the file with `python -m core fit "
                          f"{shlex.quote(path)}` (double precision) or scale the mesh")
    cause = (f"--mesh {path}: it lies far from the origin for its size (coordinates up to "
             f"{far:.3g}, {size:.3g} across), and Blender keeps vertices in single precision:")
    way_out = (f"fit the file with `python -m core fit {shlex.quote(path)}` (double precision) "
               "or move the mesh near the origin")
    if share > FLOAT32_REFUSE:
        raise ScriptError(f"{cause} it would move them by up to {moved:.2g} "
                          f"({100 * share:.2g}% of its size); {way_out}")
    to_stderr(f"warning: {cause} it moves them by up to {moved:.2g} ({100 * share:.2g}% of "
              f"its size), and the fit and its figures follow the moved mesh; for the exact "
              f"one, {way_out}")


def import_meshes(path: str, engine_faces: int) -> list[str]:
    """Import ``path`` with Blender's own importer; the names of the new mesh objects.
    ``engine_faces``: the triangles the engine reads in it, which the import is held to."""
    import bpy
    import numpy as np

    file = Path(path)
    importer = IMPORTERS[file.suffix.lower()]
    before = set(bpy.data.objects)
    try:
        with INTERRUPT.deferred(), native_output() as said:
            getattr(getattr(bpy.ops, importer[0]), importer[1])(filepath=str(file.resolve()))
    except RuntimeError as exc:
        raise ScriptError(f"--mesh {path}: cannot read it ({_one_line(exc)})") from None
    new = [o for o in bpy.data.objects if o not in before and o.type == "MESH"]
    if not new:
        complaint = first_complaint(said.getvalue())
        raise ScriptError(f"--mesh {path}: no mesh could be read from it"
                          + (f" ({complaint})" if complaint else ""))
    triangles = 0
    for obj in new:
        corners = np.empty(len(obj.data.polygons), dtype=np.int64)
        obj.data.polygons.foreach_get("loop_total", corners)
        triangles += int((corners - 2).sum())
    if not triangles:
        # Blender's importer is the one that fails (its STL reader takes keywords in lower
        # case only): the engine read faces.
        raise ScriptError(f"--mesh {path}: Blender's importer read no faces from it, though "
                          f"the engine reads it; fit it with `python -m core fit "
                          f"{shlex.quote(path)}`")
    if file.suffix.lower() == ".stl" and triangles != engine_faces:
        # Blender's STL importer keeps one of each set of triangles on the same corners,
        # either way round, where the engine keeps repeats facing each way and leaves out a
        # part doubled back to back: the two meshes differ, and the fit is of Blender's.
        to_stderr(f"warning: --mesh {path}: Blender's importer read {triangles:,} triangles "
                  f"where the engine reads {engine_faces:,} (it keeps one of the triangles "
                  "that repeat others, either way round, which the engine keeps facing each "
                  "way, or leaves out as a part doubled back to back), and the fit is of what "
                  f"Blender read; `python -m core fit {shlex.quote(path)}` reads it as the "
                  "engine does")
    return [o.name for o in new]


@contextmanager
def stdout_to_stderr() -> Iterator[None]:
    """What this process writes to its stdout meanwhile (Blender's C code too) goes to its
    stderr, as it comes."""
    flush_streams()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        with contextlib.suppress(OSError, AttributeError, TypeError):
            ctypes.CDLL(None).fflush(None)  # C's stdout is block-buffered in a pipe
        flush_streams()
        os.dup2(saved, 1)
        os.close(saved)


def flush_streams() -> None:
    """Out with what Python holds for stdout and stderr, where they are there to take it."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(AttributeError, OSError, ValueError):
            stream.flush()


@contextmanager
def native_output() -> Iterator[io.StringIO]:
    """Collect what is written to file descriptors 1 and 2 meanwhile; filled on exit.

    Blender's importers log from C, straight to the descriptors, a warning for every line
    they skip and a timing, which would bury run_fit's one-line error under dozens.
    """
    said = io.StringIO()
    flush_streams()
    saved = {fd: os.dup(fd) for fd in (1, 2)}  # both open: see open_standard_descriptors
    with tempfile.TemporaryFile() as sink:
        try:
            for fd in saved:
                os.dup2(sink.fileno(), fd)
            yield said
        finally:
            # C's stdout is block-buffered when not a terminal: out with it before the
            # descriptor points back at the terminal.
            with contextlib.suppress(OSError, AttributeError, TypeError):
                ctypes.CDLL(None).fflush(None)
            flush_streams()
            for fd, copy in saved.items():
                os.dup2(copy, fd)
                os.close(copy)
            sink.seek(0)
            said.write(sink.read().decode("utf-8", "replace"))


def first_complaint(log: str) -> str:
    """The first warning or error in Blender's log lines ("… io.obj | WARNING text")."""
    for line in log.splitlines():
        _, bar, message = line.partition(" | ")
        level, _, text = message.strip().partition(" ")
        if bar and level in ("WARNING", "ERROR") and text.strip():
            return text.strip()
    return ""


class Interrupt:
    """Ctrl+C or SIGTERM: a KeyboardInterrupt, but never inside a Blender operator.

    SIGTERM is what `timeout`, a render farm or a shutdown sends; it stops the run as
    Ctrl+C does (`python -m core fit` does the same), so the job folder is a cancelled
    fit's or gone, and a retry into it is not refused.

    Blender runs an operator's Python (poll, execute, file handlers) in callbacks that print
    an exception escaping them as a traceback and turn it into an unrelated error. Inside
    :meth:`deferred`, a stop is only recorded (and ``on_request`` asks the running fit to
    stop); it is raised once the operator has returned. After the first stop, both signals
    are ignored: a second one, or the copy `timeout -s INT` sends the whole process group,
    must not interrupt the clean-up. Installed by run_fit itself, so that plain Python and
    background Blender, which has handlers of its own, behave the same.
    """

    # SIGHUP too, where there is one: the terminal of an ssh session closed.
    SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP")
                    if hasattr(signal, name))

    def __init__(self) -> None:
        self.requested = False
        self._deferring = False
        self._on_request: Callable[[], None] | None = None

    def install(self) -> None:
        for signum in self.SIGNALS:
            # One the caller ignores (nohup's SIGHUP, a background job's SIGINT) stays so.
            if signal.getsignal(signum) is not signal.SIG_IGN:
                signal.signal(signum, self._handle)

    def _handle(self, _signum: int, _frame: object) -> None:
        for signum in self.SIGNALS:
            signal.signal(signum, signal.SIG_IGN)
        self.requested = True
        if not self._deferring:
            raise KeyboardInterrupt
        if self._on_request is not None:
            self._on_request()

    @contextmanager
    def deferred(self, on_request: Callable[[], None] | None = None) -> Iterator[None]:
        self._deferring, self._on_request = True, on_request
        try:
            yield
        finally:
            self._deferring, self._on_request = False, None
        if self.requested:
            raise KeyboardInterrupt


INTERRUPT = Interrupt()


def quiet_reports() -> contextlib.AbstractContextManager:
    """Hide bpy.ops' echo of an operator's reports ("Info: Saved copy as …", "Error: …").

    run_fit prints one line of its own for every outcome; the echo would repeat it, and a
    failure would be told twice.
    """
    return contextlib.redirect_stdout(io.StringIO())


def fit_targets(session: Session, args: argparse.Namespace) -> list[bpy.types.Object]:
    """The objects to fit: --object, --mesh, --demo, else the selection.

    Objects, not names: a linked object may share its name with a local one. Only their
    existence, type and place in the view layer are checked here; their meshes by check_fit.
    """
    import bpy

    view_layer = bpy.context.view_layer
    in_view_layer = {o.session_uid for o in view_layer.objects}
    named = [named_object(session, name, in_view_layer) for name in args.object]
    # Each once, in the order given, also where two names lead to it (Rock, Rock [lib.blend]).
    targets = list({obj.session_uid: obj for obj in named}.values())
    engine_faces = check_mesh_files(session, args.mesh)
    for path in args.mesh:
        targets += [bpy.data.objects[name] for name in import_meshes(path, engine_faces[path])]
    if args.demo:
        with INTERRUPT.deferred():
            bpy.ops.mesh.primitive_monkey_add()
        targets.append(bpy.context.active_object)
    if targets or args.mesh or args.demo:
        return targets
    # A .blend given here, or opened by Blender itself (`blender -b scene.blend --python
    # run_fit.py -- ...`): only the factory startup scene's Cube is nobody's object to fit.
    if not args.blend and not bpy.data.filepath:
        raise ScriptError("nothing to fit: open a .blend, or pass --mesh FILE, --demo or "
                          "--object NAME")
    is_result = session.results.is_result
    # Earlier results are outputs, not sources: a default run fits what the user made.
    selected = [o for o in view_layer.objects
                if o.select_get() and o.type == "MESH" and not is_result(o)]
    active = view_layer.objects.active
    if selected:
        return selected
    fittable = session.source.FITTABLE_TYPES
    if active is not None:
        refuse_missing_library(session, active)
    if active is not None and active.type in fittable and not is_result(active):
        return [active]  # a curve or text too, as the Fit button takes it
    if active is not None and active.type not in fittable:
        raise ScriptError(f"the active object {active.name} is "
                          f"{session.source.type_phrase(active)}, which has no surface to "
                          "fit; select a mesh, or pass --object NAME, --mesh FILE or --demo")
    raise ScriptError("nothing to fit: select a mesh object, or pass --object NAME, "
                      "--mesh FILE or --demo")


def named_object(session: Session, name: str, in_view_layer: set[int]) -> bpy.types.Object:
    """--object NAME: the one object of that name the scene's view layer can fit.

    NAME is matched as Blender's full name first (``name_full``: a linked object is ``Rock
    [lib.blend]``, its library's name in brackets; a local one its name), so that a local
    and a linked object of one name are each named apart, the plain name being the local
    one's, as ``bpy.data.objects["Rock"]`` is. A linked object is found by its name alone
    too, where only one of that name is in the view layer.
    """
    import bpy

    found = [o for o in bpy.data.objects if name in (o.name, o.name_full)]
    if not found:
        raise ScriptError(f"--object {name}: no such object")
    visible = [o for o in found if o.session_uid in in_view_layer]
    visible = [o for o in visible if o.name_full == name] or visible
    if len(visible) > 1:
        choices = " or ".join(f"--object {shlex.quote(o.name_full)}" for o in visible)
        raise ScriptError(f"--object {name}: objects linked from {len(visible)} library "
                          f"files have this name; pass {choices}")
    if not visible:
        scene, layer = bpy.context.scene, bpy.context.view_layer
        where = f"not in view layer '{layer.name}' of scene '{scene.name}'"
        uids = {o.session_uid for o in found}
        if any(o.session_uid in uids for o in scene.objects):
            raise ScriptError(f"--object {name}: {where} (in a collection excluded from it); "
                              "include the collection (its checkbox in the Outliner) to fit it")
        elsewhere = sorted(s.name for s in bpy.data.scenes
                           if any(o.session_uid in uids for o in s.objects))
        if elsewhere:
            scenes = ", ".join(f"'{n}'" for n in elsewhere)
            scene_option = f"--scene {shlex.quote(elsewhere[0])}"
            raise ScriptError(f"--object {name}: {where}; it is in scene {scenes}: pass "
                              f"{scene_option} to fit it there")
        raise ScriptError(f"--object {name}: {where}, nor in any scene")
    obj = visible[0]
    refuse_missing_library(session, obj)
    if obj.type not in session.source.FITTABLE_TYPES:
        if obj.is_instancer and obj.instance_collection:  # the add-on says what to fit
            raise ScriptError(in_command_words(session, session.source.refusal(obj), obj))
        raise ScriptError(f"--object {name}: it is {session.source.type_phrase(obj)}, "
                          "which has no surface to fit")
    return obj


def object_option(obj: bpy.types.Object) -> str:
    """The --object that names ``obj``, quoted for a shell where it must be."""
    return f"--object {shlex.quote(obj.name_full)}"


def in_command_words(session: Session, message: str, obj: bpy.types.Object,
                     option: str = "") -> str:
    """The add-on's one-line ``message`` about fitting ``obj`` in this command line's words:
    ``option`` (the one the fit's folder came from) where it says Output Folder, and an
    option where it tells what to do in Blender's interface (select an object, choose
    another Fits Folder)."""
    operators, results = session.operators, session.results
    if option:
        message = message.replace(operators.OUTPUT_FOLDER, option)
    source = results.find_source(*results.source_of(obj)) if results.is_result(obj) else None
    select = f"; select {source.name} to fit it again" if source is not None else None
    if select is not None and message.endswith(select):
        message = f"{message.removesuffix(select)}; pass {object_option(source)} to fit it again"
    instanced = obj.instance_collection if obj.is_instancer else None
    members = [object_option(o) for o in (instanced.all_objects if instanced else ())
               if o.type in session.source.FITTABLE_TYPES][:3]
    if members:  # "Instancer instances collection 'Rocks'; fit one of its objects, or …"
        message = message.replace("; fit one of its objects,",
                                  f"; fit one of its objects ({', '.join(members)}),")
    if message.endswith(f"choose another {operators.FITS_FOLDER}"):
        # The scene's setting, which a run can leave alone.
        message += " (the scene's setting), or pass --export-dir DIR or --out DIR"
    return message


def refuse_missing_library(session: Session, obj: bpy.types.Object) -> None:
    """Refuse an object linked from a library file that is gone, as the Fit button does:
    before its type, since Blender keeps it as an empty the user never made."""
    missing = session.source.missing_library(obj)
    if missing:
        raise ScriptError(missing)


def job_folders(session: Session, objects: Sequence[bpy.types.Object],
                export_dir: Path | None) -> list[Path | None]:
    """Each object's job folder: --export-dir itself for one object, else one subfolder
    each, named as the object (in any script), unique even where names clean up alike
    (Cube.001, Cube:001) or differ only in case (a case-insensitive file system)."""
    if export_dir is None:
        return [None] * len(objects)
    if len(objects) == 1:
        return [export_dir]
    used: set[str] = set()
    folders = []
    for obj in objects:
        base = session.fileutil.folder_name(obj.name)
        name, k = base, 1
        while name.casefold() in used:
            k += 1
            name = f"{base}_{k}"
        used.add(name.casefold())
        folders.append(export_dir / name)
    return folders


def _one_line(exc: BaseException) -> str:
    """bpy.ops turns an operator's error report into "Error: message\\n"; an OSError says
    why without its errno and file name, which the message gives already."""
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return (lines[-1] if lines else type(exc).__name__).removeprefix("Error: ")


@contextmanager
def watching_events(results: ModuleType, show: Callable[[dict], None]) -> Iterator[None]:
    """Pass every worker event the add-on applies to ``show`` as well (terminal progress)."""
    results.listeners.append(show)
    try:
        yield
    finally:
        results.listeners.remove(show)


class Session:
    """The enabled extension's modules and the fits of one run."""

    def __init__(self, package: str) -> None:
        def module(name: str) -> ModuleType:
            return importlib.import_module(f"{package}.{name}")

        self.errors = module("core.errors")
        self.fileutil = module("core.fileutil")
        self.progress = module("core.progress")
        self.schedule = module("core.schedule")
        self.deps = module("addon.deps")
        self.deps.python_option = "--python PATH"  # what picks the training Python here
        self.deps.threads_option = "--threads N"  # and what sets the worker's threads
        self.presets = module("addon.presets")
        self.properties = module("addon.properties")
        self.results = module("addon.results")
        self.source = module("addon.source")
        self.jobs = module("addon.jobs")
        self.operators = module("addon.operators")
        # Where Fit warns of stages scaled too short, a factor run_fit gave it is its
        # --scale-steps; the scene's Steps × keeps the panel's name.
        self.operators.steps_scale_option = "--scale-steps"
        self.contact_sheet = module("addon.contact_sheet")
        self.job_folder: Path | None = None  # of the fit running, or that ran last
        # Fitting several objects, each warning names its own: stderr is often logged apart.
        self.warnings_named = False

    def fit(self, obj: bpy.types.Object, options: dict[str, object],
            output_dir: Path | None, option: str = "--out", replacing: str = "") -> None:
        """Fit ``obj`` with the add-on's operator, as the Fit button does.

        ``options`` are the operator's own overrides (preset, resolution, steps scale, seed,
        device, threads, overwrite; ``overrides``, the --set texts, a tuple that the operator
        takes one a line); ``option`` is the one ``output_dir`` came from, named in messages
        where the add-on says Output Folder; ``replacing`` names the other object whose fit
        ``output_dir`` holds (--overwrite), for the summary line.
        """
        import bpy

        name, label, key = obj.name, obj.name_full, self.results.source_key(obj)
        bpy.context.view_layer.objects.active = obj
        bar = self.progress.ProgressBar(sys.stdout)
        settings = bpy.context.scene.curriculum_sdf
        schedule = self.presets.load(options["preset"] or settings.preset)
        LOG.say(f"{label}: fitting with preset {schedule.name}{steps_note(self, options)}")
        finished: dict = {}
        self.job_folder = output_dir

        def show(event: dict) -> None:
            kind = event.get("event")
            if kind == "started":
                self.job_folder = Path(event["out_dir"])
            elif kind == "finished":
                finished.update(event)
            if LOG.closed:
                return
            try:
                if kind == "warning":  # on stderr, as `python -m core fit` gives it
                    if bar.live:  # off the line of the progress bar, on the same terminal
                        sys.stdout.write("\r\033[K")
                        sys.stdout.flush()
                    named = f"{label}: " if self.warnings_named else ""
                    to_stderr(f"warning: {named}{event['message']}")
                else:
                    bar.show(event)
            except BrokenPipeError:  # in the operator: stopped as Ctrl+C stops it
                LOG.lost()
                self.jobs.request_stop()
            except OSError as exc:
                LOG.unwritable(exc)

        with (watching_events(self.results, show),
              INTERRUPT.deferred(on_request=self.jobs.request_stop), quiet_reports()):
            try:
                result = bpy.ops.object.curriculum_sdf_fit(
                    output_dir=str(output_dir or ""),
                    **{**options, "overrides": "\n".join(options["overrides"])})
            except RuntimeError as exc:
                message = in_command_words(self, _one_line(exc), obj, option)
                if not message.startswith(f"{name}:"):
                    message = f"{name}: {message}"
                # No progress entry: the operator refused the input before any worker ran.
                item = self.properties.progress(key)
                if item is None:
                    raise ScriptError(message) from None
                # A worker that died mid-fit has its report.json marked failed by the
                # operator (core.fileutil.mark_ended), for a farm reading the file.
                raise FitFailed(message) from None
        if LOG.closed:  # also where the fit ended before the stop reached it
            raise StdoutClosed
        if result == {"CANCELLED"}:  # and no error report: the user stopped it (Ctrl+C)
            # A worker that had to be killed for it has its report.json marked cancelled by
            # the operator too.
            raise FitCancelled
        item = self.properties.progress(key)
        run = self.results.ended_run(key)
        outcome = run.outcome if run is not None else None
        if outcome is self.results.Outcome.NO_SURFACE:
            # As `python -m core fit`: a run checked by its exit status must not take a fit
            # without a final mesh for a result, so nothing is saved or rendered after it.
            raise FitFailed(self.results.no_surface_message(name, finished, "--resolution"))
        if outcome is not self.results.Outcome.FINISHED:
            raise FitFailed(f"{name}: {item.status if item else 'did not run'}")
        ref = self.results.source_of(obj)
        final = self.results.final_object(*ref)
        stages = self.results.result_objects(*ref)
        collection = self.results.result_collection(*ref)
        report = self.results.stored_path(final, self.results.REPORT_KEY) if final else None
        where = report.parent if report else output_dir
        notes = [run.replaced_note(),
                 f"replaced the fit of {replacing} that the folder held" if replacing else ""]
        LOG.say(f"{label}: {len(stages)} stage object{'' if len(stages) == 1 else 's'}"
                f"{' + final' if final else ''} in collection "
                f"'{collection.name if collection else ''}'; job folder {where}"
                f"{''.join(f'; {note}' for note in notes if note)}")
        for note in run.kept_notes():
            LOG.say(f"{label}: {note}")

    def cancelled_note(self, label: str) -> str:
        """What the job folder of the fit of ``label`` just cancelled keeps, for the log;
        "" where it keeps nothing (stopped before its worker began training)."""
        report = self.fileutil.read_report(self.job_folder) if self.job_folder else None
        if report is None or report.get("status") != "cancelled":
            return ""  # none, or the last fit's, which ended before this one began
        done = len(report.get("stages") or ())
        total = len((report.get("schedule") or {}).get("stages") or ())
        kept = "their meshes and report.json" if done else "report.json"
        return (f"{label}: cancelled with {done} of {total} stages done; job folder "
                f"{self.job_folder} keeps {kept}")


def steps_note(session: Session, options: dict[str, object]) -> str:
    """How the fit's steps are scaled, where they are (the scene's Steps × applies also to
    a --preset given), for its first line: `` (Steps × 0.5 from the scene)``."""
    import bpy

    given = options["steps_scale"]
    scale = session.properties.as_typed(given or bpy.context.scene.curriculum_sdf.steps_scale)
    if scale == 1.0:
        return ""
    return f" (--scale-steps {scale:g})" if given else f" (Steps × {scale:g} from the scene)"


def save_blend(session: Session, path: Path, found: FileStamp | None,
               targets: Sequence[bpy.types.Object]) -> None:
    """Save the scene as ``path``, which this run found as ``found`` (file_stamp) before it
    opened anything; where another run has written it since (a farm's task for another
    object, saving the same .blend), save it beside it instead, and fail (exit 1).

    Another run's file is never replaced: the scene this run opened lacks what that run
    fitted. Its own scene still holds all it fitted, hence the file beside, named for the
    first of ``targets`` (``scene.Box.blend``). Both under the lock of ``path``, so that two
    runs never both find it unchanged, nor take one name beside it.
    """
    with save_lock(path):
        if file_stamp(path) == found:
            write_blend(path, path)
            return
        stem = f"{path.stem}.{session.fileutil.folder_name(targets[0].name)}"
        beside = next(p for k in itertools.count(1)
                      if not (p := path.with_name(f"{stem}{f'.{k}' if k > 1 else ''}.blend"))
                      .exists())
        write_blend(beside, path)
    raise FitFailed(f"--save {path}: another run wrote it while this one ran, so it is not "
                    f"replaced and what that run saved stays; this run's scene is saved as "
                    f"{beside} instead; give each task its own --save, or fit the objects in "
                    "one run")


def write_blend(path: Path, given: Path) -> None:
    """Save to a temporary file beside ``path``, then replace it: never a half-written file.
    ``given`` is the --save the user gave, for messages."""
    import bpy

    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.blend")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # copy=True: the session keeps its own file path; the temp name never becomes it.
        with INTERRUPT.deferred(), quiet_reports():
            bpy.ops.wm.save_as_mainfile(filepath=str(tmp), copy=True, check_existing=False)
            readable = _reads_back(tmp)
        if not readable:
            raise FitFailed(f"--save {given}: cannot write it (the file came out cut short; "
                            "is the disk full?)")
        os.replace(tmp, path)
    except (RuntimeError, OSError) as exc:
        # After the fits (a disk that filled up meanwhile): a failed run, not a mistake.
        raise FitFailed(f"--save {given}: cannot write it ({_one_line(exc)})") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)


@contextmanager
def save_lock(path: Path) -> Iterator[None]:
    """Hold the lock of the file ``path`` for the block, waiting while another run holds it
    (it saves for seconds at most): a lock file beside it, ``.NAME.lock``.

    Not ``path`` itself, which each save replaces by another file. The lock file goes when
    the block ends; a run that found it gone or replaced once it had the lock tries again,
    so two runs never hold two files of one name. On Windows, which cannot remove a file
    open elsewhere, the file stays.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = path.with_name(f".{path.name}.lock")
    if os.name == "nt":
        import msvcrt

        with open(lock, "a+b") as handle:
            while True:
                try:  # LK_LOCK itself gives up after 10 s
                    msvcrt.locking(handle.fileno(), msvcrt.LK_LOCK, 1)
                    break
                except OSError:
                    continue
            try:
                yield
            finally:
                handle.seek(0)
                msvcrt.locking(handle.fileno(), msvcrt.LK_UNLCK, 1)
        return
    import fcntl

    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            if os.path.samestat(os.fstat(fd), os.stat(lock)):
                break
        except FileNotFoundError:  # removed by the run that held it
            pass
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)  # before letting go: a waiting run then tries anew
        os.close(fd)


def _reads_back(blend: Path) -> bool:
    """Whether Blender can read the .blend it has just written.

    Blender reports success for a file that a write cut short (a full disk, a file size
    limit: a short write is no error to it), which then opens as "Missing DNA block".
    """
    import bpy

    try:
        with bpy.data.libraries.load(str(blend)):  # the file's index only; links nothing
            pass
    except OSError:
        return False
    return True


def render_sheet(session: Session, targets: Sequence[bpy.types.Object], path: Path
                 ) -> tuple[int, int]:
    """The contact sheet of the fitted ``targets``; one that cannot be rendered or written
    fails the run (exit 1, as --save). A stop meanwhile (Ctrl+C, a farm's SIGTERM) writes
    none: nothing is rendered or saved after it, as after one during a fit."""
    try:
        # A render runs Python callbacks too: the stop waits for it (seconds at most).
        with INTERRUPT.deferred():
            return session.contact_sheet.render(targets, path, lambda: INTERRUPT.requested)
    except (RuntimeError, OSError, session.errors.UserError) as exc:
        raise FitFailed(f"--render {path}: cannot write it ({_one_line(exc)})") from None


def open_scene(args: argparse.Namespace) -> None:
    # The first import of bpy (the module) runs Blender's start-up Python: an interrupt
    # raised in there is printed as screens of tracebacks, or crashes it.
    with INTERRUPT.deferred():
        try:
            import bpy
        except ModuleNotFoundError as exc:
            if exc.name != "bpy":
                raise
            raise ScriptError("this Python has no Blender (no bpy module): run it as "
                              "`blender -b [scene.blend] --python run_fit.py -- …`, or with a "
                              "Python that has bpy (the project's .venv/bin/python)") from None

    if args.blend:
        blend = Path(args.blend)
        if blend.suffix.lower() in IMPORTERS:
            raise ScriptError(f"{args.blend}: a mesh file, not a .blend; "
                              f"fit it with --mesh {shlex.quote(args.blend)}")
        if blend.suffix.lower() == ".off":
            raise ScriptError(f"{args.blend}: an OFF mesh file, not a .blend; fit it with "
                              f"`python -m core fit {shlex.quote(args.blend)}`")
        if blend.is_dir():
            raise ScriptError(f"{args.blend}: is a folder, not a .blend file")
        if not blend.is_file():
            # A named pipe or a device would wait for a writer or never end.
            raise ScriptError(f"{args.blend}: " + ("is not a regular file" if blend.exists()
                                                   else "no such file"))
        try:
            # Blender's own lines ("Read blend: …", a missing library's warning) to stderr:
            # stdout is the run's lines alone, for whoever parses them.
            with INTERRUPT.deferred(), stdout_to_stderr():
                bpy.ops.wm.open_mainfile(filepath=str(blend.resolve()))
        except RuntimeError as exc:
            raise ScriptError(f"{args.blend}: cannot open it ({_one_line(exc)})") from None
    elif (args.demo or args.mesh) and not args.object and not bpy.data.filepath:
        # The startup scene's Cube, Camera and Light are nobody's to fit or save: the scene
        # holds what was fitted (unless --object names one of them). Before the add-on is
        # enabled: reading the home file must not reset it.
        with INTERRUPT.deferred():
            bpy.ops.wm.read_homefile(use_empty=True)
    if args.scene is not None:
        switch_scene(args.scene)


def switch_scene(name: str) -> None:
    """--scene NAME: make it the window's scene, which is what the add-on's operator, the
    imports of --mesh and --demo and --save take as the scene (``bpy.context.scene``)."""
    import bpy

    scene = bpy.data.scenes.get(name)
    if scene is None:
        names = ", ".join(shlex.quote(s.name) for s in bpy.data.scenes)
        raise ScriptError(f"--scene {name}: no such scene (there are: {names})")
    window = bpy.context.window or next(iter(bpy.context.window_manager.windows), None)
    if window is None:  # a file saved without its interface: no window to show another scene
        raise ScriptError(f"--scene {name}: this .blend has no window to switch scenes in; "
                          "save it with that scene active instead")
    window.scene = scene


def run(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    outputs = Outputs.from_args(args)
    open_scene(args)
    session = Session(extension_package())
    try:
        outputs.check_existing(session, args.overwrite)
        return fit_and_write(session, args, outputs)
    except session.errors.UserError as exc:
        outputs.remove_empty_new_folders(session)
        raise ScriptError(str(exc)) from None
    except BaseException:
        outputs.remove_empty_new_folders(session)
        raise


def check_options(session: Session, args: argparse.Namespace) -> None:
    """The numbers, before anything is made (the worker would only refuse them later)."""
    if args.seed is not None:
        session.schedule.check_seed("--seed", args.seed)
    for label, value in (("--resolution", args.resolution),
                         ("--stage-resolution", args.stage_resolution)):
        if value is not None:
            session.schedule.check_resolution(label, value)
    if args.scale_steps is not None:
        session.schedule.check_scale_steps("--scale-steps", args.scale_steps)
    if args.threads is not None:
        session.operators.check_threads(args.threads)


def schedule_overrides(args: argparse.Namespace) -> list[str]:
    """--set, then --stage-resolution and --precision as the settings they change: after
    it, so that they win over a --set of the same setting, as `python -m core fit`'s do."""
    overrides = list(args.overrides)
    if args.stage_resolution is not None:
        overrides.append(f"extraction.resolution={args.stage_resolution}")
    if args.precision:
        overrides.append(f"training.precision={args.precision}")
    return overrides


def preset_options(session: Session, args: argparse.Namespace) -> dict[str, object]:
    """The operator's ``preset``, ``steps_scale`` and ``overrides`` for this run.

    --preset's file (by its absolute path: the worker runs in the extension's folder) or
    the scene's preset, and --scale-steps or the scene's Steps ×, which the operator
    applies, as it hands the overrides to its worker (``--set``): report.json names the
    preset and its file as given, and its ``schedule`` holds what ran.
    """
    import bpy

    preset = str(Path(session.presets.load(args.preset).source).absolute()) if args.preset else ""
    # 0 is the operator's "the scene's"; a 0 the user typed was refused before. Its float32
    # property holds nothing below 1e-38 (1e-300 became 0, and the scene's factor ran):
    # from far above that, every stage is one step.
    steps_scale = max(args.scale_steps, 1e-30) if args.scale_steps is not None else 0.0
    overrides = schedule_overrides(args)
    # A preset that is not found, or a --set it refuses, fails before anything is imported.
    session.operators.fit_schedule(bpy.context, preset, steps_scale, overrides)
    return {"preset": preset, "steps_scale": steps_scale, "overrides": tuple(overrides)}


def check_device(session: Session, args: argparse.Namespace) -> None:
    """CUDA asked for (or set in the scene) exists in the training Python's torch."""
    import bpy

    device = args.device.upper() if args.device else bpy.context.scene.curriculum_sdf.device
    if device != "CUDA":
        return
    python = session.deps.training_python()
    # Before check_fit, which asks the same (cached) question in the panel's words.
    if not session.deps.has_cuda(python):
        where = "--device cuda" if args.device else "device CUDA (the scene's setting)"
        raise ScriptError(f"{where}: the torch of {python.executable} sees no CUDA device; "
                          "use --device cpu or auto")


def discard_unstarted(session: Session, folder: Path, made: bool) -> None:
    """After Ctrl+C: a job folder without report.json holds only what the add-on wrote
    before its worker began; that goes, so the folder is a cancelled fit's or gone."""
    if (folder / "report.json").exists():
        return
    operators = session.operators
    for name in (operators.INPUT_MESH, operators.WORKER_LOG, operators.SOURCE_RECORD):
        (folder / name).unlink(missing_ok=True)
    if made:
        session.fileutil.remove_if_empty(folder)


def fit_and_write(session: Session, args: argparse.Namespace, outputs: Outputs) -> int:
    """Fit every target and write the outputs."""
    import bpy

    check_options(session, args)
    if args.python:
        preferences = session.deps.preferences()
        if preferences is None:
            raise ScriptError("--python: the installed extension has no preferences")
        python = session.deps.resolve_python(args.python)
        if not os.path.isabs(python):
            raise ScriptError(f"--python {args.python}: not found on PATH")
        # In memory only: background Blender never saves preferences.
        # absolute(), not resolve(): a venv's python is a symlink to a Python without its packages.
        preferences.python_path = str(Path(python).absolute())
    status = session.deps.status()
    if not status.ok:
        raise ScriptError(status.problem)
    options = {
        **preset_options(session, args),
        "resolution": args.resolution or 0,
        "seed": -1 if args.seed is None else args.seed,
        "device": args.device.upper() if args.device else "SETTINGS",
        # -1: the operator's "the preference's".
        "threads": -1 if args.threads is None else args.threads,
        # The output checks above refused a non-empty folder unless --overwrite: the
        # operator may write where they let it.
        "overwrite": args.overwrite,
    }
    if args.layout:
        bpy.context.scene.curriculum_sdf.layout = args.layout.upper().replace("-", "_")
    targets = fit_targets(session, args)
    folders = job_folders(session, targets, outputs.export_dir)
    # The device and every object's evaluated mesh, before the first fit: a run must not
    # fit one object for minutes and then refuse the next.
    check_device(session, args)
    try:
        if outputs.export_dir is None:  # the scene's Fits Folder, one subfolder per name
            session.operators.check_fits_folder_names(bpy.context, targets)
    except session.errors.UserError as exc:
        raise ScriptError(_one_line(exc)) from None
    for obj, folder in zip(targets, folders, strict=True):
        try:
            session.operators.check_fit(bpy.context, obj, output_dir=str(folder or ""),
                                        **options)
        except session.errors.UserError as exc:  # in this run's words, not the panel's
            raise ScriptError(in_command_words(session, _one_line(exc), obj,
                                               outputs.folder_option)) from None
    view_layer = bpy.context.view_layer
    active = view_layer.objects.active
    session.warnings_named = len(targets) > 1
    for obj, folder in zip(targets, folders, strict=True):
        made = folder is not None and not folder.exists()
        try:
            session.fit(obj, options, folder, outputs.folder_option,
                        other_fit(session, obj, folder))
        except (KeyboardInterrupt, FitCancelled) as exc:
            if folder is not None:
                discard_unstarted(session, folder, made)
            note = session.cancelled_note(obj.name_full)
            if note:
                LOG.tell(note)
            raise (exc if isinstance(exc, FitCancelled) else FitCancelled()) from None
    # Fitting makes each source active in turn; the user's choice comes back.
    view_layer.objects.active = active
    if outputs.render is not None:
        width, height = render_sheet(session, targets, outputs.render)
        LOG.say(f"contact sheet ({width}x{height}): {outputs.render}")
    if outputs.save is not None:
        save_blend(session, outputs.save, outputs.save_found, targets)
        LOG.say(f"scene: {outputs.save}")
    if outputs.export_dir is not None and len(targets) == 1:
        LOG.say(f"meshes and report.json: {outputs.export_dir}")
    elif outputs.export_dir is not None:
        for obj, folder in zip(targets, folders, strict=True):
            LOG.say(f"meshes and report.json of {obj.name_full}: {folder}")
    folders = "job folder" if len(targets) == 1 else "job folders"
    if not (outputs.files or outputs.folders):
        # The add-on's user folder is no place anyone looks for a run's results.
        LOG.say(f"no --out: the scene is not saved, and the meshes are only in the {folders} "
                "above; pass --out DIR for scene.blend, meshes/ and contact_sheet.png")
    elif (outputs.save is not None and outputs.export_dir is None
          and not bpy.context.scene.curriculum_sdf.fits_folder):
        # A farm's node keeps them; the .blend on the share does not.
        LOG.say(f"the saved scene's results read their models from the {folders} above, in "
                "this machine's user folder; pass --export-dir DIR (or --out DIR) to keep "
                "them beside it")
    return EXIT_OK


def other_fit(session: Session, obj: bpy.types.Object, folder: Path | None) -> str:
    """The object whose fit ``folder`` holds (its ``source.json``), named, where that is not
    ``obj``: --overwrite lets this run replace it; "" where there is none."""
    owner = session.operators.recorded_source(folder) if folder is not None else None
    if owner is None or owner == (obj.name, session.results.library_of(obj)):
        return ""
    return session.operators.owner_name(owner)


def main(argv: Sequence[str] | None = None) -> int:
    inside_blender = "bpy" in sys.modules  # Blender imports it before running a script
    argv = script_args(sys.argv if argv is None else argv, inside_blender)
    open_standard_descriptors()
    INTERRUPT.install()
    try:
        return run(argv)
    except (StdoutClosed, BrokenPipeError):
        LOG.lost()
        to_stderr("cancelled: stdout was closed (broken pipe)")
        return EXIT_BROKEN_PIPE
    except (KeyboardInterrupt, FitCancelled):
        to_stderr("cancelled")
        return EXIT_CANCELLED
    except FitFailed as exc:
        to_stderr(f"error: {exc}")
        return EXIT_FAILED
    except ScriptError as exc:
        to_stderr(f"error: {exc}")
        return EXIT_USER
    except Exception:
        # A bug: the whole story, and still a failing exit status.
        to_stderr(traceback.format_exc().rstrip("\n"))
        return EXIT_FAILED


if __name__ == "__main__":
    # Inside Blender an uncaught exception would not change the exit status; SystemExit does.
    sys.exit(main())
