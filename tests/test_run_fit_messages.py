"""What run_fit.py says, and leaves, where the add-on says more than a fit's own lines: a
refit's notes of earlier results it left as the user's own, the state of the fits in the
subfolders of an --out it refuses, and a SIGTERM while it renders the contact sheet.

The runs are subprocesses, all at the same time.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from .helpers import temporaries
from .test_run_fit import ROOT, SCRIPT, TIMEOUT, assert_ok, run_at_once

pytest.importorskip("bpy")
pytestmark = pytest.mark.blender

# Suzanne with two results of an earlier fit, its stage 1 and its final, which the user
# renamed "Keeper"; and a cube "Box".
MAKE_SCENE = """\
import sys, bpy
sys.path.insert(0, sys.argv[2])
import run_fit
bpy.ops.wm.read_homefile(use_empty=True)
results = __import__(run_fit.extension_package() + ".addon.results", fromlist=["_"])
bpy.ops.mesh.primitive_monkey_add()
source = bpy.context.active_object
for name, given, stage in (("Suzanne · stage 1", "Suzanne · stage 1", 1),
                           ("Keeper", "Suzanne · final", 2)):
    obj = bpy.data.objects.new(name, source.data.copy())
    bpy.context.scene.collection.objects.link(obj)
    obj[results.SOURCE_KEY], obj[results.SOURCE_OBJECT_KEY] = source.name, source
    obj[results.NAME_KEY], obj[results.STAGE_KEY] = given, stage
    obj[results.FINAL_KEY] = stage == 2
bpy.ops.mesh.primitive_cube_add()
bpy.context.active_object.name = "Box"
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
"""


def fit_folder(folder: Path, status: str) -> None:
    """``folder`` as a fit whose report.json says ``status`` left it."""
    folder.mkdir(parents=True)
    for name in ("input.ply", "worker.log", "stage_1.ply"):
        (folder / name).write_text("x", encoding="utf-8")
    (folder / "report.json").write_text(json.dumps({"status": status, "stages": []}),
                                        encoding="utf-8")


def stopped_at_render(out: Path, preset: Path) -> subprocess.Popen:
    """``run_fit.py --demo`` into ``out``, sent SIGTERM (as a farm stops a job) once its fit
    is done: it is rendering the contact sheet then."""
    process = subprocess.Popen(
        [sys.executable, SCRIPT, "--demo", "--preset", preset, "--out", out], cwd=ROOT,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ.copy())
    for line in process.stdout:
        if line.startswith("Suzanne: 2 stage objects + final"):
            process.send_signal(signal.SIGTERM)
            return process
    raise AssertionError(f"run_fit ended before its summary: {process.communicate()}")


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory, tiny_preset: Path
         ) -> tuple[dict[str, subprocess.CompletedProcess], Path]:
    folder = tmp_path_factory.mktemp("run-fit-messages")
    made = run_at_once({"scene": ["-c", MAKE_SCENE, folder / "scene.blend", ROOT]})["scene"]
    assert made.returncode == 0, made.stderr
    # An earlier run's fits of both objects, one subfolder each.
    fit_folder(folder / "both" / "meshes" / "Suzanne", "cancelled")
    fit_folder(folder / "both" / "meshes" / "Box", "complete")
    blend, preset = folder / "scene.blend", ["--preset", tiny_preset]
    started = {name: subprocess.Popen([sys.executable, *map(str, argv)], cwd=ROOT,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True, env=os.environ.copy())
               for name, argv in {
                   "refit": [SCRIPT, blend, "--object", "Suzanne", *preset,
                             "--export-dir", folder / "refit"],
                   "both": [SCRIPT, blend, "--object", "Suzanne", "--object", "Box", *preset,
                            "--out", folder / "both"],
               }.items()}
    started["render"] = stopped_at_render(folder / "render", tiny_preset)
    done = {}
    for name, process in started.items():
        stdout, stderr = process.communicate(timeout=TIMEOUT)
        done[name] = subprocess.CompletedProcess(process.args, process.returncode, stdout,
                                                 stderr)
    return done, folder


def test_a_refit_says_which_earlier_results_stayed_as_the_users_own(runs: tuple) -> None:
    result = runs[0]["refit"]
    assert_ok(result)
    lines = result.stdout.splitlines()
    # As the add-on's Fit reports it; before, run_fit said only how many it replaced.
    summary = next(k for k, line in enumerate(lines) if line.startswith("Suzanne: 2 stage"))
    assert lines[summary].endswith("; replaced 1 earlier result")
    assert lines[summary + 1] == ("Suzanne: Keeper stayed as your own (renamed by you, so not "
                                  "replaced), no longer a result")


def test_out_with_several_objects_names_the_state_of_each_subfolders_fit(runs: tuple
                                                                         ) -> None:
    result, folder = runs[0]["both"], runs[1]
    assert result.returncode == 2, result.stdout + result.stderr
    meshes = folder / "both" / "meshes"
    # Before, "(an earlier fit?)": the fits are in the objects' subfolders, not in meshes/.
    assert result.stderr.splitlines()[-1] == (
        f"error: --out {meshes}: already holds files (Box: a complete fit; Suzanne: a "
        "cancelled fit); choose another --out or pass --overwrite")
    assert sorted(p.name for p in meshes.iterdir()) == ["Box", "Suzanne"]


def test_sigterm_while_rendering_the_sheet_is_a_cancel_that_writes_no_sheet(runs: tuple
                                                                           ) -> None:
    result, out = runs[0]["render"], runs[1] / "render"
    # As a SIGTERM while it trains: cancelled, 130, nothing rendered or saved after it.
    assert result.returncode == 130, result.stdout + result.stderr
    assert result.stderr.splitlines()[-1] == "cancelled"
    assert "Traceback" not in result.stdout + result.stderr
    # Before, the sheet was written all the same.
    assert [p.name for p in out.iterdir()] == ["meshes"] and not temporaries(out)
    # The fit itself had ended: its folder is kept as it finished.
    report = json.loads((out / "meshes" / "report.json").read_text(encoding="utf-8"))
    assert report["status"] == "complete" and (out / "meshes" / "final.ply").is_file()


def test_a_python_without_blender_is_told_how_to_run_it(tmp_path: Path) -> None:
    # `python3 run_fit.py scene.blend` with a Python that has no bpy: one line, not a trace.
    without = ("import runpy, sys\nsys.modules['bpy'] = None\n"
               "sys.argv = ['run_fit.py', sys.argv[1]]\n"
               f"runpy.run_path({str(SCRIPT)!r}, run_name='__main__')\n")
    result = subprocess.run([sys.executable, "-c", without, str(tmp_path / "scene.blend")],
                            cwd=tmp_path, capture_output=True, text=True, timeout=TIMEOUT)
    assert result.returncode == 2, result.stderr
    assert result.stderr.splitlines() == [
        "error: this Python has no Blender (no bpy module): run it as `blender -b "
        "[scene.blend] --python run_fit.py -- …`, or with a Python that has bpy (the "
        "project's .venv/bin/python)"]
