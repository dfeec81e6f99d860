"""Which Python trains, and whether it has what the worker imports.

Torch is far too large to bundle, so the worker runs either with a Python the user points
to (one that already has torch) or with Blender's own Python plus packages installed on
request into the extension's user folder. Nothing here imports torch: Blender's Python
usually lacks it, and the answer must come from the interpreter that will really run.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import bpy

from ..core.dependencies import MODULES
from ..core.errors import UserError

T = TypeVar("T")

# The extension's own package ("bl_ext.<repo>.curriculum_sdf" once installed); this module
# lives one level below it.
EXTENSION_PACKAGE = __package__.rpartition(".")[0]
EXTENSION_ROOT = Path(__file__).resolve().parent.parent

# numpy comes from whichever Python runs the worker and is never installed by us: upgrading
# or shadowing Blender's numpy breaks Blender itself.
INSTALLABLE = tuple(dist for dist in MODULES.values() if dist != "numpy")

# Prints the import names the interpreter cannot find, without importing them (fast).
_FIND_MISSING = (
    "import importlib.util, json, sys\n"
    "print(json.dumps([m for m in sys.argv[1:] if importlib.util.find_spec(m) is None]))"
)
# Prints torch's version and the devices it can use (slow: imports torch).
_DESCRIBE_TORCH = (
    "import json, torch\n"
    "devices = ['cpu']\n"
    "if torch.cuda.is_available():\n"
    "    devices += [f'cuda:{i} {torch.cuda.get_device_name(i)}'"
    " for i in range(torch.cuda.device_count())]\n"
    "mps = getattr(torch.backends, 'mps', None)\n"
    "if mps is not None and mps.is_available():\n"
    "    devices.append('mps')\n"
    "print(json.dumps({'torch': torch.__version__, 'devices': devices}))"
)

# Probe timeouts: a cold interpreter start on a slow disk can take a few seconds, and a
# cold torch import ten times that.
PROBE_SECONDS = 30.0
TORCH_PROBE_SECONDS = 300.0


# A path property that may start with "//" (the .blend's folder): Blender 5 warns about the
# prefix unless told so, and older versions do not know the option.
BLEND_RELATIVE = {"PATH_SUPPORTS_BLEND_RELATIVE"} if bpy.app.version >= (5, 0) else set()


def check_blend_relative(label: str, path: str, kind: str) -> None:
    """Refuse ``path`` (``label``'s, a ``kind`` such as "folder") when it starts with "//"
    while the .blend is unsaved: Blender would silently take it from the working folder."""
    if path.startswith("//") and not bpy.data.filepath:
        raise UserError(f"{label} {path}: relative to the .blend ('//'), but this file is not "
                        f"saved yet; save it first or give an absolute {kind}")


def user_path(*parts: str) -> Path | None:
    """Where the extension's writable folder (deps, presets, jobs), or ``parts`` below it,
    is, made or not; None where Blender names none. Reading needs none of it made.

    Asked without Blender's ``create``: where it cannot make the folder (a read-only home,
    BLENDER_USER_RESOURCES under a file) that answers "", which Path takes for the working
    folder, so jobs/ went there and presets/ could be the built-in one.
    """
    try:
        base = bpy.utils.extension_path_user(EXTENSION_PACKAGE)
    except ValueError:
        # Not running as an installed extension (tests, development checkouts).
        base = bpy.utils.user_resource("DATAFILES", path=EXTENSION_PACKAGE)
    # Absolute: the worker, which gets paths below it, runs in another folder.
    return Path(os.path.abspath(base)).joinpath(*parts) if base else None


def user_folder(*parts: str) -> Path:
    """:func:`user_path`, made if missing; UserError, saying where, when it cannot be."""
    folder = user_path(*parts)
    if folder is None:
        raise UserError("Blender names no user folder for the extension (is there a home "
                        "folder?)")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot make the extension's user folder {folder} "
                        f"({exc.strerror or exc})") from None
    return folder


def site_packages() -> Path | None:
    """Where "Install dependencies" puts packages for Blender's own Python, made or not."""
    return user_path("site-packages")


