"""A fit's results in Blender: refits replacing them, renames, undo, names at Blender's
limits, output folders, fits that end without a final surface or by a stop; results found by
their pointer to the source after a rename, a save and reopen, a duplicate or its deletion,
and by name where an earlier version marked them so.

Real bpy and the real worker, with the tiny presets of conftest; most checks need no fit.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from .addon_helpers import (
    UserErrorType,
    activate,
    cube,
    draw_panel,
    fake_final,
    feed,
    fitted,
    marked_names,
    monkey,
    progress,
    tetra,
    tick_until,
    write_ply,
)
from .conftest import ROOT, tiny_schedule_toml

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender


def test_refit_replaces_every_earlier_result_of_a_long_named_source(addon, blank_scene,
                                                                     tiny_preset, tmp_path):
    results = addon.addon.results
    three = tmp_path / "three.toml"
    three.write_text(tiny_schedule_toml() + "\n[[stages]]\nsteps = 5\nlayers = 4\n",
                     encoding="utf-8")
    name = "L" * 250  # Blender 5 keeps 255 bytes of a name
    source = monkey(name)
    activate(source)
    assert bpy.ops.object.curriculum_sdf_fit(preset=str(three), output_dir=str(tmp_path / "a"),
                                             device="CPU") == {"FINISHED"}
    stages = results.result_objects(name)
    assert [o.name.endswith(f" · stage {k}") for k, o in enumerate(stages, 1)] == [True] * 3
    assert results.final_object(name).name.endswith(" · final")
    (collection,) = bpy.data.collections
    # The user renames the result collection and moves it under a collection of theirs.
    parent = bpy.data.collections.new("Mine")
    bpy.context.scene.collection.children.link(parent)
    bpy.context.scene.collection.children.unlink(collection)
    parent.children.link(collection)
    collection.name = "My results"
    user_object = monkey("Keep me")

    activate(source)
    assert bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), device="CPU",
                                             output_dir=str(tmp_path / "b")) == {"FINISHED"}
    stages = results.result_objects(name)
    assert [o[results.STAGE_KEY] for o in stages] == [1, 2]  # no stage 3 of the old fit
    assert len([o for o in bpy.data.objects if o.get(results.FINAL_KEY)]) == 1
    assert set(bpy.data.collections) == {collection, parent}
    assert collection.name not in bpy.context.scene.collection.children
    assert len(collection.objects) == 3
    assert bpy.data.objects.get("Keep me") is user_object

    # Shift+D of the final object, then Re-extract with the copy active: the copy changes.
    final = results.final_object(name)
    copy = final.copy()
    copy.data = final.data.copy()
    collection.objects.link(copy)
    activate(copy)
    faces = len(final.data.polygons)
    assert bpy.ops.object.curriculum_sdf_reextract(resolution=16) == {"FINISHED"}
    assert copy["resolution"] == 16 and len(copy.data.polygons) < faces
    assert len(final.data.polygons) == faces


def test_result_objects_are_not_sources_and_reextract_checks_its_resolution(
        addon, blank_scene, tmp_path):
    model = tmp_path / "job" / "model.pt"
    model.parent.mkdir()
    model.write_bytes(b"")
    final = fake_final("Gone", model)
    activate(final)
    assert not bpy.ops.object.curriculum_sdf_fit.poll()
    with pytest.raises(UserErrorType(addon), match="is a result of fitting Gone"):
        addon.addon.operators.check_fit(bpy.context, final)
    with pytest.raises(RuntimeError, match="resolution must be 8..1024"):
        bpy.ops.object.curriculum_sdf_reextract(resolution=4)
    assert not list(model.parent.glob("extract_*.log"))

    # Another source's fit lives in that folder: a second source may not write there.
    other = monkey("Other")
    activate(other)
    with pytest.raises(RuntimeError, match="holds the fit of Gone"):
        bpy.ops.object.curriculum_sdf_fit(output_dir=str(model.parent))


def test_job_follows_a_renamed_source_and_results_land_on_the_linked_one(
        addon, blank_scene, slow_preset, tmp_path):
    jobs, operators, results = addon.addon.jobs, addon.addon.operators, addon.addon.results
    source = monkey("Alpha")
    activate(source)
    job = jobs.start(operators.start_fit(bpy.context, source, preset=str(slow_preset),
                                         output_dir=str(tmp_path / "a")))
    source.name = "Alpha renamed"
    assert bpy.ops.object.curriculum_sdf_cancel.poll()
    with pytest.raises(RuntimeError, match="already fitting"):
        bpy.ops.object.curriculum_sdf_fit(preset=str(slow_preset))
    assert bpy.ops.object.curriculum_sdf_cancel() == {"FINISHED"}
    tick_until(addon, lambda: not progress("Alpha").running, timeout=10)
    assert job.process.poll() is not None and not jobs.running()

    # A linked object and a local one of the same name: the linked one is the source.
    library = tmp_path / "library.blend"
    twin = monkey("Twin")
    bpy.data.libraries.write(str(library), {twin})
    twin.location = (9.0, 0.0, 0.0)  # the local one, elsewhere
    with bpy.data.libraries.load(str(library), link=True) as (_, linked):
        linked.objects = ["Twin"]
    (linked_twin,) = linked.objects
    bpy.context.scene.collection.objects.link(linked_twin)
    bpy.context.view_layer.update()
    run = results.FitRun(linked_twin, bpy.context.scene, "OVERLAY")
    assert run.key != results.source_key(twin)
    assert run._placement(1) == linked_twin.matrix_world
    run.close("", cancelled=True)


def test_results_follow_a_source_renamed_mid_fit(addon, blank_scene, tmp_path):
    results = addon.addon.results
    ply = tmp_path / "tetra.ply"
    addon.core.ply.write_ply(ply, np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]),
                             np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    source = monkey("Bunny")

    def stage(run, k: int) -> None:  # the worker's event for a finished stage
        run.apply({"event": "stage_finished", "stage": k, "stages": 2, "mesh": str(ply)})

    run = results.FitRun(source, bpy.context.scene, "OVERLAY")
    stage(run, 1)
    source.name = "Rabbit"  # the user renames the source while it trains
    stage(run, 2)
    run.apply({"event": "finished", "final_mesh": str(ply), "model": str(tmp_path / "m.pt"),
               "report": str(tmp_path / "r.json"), "final": {"resolution": 32}})
    run.close("", cancelled=False)
    marked = [o for o in [*bpy.data.objects, *bpy.data.collections] if results.is_result(o)]
    assert len(marked) == 4  # two stages, the final, the collection
    assert {o[results.SOURCE_KEY] for o in marked} == {"Rabbit"}
    assert len(results.result_objects("Rabbit")) == 2
    assert results.final_for(source) is results.final_object("Rabbit") is not None
    assert results.job_key(results.result_objects("Rabbit")[0]) == results.source_key(source)
    assert progress("Rabbit").status == "Finished"

    refit = results.FitRun(source, bpy.context.scene, "OVERLAY")
    stage(refit, 1)  # replaces every result of the first fit
    assert [o.name for o in bpy.data.objects if results.is_result(o)] == ["Rabbit · stage 1"]
    refit.close("", cancelled=True)


def test_results_stay_in_the_fits_scene_when_another_takes_its_name_mid_fit(
        addon, blank_scene, tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    scene = bpy.context.scene
    source = monkey("Bunny")
    run = results.FitRun(source, scene, "OVERLAY")
    feed(run, ply, 1)
    old_name = scene.name
    scene.name = "Renamed"  # while it trains; a new scene takes the old name
    other = bpy.data.scenes.new(old_name)
    assert other.name == old_name
    try:
        feed(run, ply, 2, final=True)
        run.close("", cancelled=False)
        placed = {o.name for o in scene.objects if results.is_result(o)}
        assert placed == {"Bunny · stage 1", "Bunny · stage 2", "Bunny · final"}
        assert not [o for o in other.objects if results.is_result(o)]
        assert results.DELIVERED_KEY not in other
    finally:
        bpy.data.scenes.remove(other)
        scene.name = old_name


def test_a_long_named_sources_second_final_keeps_its_suffix(addon, blank_scene):
    name = addon.addon.results.stage_object_name("é" * 200, None)  # cut to fit
    first, second = (bpy.data.objects.new(name, None) for _ in range(2))
    assert first.name == name
    assert second.name == f"{name}.001"  # Blender's de-duplication cut nothing


def test_name_limit_follows_the_blender_version(addon):
    results = addon.addon.results
    assert results.max_name_bytes((4, 2, 0)) == results.max_name_bytes((4, 5, 3)) == 63
    assert results.max_name_bytes((5, 0, 1)) == 255
    assert results.MAX_NAME_BYTES == results.max_name_bytes(bpy.app.version)


def thin_box(name: str) -> bpy.types.Object:
    """A 2 x 2 x 0.004 box: thinner than a grid cell of a coarse final resolution."""
    obj = monkey(name)
    mesh = bpy.data.meshes.new(name)
    import bmesh  # exists once bpy is imported, which the helpers do (or skip)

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
    # The worker warned before training: the box is a fraction of a cell of that grid.
    assert "a part of the mesh is only 0.004 thick" in item.warning
    # Its stages had none either, so none has an object: said, not left to be noticed.
    assert "stages 1, 2 found no surface yet at 32³, so they have no object" in item.warning
    shown = draw_panel(addon)
    assert "Finished without a final surface" in shown
    assert "no surface at 8³" in " ".join(shown)
    # Where the worker knows a likelier cause (its loss rose), that is what to change.
    rose = results.no_surface_message("Thin", {
        "final": {"resolution": 8}, "out_dir": "/job", "remedy": "fit again with a lower "
        "learning rate (lr 1)", "cause": "its training loss rose, as the warning said"})
    assert rose == ("Thin: the fitted field has no surface at 8³ (its training loss rose, as the "
                    "warning said), so there is no final object; fit again with a lower learning "
                    "rate (lr 1) (the model and report are in /job)")


def test_a_part_doubled_back_to_back_is_a_warning_of_the_fit(addon, blank_scene, tiny_preset,
                                                             tmp_path):
    import bmesh
    from mathutils import Matrix

    source = cube("Doubled")
    bm = bmesh.new()
    bm.from_mesh(source.data)
    copy = bmesh.ops.duplicate(bm, geom=[*bm.verts, *bm.edges, *bm.faces])["geom"]
    bmesh.ops.reverse_faces(bm, faces=[g for g in copy if isinstance(g, bmesh.types.BMFace)])
    bmesh.ops.create_cube(bm, size=2.0, matrix=Matrix.Translation((4.0, 0.0, 0.0)))
    bm.to_mesh(source.data)
    bm.free()
    activate(source)
    assert bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), resolution=16,
                                             output_dir=str(tmp_path / "job"),
                                             device="CPU") == {"FINISHED"}
    item = progress("Doubled")
    assert "24 of the mesh's 36 faces (2 parts) are doubled" in item.warning, item.warning
    assert len(source.data.polygons) == 18  # the source as it was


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
    # An undo while the refit goes on loads a state with the first fit's results: the
    # refit's stage, made after that state, comes back and they go again.
    bpy.ops.ed.undo()
    assert [o.name for o in bpy.data.objects if results.is_result(o)] == ["A · stage 1"]
    feed(refit, ply, 2, final=True)
    refit.close("", cancelled=False)
    assert sorted(o.name for o in bpy.data.objects if results.is_result(o)) == [
        "A · final", "A · stage 1", "A · stage 2"]


def test_a_damaged_record_of_deliveries_is_replaced_and_the_fit_is_still_a_step(
        addon, blank_scene, tmp_path):
    # Edited in the scene's Custom Properties into a number: the fit's end neither fails on
    # it nor leaves its objects outside any undo step, where the next undo would take them.
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    source, other = monkey("Rock"), monkey("Other")
    bpy.ops.ed.undo_push(message="set-up")
    run = results.FitRun(source, bpy.context.scene, "OVERLAY")
    feed(run, ply, 1, 2, final=True)
    bpy.context.scene[results.DELIVERED_KEY] = 5
    run.close("", cancelled=False)
    assert results.DELIVERED_KEY not in bpy.context.scene
    assert progress("Rock").status == "Finished"
    other.location.x = 3.0
    bpy.ops.ed.undo_push(message="move Other")
    bpy.ops.ed.undo()
    assert sorted(o.name for o in bpy.data.objects if results.is_result(o)) == [
        "Rock · final", "Rock · stage 1", "Rock · stage 2"]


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
    # Pasted with spaces around it: the folder named, not one called " " in the working one.
    plan = operators.check_fit(bpy.context, bpy.context.active_object, preset=preset,
                               output_dir=f" {job}\t ")
    assert plan.folder == job
    bpy.context.scene.curriculum_sdf.fits_folder = f"  {tmp_path / 'fits'} "
    try:
        plan = operators.check_fit(bpy.context, bpy.context.active_object, preset=preset)
        assert plan.folder == tmp_path / "fits" / "Out"
        bpy.context.scene.curriculum_sdf.fits_folder = "   "  # blank: no Fits Folder
        plan = operators.check_fit(bpy.context, bpy.context.active_object, preset=preset)
        assert plan.folder is None
    finally:
        bpy.context.scene.curriculum_sdf.fits_folder = ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "job", "own"]


def fit_error(**kwargs) -> str:
    with pytest.raises(RuntimeError) as refused:
        bpy.ops.object.curriculum_sdf_fit(**kwargs)
    message = str(refused.value)
    assert "Traceback" not in message and message.count("\n") <= 1, message
    return message


def edit(obj) -> None:
    """Enter Edit Mode on ``obj`` as the Tab key does (it becomes the active object)."""
    activate(obj)
    bpy.ops.object.mode_set(mode="EDIT")
    assert obj.mode == "EDIT"


def leave_edit_mode() -> None:
    bpy.ops.object.mode_set(mode="OBJECT")


def test_results_in_edit_mode_are_neither_swapped_nor_removed(addon, blank_scene, tiny_preset,
                                                               tmp_path):
    jobs, operators, results = addon.addon.jobs, addon.addon.operators, addon.addon.results
    source = monkey("Ed")
    activate(source)
    out = tmp_path / "job"
    assert bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), output_dir=str(out),
                                             device="CPU") == {"FINISHED"}
    final = results.final_object("Ed")
    faces = len(final.data.polygons)

    # Edit Mode first: Re-extract and Fit (from the source too) are disabled and say why.
    edit(final)
    with pytest.raises(RuntimeError, match="Ed · final is in Edit Mode; leave Edit Mode"):
        bpy.ops.object.curriculum_sdf_reextract(resolution=16)
    with pytest.raises(UserErrorType(addon), match="in Edit Mode"):
        operators.start_reextract(final, 16)
    bpy.context.view_layer.objects.active = source
    with pytest.raises(RuntimeError, match="Ed · final is in Edit Mode; leave Edit Mode"):
        bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset))
    with pytest.raises(UserErrorType(addon), match="in Edit Mode"):
        operators.check_fit(bpy.context, source, preset=str(tiny_preset))
    activate(final)
    leave_edit_mode()
    assert not list(out.glob("extract_*.log"))

    # Edit Mode entered while the worker re-extracts: the mesh stays, and so does its label.
    job = jobs.start(operators.start_reextract(final, 16))
    edit(final)
    tick_until(addon, lambda: jobs.get(job.key) is None)
    item = progress("Ed")
    assert item.status == "Not applied" and "in Edit Mode" in item.error
    assert str(out / "final_16.ply") in item.error
    leave_edit_mode()
    assert final["resolution"] == 32 and len(final.data.polygons) == faces

    # Edit Mode entered mid-refit: the edited object stays, as the user's own, whole.
    job = jobs.start(operators.start_fit(bpy.context, source, preset=str(tiny_preset),
                                         output_dir=str(out), device="CPU"))
    edit(final)
    tick_until(addon, lambda: jobs.get(job.key) is None)
    assert final.mode == "EDIT" and not results.is_result(final)
    assert results.MODEL_KEY not in final and len(final.data.polygons) == faces
    assert "Ed · final stayed as your own" in progress("Ed").warning
    new_final = results.final_object("Ed")
    assert new_final is not None and new_final != final
    assert [o[results.STAGE_KEY] for o in results.result_objects("Ed")] == [1, 2]
    assert not [m.name for m in bpy.data.meshes if m.users == 0]
    leave_edit_mode()
    assert len(final.data.polygons) == faces


def test_a_folder_another_fit_holds_or_wrote_meanwhile_is_refused_untouched(
        addon, blank_scene, tiny_preset, tmp_path, monkeypatch):
    operators = addon.addon.operators
    activate(monkey("Late"))
    other = tmp_path / "other"
    other.mkdir()
    (other / "input.ply").write_bytes(b"the other fit's mesh")
    # Another process's fit (its worker, run_fit, another Blender) holds the folder; a lock
    # this process held would be its own.
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; sys.path.insert(0, sys.argv[1]); "
         "from pathlib import Path; from core.fileutil import hold_folder\n"
         "with hold_folder(Path(sys.argv[2])):\n print('held', flush=True); sys.stdin.read()",
         str(ROOT), str(other)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        # Said first: the overwrite "already holds files" offers is no help.
        message = fit_error(preset=str(tiny_preset), output_dir=str(other))
    finally:
        holder.communicate("", timeout=30)
    assert message.strip().endswith(f"{other}: another fit is writing to this folder; wait "
                                    "for it or choose another Output Folder")
    assert sorted(p.name for p in other.iterdir()) == ["input.ply"]  # no worker.log either
    assert (other / "input.ply").read_bytes() == b"the other fit's mesh"

    # Another fit wrote its input after this one's checks and let go of the folder again
    # (its worker not yet started, or already done).
    empty = tmp_path / "empty"
    check_fit = operators.check_fit

    def then_another_fit_writes(*args, **kwargs):
        plan = check_fit(*args, **kwargs)
        empty.mkdir()
        (empty / "input.ply").write_bytes(b"the other fit's mesh")
        return plan

    monkeypatch.setattr(operators, "check_fit", then_another_fit_writes)
    message = fit_error(preset=str(tiny_preset), output_dir=str(empty))
    assert "another fit is writing to this folder" in message
    assert (empty / "input.ply").read_bytes() == b"the other fit's mesh"
    assert not bpy.context.window_manager.curriculum_sdf.jobs  # nothing ever started


@pytest.mark.skipif(os.name == "nt", reason="Windows cannot hand a lock to a child")
def test_the_folder_is_never_free_between_the_addon_and_its_worker(
        addon, blank_scene, tiny_preset, tmp_path):
    from curriculum_sdf.core.fileutil import hold_folder

    source = monkey("Handed")
    job = tmp_path / "job"
    started = addon.addon.jobs.start(addon.addon.operators.start_fit(
        bpy.context, source, preset=str(tiny_preset), output_dir=str(job)))
    # The worker is still starting (its Python, then torch) and holds the folder already:
    # another fit's input would otherwise replace this one's before the worker reads it.
    with pytest.raises(UserErrorType(addon), match="another fit is writing"), hold_folder(job):
        pass
    tick_until(addon, lambda: started.done)
    assert progress("Handed").status == "Finished", progress("Handed").error
    with hold_folder(job):  # let go with the worker
        pass


def test_long_messages_are_wrapped_to_the_sidebar_and_lose_nothing(addon):
    panel = addon.addon.panel
    message = ("a part of the mesh is only 0.004 thick at the thinnest, 0.05 of a cell of the "
               "256³ grid (0.0078): it may come out holed, or not at all; a larger resolution "
               "helps, and parts far apart fit better one by one")
    lines = panel.wrapped(message, 300.0)  # a sidebar 300 pixels wide
    assert len(lines) > 3 and max(map(len, lines)) <= 300 / panel._CHAR_PIXELS
    assert " ".join(lines) == message
    assert panel.wrapped(message, None) == [message]  # no window: nothing to fit


# The pointer to the source on every result and the result collection (the contract's name).
POINTER = "curriculum_sdf_source_object"


def delete(obj) -> None:
    """Blender's Delete (X) of ``obj`` alone."""
    for other in bpy.context.scene.objects:
        other.select_set(other == obj)
    activate(obj)
    assert bpy.ops.object.delete() == {"FINISHED"}


