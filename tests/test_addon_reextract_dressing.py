"""Re-extract swaps a final's mesh and keeps what the user gave it (materials, custom
properties, flat shading); a record of the result's that the user damaged in Custom
Properties is refused in one line, and a failure while applying one job's result ends that
job only, never the others the same timer feeds; pressed back in the undo history, it is a
change like any other made there.

Real bpy, real fits with the tiny preset of conftest and the real Re-extract worker, driven
by ticking the add-on's timer.
"""

from __future__ import annotations

import pytest

from .addon_helpers import UserErrorType, activate, cube, progress, tick_until

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.blender


def fitted_final(addon, name: str, tiny_preset, folder) -> bpy.types.Object:
    source = cube(name, size=1.0)
    activate(source)
    assert bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), output_dir=str(folder),
                                             device="CPU", resolution=16) == {"FINISHED"}
    return addon.addon.results.final_object(name)


def test_reextract_keeps_materials_custom_properties_and_flat_shading(addon, blank_scene,
                                                                      tiny_preset, tmp_path):
    final = fitted_final(addon, "Dressed", tiny_preset, tmp_path / "job")
    red, blue = bpy.data.materials.new("Red"), bpy.data.materials.new("Blue")
    final.data.materials.append(red)
    final.data.materials.append(None)
    final.material_slots[1].link = "OBJECT"
    final.material_slots[1].material = blue
    final.data["note"] = "the artist's"
    final.data.shade_flat()
    activate(final)

    assert bpy.ops.object.curriculum_sdf_reextract(resolution=20) == {"FINISHED"}
    assert final["resolution"] == 20
    assert list(final.data.materials) == [red, None]
    assert [(s.link, s.material) for s in final.material_slots] == [("DATA", red),
                                                                     ("OBJECT", blue)]
    assert final.data["note"] == "the artist's"
    assert not any(p.use_smooth for p in final.data.polygons)
    final.data.shade_smooth()
    assert bpy.ops.object.curriculum_sdf_reextract(resolution=16) == {"FINISHED"}
    assert all(p.use_smooth for p in final.data.polygons)


def test_damaged_records_are_refused_or_cost_only_their_own_job(addon, blank_scene,
                                                                tiny_preset, tmp_path):
    jobs, operators, results = addon.addon.jobs, addon.addon.operators, addon.addon.results
    final = fitted_final(addon, "Edited", tiny_preset, tmp_path / "job")
    faces = len(final.data.polygons)
    activate(final)
    # Anchors edited: no record of where the mesh was, as if deleted; it still re-extracts.
    final[results.ANCHOR_KEY] = [1, 2, 3]
    assert bpy.ops.object.curriculum_sdf_reextract(resolution=20) == {"FINISHED"}
    # The placement record edited: refused before anything runs.
    final[results.MESH_MATRIX_KEY] = "abc"
    with pytest.raises(RuntimeError, match="Edited · final: its custom property "
                                           f"{results.MESH_MATRIX_KEY} .* is damaged"):
        bpy.ops.object.curriculum_sdf_reextract(resolution=16)
    del final[results.MESH_MATRIX_KEY]

    # Damaged while its worker runs, beside a fit of another object: the Re-extract fails in
    # one line when it ends, and the fit goes on to its end, fed by the same timer.
    faces = len(final.data.polygons)
    other = cube("Other", size=1.0)
    extract = jobs.start(operators.start_reextract(final, 16))
    final[results.MESH_MATRIX_KEY] = "abc"
    fit = jobs.start(operators.start_fit(bpy.context, other, preset=str(tiny_preset),
                                         output_dir=str(tmp_path / "other"), device="CPU",
                                         resolution=16))
    tick_until(addon, lambda: jobs.get(extract.key) is None and jobs.get(fit.key) is None)
    item = progress("Edited")
    assert item.status == "Failed" and not item.running
    assert item.error.startswith(f"Edited · final: its custom property {results.MESH_MATRIX_KEY}")
    assert len(final.data.polygons) == faces and final["resolution"] == 20
    assert progress("Other").status == "Finished" and results.final_object("Other")
    with pytest.raises(UserErrorType(addon), match="is damaged"):
        operators.start_reextract(final, 16)


def test_reextract_pressed_back_in_the_undo_history_applies_as_a_step_of_its_own(
        addon, blank_scene, tiny_preset, tmp_path):
    results = addon.addon.results
    final = fitted_final(addon, "Undone", tiny_preset, tmp_path / "job")
    other = cube("Other", size=1.0)
    bpy.ops.ed.undo_push(message="set-up")
    other.location.x = 5.0
    bpy.ops.ed.undo_push(message="move Other")
    bpy.ops.ed.undo()
    assert bpy.ops.ed.redo.poll() and bpy.data.objects["Other"].location.x == 0.0
    final = results.final_object("Undone")
    activate(final)

    # As any change made there: the redo steps end, and the new mesh is applied.
    assert bpy.ops.object.curriculum_sdf_reextract(resolution=20) == {"FINISHED"}
    final = results.final_object("Undone")
    assert final["resolution"] == 20 and progress("Undone").status == "Re-extracted at 20³"
    assert not bpy.ops.ed.redo.poll()
    bpy.ops.ed.undo()
    assert results.final_object("Undone")["resolution"] == 16
