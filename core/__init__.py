"""Headless Curriculum DeepSDF engine.

The pipeline, one module per step: ``mesh`` (load and check) → ``samples`` (SDF training
points) → ``schedule`` (curriculum stages from a preset) → ``network`` + ``loss`` →
``trainer`` → ``extraction`` (marching cubes) → ``metrics``; ``pipeline`` runs them in order
and ``cli`` is the command line built on exactly those calls.

Importing this package must stay cheap and torch-free: the Blender add-on imports
``schedule``, ``ply``, ``mesh``, ``fileutil``, ``device``, ``cli`` and a few more inside
Blender, where torch may not be installed; those import torch, numba and trimesh inside the
functions that need them (tests/test_layering.py holds the list).
"""

from __future__ import annotations

import os
import stat
import sys
from collections.abc import Mapping

# OpenMP threads (torch's, and numba's where a user picks its omp layer) busy-wait for work
# by default and stole the cores from each other: training ran up to 50x slower on two
# cores. OpenMP reads this when it loads, at the first torch or numba import, which comes
# later.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# numba's OpenMP threading layer, when it starts its threads (at sampling), sets the OpenMP
# count torch shares with it to NUMBA_NUM_THREADS: torch then ignored OMP_NUM_THREADS.
# numba's own work queue shares nothing with torch. A numba loaded before core has read the
# variable already, but takes its setting until its threads start.
if "NUMBA_THREADING_LAYER" not in os.environ:
    os.environ["NUMBA_THREADING_LAYER"] = "workqueue"
    if "numba" in sys.modules:
        sys.modules["numba"].config.THREADING_LAYER = "workqueue"


def _writable(folder: str) -> bool:
    """Whether ``folder`` can be made (where missing) and written in, without making it."""
    while not os.path.isdir(folder):
        parent = os.path.dirname(folder)
        if parent == folder:
            return False
        folder = parent
    # access() says no on a read-only mount even to root, and honours permissions otherwise.
    return os.access(folder, os.W_OK | os.X_OK)


def _numba_user_cache(environ: Mapping[str, str]) -> str:
    """numba's own user-wide cache folder (numba.misc.appdirs' rule, without importing numba,
    which takes a while and is absent in Blender's Python)."""
    if sys.platform == "win32":
        local = environ.get("LOCALAPPDATA") or os.path.expanduser("~/AppData/Local")
        return os.path.join(local, "numba", "Cache")
    if sys.platform == "darwin":
        return os.path.join(os.path.expanduser("~/Library/Caches"), "numba")
    return os.path.join(environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "numba")


def numba_cache_fallback(package_dir: str, environ: Mapping[str, str] = os.environ
                         ) -> str | None:
    """A folder for numba's cache where numba would find none, else None (numba's own choice).

    numba caches a ``cache=True`` kernel beside its source (``__pycache__``) or in the user's
    cache folder, and with neither writable (a read-only install without a writable HOME) it
    refuses to compile the kernel at all. Then the kernels go into a folder of this user's in
    the temporary folder, kept between runs, since compiling them takes half a minute.
    """
    if environ.get("NUMBA_CACHE_DIR"):
        return None
    if _writable(os.path.join(package_dir, "__pycache__")) or _writable(
            _numba_user_cache(environ)):
        return None
    import tempfile

    try:
        base = tempfile.gettempdir()  # the first of TMPDIR, /tmp, ... it can write in
    except OSError:  # nowhere at all: numba's own error says what it could not do
        return None
    uid = os.getuid() if hasattr(os, "getuid") else None
    folder = os.path.join(base, "curriculum-sdf-numba" + ("" if uid is None else f"-{uid}"))
    try:
        os.makedirs(folder, mode=0o700, exist_ok=True)
        info = os.lstat(folder)
    except OSError:
        info = None
    # numba loads machine code from its cache: in a shared /tmp the folder must be this
    # user's alone, or another user could plant code for us to run. Windows' %TEMP% is the
    # user's own, and Python reports every writable folder there as 0o777, with no owner.
    # Otherwise a fresh private one, which caches for this process only.
    if (info is None or not stat.S_ISDIR(info.st_mode) or (os.name != "nt" and (
            info.st_mode & 0o022 or (uid is not None and info.st_uid != uid)))):
        try:
            fresh = tempfile.mkdtemp(prefix="curriculum-sdf-numba-")
        except OSError:
            return None
        import atexit
        import shutil

        # Its kernels serve no later process. A child started meanwhile inherits the
        # variable and shares the folder; numba makes it again should the child outlive us.
        atexit.register(shutil.rmtree, fresh, ignore_errors=True)
        return fresh
    return folder


# Before numba loads (geometry imports it), since it reads the variable once, then.
if _cache := numba_cache_fallback(os.path.dirname(os.path.abspath(__file__))):
    os.environ["NUMBA_CACHE_DIR"] = _cache