@pytest.fixture
def blend_file(blank_scene, tmp_path) -> Iterator[Path]:
    """Where a test saves the session to reopen it; a new, unsaved file again after it."""
    yield tmp_path / "scene.blend"
    bpy.ops.wm.read_homefile(use_empty=True)


def save_and_reopen(path: Path) -> None:
    assert bpy.ops.wm.save_as_mainfile(filepath=str(path)) == {"FINISHED"}
    assert bpy.ops.wm.open_mainfile(filepath=str(path)) == {"FINISHED"}


def test_a_source_renamed_after_its_fit_keeps_its_results(addon, blank_scene, tmp_path):
    results, refusal = addon.addon.results, addon.addon.source.refusal
    ply = tetra(tmp_path / "tetra.ply")
    source = monkey("Rock")
    fitted(addon, source, ply)
    source.name = "Stone"  # nothing of the add-on runs now
    ref = results.source_of(source)
    assert [o.name for o in results.result_objects(*ref)] == ["Rock · stage 1", "Rock · stage 2"]
    final = results.final_for(source)
    assert final is results.final_object(*ref) and final.name == "Rock · final"
    assert results.result_collection(*ref).name == "Curriculum SDF: Rock"
    assert results.job_key(final) == results.source_key(source)
    assert refusal(final) == ("Rock · final is a result of fitting Stone; select Stone to "
                              "fit it again")
    activate(source)
    shown = draw_panel(addon)
    assert "Chamfer ×10³ per stage (lower is better)" in shown and "Stage 2" in shown
    assert bpy.ops.object.curriculum_sdf_reextract.poll()
    edit(final)
    assert refusal(source).startswith("Rock · final is in Edit Mode")
    leave_edit_mode()

    # Replaces the first fit's set, in the same collection, which takes the new name.
    fitted(addon, source, ply)
    assert marked_names(addon) == ["Curriculum SDF: Stone", "Stone · final", "Stone · stage 1",
                                   "Stone · stage 2"]
    assert {d[results.SOURCE_KEY] for d in bpy.data.objects if results.is_result(d)} == {"Stone"}


