"""Output files and folders: an interrupted run leaves the previous file or none, never a torn
one, and a new fit never mixes into an earlier one's folder."""

from __future__ import annotations

import errno
import fnmatch
import json
import os
import re
import signal
import stat
import tempfile
import threading
import unicodedata
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager, suppress
from pathlib import Path
from typing import Literal

from .errors import UserError

# Only on Windows, whose locks need a file (see hold_folder).
LOCK_NAME = ".curriculum-sdf.lock"
# What a fit writes into its folder; nothing else there is its to replace or delete.
FINAL_MESH = "final.ply"
FIT_MESHES = (FINAL_MESH, "stage_*.ply")
FIT_OUTPUTS = ("report.json", "model.pt", *FIT_MESHES)


def is_fit_output(name: str, patterns: tuple[str, ...] = FIT_OUTPUTS) -> bool:
    """Whether ``name`` is a plain file name (no folder) of one of a fit's files."""
    return ("/" not in name and "\\" not in name
            and any(fnmatch.fnmatchcase(name, pattern) for pattern in patterns))


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """Yield a temporary path beside ``path``; it replaces ``path`` only if the block succeeds."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        exc.filename = str(path)  # not the temporary name, which the user never gave
        raise
    os.close(fd)
    try:
        yield tmp
        # mkstemp makes the file private (0600); results get the permissions of any new file.
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        # A failed write (disk full) names no file, a failed replace the temporary one.
        if isinstance(exc, OSError) and exc.filename in (None, tmp):
            exc.filename, exc.filename2 = str(path), None
        raise


def remove_temporaries(folder: str | os.PathLike, names: tuple[str, ...] = ("*",)) -> None:
    """Delete what :func:`atomic_path` left in ``folder`` when its writer was killed.

    ``names`` are globs of the files whose temporaries go, so a fit clears only its own and
    not a user's ``.draft.tmp``. Only for a folder whose writer is known to be gone (see
    :func:`hold_folder`): a live one's file would vanish.
    """
    for name in names:
        for tmp in Path(folder).glob(f".{name}.*.tmp"):
            tmp.unlink(missing_ok=True)


@contextmanager
def hold_folder(folder: Path, option: str = "folder", pass_on: bool = False
                ) -> Iterator[int | None]:
    """Keep ``folder`` to this process while the block runs: a second writer is refused
    (``option`` names where the user chooses another, as for :func:`folder_busy`).

    Two fits into one folder would interleave their meshes and delete each other's
    temporaries. The lock is the operating system's, so a killed holder releases it. On
    POSIX the block gets the locked descriptor, which a parent can hand to the child that
    writes there next (``handed_lock_env``), so that no other fit takes the folder between
    the two; elsewhere None.

    ``pass_on``: the next ``hold_folder`` of ``folder`` in this process, within the block,
    goes on under this lock instead of being refused: a command holds its folder from its
    first check, and the fit it then starts takes the folder over without letting it go.
    """
    passed = _passed_identity(folder)
    if passed is not None:
        yield _passed.pop(passed)  # taken once; the holder's block lets it go
        return
    handed = _handed_lock(folder)
    if handed is not None:
        del os.environ[LOCK_FD_VARIABLE]  # taken once: it closes with this block
    with ExitStack() as held:
        try:
            fd = held.enter_context(_locked(folder, handed))
        except BlockingIOError:
            raise folder_busy(folder, option) from None
        identity = _identity(folder)
        _held_here.add(identity)
        held.callback(_held_here.discard, identity)
        if pass_on:
            _passed[identity] = fd
            held.callback(_passed.pop, identity, None)
        yield fd


def _passed_identity(folder: Path) -> tuple[int, int] | None:
    """``folder``'s identity where a holder in this process passes its lock on to the next
    hold of it (``hold_folder``'s pass_on); else None."""
    if not _passed:
        return None
    try:
        identity = _identity(folder)
    except OSError:
        return None  # a missing folder: its own hold says so
    return identity if identity in _passed else None


@contextmanager
def _locked(folder: Path, handed: int | None = None, make: bool = True) -> Iterator[int | None]:
    """Lock ``folder`` for the block without waiting; BlockingIOError while another process
    holds it. Yields the locked descriptor on POSIX (``handed``, where given), else None.
    ``make``: whether Windows may create its lock file; without one no fit holds the folder.
    """
    if os.name == "nt":
        import msvcrt

        # Windows locks byte ranges of files, not folders. The file stays (deleting it would
        # let a third writer lock a new one while the second holds the old), and
        # check_output_dir does not count it as content.
        try:
            handle = open(folder / LOCK_NAME, "a+b" if make else "r+b")
        except FileNotFoundError:
            if make:
                raise
            yield None
            return
        with handle:
            handle.seek(0)
            try:
                msvcrt.locking(handle.fileno(), msvcrt.LK_NBLCK, 1)
            except OSError:
                raise BlockingIOError(errno.EAGAIN, "locked", str(folder)) from None
            try:
                yield None
            finally:
                handle.seek(0)
                # Unlocked before closing: Windows may release a lock left to close() late.
                msvcrt.locking(handle.fileno(), msvcrt.LK_UNLCK, 1)
        return
    import fcntl

    fd = os.open(folder, os.O_RDONLY) if handed is None else handed
    try:
        # On a handed descriptor this succeeds: the lock is already this descriptor's.
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        yield fd
    finally:
        os.close(fd)  # which releases the lock


@contextmanager
def hold_folder_when_made(folder: Path) -> Iterator[Callable[[], None]]:
    """Hold ``folder`` for the block: at once where it exists, so a second writer is refused
    before any work; else from when the block calls what it gets, which makes the folder
    then, so that input refused by the work before leaves no folder behind."""
    with ExitStack() as held:
        holding = folder.is_dir()
        if holding:
            held.enter_context(hold_folder(folder))

        def make_and_hold() -> None:
            nonlocal holding
            if not holding:
                folder.mkdir(parents=True, exist_ok=True)
                held.enter_context(hold_folder(folder))
                holding = True

        yield make_and_hold


def remove_if_empty(folder: Path) -> None:
    """Remove ``folder`` if nothing but a lock file of ours is in it (a fit that never
    wrote anything there); on Windows ``hold_folder`` leaves that file behind."""
    with suppress(OSError):  # not empty, gone, or the lock file still open
        if not folder_content(folder):
            (folder / LOCK_NAME).unlink(missing_ok=True)
            folder.rmdir()


# The environment variable that tells a child which inherited descriptor holds its folder.
LOCK_FD_VARIABLE = "CURRICULUM_SDF_LOCK_FD"
# The folders this process holds (hold_folder), by _identity: its own locks are no other
# fit's, though a trial lock would find them taken.
_held_here: set[tuple[int, int]] = set()
# The folders whose holder in this process passes its lock on to their next hold_folder
# (pass_on), by _identity, with the locked descriptor (None on Windows).
_passed: dict[tuple[int, int], int | None] = {}


def _identity(folder: Path | int) -> tuple[int, int]:
    """The device and inode of ``folder`` (a path, or an open descriptor of it)."""
    found = os.fstat(folder) if isinstance(folder, int) else os.stat(folder)
    return found.st_dev, found.st_ino


def handed_lock_env(fd: int | None) -> dict[str, str]:
    """What a child's environment needs to take over the lock ``hold_folder`` gave as
    ``fd`` (pass ``fd`` to it too: subprocess's ``pass_fds``); nothing where there is none."""
    return {} if fd is None else {LOCK_FD_VARIABLE: str(fd)}


def _handed_lock(folder: Path) -> int | None:
    """The descriptor the parent handed over (``handed_lock_env``), locked on ``folder``."""
    text = os.environ.get(LOCK_FD_VARIABLE)
    if text is None or os.name == "nt":  # Windows cannot hand a lock over
        return None
    try:
        fd = int(text)
        handed = _identity(fd) == _identity(folder)
    except (ValueError, OSError):
        return None
    # Another folder's (a parent's mistake): it stays held until this process ends.
    return fd if handed else None


def check_not_held(folder: Path, option: str = "folder") -> None:
    """Refuse ``folder`` while another process holds it (``hold_folder``), asked without
    taking it: before its other checks, whose advice (--overwrite) would be wrong for it."""
    if _held_elsewhere(folder):
        raise folder_busy(folder, option)


def _held_elsewhere(folder: Path) -> bool:
    """Whether another process holds ``folder`` (``hold_folder``), asked with a trial lock
    that goes at once. This process's own locks, taken or handed to it, are not another's."""
    try:
        if (not folder.is_dir() or _identity(folder) in _held_here
                or _handed_lock(folder) is not None):
            return False
        with _locked(folder, make=False):
            return False
    except BlockingIOError:
        return True
    except OSError:
        # A path the system refuses (a name too long), or a folder that cannot be opened:
        # the checks after, or the fit's own lock, will answer.
        return False


def folder_busy(folder: Path, option: str = "folder") -> UserError:
    """The refusal of a folder that another process is writing to; ``option`` names where
    the user chooses another (the add-on's Output Folder). The lock does not say whose it
    is, the folder does: an evaluation's has its mark, any other is a fit's."""
    from .evaluate import is_evaluation_folder  # here: evaluate imports this module

    holder = "evaluation" if is_evaluation_folder(folder) else "fit"
    return UserError(f"{folder}: another {holder} is writing to this folder; wait for it or "
                     f"choose another {option}")


# What a report.json says of a fit that is no longer running but never said how it ended
# (killed by SIGKILL, a crash or a power cut): see fit_status.
INTERRUPTED = "interrupted"


def read_report(folder: Path) -> dict | None:
    """``folder``'s report.json as the fit wrote it; None where there is none, or it is not a
    fit's (not JSON, not an object)."""
    try:
        report = json.loads((folder / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return report if isinstance(report, dict) else None


def fit_status(folder: str | os.PathLike) -> str | None:
    """The status of the fit in ``folder`` as it stands now: its report's (None without one),
    but ``interrupted`` where the report says ``running`` while no process holds the folder.

    A fit holds its folder for as long as it runs, and the lock goes with the process, so a
    fit killed before it could record its end is told from a live one by the lock alone. (A
    process that holds the folder itself is not the fit that wrote the report: the fit
    never asks.)
    """
    folder = Path(folder)
    # The lock first: a fit that ends in between has written its end before letting go, and
    # one that starts in between writes its report only after sampling.
    held = _held_elsewhere(folder)
    report = read_report(folder)
    status = None if report is None else report.get("status")
    return INTERRUPTED if status == "running" and not held else status


# The ends that a caller who saw a fit's process end may record for it (mark_ended).
EndStatus = Literal["failed", "cancelled"]
ENDS: tuple[EndStatus, ...] = ("failed", "cancelled")


def mark_ended(folder: str | os.PathLike, status: EndStatus, error: str | None = None, *,
               unreported: bool = False) -> None:
    """Record in ``folder``'s report.json that its fit ended with ``status``, as the fit
    itself would have: "failed" with ``error``, or "cancelled"; where the report still says
    running, or, with ``unreported``, where the fit wrote none (it ended while sampling). For
    the caller that saw the fit's process end without writing its end (kill -9, the
    out-of-memory killer, a crash, or a cancel it ignored until it was killed), so that
    whoever reads the file (a farm, a script) does not wait for it, or find nothing.

    Only while holding the folder, and only over a report still running: a fit that took
    the folder meanwhile writes there now, and a report the fit ended itself is its own word.
    """
    if status not in ENDS:  # "complete" is the fit's own word, and only it can tell
        raise ValueError(f"mark_ended: status must be one of {', '.join(ENDS)} (got {status!r})")
    folder = Path(folder)
    end = {"status": status} if error is None else {"status": status, "error": error}
    try:
        with hold_folder(folder):
            report = read_report(folder)
            if report is not None and report.get("status") == "running":
                write_report_end(folder, report | end)
            elif unreported and not (folder / "report.json").exists():
                write_json(folder / "report.json", end)
    except (UserError, OSError):
        pass  # held by another fit, or gone: not the caller's to mark


# How write_json begins a fit's report, its status first, while the fit runs: the bytes
# write_report_end overwrites where the disk has no room for a new copy.
_RUNNING_START = b'{\n  "status": "running",'


def write_report_end(folder: Path, report: dict) -> None:
    """Write ``report``, whose status says how its fit ended, as ``folder``'s report.json.

    A full disk refuses the new copy that an atomic write makes; then the status alone goes
    over the "running" of the report there, in its own bytes, which needs no room: the rest
    stays as the fit last wrote it, but nobody waits for a fit that has ended. The copy's
    OSError is raised where that cannot be done either.
    """
    path = folder / "report.json"
    try:
        write_json(path, report)
    except OSError:
        if not _end_in_place(path, report["status"]):
            raise


def _end_in_place(path: Path, status: str) -> bool:
    """Overwrite the start of the running report ``path`` with ``status``, in as many bytes
    (its first line and status line in one); whether it was done."""
    end = f'{{"status": {json.dumps(status)},'.encode().ljust(len(_RUNNING_START))
    try:
        with open(path, "r+b") as file:
            if len(end) != len(_RUNNING_START) or file.read(len(end)) != _RUNNING_START:
                return False
            file.seek(0)
            file.write(end)
    except OSError:
        return False
    return True


@contextmanager
def stops_held() -> Iterator[None]:
    """Hold Ctrl+C and SIGTERM off while the block runs, then let the first that came take
    effect: for writes that must all be done or none, a mesh and the report that lists it.

    Signals reach only the main thread's handlers; elsewhere the block runs as it is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    held: dict[int, object] = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        # None: a handler set outside Python (an embedding program's), not ours to swap.
        if signal.getsignal(signum) is not None:
            held[signum] = signal.signal(signum, lambda number, _frame: came.append(number))
    try:
        yield
    finally:
        for signum, handler in held.items():
            signal.signal(signum, handler)
        if came:
            signal.raise_signal(came[0])  # to the handler it was meant for, now


def check_extract_target(out: Path, model: Path) -> None:
    """Refuse to mesh ``model`` into ``out`` where that would make a fit's report wrong:
    ``out`` in a folder a fit is writing to, under a name its meshes have, or a mesh that the
    report in ``out``'s folder describes as something else (see ``pipeline.write_extraction``).
    Asked before the work; the write asks again, holding the folder."""
    if named_like_fit_mesh(out):
        check_not_held(out.parent, "--out")
        extract_target_role(read_report(out.parent), out, model)


def named_like_fit_mesh(path: Path) -> bool:
    """Whether ``path`` has the name of a mesh a fit writes (final.ply, stage_N.ply)."""
    # In any case: a disk that ignores case takes FINAL.PLY for final.ply.
    return is_fit_output(path.name.lower(), FIT_MESHES)


def is_report_mesh(out: Path, name: object) -> bool:
    """Whether the mesh ``name`` of the report in ``out``'s folder is the file ``out``: the
    same name, or one that differs only in case on a disk that ignores it. (Not any link to
    it: writing ``out`` replaces the name, not the file it leads to.)"""
    if not isinstance(name, str) or not is_fit_output(name, FIT_MESHES):
        return False
    there = out.parent / name
    return name == out.name or (name.lower() == out.name.lower() and out.exists()
                                and there.exists() and os.path.samefile(out, there))


def extract_target_role(report: dict | None, out: Path, model: Path) -> str | None:
    """What ``report`` (of ``out``'s folder) says ``out`` is, where ``model`` may be meshed
    into it: "final", one of the "earlier" meshes, or None (not one of its files). Refuses a
    stage's mesh, and the final mesh from another model than the fit's."""
    folder = out.parent
    try:
        entry = report.get("final")
        # A final field without a surface wrote no mesh: extract may write the one it lacks.
        final = entry is not None and is_report_mesh(out, entry.get("mesh") or FINAL_MESH)
        stages = [row for row in report.get("stages", []) if is_report_mesh(out, row.get("mesh"))]
        earlier = any(is_report_mesh(out, name) for name in report.get("earlier_meshes", []))
    except (AttributeError, TypeError):
        return None  # no report, or not a fit's: it describes nothing
    if final:
        own = folder / "model.pt"
        if not (own.exists() and os.path.samefile(model, own)):
            raise UserError(f"{out}: is the final mesh of the fit in {folder} (its report.json "
                            f"describes it), and {model} is not that fit's model; extract "
                            f"{own} onto it, or choose another --out")
        return "final"
    if stages:
        raise UserError(f"{out}: is the mesh of stage {stages[0].get('index')} of the fit in "
                        f"{folder} (its report.json describes it), and extract meshes the "
                        "model's final field; choose another --out")
    return "earlier" if earlier else None


def _umask() -> int:
    mask = os.umask(0)  # the only portable way to read it is to set it
    os.umask(mask)
    return mask


def write_json(path: str | os.PathLike, data: object) -> None:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")


# What a file manager leaves in any folder it shows: no content of the user's.
_SYSTEM_FILES = frozenset({".DS_Store", "Thumbs.db", "desktop.ini"})
# Names Windows gives to devices, whatever the suffix: no file or folder may have them.
# Windows reserves these names with any extension (CON.txt), and also with superscript
# digits (COM¹) and trailing spaces; CONIN$ and CONOUT$ open the console.
_WINDOWS_DEVICES = frozenset({"con", "prn", "aux", "nul", "conin$", "conout$",
                              *(f"{port}{digit}" for port in ("com", "lpt")
                                for digit in "0123456789¹²³")})


def is_windows_device(name: str) -> bool:
    """Whether Windows reads the file or folder name ``name`` as a device."""
    return name.split(".")[0].rstrip(" ").casefold() in _WINDOWS_DEVICES


def folder_content(folder: Path) -> set[str]:
    """The names in ``folder`` (none if it is missing) that are content: not the fit's lock
    file (Windows), not a file manager's .DS_Store, Thumbs.db or desktop.ini."""
    if not folder.is_dir():
        return set()
    return {entry.name for entry in folder.iterdir()} - {LOCK_NAME} - _SYSTEM_FILES


def folder_name(name: str, max_bytes: int = 100) -> str:
    """``name`` as one folder name on any file system: letters and digits of any script
    stay, anything else but "." and "-" becomes "_", cut to ``max_bytes`` of UTF-8 (an
    object's name may have 255 bytes, more than a folder name with a suffix may); a
    Windows device name (CON, aux.1) gets a "_"."""
    safe = re.sub(r"[^\w.-]+", "_", unicodedata.normalize("NFC", name)).strip("._")
    safe = safe.encode()[:max_bytes].decode("utf-8", "ignore").rstrip("._") or "object"
    return f"{safe}_" if is_windows_device(safe) else safe


def check_output_dir(out_dir: Path, overwrite: bool = False, option: str = "--out") -> None:
    """Refuse to mix a new fit into an earlier one's folder, or one that cannot be made.

    ``option`` names the setting the folder came from, for the message.
    """
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"{out_dir}: exists and is not a folder")
    if not overwrite and folder_content(out_dir):  # listed only when it matters
        raise UserError(f"{out_dir}: already holds files ({folder_holds(out_dir)}); "
                        f"choose another {option} or pass --overwrite")
    check_writable(out_dir)


def folder_holds(folder: Path) -> str:
    """What the folder ``folder``, which holds files, holds, as its refusal says it: the
    state of the fit there (``a complete fit``), an evaluation, or ``an earlier fit?``."""
    from .evaluate import is_evaluation_folder  # here: evaluate imports this module

    status = fit_status(folder)
    return ("a fit that was interrupted: its report.json says running, but no process is "
            "writing there" if status == INTERRUPTED else
            f"a {status} fit" if status in ("complete", "cancelled", "failed") else
            "an evaluation" if is_evaluation_folder(folder) else "an earlier fit?")


def check_writable(path: Path, folder: Path | None = None) -> None:
    """``folder`` (default ``path``; made later where missing) can take new files.

    Tried with a temporary file in the nearest existing folder, not ``os.access``: that
    says yes to root in a read-only or virtual file system (/proc), and to a full disk.
    Errors name ``path``, the name the user gave.
    """
    folder = Path(os.path.abspath(path if folder is None else folder))
    existing = next(p for p in (folder, *folder.parents) if os.path.lexists(p))
    if not existing.exists():
        raise UserError(f"{path}: cannot be made, {existing} is a broken link")
    if not existing.is_dir():
        raise UserError(f"{path}: cannot be made, {existing} is a file")
    try:
        with tempfile.NamedTemporaryFile(dir=existing, prefix=".curriculum-sdf-check-"):
            pass
    except OSError as exc:
        # /proc answers "no such file" for a file it will not create.
        reason = "it takes no new files" if exc.errno == errno.ENOENT else exc.strerror or exc
        raise UserError(f"{path}: cannot write in {existing} ({reason})") from None


def check_output_file(path: Path, suffix: str, *inputs: Path, overwrite: bool = False) -> None:
    """Refuse an output file that cannot be written, would replace one of the inputs, or
    would replace any other file unless ``overwrite``.

    Checked before the work, so a long extraction does not end in a failed write.
    """
    if path.suffix.lower() != suffix:
        raise UserError(f"{path}: the output is written as {suffix}; name it *{suffix}")
    if path.is_dir():
        raise UserError(f"{path}: is a folder; give a file name")
    if not path.parent.is_dir():
        raise UserError(f"{path.parent}: no such folder")
    check_writable(path, path.parent)
    for source in inputs:
        if path.exists() and source.exists() and os.path.samefile(path, source):
            raise UserError(f"{path}: is the input file; choose another output")
    if path.exists() and not overwrite:
        # A fit's own final.ply, say: the result of a long fit, not to be lost by a typo.
        raise UserError(f"{path}: already exists; choose another --out or pass --overwrite")


def file_stamp(path: Path) -> tuple[int, int] | None:
    """Which file ``path`` is now (inode and modification time: a file written atomically,
    as every output here is, is a new inode), None where there is none."""
    try:
        stat_result = path.stat()
    except OSError:
        return None
    return stat_result.st_ino, stat_result.st_mtime_ns


def check_input_file(path: str | os.PathLike, what: str = "") -> Path:
    """``path`` as a Path if it is a readable file's name; else a UserError that says why."""
    path = Path(path)
    label = f"{what} {path}" if what else str(path)
    if path.is_dir():
        raise UserError(f"{label}: is a folder, not a file")
    if not path.is_file():
        # Reading a named pipe would wait for a writer, a device never end.
        kind = _special_kind(path)
        raise UserError(f"{label}: is {kind}, not a regular file" if kind else
                        f"{label}: {_missing(path)}")
    return path


def _missing(path: Path) -> str:
    """Why ``path``, which is no file or folder, cannot be read: a link that leads nowhere
    is said to be one (its name exists, so "no such file" would puzzle)."""
    if not path.is_symlink():
        return "no such file"
    try:
        path.stat()
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return "is a link that loops (it leads back to itself through links)"
    return f"is a broken link (to {os.readlink(path)}, which does not exist)"


def _special_kind(path: Path) -> str | None:
    """What ``path`` is when it exists but is neither a file nor a folder."""
    try:
        mode = path.stat().st_mode
    except OSError:
        return None
    for test, kind in ((stat.S_ISFIFO, "a named pipe (FIFO)"), (stat.S_ISSOCK, "a socket"),
                       (stat.S_ISCHR, "a device"), (stat.S_ISBLK, "a device")):
        if test(mode):
            return kind
    return None
