"""``./dev`` run from another folder: ``python`` there, every other command in the project."""

import os
import subprocess

import numpy as np
import pytest

from .helpers import ROOT, TINY

DEV = ROOT / "dev"

pytestmark = pytest.mark.skipif(not (ROOT / ".venv" / ".installed").is_file(),
                                reason="./dev would first create .venv (minutes)")


def dev(*args: object, cwd) -> subprocess.CompletedProcess:
    # Without the PYTHONPATH the test run may have: ./dev must make the project importable.
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    return subprocess.run([str(DEV), *map(str, args)], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def test_dev_python_runs_in_the_callers_folder(tmp_path):
    shown = dev("python", "-c", "import os, core; print(os.getcwd()); print(core.__file__)",
                cwd=tmp_path)
    assert shown.returncode == 0, shown.stderr
    assert shown.stdout.splitlines() == [str(tmp_path), str(ROOT / "core" / "__init__.py")]
    # A user's relative paths are theirs, inputs and outputs alike.
    (tmp_path / "mine.toml").write_text(TINY.read_text())
    result = dev("python", "-m", "core", "presets", "show", "mine.toml", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("mine: ")
    result = dev("python", "-m", "core", "sample", "builtin:sphere", "--points", "100",
                 "--out", "sphere.npz", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert len(np.load(tmp_path / "sphere.npz")["sdf"]) == 100
    assert not (ROOT / "sphere.npz").exists()


def test_the_other_commands_still_run_in_the_project(tmp_path):
    # setup reads requirements.txt, which is in the project, not here.
    assert dev("setup", cwd=tmp_path).returncode == 0
    usage = dev(cwd=tmp_path)
    assert usage.returncode == 0 and "python ARGS" in usage.stdout
