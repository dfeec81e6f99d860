"""What a fit and a refit do with the scene: where stages land (Side by Side spacing, a source
that moves meanwhile), what a refit replaces and says, the collection's name, the job folder
of a fit that came to nothing, undo, and the lookups the panel makes on every redraw.

Real bpy; the worker's events are fed by hand (see addon_helpers.feed).
"""

from __future__ import annotations

import numpy as np
import pytest

from .addon_helpers import (
    activate,
    cube,
    draw_panel,
    feed,
    fitted,
    marked_names,
    monkey,
    progress,
    tetra,
    write_ply,
)

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender


def gn_instancer(name: str, instanced: bpy.types.Object) -> bpy.types.Object:
    """A mesh object whose geometry nodes put ``instanced`` on 3 points 2 apart along X, in
    place of its own mesh: its bounding box knows nothing of them."""
    tree = bpy.data.node_groups.new(name, "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    line = tree.nodes.new("GeometryNodeMeshLine")
    line.inputs["Count"].default_value = 3
    line.inputs["Offset"].default_value = (2.0, 0.0, 0.0)
    info = tree.nodes.new("GeometryNodeObjectInfo")
    info.inputs["Object"].default_value = instanced
    on_points = tree.nodes.new("GeometryNodeInstanceOnPoints")
    output = tree.nodes.new("NodeGroupOutput")
    tree.links.new(line.outputs["Mesh"], on_points.inputs["Points"])
    tree.links.new(info.outputs["Geometry"], on_points.inputs["Instance"])
    tree.links.new(on_points.outputs["Instances"], output.inputs[0])
    obj = cube(name, size=0.5)
    obj.modifiers.new("instances", "NODES").node_group = tree
    obj.rotation_euler.z = 0.4
    bpy.context.view_layer.update()
    return obj


def world_x(obj: bpy.types.Object) -> tuple[float, float]:
    """The X range of ``obj``'s mesh in the world."""
    co = np.empty(len(obj.data.vertices) * 3)
    obj.data.vertices.foreach_get("co", co)
    m = np.array(obj.matrix_world, dtype=np.float64)
    xs = co.reshape(-1, 3) @ m[0, :3] + m[0, 3]
    return xs.min(), xs.max()


def test_side_by_side_spaces_stages_by_the_fitted_mesh_with_its_instances(addon, blank_scene,
                                                                           tmp_path):
    results, source_module = addon.addon.results, addon.addon.source
    block = cube("Block", size=1.0)
    source = gn_instancer("Points", block)
    mesh = source_module.source_mesh(bpy.context, source)  # what Fit sends the worker
    # Stage meshes as wide as the mesh fitted, as a fitted field's are.
    ply = tmp_path / "fitted.ply"
    write_ply(ply, mesh.vertices, mesh.faces)
    run = results.FitRun(source, bpy.context.scene, "SIDE_BY_SIDE", mesh.vertices)
    feed(run, str(ply), 1, 2, final=True)
    run.close("", cancelled=False)
    placed = [*results.result_objects("Points"), results.final_object("Points")]
    ranges = [world_x(obj) for obj in placed]
    fitted_width = ranges[0][1] - ranges[0][0]
    # The three blocks span 5 along the line (turned by the object's rotation); its own
    # bounding box, of the half-size cube it replaces, a fraction of that.
    box = np.array(source.bound_box) @ np.array(source.matrix_world)[0, :3]
    assert fitted_width > 4.5 > 2.0 * (box.max() - box.min())
    assert run.width == pytest.approx(fitted_width, rel=1e-5)
    for (_, right), (left, _) in zip(ranges[:-1], ranges[1:], strict=True):
        # Side by side with a gap of a quarter of the width: none touching.
        assert left - right == pytest.approx(results.SIDE_BY_SIDE_GAP * fitted_width, rel=1e-4)


def test_fit_spaces_a_real_side_by_side_fit_by_the_mesh_it_sends(addon, blank_scene,
                                                                  tiny_preset, tmp_path):
    # Fit itself hands the run the mesh it sends the worker (not only FitRun's own test).
    source = gn_instancer("Row", cube("Brick", size=1.0))
    bpy.context.scene.curriculum_sdf.layout = "SIDE_BY_SIDE"
    activate(source)
    bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), device="CPU",
                                      output_dir=str(tmp_path / "fit"))
    placed = [*addon.addon.results.result_objects("Row"),
              addon.addon.results.final_object("Row")]
    steps = np.diff([np.array(obj.matrix_world.translation) for obj in placed], axis=0)
    # The three bricks span 5 along the row; the instancer's own half-size cube about 0.6.
    assert len(placed) == 3 and np.all(np.linalg.norm(steps, axis=1) > 4.5)


