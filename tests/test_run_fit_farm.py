"""run_fit.py as a render farm runs it: one task per object, each opening the same unsaved
.blend, so that no scene knows the other tasks' results; output folders that an earlier
task left cancelled, interrupted or still held; an object whose library file is gone; and
run_fit itself killed mid-fit (kill -9), not its worker. Objects "." and "..", and renamed
ones, are in test_addon_fits_folder_runs.py.

The runs are subprocesses, as many at a time as can be.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from core.errors import UserError
from core.fileutil import check_output_dir, hold_folder

from .test_run_fit import (
    ROOT,
    SCRIPT,
    TIMEOUT,
    assert_ok,
    demo_at_first_stage,
    run_at_once,
    worker_of,
)

pytest.importorskip("bpy")
pytestmark = pytest.mark.blender

# The farm's scene, saved once and never again: two objects whose names make one folder name
# (a_b), and a Fits Folder beside it.
MAKE_FARM_SCENE = """\
import sys, bpy
sys.path.insert(0, sys.argv[2])
import run_fit
bpy.ops.wm.read_homefile(use_empty=True)
run_fit.extension_package()
for name in ("a/b", "a_b"):
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2)
    bpy.context.active_object.name = name
bpy.context.scene.curriculum_sdf.fits_folder = "//fits dir"
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
"""

# LibRock, linked (the object itself) from "lib dir/lib.blend" into linked.blend, active.
MAKE_LINKED_SCENE = """\
import sys, bpy
from pathlib import Path
folder = Path(sys.argv[1])
(folder / "lib dir").mkdir()
bpy.ops.wm.read_homefile(use_empty=True)
bpy.ops.mesh.primitive_ico_sphere_add()
bpy.context.active_object.name = "LibRock"
bpy.ops.wm.save_as_mainfile(filepath=str(folder / "lib dir" / "lib.blend"))
bpy.ops.wm.read_homefile(use_empty=True)
with bpy.data.libraries.load(str(folder / "lib dir" / "lib.blend"), link=True) as (_, linked):
    linked.objects = ["LibRock"]
bpy.context.scene.collection.objects.link(linked.objects[0])
bpy.context.view_layer.objects.active = linked.objects[0]
bpy.ops.wm.save_as_mainfile(filepath=str(folder / "linked.blend"))
"""


def fit_folder(folder: Path, status: str) -> Path:
    """``folder`` as a fit whose report.json says ``status`` left it."""
    folder.mkdir(parents=True)
    for name in ("input.ply", "worker.log", "stage_1.ply"):
        (folder / name).write_text("x", encoding="utf-8")
    (folder / "report.json").write_text(json.dumps({"status": status, "stages": []}),
                                        encoding="utf-8")
    return folder


def engine_refusal(folder: Path, option: str) -> str:
    """How ``python -m core fit`` (core.fileutil) words its refusal of ``folder``."""
    with pytest.raises(UserError) as refused:
        check_output_dir(folder, False, option)
    return str(refused.value)


@pytest.fixture(scope="module")
def farm(tmp_path_factory: pytest.TempPathFactory, tiny_preset: Path) -> tuple[dict, Path]:
    """The tasks: at once, a fit of a/b, one for the linked object whose library is gone,
    and some into folders a fit left or holds; then, once a/b's is done, one for a_b."""
    folder = tmp_path_factory.mktemp("run-fit-farm")
    scenes = run_at_once({"farm": ["-c", MAKE_FARM_SCENE, folder / "ff.blend", ROOT],
                          "linked": ["-c", MAKE_LINKED_SCENE, folder]})
    for made in scenes.values():
        assert made.returncode == 0, made.stderr
    (folder / "lib dir").rename(folder / "moved")
    blend, linked, preset = folder / "ff.blend", folder / "linked.blend", ["--preset", tiny_preset]
    fit_folder(folder / "cancelled" / "meshes", "cancelled")
    fit_folder(folder / "interrupted" / "meshes", "running")
    held = fit_folder(folder / "held" / "meshes", "running")
    with hold_folder(held):  # another task's fit, still running
        first = run_at_once({
            "a/b": [SCRIPT, blend, "--object", "a/b", *preset],
            "linked --object": [SCRIPT, linked, "--object", "LibRock", *preset,
                                "--out", folder / "x"],
            "linked active": [SCRIPT, linked, *preset, "--out", folder / "x"],
            **{f"--out {state}": [SCRIPT, "--demo", *preset, "--out", folder / state]
               for state in ("cancelled", "interrupted", "held")},
            "--export-dir cancelled": [SCRIPT, "--demo", *preset, "--export-dir",
                                       folder / "cancelled" / "meshes"],
        })
    second = run_at_once({"a_b": [SCRIPT, blend, "--object", "a_b", *preset]})
    return {**first, **second}, folder


