"""The Blender extension with real bpy 5.0.1 and the real worker (``python -m core``).

bpy as a module has no event loop: timers never fire and panels are never drawn, so the
interactive path is driven by calling ``jobs.tick`` by hand and panels are drawn into a
stub layout. Background mode (``bpy.app.background``) is what the operator sees here.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from .addon_helpers import (
    StubLayout,
    activate,
    capsule_metaball,
    cube,
    curve_with_depth,
    draw_panel,
    fake_final,
    monkey,
    progress,
    result,
    set_training_python,
    source_vertices,
    text_with_depth,
    tick_until,
)
from .conftest import ADDON_MODULE, TINY_STEPS

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender


# --- registration and packaging -------------------------------------------------------


def test_register_unregister_twice_leaves_nothing_behind(addon, suzanne):
    import addon_utils

    jobs = addon.addon.jobs
    handlers = len(bpy.app.handlers.load_pre)
    for _ in range(2):
        addon_utils.disable(ADDON_MODULE, default_set=True)
        assert not hasattr(bpy.types, "VIEW3D_PT_curriculum_sdf")
        assert not hasattr(bpy.types, "OBJECT_OT_curriculum_sdf_fit")
        assert not hasattr(bpy.types.Scene, "curriculum_sdf")
        assert not hasattr(bpy.types.WindowManager, "curriculum_sdf")
        assert len(bpy.app.handlers.load_pre) == handlers - 1
        assert not bpy.app.timers.is_registered(jobs.tick)
        addon_utils.enable(ADDON_MODULE, default_set=True)
        assert hasattr(bpy.types, "VIEW3D_PT_curriculum_sdf")
        assert hasattr(bpy.types.Scene, "curriculum_sdf")
        assert len(bpy.app.handlers.load_pre) == handlers
    assert bpy.ops.object.curriculum_sdf_fit.poll()


def test_zip_builds_validates_and_installs_as_extension(tmp_path):
    from tools.build_extension import build

    zip_path = build(output_dir=tmp_path / "dist")
    names = set(zipfile.ZipFile(zip_path).namelist())
    assert {"blender_manifest.toml", "__init__.py", "addon/__init__.py", "core/cli.py",
            "presets/preview.toml", "requirements.txt"} <= names
    # Only what runs: no tests, benchmark, docs (their PNG plots), CI or build outputs.
    assert {n.split("/")[0] for n in names} == {
        "blender_manifest.toml", "__init__.py", "requirements.txt", "addon", "core", "presets"}
    assert not [n for n in names if n.endswith(".pyc") or "__pycache__" in n]

    # A fresh Python with its own Blender user folder, so this process stays clean.
    script = textwrap.dedent(f"""
        import bpy
        result = bpy.ops.extensions.package_install_files(
            filepath={str(zip_path)!r}, repo="user_default", enable_on_install=True)
        assert result == {{"FINISHED"}}, result
        package = "bl_ext.user_default.curriculum_sdf"
        assert package in bpy.context.preferences.addons, list(bpy.context.preferences.addons)
        assert hasattr(bpy.types, "VIEW3D_PT_curriculum_sdf")
        import importlib
        deps = importlib.import_module(package + ".addon.deps")
        print("USER", deps.user_folder())
        print("PRESETS", bpy.context.scene.curriculum_sdf.preset)
    """)
    home = tmp_path / "home"
    home.mkdir()
    env = dict(os.environ, HOME=str(home), BLENDER_USER_RESOURCES=str(home / "blender"))
    done = subprocess.run([sys.executable, "-c", script], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"USER {home / 'blender'}" in done.stdout
    assert "PRESETS preview" in done.stdout


# --- fitting --------------------------------------------------------------------------


def test_background_fit_imports_every_stage(addon, suzanne, tiny_preset, tmp_path):
    before = source_vertices(suzanne)
    matrix = suzanne.matrix_world.copy()
    out = tmp_path / "job"
    out.mkdir()
    # A temporary file of the user's in the chosen folder: only a fit's own ones are cleared.
    # (Overwrite: a folder holding the user's files is refused without it.)
    notes = out / ".notes.txt.abc.tmp"
    notes.write_text("mine", encoding="utf-8")

    # Final mesh at 24, the stages at the preset's 32.
    assert bpy.ops.object.curriculum_sdf_fit(
        preset=str(tiny_preset), output_dir=str(out), device="CPU", resolution=24,
        overwrite=True,
    ) == {"FINISHED"}

    collection = bpy.data.collections["Curriculum SDF: Suzanne"]
    assert collection.name in bpy.context.scene.collection.children
    names = sorted(o.name for o in collection.objects)
    assert names == ["Suzanne · final", "Suzanne · stage 1", "Suzanne · stage 2"]
    for k in (1, 2):
        obj = result(f"Suzanne · stage {k}")
        assert obj["curriculum_sdf_stage"] == k
        assert obj["curriculum_sdf_source"] == "Suzanne"
        assert obj["layers"] == k + 2
        assert obj["steps"] == TINY_STEPS
        assert obj["chamfer_x1e3"] > 0 and obj["loss"] > 0
        assert obj["epsilon"] == pytest.approx((0.025, 0.01)[k - 1])
        assert obj["lambda"] == pytest.approx((0.0, 0.1)[k - 1])
        assert len(obj.data.polygons) > 100
        assert np.allclose(np.array(obj.matrix_world), np.array(matrix))
    final = result("Suzanne · final")
    assert final["curriculum_sdf_final"] and final["curriculum_sdf_stage"] == 2
    assert Path(final["curriculum_sdf_model"]) == out / "model.pt"
    assert Path(final["curriculum_sdf_report"]).is_file()
    # The final object carries its own mesh's measurement, not stage 2's.
    report = json.loads((out / "report.json").read_text(encoding="utf-8"))
    assert final["resolution"] == report["final"]["resolution"] == 24
    assert final["chamfer_x1e3"] == pytest.approx(report["final"]["chamfer_x1e3"])
    assert final["chamfer_x1e3"] != pytest.approx(result("Suzanne · stage 2")["chamfer_x1e3"])
    # Meshes live in the source's local frame: its bounding box, not the world's.
    local = np.array([v.co for v in final.data.vertices])
    assert np.abs(local).max() < 2.0
    # The source is only read.
    assert np.array_equal(source_vertices(suzanne), before)
    assert suzanne.matrix_world == matrix and len(suzanne.modifiers) == 0
    assert notes.is_file()

    texts = draw_panel(addon)
    assert "Chamfer ×10³ per stage (lower is better)" in texts

    # Re-extract: same object, new mesh from the saved model, no training.
    bpy.context.view_layer.objects.active = final
    faces = len(final.data.polygons)
    assert bpy.ops.object.curriculum_sdf_reextract(resolution=20) == {"FINISHED"}
    final = result("Suzanne · final")
    assert final["resolution"] == 20 and 0 < len(final.data.polygons) < faces
    assert "chamfer_x1e3" not in final  # it measured the mesh that was replaced
    assert (out / "final_20.ply").is_file()
    assert notes.is_file()
    # Again at that resolution: its own final_20.ply is replaced, not refused as existing.
    bpy.context.view_layer.objects.active = final
    assert bpy.ops.object.curriculum_sdf_reextract(resolution=20) == {"FINISHED"}
    assert result("Suzanne · final")["resolution"] == 20


def test_only_a_workers_own_temporaries_go_and_only_from_a_free_folder(addon, tmp_path):
    operators = addon.addon.operators
    fileutil = addon.core.fileutil
    litter, notes = tmp_path / ".model.pt.x1.tmp", tmp_path / ".notes.txt.abc.tmp"
    for path in (litter, notes):
        path.write_bytes(b"")
    # Another process writing there (a command-line fit): its temporary is no litter.
    with fileutil.hold_folder(tmp_path):
        operators.clear_temporaries(tmp_path, fileutil.FIT_OUTPUTS)
    assert litter.is_file()
    operators.clear_temporaries(tmp_path, fileutil.FIT_OUTPUTS)
    assert not litter.exists() and notes.is_file()


def test_interactive_fit_shows_stages_while_the_worker_runs(addon, suzanne, tiny_preset,
                                                            tmp_path):
    jobs, operators = addon.addon.jobs, addon.addon.operators
    bpy.context.scene.curriculum_sdf.layout = "SIDE_BY_SIDE"
    job = jobs.start(operators.start_fit(bpy.context, suzanne, preset=str(tiny_preset),
                                         output_dir=str(tmp_path / "job")))
    spacing = addon.addon.results._runs[job.key].spacing  # see test_addon_results_refit
    assert bpy.app.timers.is_registered(jobs.tick)
    seen_while_running: set[str] = set()
    progress_texts: list[str] = []

    def done() -> bool:
        running = job.process.poll() is None
        for k in (1, 2):
            if running and result(f"Suzanne · stage {k}"):
                seen_while_running.add(f"stage {k}")
        if running and not progress_texts:
            progress_texts.extend(t for t in draw_panel(addon) if t.startswith("Stage "))
        return not progress("Suzanne").running

    tick_until(addon, done)
    assert "stage 1" in seen_while_running
    assert progress_texts and " · step " in progress_texts[0]
    item = progress("Suzanne")
    assert item.status == "Finished" and not item.error and item.total_steps == 2 * TINY_STEPS
    # Side by side: stage k k spacings along +X, the final one after them.
    for k, name in ((1, "stage 1"), (2, "stage 2"), (3, "final")):
        offset = result(f"Suzanne · {name}").matrix_world.translation - suzanne.location
        assert offset.x == pytest.approx(spacing * k, rel=1e-5)
    assert jobs.tick() is None  # nothing left: the timer unregisters itself


def test_cancel_keeps_imported_stages_and_source_deleted_mid_fit(addon, suzanne, slow_preset,
                                                                 tmp_path):
    jobs, operators = addon.addon.jobs, addon.addon.operators
    job = jobs.start(operators.start_fit(bpy.context, suzanne, preset=str(slow_preset),
                                         output_dir=str(tmp_path / "job")))
    with pytest.raises(RuntimeError, match="already fitting"):
        bpy.ops.object.curriculum_sdf_fit(preset=str(slow_preset))

    matrix = suzanne.matrix_world.copy()
    bpy.data.objects.remove(suzanne)  # the user deletes the source mid-fit
    tick_until(addon, lambda: result("Suzanne · stage 1") is not None)
    assert np.allclose(np.array(result("Suzanne · stage 1").matrix_world), np.array(matrix))

    # With the source gone, its result objects lead the Cancel button to the job.
    bpy.context.view_layer.objects.active = result("Suzanne · stage 1")
    started = time.monotonic()
    assert bpy.ops.object.curriculum_sdf_cancel() == {"FINISHED"}
    assert time.monotonic() - started < 1.5
    assert job.process.poll() is not None
    for _ in range(5):
        jobs.tick()
    assert not progress("Suzanne").running
    assert result("Suzanne · stage 1") is not None
    assert result("Suzanne · stage 2") is None and result("Suzanne · final") is None
    assert progress("Suzanne").status == "Cancelled"


def test_fit_with_several_selected_fits_the_active_one_and_says_so(addon, suzanne,
                                                                  tiny_preset, tmp_path):
    from contextlib import redirect_stdout
    from io import StringIO

    for name in ("Cube", "Other"):
        cube(name).select_set(True)
    bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))  # not fittable: not counted
    bpy.context.scene.collection.objects.link(bpy.data.objects["Cam"])
    bpy.data.objects["Cam"].select_set(True)
    said = StringIO()
    addon.addon.jobs.request_stop()  # the worker is stopped as soon as it runs: no training
    with redirect_stdout(said):  # bpy.ops echoes an operator's reports to stdout
        assert bpy.ops.object.curriculum_sdf_fit(
            preset=str(tiny_preset), device="CPU", output_dir=str(tmp_path / "job"),
        ) == {"CANCELLED"}
    assert ("Fitting Suzanne (the active object; 2 other selected objects are not fitted: "
            "make each active and Fit it)") in said.getvalue()
    assert progress("Suzanne").status == "Cancelled" and len(progress_entries()) == 1


def test_fit_while_its_final_re_extracts_says_re_extracting(addon, blank_scene, tmp_path):
    jobs, operators = addon.addon.jobs, addon.addon.operators
    source = monkey("Src")
    model = tmp_path / "model.pt"
    model.write_bytes(b"not a model")  # the worker's answer does not matter: it is not read
    final = fake_final("Src", model)
    job = jobs.start(operators.start_reextract(final, 16))
    try:
        activate(source)
        with pytest.raises(RuntimeError, match=r"Src: already re-extracting \(cancel it "
                                               r"first\)"):
            bpy.ops.object.curriculum_sdf_fit()
    finally:
        job.cancel()


def test_a_resolution_out_of_range_is_refused_at_both_ends(addon, blank_scene, tmp_path):
    source = monkey("Src")
    model = tmp_path / "model.pt"
    model.write_bytes(b"")
    activate(fake_final("Src", model))
    for value in (4, 5000, -8):  # a script's 5000 was clamped into a 1024³ run
        with pytest.raises(RuntimeError, match=rf"resolution must be 8..1024 \(got {value}\)"):
            bpy.ops.object.curriculum_sdf_reextract(resolution=value)
    assert not list(tmp_path.glob("extract_*.log"))  # no worker started
    activate(source)
    for value in (4, 5000, -8):
        with pytest.raises(RuntimeError, match=rf"final resolution must be 8..1024 "
                                               rf"\(got {value}\)"):
            bpy.ops.object.curriculum_sdf_fit(resolution=value)
    assert not addon.addon.jobs.running() and not bpy.data.collections


def test_killed_worker_is_reported_and_blender_carries_on(addon, suzanne, slow_preset,
                                                          tmp_path):
    jobs, operators = addon.addon.jobs, addon.addon.operators
    job = jobs.start(operators.start_fit(bpy.context, suzanne, preset=str(slow_preset),
                                         output_dir=str(tmp_path / "job")))
    item = progress("Suzanne")
    tick_until(addon, lambda: item.done_steps > 0)  # killed mid-training
    job.process.kill()
    tick_until(addon, lambda: not progress("Suzanne").running, timeout=10)
    assert item.status == "Failed" and "killed" in item.error
    assert any("killed" in t for t in draw_panel(addon))
    bpy.data.meshes.new("still fine")  # Blender is unharmed


def test_disabling_the_addon_or_loading_a_file_stops_running_jobs(addon, suzanne,
                                                                    slow_preset, tmp_path):
    import addon_utils

    def start(folder: str):
        return addon.addon.jobs.start(addon.addon.operators.start_fit(
            bpy.context, suzanne, preset=str(slow_preset), output_dir=str(tmp_path / folder)))

    job = start("a")
    addon_utils.disable(ADDON_MODULE, default_set=True)
    assert job.process.poll() is not None
    addon_utils.enable(ADDON_MODULE, default_set=True)

    job = start("b")
    bpy.ops.wm.read_homefile(use_empty=True)  # load_pre
    assert job.process.poll() is not None and not addon.addon.jobs.running()
    assert ADDON_MODULE in bpy.context.preferences.addons


@pytest.mark.parametrize("case, message", [
    ("camera", "Thing is a camera, which has no surface"),
    ("empty_mesh", "no faces"),
    ("edges_only", "no faces"),
    ("zero_scale", "zero scale"),
])
def test_bad_input_is_one_error_line_and_no_scene_change(addon, blank_scene, case, message):
    if case == "camera":
        obj = bpy.data.objects.new("Thing", bpy.data.cameras.new("Thing"))
    else:
        mesh = bpy.data.meshes.new("Thing")
        if case == "edges_only":
            mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1), (1, 2)], [])
        elif case == "zero_scale":
            mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)], [],
                             [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)])
        obj = bpy.data.objects.new("Thing", mesh)
        if case == "zero_scale":
            obj.scale = (1.0, 0.0, 1.0)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    objects = len(bpy.data.objects)
    with pytest.raises(RuntimeError, match=message) as error:
        bpy.ops.object.curriculum_sdf_fit()
    assert "Traceback" not in str(error.value)
    assert len(bpy.data.objects) == objects and not bpy.data.collections
    assert not addon.addon.jobs.running()


def test_saved_file_keeps_paths_in_its_folder_relative(addon, blank_scene, tmp_path):
    results = addon.addon.results
    project, elsewhere = tmp_path / "project", tmp_path / "jobs" / "job"
    final = bpy.data.objects.new("Thing · final", bpy.data.meshes.new("Thing · final"))
    bpy.context.scene.collection.objects.link(final)
    final[results.MODEL_KEY] = str(project / "meshes" / "model.pt")
    final[results.REPORT_KEY] = str(elsewhere / "report.json")
    blend = project / "scene.blend"
    project.mkdir()
    assert bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True) == {"FINISHED"}
    # The session is not the saved file: its paths stay absolute.
    assert final[results.MODEL_KEY] == str(project / "meshes" / "model.pt")
    with bpy.data.libraries.load(str(blend)) as (source, loaded):
        loaded.objects = ["Thing · final"]
    saved = loaded.objects[0]
    try:
        # In the file: relative to it inside its folder; a job elsewhere keeps its place.
        assert saved[results.MODEL_KEY] == "//meshes/model.pt"
        assert saved[results.REPORT_KEY] == str(elsewhere / "report.json")
    finally:
        bpy.data.objects.remove(saved)


def test_contact_sheet_counts_the_faces_that_were_fitted(addon, blank_scene):
    results = addon.addon.results
    mesh = bpy.data.meshes.new("SubCube")
    mesh.from_pydata([(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], [],
                     [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4),
                      (1, 5, 7, 3)])
    cube = bpy.data.objects.new("SubCube", mesh)
    bpy.context.scene.collection.objects.link(cube)
    cube.modifiers.new("Subdivision", "SUBSURF").levels = 2  # 6 faces become 96
    stage = bpy.data.objects.new("SubCube · stage 1", mesh.copy())
    stage[results.SOURCE_KEY], stage[results.STAGE_KEY] = "SubCube", 1
    from curriculum_sdf.addon import contact_sheet  # run_fit.py's, not registered

    source_panel = contact_sheet.panels_of("SubCube")[0]
    assert source_panel.label.splitlines() == ["source", "SubCube", "96 faces"]


# --- dependencies, presets, drawing ----------------------------------------------------


@pytest.fixture
def python_without_torch(tmp_path: Path) -> Path:
    """A real interpreter that lacks torch: a bare venv (no pip, no packages)."""
    venv = tmp_path / "bare-venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True,
                   timeout=120)
    return next(p for p in (venv / "bin" / "python", venv / "Scripts" / "python.exe")
                if p.exists())


def test_missing_dependencies_disable_fit_with_the_reason(addon, suzanne,
                                                          python_without_torch):
    try:
        set_training_python(addon, str(python_without_torch))
        assert not bpy.ops.object.curriculum_sdf_fit.poll()
        problem = addon.addon.deps.status().problem
        assert "lacks torch" in problem and str(python_without_torch) in problem
        texts = draw_panel(addon)
        assert "Training is not available" in texts and "Open Preferences" in texts
        with pytest.raises(RuntimeError, match="lacks torch"):
            bpy.ops.preferences.curriculum_sdf_check()
        set_training_python(addon, str(python_without_torch.parent / "missing-python"))
        assert "not found" in addon.addon.deps.status().problem
    finally:
        set_training_python(addon, "")
    assert bpy.ops.object.curriculum_sdf_fit.poll()


def test_a_python_that_hangs_is_checked_without_freezing_and_said_to_time_out(
        addon, suzanne, tmp_path, monkeypatch):
    deps, operators = addon.addon.deps, addon.addon.operators
    hang = tmp_path / "hang.sh"
    hang.write_text("#!/bin/sh\nexec sleep 30\n", encoding="utf-8")
    hang.chmod(0o755)
    monkeypatch.setattr(deps, "PROBE_SECONDS", 1.0)
    monkeypatch.setattr(deps, "waits", lambda: False)  # Blender with a window
    try:
        set_training_python(addon, str(hang))
        started = time.monotonic()  # poll() and draw() get "checking" at once
        assert deps.status().checking
        # Enabled meanwhile: a script's first call must not fail for the check, and
        # execute() waits for the answer.
        assert bpy.ops.object.curriculum_sdf_fit.poll()
        # Pressed in the interface (invoke), Fit waits for the answer as a modal; a script's
        # call (execute) waits in execute.
        assert operators.awaited_check(bpy.context, "SETTINGS") == deps.CHECKING
        assert time.monotonic() - started < 0.5
        assert bpy.app.timers.is_registered(deps._redraw_when_answered)
        layout = StubLayout()
        addon.addon.panel._draw_dependencies(layout)
        assert layout.texts == ["Checking the Python for training…"]
        expected = f"cannot run {hang} as Python: it did not answer within 1 s"
        assert deps.status(wait=True).problem == expected  # run_fit's, and Check's
        assert deps.status().problem == expected  # kept: asked once
        # Pressed now, Fit says it at once; its torch is not asked about CUDA.
        assert operators.awaited_check(bpy.context, "CUDA") == ""
        assert not bpy.ops.object.curriculum_sdf_fit.poll()
        with pytest.raises(RuntimeError, match=re.escape(expected)):
            bpy.ops.object.curriculum_sdf_fit()
    finally:
        set_training_python(addon, "")
        if bpy.app.timers.is_registered(deps._redraw_when_answered):
            bpy.app.timers.unregister(deps._redraw_when_answered)


def test_fit_on_cuda_waits_for_torch_without_freezing_then_says_there_is_none(
        addon, suzanne, tiny_preset, tmp_path, monkeypatch):
    deps, operators = addon.addon.deps, addon.addon.operators
    # A Python with every package (it says so at once) whose torch takes a second to import
    # and sees no CUDA.
    slow = tmp_path / "slow-torch.sh"
    slow.write_text(textwrap.dedent("""\
        #!/bin/sh
        case "$2" in
            *torch.cuda*) sleep 1; echo '{"torch": "2.0", "devices": ["cpu"]}' ;;
            *) echo '[]' ;;
        esac
        """), encoding="utf-8")
    slow.chmod(0o755)
    monkeypatch.setattr(deps, "waits", lambda: False)  # Blender with a window
    try:
        set_training_python(addon, str(slow))
        assert deps.status(wait=True).ok
        started = time.monotonic()
        # Pressed in the interface with Device CUDA, Fit waits as a modal for the answer,
        # which comes in a thread: before, has_cuda imported torch right there, in Blender's
        # main thread, freezing it for as long as that took (up to 300 s).
        assert operators.awaited_check(bpy.context, "CUDA") == deps.CHECKING_CUDA
        assert deps.has_cuda(deps.training_python(), wait=False) is None
        assert operators.awaited_check(bpy.context, "SETTINGS") == ""  # the scene's Auto
        bpy.context.scene.curriculum_sdf.device = "CUDA"
        assert operators.awaited_check(bpy.context, "SETTINGS") == deps.CHECKING_CUDA
        assert operators.awaited_check(bpy.context, "CPU") == ""
        assert time.monotonic() - started < 0.5
        assert bpy.app.timers.is_registered(deps._redraw_when_answered)
        assert operators.waiting_line(deps.CHECKING_CUDA) == (
            "Checking whether the torch of the Python for training sees CUDA… Fit starts once "
            "it answers (Esc cancels)")
        # A script's call waits in execute, and is refused in the panel's words.
        with pytest.raises(RuntimeError, match=re.escape(
                f"Device is CUDA, but the torch of {slow} sees no CUDA device; set Device to "
                "CPU or Auto")):
            bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset))
        assert time.monotonic() - started >= 0.9
        # Known now: a Fit pressed now is refused at once, without asking again.
        assert operators.awaited_check(bpy.context, "CUDA") == ""
        assert deps.has_cuda(deps.training_python(), wait=False) is False
        assert not bpy.data.collections and not addon.addon.jobs.running()
    finally:
        set_training_python(addon, "")
        if bpy.app.timers.is_registered(deps._redraw_when_answered):
            bpy.app.timers.unregister(deps._redraw_when_answered)


def test_fit_pressed_again_while_it_waits_for_the_check_is_refused_at_once(addon, suzanne):
    operators = addon.addon.operators
    assert bpy.ops.object.curriculum_sdf_fit.poll()
    # What the first press's invoke records while it waits for the check (bpy as a module
    # runs no modal operators: its INVOKE_DEFAULT calls execute).
    operators.waiting_fits.add(suzanne.session_uid)
    try:
        # Before, the second press waited too, and then failed as "already fitting".
        assert not bpy.ops.object.curriculum_sdf_fit.poll()
        with pytest.raises(RuntimeError, match=re.escape(
                "Fit of Suzanne is waiting for the check of the Python for training and "
                "starts once it answers (Esc cancels it)")):
            bpy.ops.object.curriculum_sdf_fit()
        other = monkey("Other")
        activate(other)  # another object's Fit is not held up by it
        assert bpy.ops.object.curriculum_sdf_fit.poll()
    finally:
        operators.waiting_fits.discard(suzanne.session_uid)
    activate(suzanne)
    assert bpy.ops.object.curriculum_sdf_fit.poll()
    assert not bpy.data.collections


def test_check_reports_torch_and_devices_of_the_training_python(addon):
    try:
        set_training_python(addon, sys.executable)
        assert bpy.ops.preferences.curriculum_sdf_check() == {"FINISHED"}
        message = bpy.context.window_manager.curriculum_sdf.deps_message
        import torch

        assert message.startswith(f"torch {torch.__version__}; devices: cpu")
    finally:
        set_training_python(addon, "")


def test_cuda_without_cuda_is_refused_up_front_in_the_panels_words(addon, suzanne,
                                                                   tiny_preset):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this torch has CUDA")
    jobs_folder = addon.addon.deps.user_folder("jobs")
    before = set(jobs_folder.iterdir())
    # A .blend saved on a GPU workstation, opened on a machine without one.
    bpy.context.scene.curriculum_sdf.device = "CUDA"
    with pytest.raises(RuntimeError, match=r"Device is CUDA, but the torch of .* sees no CUDA "
                                           r"device; set Device to CPU or Auto") as refused:
        bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset))
    assert "--device" not in str(refused.value)
    assert set(jobs_folder.iterdir()) == before and not bpy.data.collections
    assert not addon.addon.jobs.running() and progress_entries() == []


def progress_entries() -> list[str]:
    return [item.name for item in bpy.context.window_manager.curriculum_sdf.jobs]


def test_install_refuses_offline_and_reports_pip_failure(addon, monkeypatch, tmp_path):
    deps = addon.addon.deps
    system = bpy.context.preferences.system
    system.use_online_access = False
    with pytest.raises(RuntimeError, match="Online access is disabled"):
        bpy.ops.preferences.curriculum_sdf_install()

    # Online, but pip finds no packages anywhere: the job runs pip and says it failed.
    monkeypatch.setenv("PIP_NO_INDEX", "1")
    monkeypatch.setenv("PIP_FIND_LINKS", str(tmp_path))
    system.use_online_access = True
    try:
        with pytest.raises(RuntimeError, match="Install failed"):
            bpy.ops.preferences.curriculum_sdf_install()
    finally:
        system.use_online_access = False
    constraints = deps.site_packages().parent / "constraints.txt"
    assert constraints.read_text() == f"numpy=={np.__version__}\n"
    argv = deps.install_command(deps.site_packages(), constraints)
    assert "torch==2.15.0" in argv and not [a for a in argv if a.startswith("numpy")]
    assert argv[:4] == [sys.executable, "-m", "pip", "install"]


def test_python_for_training_paths_are_made_absolute(addon, tmp_path, monkeypatch):
    resolve = addon.addon.deps.resolve_python
    monkeypatch.chdir(tmp_path)
    # A path (it has a separator) is taken from the working folder, never looked up on PATH.
    assert resolve("./venv/bin/python") == str(tmp_path / "venv" / "bin" / "python")
    assert resolve("venv/bin/python") == str(tmp_path / "venv" / "bin" / "python")
    assert resolve("~/py/python") == os.path.expanduser("~/py/python")
    assert resolve("no-such-python3.99") == "no-such-python3.99"  # a name not on PATH


def test_python_for_training_relative_to_an_unsaved_blend_is_refused(addon, suzanne,
                                                                     tmp_path):
    import warnings

    prefs = bpy.context.preferences.addons[ADDON_MODULE].preferences
    assert prefs.bl_rna.properties["python_path"].is_path_supports_blend_relative
    assert not bpy.data.filepath
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # Blender's "does not support blend relative"
            set_training_python(addon, "//venv/bin/python")
        expected = ("Python for training //venv/bin/python: relative to the .blend ('//'), "
                    "but this file is not saved yet; save it first or give an absolute path")
        assert addon.addon.deps.status().problem == expected
        with pytest.raises(RuntimeError, match=re.escape(expected)):
            bpy.ops.object.curriculum_sdf_fit()
        with pytest.raises(RuntimeError, match=re.escape(expected)):
            bpy.ops.preferences.curriculum_sdf_check()
        assert expected.split(": ", 1)[1] in draw_panel(addon)  # the panel's second line
        status = bpy.context.window_manager.curriculum_sdf
        assert status.deps_message == expected  # Check's answer, under the setting
        # Another Python: that answer was not of it, and goes; so does "not found" for a
        # path that is there but is no program.
        set_training_python(addon, os.devnull)
        assert status.deps_message == ""
        assert addon.addon.deps.status().problem == ("Python for training is not a program: "
                                                     f"{os.devnull}")
        set_training_python(addon, "//venv/bin/python")
        # Saved, it is the .blend's folder.
        blend = tmp_path / "scene.blend"
        assert bpy.ops.wm.save_as_mainfile(filepath=str(blend)) == {"FINISHED"}
        python = addon.addon.deps.training_python().executable
        assert python == str(tmp_path / "venv" / "bin" / "python")
    finally:
        set_training_python(addon, "")
        if bpy.data.filepath:
            bpy.ops.wm.read_homefile(use_empty=True)  # unsaved again, for the other tests


def test_panel_and_preferences_draw(addon, suzanne):
    texts = draw_panel(addon)
    assert {"Stage", "Layers", "ε", "λ", "Steps"} <= set(texts)
    layout = StubLayout()
    prefs = addon.addon.preferences.CurriculumSDFPreferences
    prefs.draw(SimpleNamespace(layout=layout, python_path=""), bpy.context)
    assert any(t.startswith("Training runs with") for t in layout.texts)


def test_contact_sheet_shows_a_sheared_source_and_its_stages_alike(addon, blank_scene):
    from curriculum_sdf.addon import contact_sheet  # run_fit.py's, not registered

    results = addon.addon.results
    parent = bpy.data.objects.new("Rig", None)
    bpy.context.scene.collection.objects.link(parent)
    parent.scale = (3.0, 1.0, 1.0)
    source = cube("Sheared")
    source.parent, source.rotation_euler = parent, (0.0, 0.0, 0.785)
    bpy.context.view_layer.update()
    stage = bpy.data.objects.new("Sheared · stage 1", source.data.copy())
    bpy.context.scene.collection.objects.link(stage)
    results.place(stage, source.matrix_world)  # as a fit places its results
    stage[results.SOURCE_KEY], stage[results.STAGE_KEY] = "Sheared", 1
    bpy.context.view_layer.update()

    def shape(obj) -> np.ndarray:
        """World vertices about their centre: what the sheet's camera sees of ``obj``."""
        world = np.array([obj.matrix_world @ v.co for v in obj.data.vertices])
        return np.round(world - world.mean(0), 5)

    expected = shape(source)
    scene, made = bpy.data.scenes.new("sheet"), []
    try:
        contact_sheet._build(scene, [contact_sheet.panels_of(source)], 2, 1.5, made)
        scene.view_layers[0].update()  # as rendering it does
        copies = [o for o in scene.objects if o.type == "MESH"]
        assert len(copies) == 2
        for copy in copies:  # before, the source's copy lost its shear: an upright box
            assert np.allclose(shape(copy), expected, atol=1e-4), copy.name
    finally:
        contact_sheet._remove(scene, made)
    assert np.allclose(shape(source), expected)  # the user's objects are as they were