def test_every_stage_lands_where_the_source_was_when_its_mesh_was_taken(addon, blank_scene,
                                                                        tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    scene = bpy.context.scene
    source = monkey("Walker")
    # Animated: the frame changes while it trains (playback, scrubbing the timeline).
    for frame, x, turn in ((1, 0.0, 0.0), (10, 4.0, 1.2)):
        source.location.x, source.rotation_euler.z = x, turn
        source.keyframe_insert("location", frame=frame)
        source.keyframe_insert("rotation_euler", frame=frame)
    scene.frame_set(1)
    taken = np.array(source.matrix_world)
    run = results.FitRun(source, scene, "OVERLAY")
    feed(run, ply, 1)
    scene.frame_set(10)
    assert not np.allclose(np.array(source.matrix_world), taken)
    feed(run, ply, 2, final=True)
    run.close("", cancelled=False)
    final = results.final_object("Walker")
    placed = [*results.result_objects("Walker"), final]
    assert len(placed) == 3
    for obj in placed:  # before, stage 2 and the final were placed at frame 10
        assert np.allclose(np.array(obj.matrix_world), taken, atol=1e-6), obj.name
    # Re-extract keeps the placement the final has, wherever the source is now.
    results.replace_mesh(final, tetra(tmp_path / "again.ply"), 16)
    assert np.allclose(np.array(final.matrix_world), taken, atol=1e-6)


def test_a_refit_says_what_it_replaced_and_keeps_what_the_user_renamed(addon, blank_scene,
                                                                        tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    source = monkey("Cx")
    fitted(addon, source, ply)
    keeper = results.final_object("Cx")
    keeper.name = "Keeper"  # the user's name for it: they mean to keep it
    copy = results.result_objects("Cx")[0].copy()  # Shift+D: "Cx · stage 1.001"
    bpy.context.scene.collection.objects.link(copy)
    assert copy.name == "Cx · stage 1.001" and results.is_result(copy)

    fitted(addon, source, ply)
    assert bpy.data.objects.get("Keeper") is keeper and not results.is_result(keeper)
    assert not [k for k in keeper.keys() if k.startswith("curriculum_sdf")]
    assert marked_names(addon) == ["Curriculum SDF: Cx", "Cx · final", "Cx · stage 1",
                                   "Cx · stage 2"]
    item = progress("Cx")
    # Before, "Finished" alone: Keeper went without a word.
    assert item.status == "Finished; replaced 3 earlier results"
    assert item.warning == ("Keeper stayed as your own (renamed by you, so not replaced), no "
                            "longer a result")
    activate(source)
    assert "Finished; replaced 3 earlier results" in draw_panel(addon)

    fitted(addon, source, ply)  # nothing renamed: no warning, the count of this refit
    assert progress("Cx").status == "Finished; replaced 3 earlier results"
    assert progress("Cx").warning == "" and bpy.data.objects.get("Keeper") is keeper


def test_the_result_collection_follows_the_source_name_unless_the_user_renamed_it(
        addon, blank_scene, tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    source = monkey("Ren")
    fitted(addon, source, ply)
    (collection,) = bpy.data.collections
    assert collection.name == "Curriculum SDF: Ren"
    source.name = "Renamed"
    fitted(addon, source, ply)
    # The same collection, named as its objects are (before: still "Curriculum SDF: Ren").
    assert list(bpy.data.collections) == [collection]
    assert collection.name == "Curriculum SDF: Renamed"
    assert sorted(o.name for o in collection.objects) == [
        "Renamed · final", "Renamed · stage 1", "Renamed · stage 2"]
    collection.name = "Hero takes"
    source.name = "Hero"
    fitted(addon, source, ply)
    assert collection.name == "Hero takes"
    assert results.result_collection("Hero") == collection


def job_folder(path):
    """What a job folder holds once its worker refused the mesh."""
    path.mkdir()
    for name in ("input.ply", "worker.log", "report.json"):
        (path / name).write_text("x", encoding="utf-8")
    return path


def test_a_fit_that_came_to_nothing_leaves_no_job_folder_of_its_own(addon, blank_scene,
                                                                    tmp_path):
    from curriculum_sdf.core.fileutil import hold_folder

    results = addon.addon.results
    source = monkey("Doubled")
    refusal = "Doubled: the mesh encloses no volume (every face has a twin facing away)"

    def attempt(folder, *, stage: bool = False, job_folder: bool = True) -> None:
        run = results.FitRun(source, bpy.context.scene, "OVERLAY",
                             job_folder=folder if job_folder else None)
        if stage:
            feed(run, tetra(folder / "stage_1.ply"), 1)
        run.apply({"event": "error", "message": refusal})
        run.close("", cancelled=False)

    refused = job_folder(tmp_path / "refused")
    attempt(refused)  # before, one folder of input.ply and worker.log per attempt stayed
    assert not refused.exists() and progress("Doubled").error == refusal
    cancelled = job_folder(tmp_path / "cancelled")
    run = results.FitRun(source, bpy.context.scene, "OVERLAY", job_folder=cancelled)
    run.close("", cancelled=True)
    assert not cancelled.exists()

    # A stage came of it: the folder holds its mesh, which its object was made from.
    staged = job_folder(tmp_path / "staged")
    attempt(staged, stage=True)
    assert (staged / "stage_1.ply").is_file()
    # An Output Folder the user chose keeps what the fit wrote there.
    chosen = job_folder(tmp_path / "chosen")
    attempt(chosen, job_folder=False)
    assert sorted(p.name for p in chosen.iterdir()) == ["input.ply", "report.json", "worker.log"]
    # Another fit took the folder meanwhile (someone chose it as Output Folder).
    taken = job_folder(tmp_path / "taken")
    with hold_folder(taken):
        attempt(taken)
    assert (taken / "input.ply").is_file()


def test_a_finished_fit_is_one_undo_step(addon, blank_scene, tmp_path):
    ply = tetra(tmp_path / "tetra.ply")
    source = monkey("U")
    bpy.ops.ed.undo_push(message="the user's last step")
    fitted(addon, source, ply)
    assert len(marked_names(addon)) == 4
    bpy.ops.ed.undo()  # before, only the final went: every stage was a step of its own
    assert marked_names(addon) == []
    bpy.ops.ed.redo()
    assert marked_names(addon) == ["Curriculum SDF: U", "U · final", "U · stage 1",
                                   "U · stage 2"]


def test_undo_during_a_fit_undoes_the_users_step_and_keeps_the_stages(addon, blank_scene,
                                                                       tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    source, other = monkey("U"), monkey("Other")
    bpy.ops.ed.undo_push(message="before the fit")
    run = results.FitRun(source, bpy.context.scene, "OVERLAY")
    other.location.x = 5.0
    bpy.ops.ed.undo_push(message="the user moves Other")
    feed(run, ply, 1)
    # Ctrl+Z: before, it took stage 1 away (for good: the next stage's step ended the redo)
    # and left Other where it was moved to.
    bpy.ops.ed.undo()
    assert bpy.data.objects["Other"].location.x == 0.0
    assert [o.name for o in results.result_objects("U")] == ["U · stage 1"]

    feed(run, ply, 2)
    bpy.data.objects.remove(bpy.data.objects["U · stage 2"])  # the user deletes one
    bpy.ops.ed.undo_push(message="the user deletes stage 2")
    bpy.data.objects["Other"].location.x = 7.0
    bpy.ops.ed.undo_push(message="the user moves Other again")
    bpy.ops.ed.undo()
    assert bpy.data.objects["Other"].location.x == 0.0
    # What the loaded state had received and lacks, the user deleted: it stays deleted.
    assert [o.name for o in results.result_objects("U")] == ["U · stage 1"]
    feed(run, ply, final=True)
    run.close("", cancelled=False)
    assert marked_names(addon) == ["Curriculum SDF: U", "U · final", "U · stage 1"]
    assert "curriculum_sdf_delivered" not in bpy.context.scene  # nothing of it in a saved file


def test_an_undo_after_a_fit_ended_brings_back_no_record_of_it(addon, blank_scene, tmp_path):
    results = addon.addon.results
    ply = tetra(tmp_path / "tetra.ply")
    source, other = monkey("U"), monkey("Other")
    bpy.ops.ed.undo_push(message="before the fit")
    ended = results.FitRun(source, bpy.context.scene, "OVERLAY")
    feed(ended, ply, 1)
    other.location.x = 3.0
    bpy.ops.ed.undo_push(message="the user moves Other")  # a state with the fit's record
    running = results.FitRun(other, bpy.context.scene, "OVERLAY")
    feed(running, ply, 1)
    feed(ended, ply, 2, final=True)
    ended.close("", cancelled=False)
    bpy.ops.ed.undo()
    # Before, the ended fit's entry came back with the state, and went into a saved file.
    assert list(bpy.context.scene["curriculum_sdf_delivered"].keys()) == [running.run_id]
    running.close("", cancelled=True)
    bpy.ops.ed.undo()
    assert "curriculum_sdf_delivered" not in bpy.context.scene


def test_a_file_saved_while_a_fit_ran_opens_without_its_record(addon, blank_scene, tmp_path):
    results = addon.addon.results
    run = results.FitRun(monkey("Saved"), bpy.context.scene, "OVERLAY")
    feed(run, tetra(tmp_path / "tetra.ply"), 1)
    assert "curriculum_sdf_delivered" in bpy.context.scene
    blend = tmp_path / "mid-fit.blend"
    assert bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True) == {"FINISHED"}
    run.close("", cancelled=True)
    assert bpy.ops.wm.open_mainfile(filepath=str(blend)) == {"FINISHED"}
    assert "curriculum_sdf_delivered" not in bpy.context.scene
    assert [o.name for o in results.result_objects("Saved")] == ["Saved · stage 1"]
    bpy.ops.wm.read_homefile(use_empty=True)  # unsaved again, for the other tests


def test_lookups_see_results_copied_renamed_moved_or_unmarked_since_the_last(
        addon, blank_scene, tmp_path, monkeypatch):
    results = addon.addon.results
    # As in a Blender with a window, which redraws (this one, in the background, walks every
    # object on every lookup).
    monkeypatch.setattr(results, "REUSE_MARKS", True)
    ply = tetra(tmp_path / "tetra.ply")
    source, other = monkey("Rock"), monkey("Other")
    fitted(addon, source, ply)
    assert [o.name for o in results.result_objects("Rock")] == ["Rock · stage 1",
                                                                "Rock · stage 2"]
    walked = results._marks
    assert results.final_for(source) is not None and results.in_edit_mode("Rock") is None
    assert results._marks is walked  # nothing changed: the redraw's lookups walk nothing
    # A copy made while another object goes: as many objects as before.
    copy = bpy.data.objects["Rock · stage 1"].copy()
    bpy.context.scene.collection.objects.link(copy)
    bpy.data.objects.remove(other)
    bpy.context.view_layer.update()  # as Blender evaluates the scene before it redraws
    assert len(results.result_objects("Rock")) == 3
    # Objects the user adds and moves, unmarked, a result moved: the walk stays as it is.
    walked = results._marks
    monkey("Another").location.x = 3.0
    copy.location.x = 2.0
    bpy.context.view_layer.update()
    assert len(results.result_objects("Rock")) == 3 and results._marks is walked
    # Moved to a collection of the user's, renamed, its source renamed too.
    mine = bpy.data.collections.new("Mine")
    bpy.context.scene.collection.children.link(mine)
    mine.objects.link(copy)
    bpy.context.scene.collection.objects.unlink(copy)
    copy.name = "Favourite"
    source.name = "Stone"  # as the panel and the polls ask: by the object
    assert sorted(o.name for o in results.result_objects(*results.source_of(source))) == [
        "Favourite", "Rock · stage 1", "Rock · stage 2"]
    assert results.final_for(source) == bpy.data.objects["Rock · final"]
    # Its marker deleted (the README's way to keep one): no longer a result.
    del copy[results.SOURCE_KEY]
    assert [o.name for o in results.result_objects("Stone")] == ["Rock · stage 1",
                                                                 "Rock · stage 2"]
    source.name = "Pebble"  # and renamed once more, then the scene evaluated: by its name
    bpy.context.view_layer.update()
    assert len(results.result_objects("Pebble")) == 2
    activate(copy)
    assert results.final_for(copy) is None
