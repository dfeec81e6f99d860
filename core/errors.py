class UserError(Exception):
    """A problem with what the user gave us (a file, a preset, an option).

    The command line prints its message on one line and exits with status 2; everything
    else that escapes is a bug and is reported as an internal error.
    """


class Cancelled(Exception):
    """The user asked to stop; raised between training steps."""


def is_stop(exc: BaseException) -> bool:
    """Whether ``exc`` is the user stopping: a cancel, Ctrl+C, or Ctrl+C that arrived inside
    a numba kernel, which re-raises it as the direct cause of a SystemError."""
    while exc is not None:
        if isinstance(exc, Cancelled | KeyboardInterrupt):
            return True
        exc = exc.__cause__
    return False


def one_line(exc: BaseException) -> str:
    """An exception's message folded onto one line (its type name when it has none)."""
    return " ".join(str(exc).split()) or type(exc).__name__


def no_surface(resolution: int | str) -> str:
    """How a fit whose final field has no zero level at ``resolution`` says so, with the
    likely causes; each caller adds what its user can do about it."""
    return (f"the fitted field has no surface at {resolution}³ (a part thinner than a grid "
            "cell, or tiny beside the whole mesh, or a fit too short to form one?)")
