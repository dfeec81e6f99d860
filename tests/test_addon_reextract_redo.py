"""A Re-extract that ends while the user is back in the undo history keeps their redo steps:
its mesh is not applied then (a step would delete them), and the panel names the file that
holds it; Re-extract again applies it as one undo step.

Real bpy, a real fit with the tiny preset of conftest and the real Re-extract worker, driven
by ticking the add-on's timer.
"""

from __future__ import annotations

import pytest

from .addon_helpers import activate, cube, progress, tick_until

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.blender


def test_a_reextract_that_ends_after_an_undo_keeps_the_redo_steps(addon, blank_scene,
                                                                   tiny_preset, tmp_path):
    jobs, operators, results = addon.addon.jobs, addon.addon.operators, addon.addon.results
    box, other = cube("Box", size=1.0), cube("Other", size=1.0)
    activate(box)
    out = tmp_path / "job"
    assert bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), output_dir=str(out),
                                             device="CPU") == {"FINISHED"}
    final = results.final_object("Box")
    resolution, faces = final["resolution"], len(final.data.polygons)
    assert resolution != 16
    bpy.ops.ed.undo_push(message="set-up")  # no redo steps of an earlier test

    job = jobs.start(operators.start_reextract(final, 16))
    other.location.x = 5.0
    bpy.ops.ed.undo_push(message="move Other")
    bpy.ops.ed.undo()
    assert bpy.ops.ed.redo.poll()
    tick_until(addon, lambda: jobs.get(job.key) is None)

    # Before, the mesh was swapped as a step on top of "set-up": "move Other" was gone.
    assert bpy.ops.ed.redo.poll()
    item = progress("Box")
    assert item.status == "Not applied"
    assert "so that your redo steps stay" in item.error
    assert str(out / "final_16.ply") in item.error
    final = results.final_object("Box")
    assert final["resolution"] == resolution and len(final.data.polygons) == faces

    bpy.ops.ed.redo()
    assert bpy.data.objects["Other"].location.x == 5.0
    final = results.final_object("Box")
    assert final["resolution"] == resolution
    # At the latest step, Re-extract again applies it, one step that Ctrl+Z takes alone.
    activate(final)
    assert bpy.ops.object.curriculum_sdf_reextract(resolution=16) == {"FINISHED"}
    assert final["resolution"] == 16 and progress("Box").status == "Re-extracted at 16³"
    assert not bpy.ops.ed.redo.poll()
    bpy.ops.ed.undo()
    assert results.final_object("Box")["resolution"] == resolution
    assert bpy.data.objects["Other"].location.x == 5.0