@pytest.mark.parametrize("make_data", [curve_with_depth, text_with_depth, capsule_metaball],
                         ids=["curve", "text", "metaball"])
def test_contact_sheet_shows_a_sheared_curve_text_or_metaball_as_in_the_viewport(
        addon, blank_scene, make_data):
    from curriculum_sdf.addon import contact_sheet  # run_fit.py's, not registered
    from mathutils import Matrix

    results, source_module = addon.addon.results, addon.addon.source
    parent = bpy.data.objects.new("Rig", None)
    bpy.context.scene.collection.objects.link(parent)
    parent.scale = (3.0, 1.0, 1.0)
    data = make_data("Shape")
    source = bpy.data.objects.new("Shape", data)
    bpy.context.scene.collection.objects.link(source)
    source.parent, source.rotation_euler = parent, (0.3, 0.0, 0.785)
    bpy.context.view_layer.update()
    stage = bpy.data.objects.new("Shape · stage 1",
                                 source_module.evaluated_mesh(bpy.context, source, "stage"))
    bpy.context.scene.collection.objects.link(stage)
    stage[results.SOURCE_KEY], stage[results.STAGE_KEY] = "Shape", 1

    def shape(obj, depsgraph, matrix=None) -> np.ndarray:
        """World vertices of ``obj``'s evaluated mesh about their centre: what the viewport,
        and the sheet's camera, show of it."""
        evaluated = obj.evaluated_get(depsgraph)
        mesh = evaluated.to_mesh()
        try:
            co = np.array([v.co for v in mesh.vertices], dtype=np.float64)
        finally:
            evaluated.to_mesh_clear()
        m = np.array(obj.matrix_world if matrix is None else matrix, dtype=np.float64)
        world = co @ m[:3, :3].T
        return world - (world.min(0) + world.max(0)) / 2

    def alike(a: np.ndarray, b: np.ndarray) -> bool:
        """Every vertex of each has one of the other within 1e-4 (in any order)."""
        gaps = np.linalg.norm(a[:, None] - b[None], axis=2)
        return max(gaps.min(0).max(), gaps.min(1).max()) < 1e-4

    viewport = bpy.context.evaluated_depsgraph_get()
    expected = shape(source, viewport)
    assert len(expected) > 20
    # It is sheared: what the object's own location, rotation and scale show differs.
    unsheared = Matrix.LocRotScale(*source.matrix_world.decompose())
    assert not alike(shape(source, viewport, unsheared), expected)
    scene, made = bpy.data.scenes.new("sheet"), []
    try:
        contact_sheet._build(scene, [contact_sheet.panels_of(source)], 2, 1.5, made)
        scene.view_layers[0].update()  # as rendering it does
        copy = next(o for o in scene.objects
                    if tuple(o.color) == pytest.approx(contact_sheet.SOURCE_COLOR))
        # Before, the copy was a curve, text or metaball object: the shear was lost.
        copied = shape(copy, scene.view_layers[0].depsgraph)
        assert alike(copied, expected)
        assert len(copied) == len(expected)  # each vertex once, not also as an instance
    finally:
        contact_sheet._remove(scene, made)
        bpy.data.objects.remove(source)
        (bpy.data.metaballs if isinstance(data, bpy.types.MetaBall)
         else bpy.data.curves).remove(data)


