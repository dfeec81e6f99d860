"""A Ctrl+C or SIGTERM that a library swallows still stops the command.

trimesh wraps its optional imports in ``except BaseException``: a signal that arrived while
it was being imported (in the first second of a fit or a sample) raised its
KeyboardInterrupt into that block and was lost, and the fit ran to its end and exited 0.
Here the mesh reader swallows one the same way, at a known moment.
"""

import signal
import subprocess
import sys

import pytest

from .helpers import ROOT, TINY, cli_env

SWALLOWING = """
import os, signal, sys
from core import cli, mesh

read = mesh.load_mesh

def swallowing(*args, **kwargs):
    try:  # as trimesh's imports do
        os.kill(os.getpid(), int(sys.argv[1]))
    except BaseException:
        pass
    return read(*args, **kwargs)

mesh.load_mesh = swallowing
sys.exit(cli.main(sys.argv[2:]))
"""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("command", ["fit", "sample"])
def test_a_stop_swallowed_while_the_mesh_is_read_still_cancels(tmp_path, signum, command):
    mesh = tmp_path / "tetra.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    out = tmp_path / ("fit" if command == "fit" else "s.npz")
    extra = ["--preset", str(TINY), "--device", "cpu"] if command == "fit" else []
    result = subprocess.run([sys.executable, "-c", SWALLOWING, str(int(signum)), command,
                             str(mesh), "--out", str(out), *extra], cwd=ROOT, env=cli_env(),
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 130, result.stderr
    assert result.stderr.strip().splitlines()[-1] == "cancelled"
    assert not out.exists()


def test_a_signal_ignored_by_the_caller_stays_ignored(tmp_path):
    # A job a shell script started with & ignores SIGINT: Ctrl+C at its terminal is not for
    # it, and it runs on.
    mesh = tmp_path / "tetra.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    ignoring = SWALLOWING.replace("mesh.load_mesh = swallowing",
                                  "mesh.load_mesh = swallowing\n"
                                  "signal.signal(signal.SIGINT, signal.SIG_IGN)")
    out = tmp_path / "s.npz"
    result = subprocess.run([sys.executable, "-c", ignoring, str(int(signal.SIGINT)), "sample",
                             str(mesh), "--points", "1000", "--out", str(out)], cwd=ROOT,
                            env=cli_env(), capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert out.is_file()


def test_after_a_run_in_this_process_its_signal_handlers_and_stop_are_gone(tmp_path,
                                                                           monkeypatch):
    # A script or notebook that calls the command line, then the engine's own functions: a
    # stop of that run must not cancel the next fit, nor its handlers outlive it.
    from core import cli, errors, mesh

    before = [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)]
    read = mesh.load_mesh

    def swallowing(*args, **kwargs):
        try:  # as trimesh's imports do
            signal.raise_signal(signal.SIGTERM)
        except BaseException:
            pass
        return read(*args, **kwargs)

    monkeypatch.setattr(mesh, "load_mesh", swallowing)
    path = tmp_path / "tetra.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    assert cli.main(["sample", str(path), "--out", str(tmp_path / "s.npz")]) == 130
    assert not errors.stop_signalled.is_set()
    assert [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)] == before
