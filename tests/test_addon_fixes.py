"""Fixes from a new-user trial of the Blender side: tiny objects, disabled collections,
name limits, output folders, presets, undo mid-refit, fits without a final surface.

Real bpy and the real worker, with the tiny presets of conftest; most checks need no fit.
"""

from __future__ import annotations

import pytest

from .test_trial_addon import UserErrorType, monkey

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender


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
