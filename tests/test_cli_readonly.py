"""A read-only install with no writable HOME: numba caches its kernels where it can write.

numba refuses to compile a ``cache=True`` kernel when it can write neither beside the code
nor in the user's cache folder, so every fit failed there. The engine is copied read-only,
with a one-line kernel beside its own (compiling the real ones takes half a minute), and
run with a read-only HOME: as root through read-only mounts in a mount namespace of its
own (root writes through permissions), as anyone else through permissions.
"""

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

import core

from .helpers import ROOT

PROBE = """\
import numba


@numba.njit(cache=True)
def twice(x):
    return 2 * x
"""
# What the probe reports: its answer, where numba cached it, and whether it loaded from there.
REPORT = ("import json, os, core._probe as p; r = p.twice(21); "
          "print(json.dumps({'twice': r, 'cache_path': p.twice.stats.cache_path, "
          "'hits': sum(p.twice.stats.cache_hits.values()), "
          "'NUMBA_CACHE_DIR': os.environ.get('NUMBA_CACHE_DIR')}))")


def _can_unshare() -> bool:
    try:
        return subprocess.run(["unshare", "-m", "true"], capture_output=True).returncode == 0
    except OSError:
        return False


@pytest.fixture
def install(tmp_path):
    """A copy of the engine with the probe kernel, a HOME, a TMPDIR, and a runner that runs
    Python in the copy with both the copy and HOME read-only."""
    package = tmp_path / "install"
    shutil.copytree(ROOT / "core", package / "core", ignore=shutil.ignore_patterns("__pycache__"))
    (package / "core" / "_probe.py").write_text(PROBE)
    home, temp = tmp_path / "home", tmp_path / "tmp"
    home.mkdir()
    temp.mkdir()
    env = {key: value for key, value in os.environ.items()
           if key not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME", "PYTHONPATH")}
    env |= {"HOME": str(home), "TMPDIR": str(temp), "PYTHONPATH": str(package),
            "PYTHONDONTWRITEBYTECODE": "1"}
    read_only = [package, home]
    if os.geteuid() == 0:
        if not _can_unshare():
            pytest.skip("root without mount namespaces: nothing here is read-only to it")
        mounts = " && ".join(f'mount --bind "$ro{k}" "$ro{k}" && '
                             f'mount -o remount,bind,ro "$ro{k}" "$ro{k}"'
                             for k in range(len(read_only)))
        wrap = ["unshare", "-m", "sh", "-c", f'{mounts} && exec "$@"', "sh"]
        env |= {f"ro{k}": str(folder) for k, folder in enumerate(read_only)}
    else:
        wrap = []
        for folder in read_only:
            for path in [folder, *folder.rglob("*")]:
                path.chmod(path.stat().st_mode & ~0o222)

    def run() -> dict:
        result = subprocess.run([*wrap, sys.executable, "-c", REPORT], cwd=package, env=env,
                                capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, result.stderr
        return json.loads(result.stdout)

    yield run, package, temp
    for folder in read_only:  # so that pytest can remove them
        for path in [folder, *folder.rglob("*")]:
            path.chmod(path.stat().st_mode | stat.S_IWUSR)


def test_a_read_only_install_caches_its_kernels_in_a_folder_of_its_users(install):
    run, package, temp = install
    first = run()
    assert first["twice"] == 42
    folder = temp / f"curriculum-sdf-numba-{os.getuid()}"
    assert first["NUMBA_CACHE_DIR"] == str(folder)
    assert Path(first["cache_path"]).is_relative_to(folder)
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700  # this user's alone
    assert not (package / "core" / "__pycache__").exists()
    # The next run loads the kernel instead of compiling it again.
    assert run()["hits"] == 1


def test_a_cache_folder_others_can_write_to_is_not_used(install):
    # In a shared /tmp someone else may have made it first, to plant code numba would load.
    run, _, temp = install
    planted = temp / f"curriculum-sdf-numba-{os.getuid()}"
    planted.mkdir()
    planted.chmod(0o777)
    used = run()
    assert used["twice"] == 42
    assert Path(used["NUMBA_CACHE_DIR"]).parent == temp
    assert Path(used["NUMBA_CACHE_DIR"]) != planted and not any(planted.iterdir())
    # That fresh folder caches for its process only, which removes it when it ends.
    assert not Path(used["NUMBA_CACHE_DIR"]).exists()


def test_a_writable_install_is_left_to_numba(tmp_path):
    # The usual case: numba caches beside the code, and nothing is set.
    assert core.numba_cache_fallback(str(tmp_path), {}) is None
    # A folder the user chose is theirs, however unwritable the rest is.
    assert core.numba_cache_fallback("/nonexistent", {"NUMBA_CACHE_DIR": "/mine"}) is None


def test_on_windows_the_users_own_cache_folder_is_used_whatever_its_mode(tmp_path, monkeypatch):
    # Python reports a writable Windows folder as 0o777 and has no owners there; %TEMP% is
    # the user's own. A fresh folder each run would compile the kernels again each run.
    monkeypatch.setattr(core, "_writable", lambda folder: False)  # a read-only install
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    folder = tmp_path / "curriculum-sdf-numba"
    folder.mkdir(mode=0o777)
    folder.chmod(0o777)
    monkeypatch.setattr(os, "name", "nt")
    monkeypatch.delattr(os, "getuid")
    found = core.numba_cache_fallback("/nonexistent", {})
    monkeypatch.undo()
    assert found == str(folder)
