"""What the add-on tells a user whose Python for training lacks torch: the way to set one
where they are (the preferences; run_fit.py's --python only inside run_fit.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from .addon_helpers import set_training_python
from .helpers import ROOT

bpy = pytest.importorskip("bpy")

pytestmark = [pytest.mark.blender,
              pytest.mark.skipif(sys.platform == "win32", reason="a shell script as Python")]

PREFERENCES = "Preferences > Add-ons > Curriculum SDF"


@pytest.fixture
def python_without_torch(tmp_path: Path) -> Path:
    """A real Python that lacks torch (and every other package): this one without its site
    folders, started through a script, as the preference can only name a program."""
    script = tmp_path / "bare-python"
    script.write_text(f'#!/bin/sh\nexec "{sys.executable}" -S -I "$@"\n', encoding="utf-8")
    script.chmod(0o755)
    return script


def test_a_python_without_torch_is_met_with_the_preference_outside_run_fit(
        addon, blank_scene, python_without_torch, monkeypatch):
    deps = addon.addon.deps
    # As a user's own `blender -b --python script.py` calling the operator: background
    # Blender, where run_fit's --python is no option.
    assert bpy.app.background
    # run_fit sets it for the rest of its process (a test that ran it here came first).
    monkeypatch.setattr(deps, "python_option", "")
    try:
        set_training_python(addon, str(python_without_torch))
        problem = deps.status(wait=True).problem
        assert problem.startswith(f"the Python for training ({python_without_torch}) lacks "
                                  "torch, ")
        assert problem.endswith(f": set a Python with torch in {PREFERENCES} > Python for "
                                "Training")
        assert "--python" not in problem
        # Its start only: a script's poll error ends at 200 characters.
        with pytest.raises(RuntimeError, match="lacks torch, .*: set a Python with torch"):
            bpy.ops.object.curriculum_sdf_fit()
        # Inside run_fit.py (which sets the option), its own option is the advice.
        monkeypatch.setattr(deps, "python_option", "--python PATH")
        deps.forget_status()
        assert deps.status(wait=True).problem.endswith(": pass --python PATH, a Python with "
                                                       "torch")
    finally:
        set_training_python(addon, "")


def test_run_fit_gives_its_own_option_as_the_advice(python_without_torch):
    result = subprocess.run(
        [sys.executable, str(ROOT / "run_fit.py"), "--demo", "--python",
         str(python_without_torch)],
        cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stderr.strip().splitlines()[-1] == (
        f"error: the Python for training ({python_without_torch}) lacks torch, scipy, "
        "scikit-image, trimesh, libigl, numba, numpy: pass --python PATH, a Python with torch")
