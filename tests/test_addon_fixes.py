"""Fixes from a new-user trial of the Blender side: tiny objects, disabled collections,
name limits, output folders, presets, undo mid-refit, fits without a final surface.

Real bpy and the real worker, with the tiny presets of conftest; most checks need no fit.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import bmesh
import numpy as np
import pytest

from .test_addon import draw_panel, progress
from .test_trial_addon import UserErrorType, activate, monkey

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    from curriculum_sdf.core.ply import write_ply as write

    write(path, vertices, faces)


def test_tiny_objects_fit_and_only_a_singular_transform_is_refused(addon, blank_scene):
    source = addon.addon.source
    tiny = monkey("Tiny")
    tiny.scale = (1e-4, 1e-4, 1e-4)  # nested 0.01 x 0.01 scales of an FBX import
    bpy.context.view_layer.update()
    assert len(source.source_mesh(bpy.context, tiny).faces) > 0
    flat = monkey("Flat")
    flat.scale = (1.0, 1.0, 0.0)
    bpy.context.view_layer.update()
    with pytest.raises(UserErrorType(addon), match="Flat has zero scale"):
        source.source_mesh(bpy.context, flat)
    broken = monkey("Broken")
    broken.scale = (1.0, float("nan"), 1.0)
    bpy.context.view_layer.update()
    with pytest.raises(UserErrorType(addon), match="Broken: its transform holds"):
        source.source_mesh(bpy.context, broken)


def test_a_collection_disabled_in_viewports_is_named_as_the_collection(addon, blank_scene):
    source = addon.addon.source
    collection = bpy.data.collections.new("MonitorCol")
    bpy.context.scene.collection.children.link(collection)
    inside = monkey("Inside", collection)
    inside.modifiers.new("sub", "SUBSURF").levels = 1
    collection.hide_viewport = True
    bpy.context.view_layer.update()
    with pytest.raises(UserErrorType(addon)) as refused:
        source.source_mesh(bpy.context, inside)
    message = str(refused.value)
    assert "collection 'MonitorCol'" in message and "Restriction Toggles" in message
    assert not message.startswith("MonitorCol")
    # The object's own flag: test_trial_addon's instances test.


def test_name_limit_follows_the_blender_version(addon):
    results = addon.addon.results
    assert results.max_name_bytes((4, 2, 0)) == results.max_name_bytes((4, 5, 3)) == 63
    assert results.max_name_bytes((5, 0, 1)) == 255
    assert results.MAX_NAME_BYTES == results.max_name_bytes(bpy.app.version)


def thin_box(name: str) -> bpy.types.Object:
    """A 2 x 2 x 0.004 box: thinner than a grid cell of a coarse final resolution."""
    obj = monkey(name)
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=2.0)
    bmesh.ops.scale(bm, vec=(1.0, 1.0, 0.002), verts=bm.verts)  # the fit is in local space
    bm.to_mesh(mesh)
    bm.free()
    obj.data = mesh
    return obj


def test_a_fit_without_a_final_surface_is_a_warning_that_says_what_to_do(
        addon, blank_scene, tiny_preset, tmp_path):
    results = addon.addon.results
    source = thin_box("Thin")
    activate(source)
    assert bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), resolution=8,
                                             output_dir=str(tmp_path / "job"),
                                             device="CPU") == {"FINISHED"}
    item = progress("Thin")
    assert item.status == "Finished without a final surface" and not item.error
    assert "no surface at 8³" in item.warning and "larger Final Resolution" in item.warning
    assert str(tmp_path / "job") in item.warning
    assert results.final_object("Thin") is None
    assert "no surface at 8³" in " ".join(draw_panel(addon))


def test_a_refit_into_the_same_folder_without_any_surface_leaves_no_stale_model(
        addon, blank_scene, tiny_preset, tmp_path):
    results = addon.addon.results
    source = monkey("Thin")
    activate(source)
    job = str(tmp_path / "job")
    assert bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), output_dir=job,
                                             device="CPU") == {"FINISHED"}
    earlier = results.final_object("Thin")
    assert results.stored_path(earlier, results.MODEL_KEY) == tmp_path / "job" / "model.pt"
    # The same object, now thinner than any grid cell: no stage or final surface, so no
    # object replaces the earlier ones, but model.pt in the folder is the new field's.
    source.data = thin_box("Plate").data
    activate(source)
    assert bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), resolution=8,
                                             output_dir=job, device="CPU") == {"FINISHED"}
    assert "no surface at 8³" in progress("Thin").warning
    assert results.final_object("Thin") == earlier  # its mesh stays
    assert results.stored_path(earlier, results.MODEL_KEY) is None
    assert results.stored_path(earlier, results.REPORT_KEY) is None


def tetra(path: Path) -> str:
    write_ply(path, np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]),
              np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    return str(path)


def feed(run, ply: str, *stages: int, final: bool = False) -> None:
    """The worker's events for finished stages (and the final mesh)."""
    for k in stages:
        run.apply({"event": "stage_finished", "stage": k, "stages": 2, "mesh": ply})
    if final:
        run.apply({"event": "finished", "final_mesh": ply, "model": ply, "report": ply,
                   "final": {"resolution": 32}})


