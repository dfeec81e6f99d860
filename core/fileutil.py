"""Output files and folders: an interrupted run leaves the previous file or none, never a torn
one, and a new fit never mixes into an earlier one's folder."""

from __future__ import annotations

import errno
import fnmatch
import json
import os
import re
import stat
import tempfile
import unicodedata
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager, suppress
from pathlib import Path

from .errors import UserError

# Only on Windows, whose locks need a file (see hold_folder).
LOCK_NAME = ".curriculum-sdf.lock"
# What a fit writes into its folder; nothing else there is its to replace or delete.
FIT_MESHES = ("final.ply", "stage_*.ply")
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
def hold_folder(folder: Path) -> Iterator[int | None]:
    """Keep ``folder`` to this process while the block runs: a second writer is refused.

    Two fits into one folder would interleave their meshes and delete each other's
    temporaries. The lock is the operating system's, so a killed holder releases it. On
    POSIX the block gets the locked descriptor, which a parent can hand to the child that
    writes there next (``handed_lock_env``), so that no other fit takes the folder between
    the two; elsewhere None.
    """
    if os.name == "nt":
        import msvcrt

        # Windows locks byte ranges of files, not folders. The file stays (deleting it would
        # let a third writer lock a new one while the second holds the old), and
        # check_output_dir does not count it as content.
        handle = open(folder / LOCK_NAME, "a+b")
        try:
            handle.seek(0)
            msvcrt.locking(handle.fileno(), msvcrt.LK_NBLCK, 1)
        except OSError:
            handle.close()
            raise folder_busy(folder) from None
        try:
            yield None
        finally:
            handle.seek(0)
            # Unlocked before closing: Windows may release a lock left to close() late.
            msvcrt.locking(handle.fileno(), msvcrt.LK_UNLCK, 1)
            handle.close()
        return
    import fcntl

    fd = _handed_lock(folder)
    if fd is None:
        fd = os.open(folder, os.O_RDONLY)
    else:
        del os.environ[LOCK_FD_VARIABLE]  # taken once: it closes with this block
    try:
        try:
            # On a handed descriptor this succeeds: the lock is already this descriptor's.
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise folder_busy(folder) from None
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


def handed_lock_env(fd: int | None) -> dict[str, str]:
    """What a child's environment needs to take over the lock ``hold_folder`` gave as
    ``fd`` (pass ``fd`` to it too: subprocess's ``pass_fds``); nothing where there is none."""
    return {} if fd is None else {LOCK_FD_VARIABLE: str(fd)}


def _handed_lock(folder: Path) -> int | None:
    """The descriptor the parent handed over (``handed_lock_env``), locked on ``folder``."""
    text = os.environ.get(LOCK_FD_VARIABLE)
    if text is None:
        return None
    try:
        fd = int(text)
        held, here = os.fstat(fd), os.stat(folder)
    except (ValueError, OSError):
        return None
    # Another folder's (a parent's mistake): it stays held until this process ends.
    return fd if (held.st_dev, held.st_ino) == (here.st_dev, here.st_ino) else None


def check_not_held(folder: Path, option: str = "folder") -> None:
    """Refuse ``folder`` while another fit holds it (``hold_folder``), asked without taking
    it: before its other checks, whose advice (--overwrite) would be wrong for it. Not for a
    process that holds it itself, which would find its own lock.
    """
    if _held_elsewhere(folder):
        raise folder_busy(folder, option)


def _held_elsewhere(folder: Path) -> bool:
    """Only where the lock is the folder's own (POSIX); a lock its parent handed this process
    is its own. On Windows the lock is taken, and refused, when the fit begins."""
    try:
        if os.name == "nt" or not folder.is_dir():
            return False
    except OSError:
        return False  # a path the system refuses (a name too long): the checks after say so
    import fcntl

    if _handed_lock(folder) is not None:
        return False
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return False  # cannot be asked: the fit's own lock will answer
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # and the trial lock with it
    return False


def folder_busy(folder: Path, option: str = "folder") -> UserError:
    """The refusal of a folder that another fit is writing to; ``option`` names where the
    user chooses another (the add-on's Output Folder)."""
    return UserError(f"{folder}: another fit is writing to this folder; wait for it or "
                     f"choose another {option}")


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
        raise UserError(f"{out_dir}: already holds files (an earlier fit?); "
                        f"choose another {option} or pass --overwrite")
    check_writable(out_dir)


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
        # A fit's own final.ply, say, whose report.json would then describe another mesh.
        raise UserError(f"{path}: already exists; choose another --out or pass --overwrite")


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
                        f"{label}: no such file")
    return path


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
