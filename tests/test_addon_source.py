"""The Blender side reading the object to fit: transforms, collections, instances."""

from __future__ import annotations

import numpy as np
import pytest

from .addon_helpers import UserErrorType, monkey

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender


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
    # The object's own flag: the instances test below.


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