def test_undo_during_a_refit_leaves_one_set_of_results(addon, blank_scene, tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    source = monkey("A")
    first = results.FitRun(source, bpy.context.scene, "OVERLAY")
    feed(first, ply, 1, 2, final=True)
    first.close("", cancelled=False)
    bpy.ops.ed.undo_push(message="first fit done")

    refit = results.FitRun(bpy.data.objects["A"], bpy.context.scene, "OVERLAY")
    feed(refit, ply, 1)
    assert [o.name for o in bpy.data.objects if results.is_result(o)] == ["A · stage 1"]
    bpy.ops.ed.undo()  # back to the first fit's results, while the refit goes on
    assert len(results.result_objects("A")) == 2
    feed(refit, ply, 2, final=True)
    refit.close("", cancelled=False)
    assert sorted(o.name for o in bpy.data.objects if results.is_result(o)) == [
        "A · final", "A · stage 2"]


def test_a_worker_that_dies_of_a_requested_stop_is_cancelled(addon, tmp_path):
    jobs = addon.addon.jobs
    ended = []
    # Ctrl+C reached the worker while its Python was starting: a KeyboardInterrupt, status 1,
    # and it exited before run() looked at the stop that run_fit asked for.
    job = jobs.Job("ctrl-c", [sys.executable, "-c",
                              "import sys; sys.stderr.write('KeyboardInterrupt\\n'); sys.exit(1)"],
                   cwd=tmp_path, env=dict(os.environ), log_path=tmp_path / "worker.log",
                   on_line=lambda line: None, on_exit=ended.append)
    job.process.wait()
    job._reader.join(timeout=10)
    jobs.request_stop()
    assert job.run() is job and ended == [job]
    assert job.cancelled and job.error == ""

    # Without a stop asked for, the same exit is a failure with its reason.
    failed = jobs.Job("fails", [sys.executable, "-c", "import sys; sys.exit('broken')"],
                      cwd=tmp_path, env=dict(os.environ), log_path=tmp_path / "other.log",
                      on_line=lambda line: None, on_exit=ended.append).run()
    assert not failed.cancelled and failed.error.endswith("exit status 1: broken")


def fit_error(**kwargs) -> str:
    with pytest.raises(RuntimeError) as refused:
        bpy.ops.object.curriculum_sdf_fit(**kwargs)
    message = str(refused.value)
    assert "Traceback" not in message and message.count("\n") <= 1, message
    return message


def test_output_folders_are_checked_up_front_and_made_absolute(addon, blank_scene, tiny_preset,
                                                                 tmp_path, monkeypatch):
    operators = addon.addon.operators
    activate(monkey("Out"))
    preset = str(tiny_preset)
    file = tmp_path / "file"
    file.write_text("mine", encoding="utf-8")
    assert "exists and is not a folder" in fit_error(preset=preset, output_dir=str(file))
    assert "cannot be made" in fit_error(preset=preset, output_dir=str(file / "sub"))
    if Path("/proc").is_dir():
        assert "cannot write in /proc" in fit_error(preset=preset, output_dir="/proc/nope")
    assert not bpy.data.filepath
    assert "not saved yet" in fit_error(preset=preset, output_dir="//rel_out")

    # A user's own fit (python -m core fit) or files: the worker's --overwrite would
    # replace them, so only Overwrite lets a fit in.
    own = tmp_path / "own"
    own.mkdir()
    (own / "final.ply").write_text("mine", encoding="utf-8")
    assert "already holds files" in fit_error(preset=preset, output_dir=str(own))
    assert (own / "final.ply").read_text(encoding="utf-8") == "mine"
    plan = operators.check_fit(bpy.context, bpy.context.active_object, preset=preset,
                               output_dir=str(own), overwrite=True)
    assert plan.folder == own
    # An earlier job folder of the add-on's (a refit, after a Re-extract) is reused as it is.
    job = tmp_path / "job"
    job.mkdir()
    for name in ("input.ply", "worker.log", "report.json", "model.pt", "stage_1.ply",
                 "final.ply", "final_20.ply", "extract_20.log"):
        (job / name).write_bytes(b"")
    assert operators.check_fit(bpy.context, bpy.context.active_object, preset=preset,
                               output_dir=str(job)).folder == job

    # Relative: the working folder's, made absolute for the worker, which runs elsewhere.
    monkeypatch.chdir(tmp_path)
    plan = operators.check_fit(bpy.context, bpy.context.active_object, preset=preset,
                               output_dir="rel_out")
    assert plan.folder == tmp_path / "rel_out" and not plan.folder.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "job", "own"]


def test_save_preset_refuses_before_writing_and_reports_write_errors(addon, blank_scene):
    presets = addon.addon.presets
    folder = presets.user_dir()
    before = set(folder.iterdir())
    bpy.context.scene.curriculum_sdf.preset = "preview"
    for name, message in (("x" * 300, "at most 64 characters"),
                          ("\U0001d400" * 64, "and 200 bytes"),  # 4 bytes each in UTF-8
                          ("x.toml.toml", "leave out the .toml")):
        with pytest.raises(RuntimeError, match=message) as refused:
            bpy.ops.scene.curriculum_sdf_preset_save(name=name)
        assert "Traceback" not in str(refused.value)
        assert set(folder.iterdir()) == before  # nothing the menu would list and not load
    # A write that fails (here: a folder where the file goes) is a report too.
    (folder / "clash.toml").mkdir()
    try:
        with pytest.raises(RuntimeError, match="cannot write preset .*clash.toml") as failed:
            bpy.ops.scene.curriculum_sdf_preset_save(name="clash")
        assert "Traceback" not in str(failed.value)
    finally:
        (folder / "clash.toml").rmdir()
    assert bpy.ops.scene.curriculum_sdf_preset_save(name="x" * 64) == {"FINISHED"}
    assert presets.load("x" * 64).name == "x" * 64
    (folder / f"{'x' * 64}.toml").unlink()


def cube(name: str, size: float = 2.0) -> bpy.types.Object:
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=size)
    bm.to_mesh(mesh)
    bm.free()
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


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