def preferences() -> bpy.types.AddonPreferences | None:
    """The add-on preferences, or None where the add-on is registered without being enabled."""
    addon = bpy.context.preferences.addons.get(EXTENSION_PACKAGE)
    return addon.preferences if addon is not None else None


@dataclass(frozen=True)
class TrainingPython:
    executable: str
    env: dict[str, str]
    custom: bool  # the user's "Python for training" rather than Blender's own


def resolve_python(text: str) -> str:
    """A "Python for training" as typed: spaces around it dropped, a bare command name
    (``python3.11``) looked up on PATH (unchanged when not found there), anything else a
    path made absolute: ``~`` expanded, ``//`` relative to the .blend, ``./x`` and ``x/y``
    to the working folder (the worker runs in another folder, so it must be absolute)."""
    text = text.strip()
    if not text:
        return ""
    if os.sep not in text and "/" not in text and not text.startswith("~"):
        return shutil.which(text) or text
    return os.path.abspath(bpy.path.abspath(os.path.expanduser(text)))


def training_python() -> TrainingPython:
    """The interpreter and environment every worker subprocess is started with.

    Raises UserError for a "Python for training" relative to an unsaved .blend.
    """
    prefs = preferences()
    text = prefs.python_path.strip() if prefs else ""
    check_blend_relative("Python for training", text, "path")
    chosen = resolve_python(text)
    if not chosen:
        return blender_python()
    env = dict(os.environ)
    # Blender's own variables must not leak into another installation's Python.
    env.pop("PYTHONPATH", None)
    env.pop("PYTHONHOME", None)
    return TrainingPython(chosen, env, custom=True)


def blender_python() -> TrainingPython:
    """Blender's own Python, with the packages Install Dependencies puts in the user folder."""
    env = dict(os.environ)
    paths = [str(site_packages() or ""), env.get("PYTHONPATH", "")]
    env["PYTHONPATH"] = os.pathsep.join(p for p in paths if p)
    return TrainingPython(sys.executable, env, custom=False)


def popen_flags() -> int:
    """No console window flashing up on Windows for each worker."""
    return getattr(subprocess, "CREATE_NO_WINDOW", 0)


@dataclass(frozen=True)
class Status:
    python: str
    missing: tuple[str, ...]  # distribution names
    problem: str  # one line, "" when the worker can run
    checking: bool = False  # no answer yet: ``problem`` says so

    @property
    def ok(self) -> bool:
        return not self.problem


CHECKING = "Checking the Python for training…"
CHECKING_CUDA = "Checking whether the torch of the Python for training sees CUDA…"
# The answers per interpreter (_cache_key), each found in a thread: a future that is done is
# the cached answer, one that is not is still to come.
_statuses: dict[tuple[str, str], Future[Status]] = {}
_devices: dict[tuple[str, str], Future[list[str]]] = {}


def forget_status() -> None:
    """Drop cached answers after the interpreter or the installed packages changed."""
    _statuses.clear()  # a probe still running answers for what was
    _devices.clear()


def status(wait: bool | None = None) -> Status:
    """Whether the training Python can run the worker; cached because poll() asks on redraws.

    The first answer for an interpreter comes from a subprocess, which a broken one keeps
    up to PROBE_SECONDS: it is found in a thread, so that poll() and the panels' draw()
    never freeze the interface, and until then a Status with ``checking`` is returned (and
    the windows are redrawn once the answer is in). ``wait`` (default: :func:`waits`) waits
    for it instead.
    """
    try:
        python = training_python()
    except UserError as exc:
        return Status("", (), str(exc))
    answer = _asked(_statuses, python, _probe_missing, python, _hint(python))
    if not _answered(answer, wait):
        return Status(python.executable, (), CHECKING, checking=True)
    return answer.result()


def waits() -> bool:
    """Whether :func:`status` waits for its answer by default: in background Blender
    (run_fit.py), which draws nothing that could show a later one."""
    return bpy.app.background