def test_tasks_for_objects_that_share_a_fits_folder_subfolder_are_refused(farm) -> None:
    runs, folder = farm
    fits = folder / "fits dir"
    assert_ok(runs["a/b"])
    result = runs["a_b"]
    # Before, it replaced the fit of a/b and exited 0.
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stderr.splitlines()[-1] == (f"error: {fits / 'a_b'}: holds the fit of a/b; "
                                              "choose another Fits Folder (the scene's "
                                              "setting), or pass --export-dir DIR or --out DIR")
    record = json.loads((fits / "a_b" / "source.json").read_text(encoding="utf-8"))
    assert record == {"object": "a/b", "library": None}
    report = json.loads((fits / "a_b" / "report.json").read_text(encoding="utf-8"))
    assert report["status"] == "complete"
    assert [p.name for p in fits.iterdir()] == ["a_b"]


def test_an_object_of_a_missing_library_is_named_so_not_as_an_empty(farm) -> None:
    runs, folder = farm
    relink = ("error: LibRock is linked from a missing library: relink lib.blend in the "
              "Outliner's Blender File view (right-click it > Relocate); it was at "
              f"{folder / 'lib dir' / 'lib.blend'}")
    for case in ("linked --object", "linked active"):
        result = runs[case]
        assert result.returncode == 2, result.stdout + result.stderr
        # Before: "--object LibRock: it is an empty, which has no surface to fit".
        assert result.stderr.splitlines()[-1] == relink, result.stderr
    assert not (folder / "x").exists()


@pytest.mark.parametrize("state", ["cancelled", "interrupted"])
def test_out_names_the_state_of_the_fit_it_holds_as_export_dir_does(farm, state: str
                                                                      ) -> None:
    runs, folder = farm
    meshes = folder / state / "meshes"
    result = runs[f"--out {state}"]
    assert result.returncode == 2, result.stdout + result.stderr
    # Before, "--out DIR: already holds files (an earlier fit?)".
    refusal = engine_refusal(meshes, "--out")
    assert result.stderr.splitlines()[-1] == f"error: --out {refusal}", result.stderr
    assert sorted(p.name for p in meshes.iterdir()) == ["input.ply", "report.json",
                                                        "stage_1.ply", "worker.log"]
    if state == "cancelled":
        assert "(a cancelled fit)" in refusal
        assert runs["--export-dir cancelled"].stderr.splitlines()[-1] == (
            f"error: --export-dir {engine_refusal(meshes, '--export-dir')}")


def test_a_folder_another_task_holds_is_refused_as_held_not_as_full(farm) -> None:
    runs, folder = farm
    result = runs["--out held"]
    assert result.returncode == 2, result.stdout + result.stderr
    # Before, "already holds files (an earlier fit?); … pass --overwrite", no help.
    assert result.stderr.splitlines()[-1] == (
        f"error: --out {folder / 'held' / 'meshes'}: another fit is writing to this folder; "
        "wait for it or choose another --out"), result.stderr


def ended(pid: int, timeout: float) -> bool:
    """Whether process ``pid`` (not this one's child) exits within ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
        except OSError:
            return True
        if state == "Z":
            return True
        time.sleep(0.1)
    return False


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux's /proc")
def test_run_fit_killed_mid_fit_leaves_a_failed_fit_and_a_quiet_log(tmp_path: Path,
                                                                    slow_preset: Path) -> None:
    out = tmp_path / "out"
    process = demo_at_first_stage(out, slow_preset)
    worker = worker_of(process.pid)
    process.kill()  # a farm's hard stop of the task: run_fit goes, its worker stays
    process.communicate(timeout=TIMEOUT)
    assert ended(worker, TIMEOUT), "the worker outlived its parent"
    log = (out / "meshes" / "worker.log").read_text(encoding="utf-8")
    # Before: a BrokenPipeError traceback, raised while saying "cancelled" to nobody.
    assert "Traceback" not in log
    assert log.splitlines()[-1] == "error: the reader of the events went away (broken pipe)"
    report = json.loads((out / "meshes" / "report.json").read_text(encoding="utf-8"))
    assert report["status"] == "failed"
