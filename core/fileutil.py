"""Output files and folders: an interrupted run leaves the previous file or none, never a torn
one, and a new fit never mixes into an earlier one's folder."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import UserError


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


def remove_temporaries(folder: str | os.PathLike) -> None:
    """Delete what :func:`atomic_path` left in ``folder`` when its writer was killed.

    Only for a folder whose writer is known to be gone: a live one's file would vanish.
    """
    for tmp in Path(folder).glob(".*.tmp"):
        tmp.unlink(missing_ok=True)


def _umask() -> int:
    mask = os.umask(0)  # the only portable way to read it is to set it
    os.umask(mask)
    return mask


def write_json(path: str | os.PathLike, data: object) -> None:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")


def check_output_dir(out_dir: Path, overwrite: bool = False) -> None:
    """Refuse to mix a new fit into an earlier one's folder."""
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"{out_dir}: exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise UserError(f"{out_dir}: already holds files (an earlier fit?); "
                        "choose another --out or pass --overwrite")


def check_output_file(path: Path, suffix: str, *inputs: Path) -> None:
    """Refuse an output file that cannot be written or would replace one of the inputs.

    Checked before the work, so a long extraction does not end in a failed write.
    """
    if path.suffix.lower() != suffix:
        raise UserError(f"{path}: the output is written as {suffix}; name it *{suffix}")
    if path.is_dir():
        raise UserError(f"{path}: is a folder; give a file name")
    if not path.parent.is_dir():
        raise UserError(f"{path.parent}: no such folder")
    for source in inputs:
        if path.exists() and source.exists() and os.path.samefile(path, source):
            raise UserError(f"{path}: is the input file; choose another output")


def check_input_file(path: str | os.PathLike, what: str = "") -> Path:
    """``path`` as a Path if it is a readable file's name; else a UserError that says why."""
    path = Path(path)
    label = f"{what} {path}" if what else str(path)
    if path.is_dir():
        raise UserError(f"{label}: is a folder, not a file")
    if not path.is_file():
        raise UserError(f"{label}: no such file")
    return path