def _asked(answers: dict[tuple[str, str], Future[T]], python: TrainingPython,
           probe: Callable[..., T], *args: object) -> Future[T]:
    """``answers``' future for ``python``, asked of ``probe(*args)`` in a thread if it is
    not yet (the probe touches no bpy). A daemon thread: one waiting for a Python that
    hangs must not hold up Blender's exit."""
    key = _cache_key(python)
    if key in answers:
        return answers[key]
    answer: Future[T] = Future()

    def run() -> None:
        try:
            answer.set_result(probe(*args))
        except BaseException as exc:  # a UserError, or a bug: raised where it is read
            answer.set_exception(exc)

    threading.Thread(target=run, name="curriculum-sdf python check", daemon=True).start()
    answers[key] = answer
    return answer


def _answered(answer: Future, wait: bool | None) -> bool:
    """Whether ``answer`` may be read now: it is in, or ``wait`` (default: :func:`waits`)
    says to wait for it. If not, the windows are redrawn once it is in."""
    if answer.done() or (waits() if wait is None else wait):
        return True
    if not bpy.app.timers.is_registered(_redraw_when_answered):
        bpy.app.timers.register(_redraw_when_answered, first_interval=0.2, persistent=True)
    return False


def _redraw_when_answered() -> float | None:
    """bpy.app.timers callback: once every probe has answered, redraw, so that the Fit
    button and the panels show the answer instead of CHECKING."""
    if any(not answer.done() for answer in (*_statuses.values(), *_devices.values())):
        return 0.2
    redraw()
    return None


# The areas that show the add-on: the sidebar's panel (with Fit) and the preferences.
_SHOWN_IN = frozenset({"VIEW_3D", "PREFERENCES"})


def redraw() -> None:
    """Repaint the areas that show the add-on, so that a change made outside a draw (a
    check's answer, a job's progress) shows; there are no windows in background mode."""
    wm = bpy.context.window_manager
    for window in wm.windows if wm else ():
        for area in window.screen.areas:
            if area.type in _SHOWN_IN:
                area.tag_redraw()


def _cache_key(python: TrainingPython) -> tuple[str, str]:
    return python.executable, python.env.get("PYTHONPATH", "")


# The option that picks the training Python where the add-on runs inside a script that
# has one: run_fit.py sets "--python PATH". Not bpy.app.background: a user's own
# `blender -b --python script.py` is background too, and has no such option.
python_option = ""
# Likewise the option that sets a worker's threads there, instead of the preference:
# run_fit.py's "--threads N".
threads_option = ""
# Where the preferences are, in Blender's interface.
PREFERENCES = "Preferences > Add-ons > Curriculum SDF"


def _hint(python: TrainingPython) -> str:
    """What to do about a Python without the packages, where the user is."""
    if python_option:
        return f"pass {python_option}, a Python with torch"
    if python.custom:
        return f"set a Python with torch in {PREFERENCES} > Python for Training"
    return f"use Install Dependencies or set a Python for Training in {PREFERENCES}"


def _probe_missing(python: TrainingPython, hint: str) -> Status:
    where = f"the Python for training ({python.executable})" if python.custom else "Blender"
    if python.custom and Path(python.executable).is_dir():
        return Status(python.executable, (),
                      f"Python for training is a folder, not a program: {python.executable}")
    if python.custom and not Path(python.executable).is_file():
        what = "is not a program" if Path(python.executable).exists() else "not found"
        return Status(python.executable, (), f"Python for training {what}: {python.executable}")
    try:
        result = subprocess.run(
            [python.executable, "-c", _FIND_MISSING, *MODULES],
            env=python.env, capture_output=True, text=True, timeout=PROBE_SECONDS,
            creationflags=popen_flags(),
        )
        missing_modules = json.loads(result.stdout.strip().splitlines()[-1])
    except subprocess.TimeoutExpired:
        return Status(python.executable, (), f"cannot run {python.executable} as Python: "
                                             f"it did not answer within {PROBE_SECONDS:g} s")
    except (OSError, subprocess.SubprocessError, ValueError, IndexError):
        return Status(python.executable, (), f"cannot run {python.executable} as Python")
    missing = tuple(MODULES[m] for m in missing_modules)
    if not missing:
        return Status(python.executable, (), "")
    return Status(python.executable, missing,
                  f"{where} lacks {', '.join(missing)}: {hint}")


