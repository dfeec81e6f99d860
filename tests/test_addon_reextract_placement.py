"""Re-extract keeps a final where it is in the world, also after the user applied its
transforms or set its origin, which move its mesh data and its matrix together.

Real bpy, a real fit with the tiny preset of conftest and the real Re-extract worker.
"""

from __future__ import annotations

import numpy as np
import pytest

from .addon_helpers import activate, cube

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.blender


def world_box(obj: bpy.types.Object) -> np.ndarray:
    """The world-space bounding box of ``obj``'s mesh, (2, 3)."""
    co = np.empty(len(obj.data.vertices) * 3)
    obj.data.vertices.foreach_get("co", co)
    matrix = np.array(obj.matrix_world)
    world = co.reshape(-1, 3) @ matrix[:3, :3].T + matrix[:3, 3]
    return np.stack([world.min(0), world.max(0)])


def select_only(obj: bpy.types.Object) -> None:
    for other in bpy.context.view_layer.objects:
        other.select_set(False)
    obj.select_set(True)
    activate(obj)


def test_reextract_keeps_the_final_in_place_after_apply_transforms_and_set_origin(
        addon, blank_scene, tiny_preset, tmp_path):
    source = cube("Orb", size=2.0)
    source.location, source.scale = (10.0, 0.0, 0.0), (3.0, 3.0, 3.0)
    bpy.context.view_layer.update()
    activate(source)
    assert bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), device="CPU",
                                             resolution=16,
                                             output_dir=str(tmp_path / "job")) == {"FINISHED"}
    final = addon.addon.results.final_object("Orb")
    placed = world_box(final)
    cell = 6.0 / 15  # a grid spacing in the world: the box spans about 6 units

    select_only(final)
    bpy.ops.object.transform_apply(location=True, rotation=True, scale=True)
    assert np.array(final.matrix_world) == pytest.approx(np.eye(4))
    assert bpy.ops.object.curriculum_sdf_reextract(resolution=16) == {"FINISHED"}
    # The same field at the same resolution: the same mesh, where it was.
    np.testing.assert_allclose(world_box(final), placed, atol=1e-4)

    bpy.ops.object.origin_set(type="ORIGIN_GEOMETRY", center="BOUNDS")
    assert final.location.x == pytest.approx(10.0, abs=0.5)
    assert bpy.ops.object.curriculum_sdf_reextract(resolution=20) == {"FINISHED"}
    np.testing.assert_allclose(world_box(final), placed, atol=cell)
    # Moved as an object (G), the new mesh goes with it: its data did not move.
    final.location.x += 5.0
    bpy.context.view_layer.update()
    assert bpy.ops.object.curriculum_sdf_reextract(resolution=16) == {"FINISHED"}
    np.testing.assert_allclose(world_box(final), placed + [5.0, 0.0, 0.0], atol=1e-4)
