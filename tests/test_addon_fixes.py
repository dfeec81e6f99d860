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
    results = addon.addon.results
    tiny = monkey("Tiny")
    tiny.scale = (1e-4, 1e-4, 1e-4)  # nested 0.01 x 0.01 scales of an FBX import
    bpy.context.view_layer.update()
    assert len(results.source_mesh(bpy.context, tiny).faces) > 0
    flat = monkey("Flat")
    flat.scale = (1.0, 1.0, 0.0)
    bpy.context.view_layer.update()
    with pytest.raises(UserErrorType(addon), match="Flat has zero scale"):
        results.source_mesh(bpy.context, flat)
    broken = monkey("Broken")
    broken.scale = (1.0, float("nan"), 1.0)
    bpy.context.view_layer.update()
    with pytest.raises(UserErrorType(addon), match="Broken: its transform holds"):
        results.source_mesh(bpy.context, broken)


def test_a_collection_disabled_in_viewports_is_named_as_the_collection(addon, blank_scene):
    results = addon.addon.results
    collection = bpy.data.collections.new("MonitorCol")
    bpy.context.scene.collection.children.link(collection)
    inside = monkey("Inside", collection)
    inside.modifiers.new("sub", "SUBSURF").levels = 1
    collection.hide_viewport = True
    bpy.context.view_layer.update()
    with pytest.raises(UserErrorType(addon)) as refused:
        results.source_mesh(bpy.context, inside)
    message = str(refused.value)
    assert "collection 'MonitorCol'" in message and "Restriction Toggles" in message
    assert not message.startswith("MonitorCol")

    own = monkey("OwnFlag")
    own.modifiers.new("sub", "SUBSURF").levels = 1
    own.hide_viewport = True
    bpy.context.view_layer.update()
    with pytest.raises(UserErrorType(addon), match="OwnFlag is disabled in viewports"):
        results.source_mesh(bpy.context, own)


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