def test_contact_sheet_shows_the_fitted_mesh_not_a_moved_copy_of_its_modifiers(addon,
                                                                               blank_scene):
    from curriculum_sdf.addon import contact_sheet  # run_fit.py's, not registered

    results = addon.addon.results
    source, cutter = cube("Cut"), cube("Cutter", 1.0)
    cutter.location = (1.0, 1.0, 1.0)  # takes a corner off; it stays put in the sheet
    boolean = source.modifiers.new("cut", "BOOLEAN")
    boolean.operation, boolean.object = "DIFFERENCE", cutter
    stage = bpy.data.objects.new("Cut · stage 1", source.data.copy())
    stage[results.SOURCE_KEY], stage[results.STAGE_KEY] = "Cut", 1
    bpy.context.view_layer.update()
    faces = addon.addon.source.evaluated_face_count(bpy.context, source)
    assert faces > 6

    scene, made = bpy.data.scenes.new("sheet"), []
    try:
        contact_sheet._build(scene, [contact_sheet.panels_of(source)], 2, 1.5, made)
        copy = next(o for o in scene.objects
                    if tuple(o.color) == pytest.approx(contact_sheet.SOURCE_COLOR))
        assert not copy.modifiers and copy.data is not source.data
        assert len(copy.data.polygons) == faces
    finally:
        contact_sheet._remove(scene, made)
    # The user's object is as it was, and nothing of the sheet is left.
    assert len(source.modifiers) == 1 and len(source.data.polygons) == 6
    assert sorted(m.name for m in bpy.data.meshes) == ["Cut", "Cut.001", "Cutter"]
