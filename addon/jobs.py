"""Worker subprocesses and the main-thread timer that feeds their output to Blender.

A reader thread per worker only moves stdout lines into a queue: Python threads touching
Blender data crash it, so every bpy call happens in :func:`tick` (a bpy.app.timers callback
on the main thread) or, in background mode, in :meth:`Job.run` on the caller's thread. This
is the shape of Blender's own extension manager (bl_pkg), which runs its jobs the same way.
"""

from __future__ import annotations

import contextlib
import queue
import signal
import subprocess
import threading
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import IO

import bpy

from ..core.cli import EXIT_CANCELLED, EXIT_USER
from ..core.errors import UserError
from ..core.fileutil import handed_lock_env
from .deps import popen_flags, redraw

# The protocol asks the worker to stop between steps; after this it is terminated, then
# killed, so Cancel always returns within about a second even mid-step.
CANCEL_GRACE_SECONDS = 0.4
TICK_SECONDS = 0.1

# How the command line starts the one line it prints for a user's mistake (exit EXIT_USER).
_USER_ERROR = "error: "

LineHandler = Callable[[str], None]
ExitHandler = Callable[["Job"], None]


def _read_lines(stream: IO[bytes], lines: queue.Queue[str | None]) -> None:
    """Reader thread body: no bpy here, only the queue (None marks end of output)."""
    try:
        for raw in stream:
            lines.put(raw.decode("utf-8", "replace").rstrip("\r\n"))
    finally:
        lines.put(None)


class Job:
    """One worker process; its stdout lines go to ``on_line``, its end to ``on_exit``.

    ``error`` holds the one-line reason a job failed ("" when it did not), ``cancelled``
    whether the user stopped it.
    """

    def __init__(self, key: str, argv: list[str], *, cwd: Path, env: dict[str, str],
                 log_path: Path, on_line: LineHandler, on_exit: ExitHandler,
                 label: str = "the worker", folder_lock: int | None = None) -> None:
        self.key = key
        self.label = label  # names the process in error messages
        self.log_path = log_path
        self.on_line = on_line
        self.on_exit = on_exit
        self.error = ""
        self.cancelled = False
        self.done = False
        self._lines: queue.Queue[str | None] = queue.Queue()
        try:
            log = open(log_path, "wb")
        except OSError as exc:  # a read-only share, say: not the Python's fault
            raise UserError(f"{log_path.parent}: cannot write here "
                            f"({exc.strerror or exc})") from None
        with log:
            try:
                # The child keeps its own copy of the log handle; ours can close right away.
                # ``folder_lock``: the held descriptor of the folder it writes (hold_folder's),
                # inherited so that the folder is never free between its caller and it.
                self.process = subprocess.Popen(
                    argv, cwd=cwd, env={**env, **handed_lock_env(folder_lock)},
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log,
                    creationflags=popen_flags(),
                    pass_fds=() if folder_lock is None else (folder_lock,),
                )
            except OSError as exc:
                raise UserError(f"cannot start {argv[0]}: {exc.strerror or exc}") from None
        self._reader = threading.Thread(
            target=_read_lines, args=(self.process.stdout, self._lines),
            name=f"curriculum-sdf {key}", daemon=True,
        )
        self._reader.start()

    def pump(self, block: bool = False, timeout: float | None = None) -> bool:
        """Hand over the lines that arrived (all of them until EOF when ``block``, or until
        none came for ``timeout`` seconds).

        Returns True once the worker has exited and everything was handled.
        """
        while not self.done:
            try:
                line = self._lines.get(block=block, timeout=timeout)
            except queue.Empty:
                return False
            if line is None:
                self._finish()
            elif line.strip() and not (self.cancelled or self.error):
                # After Cancel or a failure nothing more is applied: the user keeps what
                # they saw.
                try:
                    self.on_line(line)
                except Exception as exc:  # a handler bug must cost this job, not Blender
                    self.fail(f"internal error while applying worker output: {exc}")
        return True

    def run(self) -> Job:
        """Background mode: apply every line as it arrives until the worker exits, or
        cancel it once :func:`request_stop` was called."""
        global _stop_requested
        while not self.pump(block=True, timeout=TICK_SECONDS):
            if _stop_requested:
                self.cancel()
        _stop_requested = False  # it was meant for this job, finished now either way
        return self

    def fail(self, message: str) -> None:
        """Stop the worker because of ``message`` (keeps the first reason)."""
        self.error = self.error or message
        self.stop()

    def cancel(self) -> None:
        self.cancelled = True
        self.stop()

    def stop(self) -> None:
        """Ask the worker to stop, then insist; returns when it has exited. One killed
        here records no end of its own: ``on_exit`` sees to its files."""
        process = self.process
        if process.poll() is None:
            try:
                # "cancel" then EOF: either one makes the worker stop between steps.
                process.stdin.write(b"cancel\n")
                process.stdin.close()
            except OSError:
                pass  # it is exiting already
            for escalate in (process.terminate, process.kill):
                try:
                    process.wait(CANCEL_GRACE_SECONDS)
                    break
                except subprocess.TimeoutExpired:
                    escalate()
            process.wait()
        # Its stdout is closed now, so the reader reaches EOF at once.
        self._reader.join(timeout=1.0)
        self.pump()

    def stderr_tail(self) -> str:
        """The last non-empty line the worker wrote to its log (stderr)."""
        try:
            text = self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        lines = [line.strip() for line in text.splitlines() if line.strip()]
        return lines[-1] if lines else ""

    def _failure(self, returncode: int) -> str:
        """Why the worker failed, in one line."""
        tail = self.stderr_tail()
        if returncode == EXIT_USER and tail.startswith(_USER_ERROR):
            # The command line's own reason for a user's mistake (a damaged model.pt) is
            # the whole story; the process details would only hide it.
            return tail.removeprefix(_USER_ERROR)
        # Negative: killed by a signal (POSIX), e.g. the out-of-memory killer.
        how = (f"was killed (signal {-returncode})" if returncode < 0
               else f"stopped with exit status {returncode}")
        return f"{self.label} {how}" + (f": {tail}" if tail else "")

    def _finish(self) -> None:
        self.done = True
        returncode = self.process.wait()
        if self.process.stdin and not self.process.stdin.closed:
            self.process.stdin.close()
        # Ctrl+C at a terminal reaches the worker too (as SIGTERM does where a farm or a
        # shutdown stops the process group): it exits as cancelled, or is killed or stops
        # with a KeyboardInterrupt (status 1) if it arrives before its Python can turn it
        # into a clean cancel, maybe before run() has seen the stop it asked for. The user
        # stopped it either way; not so a worker that stop() ended after a failure.
        stopped_by = (EXIT_CANCELLED, -signal.SIGINT, -signal.SIGTERM)
        self.cancelled = self.cancelled or (not self.error and (
            returncode in stopped_by or (returncode != 0 and _stop_requested)))
        if returncode != 0 and not self.cancelled and not self.error:
            self.error = self._failure(returncode)
        _running.pop(self.key, None)
        self.on_exit(self)


