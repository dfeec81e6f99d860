import sys
import threading


class UserError(Exception):
    """A problem with what the user gave us (a file, a preset, an option).

    The command line prints its message on one line and exits with status 2; everything
    else that escapes is a bug and is reported as an internal error.
    """


class Cancelled(Exception):
    """The user asked to stop; raised between training steps."""


class Diverged(Exception):
    """Training's loss stopped being a number (NaN or infinite): the weights are lost, so the
    fit fails, saying what to change, rather than going on to a field with no surface."""


# Set by the command line's Ctrl+C and SIGTERM handlers, which raise KeyboardInterrupt too: a
# library that catches BaseException around its imports (trimesh does) swallows that, so the
# stop is kept here for the next check to raise again.
stop_signalled = threading.Event()


def raise_if_stopped() -> None:
    """Stop now (KeyboardInterrupt) where a Ctrl+C or SIGTERM came that was swallowed."""
    if stop_signalled.is_set():
        raise KeyboardInterrupt


def is_stop(exc: BaseException) -> bool:
    """Whether ``exc`` is the user stopping: a cancel, Ctrl+C, or Ctrl+C that arrived inside
    a numba kernel, which re-raises it as the direct cause of a SystemError; after a Ctrl+C
    or SIGTERM, any failure."""
    if stop_signalled.is_set():  # whatever failed after it (trimesh, cut off mid-import)
        return True
    while exc is not None:
        if isinstance(exc, Cancelled | KeyboardInterrupt):
            return True
        exc = exc.__cause__
    return False


def one_line(exc: BaseException) -> str:
    """An exception's message folded onto one line (its type name when it has none)."""
    return " ".join(str(exc).split()) or type(exc).__name__


def no_surface(resolution: int | str, cause: str | None = None) -> str:
    """How a fit whose final field has no zero level at ``resolution`` says so, with the
    likely causes (``cause``: the one a warning of the fit gave); each caller adds what its
    user can do about it."""
    why = cause or ("a part thinner than a grid cell, or tiny beside the whole mesh, or a fit "
                    "too short to form one?")
    return f"the fitted field has no surface at {resolution}³ ({why})"


def learning_rate_note(lr: float) -> str:
    """What a fit that training pushed off the shape (its loss NaN, or risen) says of its
    learning rate, after advising a lower one."""
    return f"(training.lr is {lr:g}; the presets use 5e-4 to 1e-3)"


OUT_OF_MEMORY = "out of memory: try a smaller [training] batch or fewer [sampling] points"
READER_GONE = "the reader of the events went away (broken pipe)"


def failure(exc: BaseException, out_of_memory: str = OUT_OF_MEMORY) -> tuple[str, str]:
    """The kind ("user", "training", "memory", "io", "setup" or "internal") and the one-line
    message of the failure ``exc``: what the command line prints and a fit's report.json
    records as its ``error``. ``out_of_memory`` is the advice for running out of memory. (The
    command line adds to an internal error's line the log of its traceback, which it writes
    only then.)
    """
    if isinstance(exc, UserError):
        return "user", one_line(exc)
    if isinstance(exc, Diverged):
        return "training", one_line(exc)
    if isinstance(exc, ModuleNotFoundError) and exc.name:
        # A Python of the user's own (the command line's, the add-on's Python for training)
        # without one of the dependencies: no bug, and no traceback to read.
        from .dependencies import MODULES

        module = exc.name.partition(".")[0]
        return "setup", (f"this Python ({sys.executable}) has no module {module!r}: install "
                         f"{MODULES.get(module, module)} into it (requirements.txt has the "
                         "versions)")
    if isinstance(exc, MemoryError):
        return "memory", out_of_memory
    if isinstance(exc, BrokenPipeError):
        # Under --events, where a fit has a reader: a parent gone, or one that stopped reading.
        return "io", READER_GONE
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if exc.filename else ""
        return "io", f"{where}{exc.strerror or one_line(exc)}"
    if type(exc).__name__ == "OutOfMemoryError":  # torch.OutOfMemoryError, without torch
        return "memory", f"out of memory on the device: {one_line(exc)[:200]}"
    if isinstance(exc, RuntimeError) and "can't allocate memory" in str(exc):
        # torch's CPU allocator fails with a plain RuntimeError, not MemoryError.
        return "memory", out_of_memory
    return "internal", f"internal error: {one_line(exc)[:300]}"
