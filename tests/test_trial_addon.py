"""What a new-user trial of the add-on found: refits, presets by name, odd sources, keys.

Real bpy and the real worker, with the tiny presets of conftest; most checks need no fit.
"""

from __future__ import annotations

from pathlib import Path

import bmesh
import numpy as np
import pytest

from .conftest import tiny_schedule_toml
from .test_addon import draw_panel, progress, tick_until

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender


def monkey(name: str, collection=None) -> bpy.types.Object:
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_monkey(bm)
    bm.to_mesh(mesh)
    bm.free()
    obj = bpy.data.objects.new(name, mesh)
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


def activate(obj) -> None:
    bpy.context.view_layer.objects.active = obj


def fake_final(source_name: str, model: Path) -> bpy.types.Object:
    """A result object as a fit leaves it, without fitting."""
    obj = monkey(f"{source_name} · final")
    obj["curriculum_sdf_source"], obj["curriculum_sdf_stage"] = source_name, 2
    obj["curriculum_sdf_final"], obj["curriculum_sdf_model"] = True, str(model)
    return obj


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


def test_preset_is_kept_by_name_and_a_missing_one_is_named(addon, suzanne):
    settings = bpy.context.scene.curriculum_sdf
    for name in ("alpha", "beta", "gamma"):
        assert bpy.ops.scene.curriculum_sdf_preset_save(name=name) == {"FINISHED"}
    settings.preset = "beta"
    settings.preset = "alpha"
    assert bpy.ops.scene.curriculum_sdf_preset_delete() == {"FINISHED"}
    settings.preset = "beta"
    assert bpy.ops.scene.curriculum_sdf_preset_delete.poll()
    assert settings.preset_menu == "beta"  # the menu follows the name, not a position
    settings.preset_menu = "gamma"
    assert settings.preset == "gamma"

    settings.preset = "beta"
    (addon.addon.presets.user_dir() / "beta.toml").unlink()  # gone from disk
    assert settings.preset == "beta"
    with pytest.raises(RuntimeError, match="preset 'beta' not found"):
        bpy.ops.object.curriculum_sdf_fit()
    assert settings.preset_menu == addon.addon.presets.MISSING
    assert "preset 'beta' not found" in draw_panel(addon)

    # A typed ".toml" is not part of the name: the preset saved loads, and saves again.
    settings.preset = "preview"
    assert bpy.ops.scene.curriculum_sdf_preset_save(name="x.toml") == {"FINISHED"}
    assert settings.preset == "x"
    assert (addon.addon.presets.user_dir() / "x.toml").is_file()
    assert not (addon.addon.presets.user_dir() / "x.toml.toml").exists()
    assert bpy.ops.scene.curriculum_sdf_preset_save(name="y") == {"FINISHED"}
    for name in ("gamma", "x", "y"):
        addon.addon.presets.delete(name)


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


def UserErrorType(addon):
    return addon.core.errors.UserError


def test_instances_are_fitted_and_a_viewport_disabled_modifier_is_refused(addon, blank_scene):
    fit_input = addon.addon.source
    source = monkey("GNInstances")
    tree = bpy.data.node_groups.new("instances", "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    group_in, group_out = tree.nodes.new("NodeGroupInput"), tree.nodes.new("NodeGroupOutput")
    grid = tree.nodes.new("GeometryNodeMeshGrid")  # 3x3 points by default
    on_points = tree.nodes.new("GeometryNodeInstanceOnPoints")
    tree.links.new(grid.outputs["Mesh"], on_points.inputs["Points"])
    tree.links.new(group_in.outputs[0], on_points.inputs["Instance"])
    tree.links.new(on_points.outputs["Instances"], group_out.inputs[0])
    source.modifiers.new("instances", "NODES").node_group = tree
    source.location = (5.0, 0.0, 0.0)
    bpy.context.view_layer.update()
    one = len(source.data.polygons)
    mesh = fit_input.source_mesh(bpy.context, source)
    assert fit_input.evaluated_face_count(bpy.context, source) == 9 * one
    assert len(mesh.faces) >= 9 * one  # triangulated
    # Local frame: instances around the object's origin, not at its world location.
    assert np.abs(mesh.vertices[:, 0]).max() < 4.0

    disabled = monkey("DisabledVP")
    disabled.modifiers.new("sub", "SUBSURF").levels = 1
    disabled.hide_viewport = True
    bpy.context.view_layer.update()
    with pytest.raises(UserErrorType(addon), match="DisabledVP is disabled in viewports"):
        fit_input.source_mesh(bpy.context, disabled)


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


def test_a_long_named_sources_second_final_keeps_its_suffix(addon, blank_scene):
    name = addon.addon.results.stage_object_name("é" * 200, None)  # cut to fit
    first, second = (bpy.data.objects.new(name, None) for _ in range(2))
    assert first.name == name
    assert second.name == f"{name}.001"  # Blender's de-duplication cut nothing
