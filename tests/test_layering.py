"""What each layer may import: Blender's Python loads the add-on's part of ``core`` into the
interface, where torch, numba or trimesh would cost seconds at start-up (and the training
Python may be another one); run_fit imports with Blender what the engine reads."""

import subprocess
import sys

import run_fit
from core.mesh import READABLE_SUFFIXES

from .helpers import ROOT

# The modules of core the add-on imports (addon/*.py: `from ..core.X import`).
ADDON_CORE_MODULES = ("cli", "dependencies", "device", "errors", "fileutil", "mesh", "ply",
                      "schedule", "shapes")
HEAVY = ("torch", "numba", "trimesh", "scipy", "skimage", "matplotlib", "igl")


def test_the_add_ons_part_of_core_imports_no_heavy_package():
    code = (f"import sys; import {', '.join(f'core.{m}' for m in ADDON_CORE_MODULES)}; "
            f"print(' '.join(m for m in {HEAVY!r} if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == []


def test_the_add_on_imports_no_other_part_of_core():
    used = set()
    for path in (ROOT / "addon").glob("*.py"):
        for line in path.read_text(encoding="utf-8").splitlines():
            words = line.split()
            if words[:1] == ["from"] and words[1].startswith("..core."):
                used.add(words[1].removeprefix("..core.").split(".")[0])
            elif words[:2] == ["from", "..core"]:  # from ..core import schedule as …
                used.add(words[3])
    assert used <= set(ADDON_CORE_MODULES), sorted(used - set(ADDON_CORE_MODULES))


def test_run_fit_imports_every_format_the_engine_reads_but_off():
    # OFF has no importer in Blender: run_fit tells the user to fit it with python -m core.
    assert set(run_fit.IMPORTERS) == set(READABLE_SUFFIXES) - {".off"}