def check_command(python: TrainingPython) -> list[str]:
    """The "Check" button's subprocess: prints {"torch": version, "devices": [...]}."""
    return [python.executable, "-c", _DESCRIBE_TORCH]


def _check_result(stdout: str) -> dict:
    """check_command's answer: {"torch": version, "devices": [...]}."""
    return json.loads(stdout.strip().splitlines()[-1])


def describe_check(stdout: str) -> str:
    """One line for the user from check_command's output."""
    info = _check_result(stdout)
    return f"torch {info['torch']}; devices: {', '.join(info['devices'])}"


def has_cuda(python: TrainingPython, wait: bool | None = None) -> bool | None:
    """Whether the training Python's torch sees a CUDA device: a fit asking for one is
    refused before anything is made, not by the worker after seconds.

    The first answer for an interpreter comes from a subprocess that imports torch
    (seconds; up to TORCH_PROBE_SECONDS): found in a thread as :func:`status`'s is, None
    until it is in unless ``wait`` (default: :func:`waits`) waits for it. The answer, or
    the UserError of a Python whose torch cannot say, is kept until the interpreter or its
    packages change (:func:`forget_status`; Check asks again).
    """
    answer = _devices_answer(python)
    if not _answered(answer, wait):
        return None
    return any(d.startswith("cuda") for d in answer.result())


def checking_cuda(python: TrainingPython) -> bool:
    """Whether :func:`has_cuda`'s answer for ``python`` is still to come; asking starts it."""
    return not _answered(_devices_answer(python), wait=False)


def _devices_answer(python: TrainingPython) -> Future[list[str]]:
    """The devices ``python``'s torch can use ("cpu", "cuda:0 <name>", …), to come."""
    return _asked(_devices, python, _probe_devices, python)


def _probe_devices(python: TrainingPython) -> list[str]:
    try:
        result = subprocess.run(
            check_command(python), cwd=EXTENSION_ROOT, env=python.env, capture_output=True,
            text=True, timeout=TORCH_PROBE_SECONDS, creationflags=popen_flags(),
        )
    except subprocess.TimeoutExpired:
        raise UserError(f"cannot run {python.executable}: "
                        f"it did not answer within {TORCH_PROBE_SECONDS:g} s") from None
    except (OSError, subprocess.SubprocessError) as exc:
        raise UserError(f"cannot run {python.executable}: {exc}") from None
    try:
        return list(_check_result(result.stdout)["devices"])
    except (ValueError, KeyError, IndexError):
        said = [line for line in result.stderr.splitlines() if line.strip()]
        raise UserError(f"{python.executable} could not list torch's devices: "
                        f"{said[-1].strip() if said else 'no output'}") from None


def pinned_requirements(requirements: Path = EXTENSION_ROOT / "requirements.txt") -> list[str]:
    """The project's own pins for the installable packages, so Blender gets what we test."""
    pins = {}
    for line in requirements.read_text(encoding="utf-8").splitlines():
        name, sep, version = line.strip().partition("==")
        if sep:
            pins[name.lower()] = f"{name}=={version}"
    return [pins.get(dist.lower(), dist) for dist in INSTALLABLE]


def install_command(target: Path, constraints: Path) -> list[str]:
    """pip into ``target`` with Blender's Python; writes the numpy pin to ``constraints``.

    pip's --target ignores what is installed, so without the constraint it would resolve a
    numpy of its own choosing; pinned to Blender's version the others are built against it.
    """
    import numpy

    constraints.write_text(f"numpy=={numpy.__version__}\n", encoding="utf-8")
    return [
        sys.executable, "-m", "pip", "install", "--disable-pip-version-check",
        "--no-input", "--progress-bar", "off", "--upgrade",
        # One item each, as every worker command line: a path never reads as an option.
        f"--target={target}", f"--constraint={constraints}",
        *pinned_requirements(),
    ]


def remove_numpy_copy(target: Path) -> None:
    """Delete the numpy pip drops into ``target``: the worker must import Blender's own."""
    for path in target.glob("numpy*"):
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