def test_a_duplicate_of_the_source_leaves_the_originals_results(addon, blank_scene, tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    source = monkey("Rock")
    fitted(addon, source, ply)
    original = [o.session_uid for o in bpy.data.objects if results.is_result(o)]
    copy = source.copy()  # Shift+D
    bpy.context.scene.collection.objects.link(copy)
    assert not results.result_objects(*results.source_of(copy))
    fitted(addon, copy, ply)
    # The copy takes the original's name: the original's results stay the original's.
    source.name = "Rock old"
    copy.name = "Rock"
    fitted(addon, copy, ply)
    ref = results.source_of(source)
    mine = [*results.result_objects(*ref), results.final_object(*ref)]
    assert sorted(o.session_uid for o in mine) == sorted(original)
    assert len(results.result_objects(*results.source_of(copy))) == 2
    assert len([o for o in bpy.data.objects if results.is_result(o)]) == 6
    assert len({results.result_collection(*ref), results.result_collection("Rock")}) == 2


def test_a_deleted_sources_results_stay_together_and_undo_brings_it_back(addon, blank_scene,
                                                                        tmp_path):
    results, refusal = addon.addon.results, addon.addon.source.refusal
    ply = tetra(tmp_path / "tetra.ply")
    source = monkey("Rock")
    fitted(addon, source, ply)
    # Each pointer (3 objects, the collection) is a user, besides the scene's collection.
    assert source.users == 5
    source.name = "Stone"
    bpy.ops.ed.undo_push(message="renamed")
    delete(source)
    bpy.ops.ed.undo_push(message="deleted")
    # With more than one user, Delete only unlinks it: the pointers keep it, but it is gone.
    assert bpy.data.objects["Stone"].users_scene == ()
    # Saved now, the file does not keep it; the session keeps the pointers for an undo.
    saved = tmp_path / "saved.blend"
    assert bpy.ops.wm.save_as_mainfile(filepath=str(saved), copy=True) == {"FINISHED"}
    with bpy.data.libraries.load(str(saved)) as (in_file, _):
        assert "Stone" not in in_file.objects and "Rock · final" in in_file.objects
    final = bpy.data.objects["Rock · final"]
    assert refusal(final) == ("Rock · final is a result of fitting Stone, which is no longer "
                              "in this file (deleted or renamed)")
    assert results.find_source("Stone") is None
    assert len(results.result_objects(*results.source_of(final))) == 2
    assert results.job_key(final).startswith("gone:")

    bpy.ops.ed.undo()
    source = bpy.data.objects["Stone"]
    assert results.find_source("Stone") == source
    assert results.final_for(source) == bpy.data.objects["Rock · final"]
    bpy.data.objects.remove(source)  # deleted outright: Blender sets the pointers to None
    final = bpy.data.objects["Rock · final"]
    assert POINTER in final and final[POINTER] is None
    ref = results.source_of(final)
    assert ref[0] == "Stone"  # its last name, recorded when the file was saved
    assert len(results.result_objects(*ref)) == 2


def test_results_keep_their_sources_through_saving_and_reopening(addon, blank_scene,
                                                                 blend_file, tmp_path):
    results, refusal = addon.addon.results, addon.addon.source.refusal
    ply = tetra(tmp_path / "tetra.ply")
    # A linked source: once saved, Blender keeps its library's path relative to the .blend.
    library = tmp_path / "library.blend"
    twin = monkey("Twin")
    bpy.data.libraries.write(str(library), {twin})
    bpy.data.objects.remove(twin)
    with bpy.data.libraries.load(str(library), link=True) as (_, linked):
        linked.objects = ["Twin"]
    (twin,) = linked.objects
    bpy.context.scene.collection.objects.link(twin)
    rock, gone = monkey("Rock"), monkey("Gone")
    for source in (rock, twin, gone):
        fitted(addon, source, ply)
    rock.name = "Stone"
    gone.name = "Went"
    delete(gone)  # only unlinked (see above): the file must not keep it

    save_and_reopen(blend_file)
    (twin,) = [o for o in bpy.data.objects if o.library is not None]
    assert len(results.result_objects(*results.source_of(twin))) == 2
    assert results.final_for(twin).name == "Twin · final"
    assert "Went" not in bpy.data.objects
    went = bpy.data.objects["Gone · final"]
    assert went[POINTER] is None and results.source_of(went)[0] == "Went"
    assert len(results.result_objects(*results.source_of(went))) == 2
    assert refusal(went).endswith("fitting Went, which is no longer in this file (deleted or "
                                  "renamed)")
    source = bpy.data.objects["Stone"]
    source.name = "Pebble"  # renamed again, in the reopened file
    assert [o.name for o in results.result_objects(*results.source_of(source))] == [
        "Rock · stage 1", "Rock · stage 2"]
    assert results.final_for(source).name == "Rock · final"
    fitted(addon, source, ply)
    mine = [n for n in marked_names(addon) if "Rock" in n or "Pebble" in n]
    assert mine == ["Curriculum SDF: Pebble", "Pebble · final", "Pebble · stage 1",
                    "Pebble · stage 2"]
    assert len(marked_names(addon)) == 12  # and three objects and a collection of each other


def test_results_marked_by_name_alone_by_an_earlier_version_still_work(addon, blank_scene,
                                                                      blend_file, tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    rock, cliff = monkey("Rock"), monkey("Cliff")
    fitted(addon, rock, ply)
    fitted(addon, cliff, ply)
    for data in (*bpy.data.objects, *bpy.data.collections):
        data.pop(POINTER, None)  # as a version before the pointer marked them
    assert len(results.result_objects("Rock")) == 2 and results.final_for(rock) is not None
    fitted(addon, rock, ply)  # replaces them, found by their name
    assert len([o for o in bpy.data.objects
                if results.is_result(o) and results.source_of(o) == ("Rock", "")]) == 3
    assert len(bpy.data.collections) == 2
    rock.name = "Stone"
    assert len(results.result_objects("Stone")) == 2  # the refit's results have the pointer

    # A file saved by that version (no save handler adds the pointer): opening it gives
    # its results the pointer.
    results.unregister()
    try:
        assert bpy.ops.wm.save_as_mainfile(filepath=str(blend_file)) == {"FINISHED"}
    finally:
        results.register()
    assert bpy.ops.wm.open_mainfile(filepath=str(blend_file)) == {"FINISHED"}
    cliff = bpy.data.objects["Cliff"]
    cliff.name = "Crag"
    ref = results.source_of(cliff)
    assert len(results.result_objects(*ref)) == 2 and results.final_for(cliff) is not None
    assert results.result_collection(*ref).name == "Curriculum SDF: Cliff"


def test_an_object_given_a_deleted_sources_name_does_not_take_its_results(
        addon, blank_scene, blend_file, tmp_path):
    results, refusal = addon.addon.results, addon.addon.source.refusal
    ply = tetra(tmp_path / "tetra.ply")

    def owns_nothing(obj) -> None:
        ref = results.source_of(obj)
        assert not results.result_objects(*ref) and results.final_for(obj) is None
        assert results.result_collection(*ref) is None and refusal(obj) == ""
        activate(obj)
        assert not bpy.ops.object.curriculum_sdf_reextract.poll()
        assert "Chamfer ×10³ per stage (lower is better)" not in draw_panel(addon)

    fitted(addon, monkey("Cube"), ply)
    bpy.data.objects.remove(bpy.data.objects["Cube"])
    cube = monkey("Cube")  # a new, unrelated object that Blender gives the free name
    assert cube.name == "Cube"
    owns_nothing(cube)
    final = bpy.data.objects["Cube · final"]
    assert refusal(final) == ("Cube · final is a result of fitting Cube, which is no longer "
                              "in this file (deleted or renamed)")
    assert len(results.result_objects(*results.source_of(final))) == 2
    fitted(addon, cube, ply)  # its own results, beside the deleted one's
    assert len([o for o in bpy.data.objects if results.is_result(o)]) == 6
    assert len(results.result_objects(*results.source_of(final))) == 2
    assert results.final_for(cube) not in (None, final)

    # Deleted mid-fit: the remaining stages join the earlier one, and Cancel finds the job.
    source = monkey("Ball")
    run = results.FitRun(source, bpy.context.scene, "OVERLAY")
    feed(run, ply, 1)
    bpy.data.objects.remove(source)
    ball = monkey("Ball")
    feed(run, ply, 2)
    stage = bpy.data.objects["Ball · stage 2"]
    assert len(results.result_objects(*results.source_of(stage))) == 2
    assert results.job_key(stage) == run.key  # what Cancel stops
    owns_nothing(ball)
    run.close("", cancelled=True)

    # Blender's Delete only unlinks a fitted source; the saved file then leaves it out.
    fitted(addon, monkey("Rock"), ply)
    delete(bpy.data.objects["Rock"])
    save_and_reopen(blend_file)
    owns_nothing(monkey("Rock"))
    assert len(results.result_objects(*results.source_of(bpy.data.objects["Rock · final"]))) == 2


def world_vertices(obj) -> np.ndarray:
    """``obj``'s mesh in world space, as Blender places it after evaluating the scene."""
    bpy.context.view_layer.update()
    return homogeneous(mesh_vertices(obj.data)) @ np.array(obj.matrix_world, dtype=float).T


def mesh_vertices(mesh) -> np.ndarray:
    co = np.empty(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def homogeneous(vertices: np.ndarray) -> np.ndarray:
    return np.hstack([vertices, np.ones((len(vertices), 1))])


@pytest.mark.parametrize("layout", ["OVERLAY", "SIDE_BY_SIDE"])
@pytest.mark.parametrize("mirrored", [False, True], ids=["", "mirrored"])
def test_results_line_up_under_a_sheared_parent_also_after_reextract(addon, blank_scene,
                                                                    tmp_path, layout, mirrored):
    from curriculum_sdf.core.ply import read_ply

    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    wider = tmp_path / "wider.ply"  # what Re-extract brings: another mesh of the same model
    write_ply(wider, np.array([[-1, 0, 0], [2, 0.5, 0], [0, 1.5, 0], [0.3, 0, 1.2]]),
              np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    # A rig's joint: an empty scaled unevenly (a mirror on X too), the source rotated under it.
    rig = bpy.data.objects.new("Rig", None)
    bpy.context.scene.collection.objects.link(rig)
    rig.scale = (-3.0 if mirrored else 3.0, 1.0, 1.0)
    rig.rotation_euler.y = 0.3
    source = monkey("Src")
    source.parent = rig
    source.rotation_euler.z = 0.785
    source.location = (0.5, -1.0, 2.0)
    bpy.context.view_layer.update()
    matrix = np.array(source.matrix_world, dtype=float)
    run = results.FitRun(source, bpy.context.scene, layout)
    feed(run, ply, 1, 2, final=True)
    run.close("", cancelled=False)
    width = run.spacing if layout == "SIDE_BY_SIDE" else 0.0
    placed = [*results.result_objects("Src"), results.final_object("Src")]

    def expected(k: int, path) -> np.ndarray:
        shift = np.eye(4)
        shift[0, 3] = width * k
        return homogeneous(read_ply(path)[0]) @ (shift @ matrix).T

    for k, obj in enumerate(placed, 1):
        assert np.allclose(world_vertices(obj), expected(k, ply), atol=1e-5)
        # Outward in the world, as the source's faces show: Blender turns a local normal by
        # the inverse transpose, which also undoes a mirror.
        turn = np.linalg.inv(np.array(obj.matrix_world, dtype=float)[:3, :3]).T
        normals = np.array([p.normal for p in obj.data.polygons]) @ turn.T
        world = world_vertices(obj)[:, :3]
        centers = np.array([world[list(p.vertices)].mean(axis=0) for p in obj.data.polygons])
        assert (np.einsum("ij,ij->i", normals, centers - world.mean(axis=0)) > 0).all()
    results.replace_mesh(placed[-1], wider, 16)
    assert np.allclose(world_vertices(placed[-1]), expected(3, wider), atol=1e-5)

    # Without the rig: the objects hold the whole transform, the meshes stay as extracted.
    source.parent = None
    bpy.context.view_layer.update()
    fitted(addon, source, ply)
    for obj in (*results.result_objects("Src"), results.final_object("Src")):
        assert results.MESH_MATRIX_KEY not in obj
        assert np.array_equal(mesh_vertices(obj.data), read_ply(ply)[0].astype(np.float32))


def test_reextract_gives_the_new_mesh_the_old_ones_name_and_undo_brings_that_back(
        addon, blank_scene, tmp_path):
    results = addon.addon.results
    fitted(addon, monkey("Src"), tetra(tmp_path / "tetra.ply"))
    final = results.final_object("Src")
    name = final.data.name
    pyramid = tmp_path / "pyramid.ply"
    write_ply(pyramid, np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1.0]]),
              np.array([[0, 2, 1], [0, 3, 2], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]))
    bpy.ops.ed.undo_push(message="fitted")
    results.replace_mesh(final, pyramid, 16)
    results.push_undo("re-extracted")
    assert final.data.name == name and len(final.data.vertices) == 5
    assert not [m.name for m in bpy.data.meshes if m.users == 0]

    bpy.ops.ed.undo()
    final = bpy.data.objects["Src · final"]
    assert final.data.name == name and len(final.data.vertices) == 4
    assert final["resolution"] == 32
    bpy.ops.ed.redo()
    final = bpy.data.objects["Src · final"]
    assert final.data.name == name and len(final.data.vertices) == 5


def test_a_kept_copy_stays_when_its_source_is_renamed_during_a_refit(addon, blank_scene,
                                                                      tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    source = monkey("Rock")
    fitted(addon, source, ply)
    keeper = bpy.data.objects["Rock · stage 1"].copy()
    bpy.context.scene.collection.objects.link(keeper)
    del keeper[results.SOURCE_KEY]  # the README's way to keep a copy; its pointer stays
    refit = results.FitRun(source, bpy.context.scene, "OVERLAY")
    source.name = "Stone"
    feed(refit, ply, 1)
    assert keeper.name in bpy.data.objects and not results.is_result(keeper)
    assert [o.name for o in results.result_objects("Stone")] == ["Stone · stage 1"]
    refit.close("", cancelled=True)  # a run left open would act on later tests' undo


def test_the_contact_sheet_frames_a_mesh_without_faces_on_its_vertices(addon):
    # A source edited since its fit to loose points and edges: framed, not a numpy error.
    from curriculum_sdf.addon import contact_sheet  # run_fit.py's, not registered
    from mathutils import Matrix, Vector

    extent = contact_sheet._extent
    mesh = bpy.data.meshes.new("Edges")
    mesh.from_pydata([(0, 0, 0), (2, 0, 0), (0, 4, 0)], [(0, 1)], [])
    centre, width, height = extent(mesh, Matrix.Identity(3), Vector((1, 0, 0)), Vector((0, 1, 0)))
    assert tuple(centre) == (1, 2, 0) and (width, height) == (2, 4)
    empty = bpy.data.meshes.new("Empty")
    assert extent(empty, Matrix.Identity(3), Vector((1, 0, 0)), Vector((0, 1, 0)))[1:] == (0, 0)
    bpy.data.meshes.remove(mesh)
    bpy.data.meshes.remove(empty)