_running: dict[str, Job] = {}
_stop_requested = False


def request_stop() -> None:
    """Cancel the job a background operator is waiting for (:meth:`Job.run`), or the next.

    For a signal handler (run_fit.py's Ctrl+C): it only sets a flag, because an exception
    raised into an operator's Python is printed by Blender as a traceback.
    """
    global _stop_requested
    _stop_requested = True


def get(key: str) -> Job | None:
    return _running.get(key)


def running() -> list[Job]:
    return list(_running.values())


def start(job: Job) -> Job:
    """Track ``job`` and make sure the timer that pumps it runs (interactive mode)."""
    _running[job.key] = job
    if not bpy.app.timers.is_registered(tick):
        bpy.app.timers.register(tick, first_interval=TICK_SECONDS, persistent=True)
    return job


def tick() -> float | None:
    """bpy.app.timers callback: apply what every worker sent; never blocks."""
    for job in list(_running.values()):
        try:
            job.pump()
        except Exception:  # Blender drops a timer that raises: every other job would stall
            traceback.print_exc()
            _running.pop(job.key, None)
            with contextlib.suppress(OSError):  # no worker left running unseen
                job.process.kill()
    redraw()
    return TICK_SECONDS if _running else None


def stop_all() -> None:
    """Cancel every running job (file load, add-on disabled): nothing outlives its scene."""
    for job in list(_running.values()):
        job.cancel()
    _running.clear()
    if bpy.app.timers.is_registered(tick):
        bpy.app.timers.unregister(tick)


@bpy.app.handlers.persistent
def _on_load_pre(*_args: object) -> None:
    stop_all()


def register() -> None:
    bpy.app.handlers.load_pre.append(_on_load_pre)


def unregister() -> None:
    stop_all()
    if _on_load_pre in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(_on_load_pre)
