"""The Blender side reading the object to fit: transforms, collections, instances."""

from __future__ import annotations

import re

import numpy as np
import pytest

from .addon_helpers import (
    UserErrorType,
    activate,
    capsule_metaball,
    cube,
    curve_with_depth,
    monkey,
    text_with_depth,
)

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
    # Beyond what single-precision matrices hold for the results (1e20 squared is infinite
    # in float32; 1e-20 cubed has no inverse): refused in one line, not a traceback or a
    # final placed at infinity.
    for scale in (1e20, 1e-20):
        huge = monkey(f"Scaled {scale:g}")
        huge.scale = (scale,) * 3
        bpy.context.view_layer.update()
        said = (f"Scaled {scale:g}'s scale ({scale:g}) is beyond what Blender's transforms "
                "hold (1e-12 to 1e+12); apply its scale (Object > Apply > Scale) to fit it")
        with pytest.raises(UserErrorType(addon), match=re.escape(said)):
            source.source_mesh(bpy.context, huge)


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


def bezier(name: str) -> bpy.types.Object:
    """An open 3D Bézier curve, active: a line until it gets a bevel depth."""
    data = bpy.data.curves.new(name, "CURVE")
    data.dimensions = "3D"
    spline = data.splines.new("BEZIER")
    spline.bezier_points.add(1)
    spline.bezier_points[1].co = (2.0, 0.0, 0.5)
    for point in spline.bezier_points:
        point.handle_left_type = point.handle_right_type = "AUTO"
    obj = bpy.data.objects.new(name, data)
    bpy.context.scene.collection.objects.link(obj)
    activate(obj)
    bpy.context.view_layer.update()
    return obj


def fit_poll_message() -> str:
    assert not bpy.ops.object.curriculum_sdf_fit.poll()
    with pytest.raises(RuntimeError) as refused:
        bpy.ops.object.curriculum_sdf_fit()
    return str(refused.value)


def test_fit_is_disabled_with_a_reason_where_no_surface_can_come(addon, blank_scene):
    activate(None)
    assert "Select a mesh, curve, surface, text or metaball to fit" in fit_poll_message()
    for name, data in (("Cam", bpy.data.cameras.new("Cam")), ("Nothing", None),
                       ("Lamp", bpy.data.lights.new("Lamp", "POINT"))):
        obj = bpy.data.objects.new(name, data)
        bpy.context.scene.collection.objects.link(obj)
        activate(obj)
        assert f"{name} is a" in fit_poll_message()
        assert "which has no surface" in fit_poll_message()
    # A result whose source is gone: selecting that source is no advice.
    gone = monkey("Gone · final")
    gone["curriculum_sdf_source"] = "Gone"
    activate(gone)
    message = fit_poll_message()
    assert "of fitting Gone, which is no longer in this file" in message
    assert "select Gone" not in message
    assert not bpy.data.collections  # the refusals made nothing


def test_a_collection_instance_is_refused_naming_its_collection(addon, blank_scene):
    collection = bpy.data.collections.new("Props")
    monkey("Prop", collection)
    instance = bpy.data.objects.new("CollInst", None)
    instance.instance_type, instance.instance_collection = "COLLECTION", collection
    bpy.context.scene.collection.objects.link(instance)
    activate(instance)
    message = fit_poll_message()
    assert ("CollInst instances collection 'Props'; fit one of its objects, or use Object > "
            "Apply > Make Instances Real first") in message
    assert "no surface" not in message
    instance.instance_type = "NONE"  # a plain empty again
    assert "CollInst is an empty, which has no surface" in fit_poll_message()


def test_curves_text_and_metaballs_fit_their_evaluated_mesh(addon, blank_scene, tiny_preset,
                                                             tmp_path):
    source, results = addon.addon.source, addon.addon.results
    curve = bezier("Line")
    assert bpy.ops.object.curriculum_sdf_fit.poll()  # it may get faces, so Fit says why not
    with pytest.raises(RuntimeError, match="Line is a curve without depth; give it an "
                                           "Extrude or Bevel Depth"):
        bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset))
    # Text as added, and a filled 2D curve, have faces but no depth: the same advice, not
    # the Solidify modifier a flat mesh is told of.
    flat_text = bpy.data.objects.new("Flat", bpy.data.curves.new("Flat", "FONT"))
    bpy.context.scene.collection.objects.link(flat_text)
    bpy.context.view_layer.update()
    with pytest.raises(UserErrorType(addon), match="Flat is a text without depth; give it"):
        source.source_mesh(bpy.context, flat_text)
    curve.data.bevel_depth = 0.3
    bpy.context.view_layer.update()
    assert len(source.source_mesh(bpy.context, curve).faces) > 100
    text = bpy.data.curves.new("Text", "FONT")
    text.body, text.extrude = "Hi", 0.1
    metaball = bpy.data.metaballs.new("Ball")
    metaball.elements.new().radius = 1.0  # MetaBall data has no shape keys
    for data in (text, metaball):
        obj = bpy.data.objects.new(data.name, data)
        bpy.context.scene.collection.objects.link(obj)
        bpy.context.view_layer.update()
        assert len(source.source_mesh(bpy.context, obj).faces) > 40
        assert source.evaluated_face_count(bpy.context, obj) > 0
    # A second metaball of the family: Blender meshes them all into the first.
    second = bpy.data.objects.new("Ball.001", bpy.data.metaballs.new("Ball.001"))
    second.data.elements.new().radius = 1.0
    bpy.context.scene.collection.objects.link(second)
    bpy.context.view_layer.update()
    with pytest.raises(UserErrorType(addon), match="Ball.001 makes no surface of its own: "
                                                   "Blender builds its family's into 'Ball'"):
        source.source_mesh(bpy.context, second)
    # Only a trailing number is the family's: Blender meshes "Egg.v2" and "Egg.v2.003" into
    # the first, and with no "Egg.v2", into the lowest number.
    family = [metaball_object(name) for name in ("Egg.v2.010", "Egg.v2.003", "Egg.v2.1x")]
    bpy.context.view_layer.update()
    assert [len(o.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh().polygons) > 0
            for o in family] == [False, True, True]
    with pytest.raises(UserErrorType(addon), match="Egg.v2.010 makes no surface of its own: "
                                                   "Blender builds its family's into "
                                                   "'Egg.v2.003'; fit that one"):
        source.source_mesh(bpy.context, family[0])
    # The family's own: no element to mesh, it is told so, not to fit itself.
    lonely = metaball_object("Lonely", radius=0.0)
    bpy.context.view_layer.update()
    with pytest.raises(UserErrorType(addon), match="Lonely makes no surface: its elements "
                                                   r"\(with those of its family, metaballs "
                                                   r"named Lonely.001 and so on\) enclose "
                                                   "nothing; add an element"):
        source.source_mesh(bpy.context, lonely)
    # The whole way, worker included; the curve itself is not touched.
    points = [tuple(p.co) for p in curve.data.splines[0].bezier_points]
    activate(curve)
    assert bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), device="CPU",
                                             output_dir=str(tmp_path / "job")) == {"FINISHED"}
    assert len(results.final_object("Line").data.polygons) > 0
    assert [tuple(p.co) for p in curve.data.splines[0].bezier_points] == points
    assert curve.type == "CURVE" and not results.is_result(curve)


def metaball_object(name: str, radius: float = 1.0) -> bpy.types.Object:
    """A metaball of one ball (none where ``radius`` is 0) at the origin."""
    data = bpy.data.metaballs.new(name)
    if radius:
        data.elements.new().radius = radius
    obj = bpy.data.objects.new(name, data)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def triangle_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    corners = vertices[faces]
    return float(np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0],
                                         corners[:, 2] - corners[:, 0]), axis=1).sum() / 2)


def mesh_triangles(mesh: bpy.types.Mesh) -> tuple[np.ndarray, np.ndarray]:
    mesh.calc_loop_triangles()
    co = np.empty(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", co)
    tris = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int64)
    mesh.loop_triangles.foreach_get("vertices", tris)
    return co.reshape(-1, 3), tris.reshape(-1, 3)


@pytest.mark.parametrize("make_data", [curve_with_depth, text_with_depth, capsule_metaball],
                         ids=["curve", "text", "metaball"])
def test_a_curve_text_or_metaball_is_fitted_once_as_convert_to_mesh_makes_it(
        addon, blank_scene, make_data):
    fit_input = addon.addon.source
    obj = bpy.data.objects.new("Shape", make_data("Shape"))
    bpy.context.scene.collection.objects.link(obj)
    obj.location, obj.rotation_euler = (1.0, -2.0, 0.5), (0.3, 0.0, 0.7)
    bpy.context.view_layer.update()
    # What Object > Convert > Mesh keeps of it.
    converted = bpy.data.meshes.new_from_object(
        obj.evaluated_get(bpy.context.evaluated_depsgraph_get()))
    vertices, triangles = mesh_triangles(converted)
    area = triangle_area(vertices, triangles)
    assert len(triangles) > 20
    # Hidden (H), Blender lists nothing of it as instances: its mesh comes from the object.
    for hidden in (False, True):
        obj.hide_set(hidden)
        bpy.context.view_layer.update()
        # Before, each face came twice: Blender also lists the evaluated mesh of a curve,
        # text or metaball as an instance of it.
        assert fit_input.evaluated_face_count(bpy.context, obj) == len(converted.polygons)
        mesh = fit_input.source_mesh(bpy.context, obj)
        assert len(mesh.faces) == len(triangles)
        assert triangle_area(mesh.vertices, mesh.faces) == pytest.approx(area, rel=1e-9)
        # No face twice: each triangle's corners, as positions, are those of no other.
        corners = np.sort(np.round(mesh.vertices[mesh.faces], 6).view("f8,f8,f8"), axis=1)
        assert len(np.unique(corners, axis=0)) == len(mesh.faces)
        copy = fit_input.evaluated_mesh(bpy.context, obj, "copy")  # the contact sheet's
        assert len(copy.polygons) == len(converted.polygons)
        assert len(copy.vertices) == len(converted.vertices)
        assert np.allclose(mesh_triangles(copy)[0], vertices, atol=0)  # in its own frame
        bpy.data.meshes.remove(copy)


def _instancer(name: str, build) -> bpy.types.GeometryNodeTree:
    """A geometry-nodes group whose output ``build(tree, group_input)`` makes."""
    tree = bpy.data.node_groups.new(name, "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    group_in, group_out = tree.nodes.new("NodeGroupInput"), tree.nodes.new("NodeGroupOutput")
    tree.links.new(build(tree, group_in.outputs[0]), group_out.inputs[0])
    return tree


def test_instances_of_particles_collections_and_curves_are_fitted_once(addon, blank_scene):
    fit_input = addon.addon.source
    faces = fit_input.evaluated_face_count
    # Particles shown as an object: the emitter's faces and each particle's copy.
    emitter, instanced = cube("Emitter"), cube("Instanced")
    instanced.location = (20.0, 0.0, 0.0)  # listed itself too, but as its own object
    settings = emitter.modifiers.new("particles", "PARTICLE_SYSTEM").particle_system.settings
    settings.count, settings.frame_start, settings.frame_end = 3, 1, 1
    settings.render_type, settings.instance_object = "OBJECT", instanced
    # A collection instanced by geometry nodes (Collection Info), joined to the object.
    props = bpy.data.collections.new("Props")
    monkey("Prop", props)

    def join_collection(tree, geometry):
        info = tree.nodes.new("GeometryNodeCollectionInfo")
        info.inputs["Collection"].default_value = props
        join = tree.nodes.new("GeometryNodeJoinGeometry")
        tree.links.new(geometry, join.inputs[0])
        tree.links.new(info.outputs[0], join.inputs[0])
        return join.outputs[0]

    collected = cube("Collected")
    collected.modifiers.new("props", "NODES").node_group = _instancer("props", join_collection)

    # A curve whose geometry nodes put it on a 3x3 grid: only instances, no mesh of its own.
    def on_grid(tree, geometry):
        grid = tree.nodes.new("GeometryNodeMeshGrid")
        on_points = tree.nodes.new("GeometryNodeInstanceOnPoints")
        tree.links.new(grid.outputs["Mesh"], on_points.inputs["Points"])
        tree.links.new(geometry, on_points.inputs["Instance"])
        return on_points.outputs["Instances"]

    tube = bpy.data.objects.new("Tube", curve_with_depth("Tube"))
    bpy.context.scene.collection.objects.link(tube)
    bpy.context.view_layer.update()
    tube_faces = faces(bpy.context, tube)
    tube.modifiers.new("grid", "NODES").node_group = _instancer("grid", on_grid)
    bpy.context.scene.frame_set(1)
    assert faces(bpy.context, emitter) == 6 + 3 * 6
    assert faces(bpy.context, collected) == 6 + len(props.objects["Prop"].data.polygons)
    # Before, reading the curve's own mesh, which it has none of, raised AttributeError.
    assert faces(bpy.context, tube) == 9 * tube_faces
    assert len(fit_input.source_mesh(bpy.context, tube).faces) >= 9 * tube_faces


def test_modifiers_hidden_in_edit_mode_refuse_the_fit_and_are_named(addon, blank_scene):
    source, operators = addon.addon.source, addon.addon.operators
    obj = monkey("Half")
    for vertex in obj.data.vertices:
        vertex.co.x += 1.5  # the Mirror's other half is a separate part
    mirror = obj.modifiers.new("Mirror", "MIRROR")
    subdivision = obj.modifiers.new("Subdivision", "SUBSURF")
    obj.modifiers.new("Off", "SOLIDIFY").show_viewport = False  # left out in both modes
    # Hidden in Edit Mode by default, with no button to show it, and no change of shape.
    assert not obj.modifiers.new("Collision", "COLLISION").show_in_editmode
    mirror.show_in_editmode = subdivision.show_in_editmode = False
    activate(obj)
    bpy.context.view_layer.update()
    faces = len(source.source_mesh(bpy.context, obj).faces)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        expected = ("Half is in Edit Mode, where its 'Mirror', 'Subdivision' modifiers are "
                    "hidden, so the fit would leave them out; leave Edit Mode, or show them "
                    "in Edit Mode")
        assert expected in fit_poll_message()
        with pytest.raises(UserErrorType(addon), match=expected):
            operators.check_fit(bpy.context, obj)
        subdivision.show_in_editmode = True
        assert "its 'Mirror' modifier is hidden, so the fit would leave it out" in (
            fit_poll_message())
        mirror.show_in_editmode = True
        assert bpy.ops.object.curriculum_sdf_fit.poll()
        assert len(source.source_mesh(bpy.context, obj).faces) == faces
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
    mirror.show_in_editmode = False
    assert bpy.ops.object.curriculum_sdf_fit.poll()  # Object Mode: nothing is hidden


def test_an_object_of_a_missing_library_is_refused_naming_the_file_and_how_to_relink(
        addon, blank_scene, tmp_path):
    # Link an object (and, to a local object, a mesh) from lib.blend, save, move lib.blend
    # away, reopen: Blender keeps placeholders, an empty and a mesh without faces.
    library, main = tmp_path / "lib.blend", tmp_path / "main.blend"
    libby = monkey("Libby")
    bpy.data.libraries.write(str(library), {libby, libby.data})
    bpy.data.meshes.remove(libby.data)  # the object goes with its mesh's last user
    assert bpy.ops.wm.save_as_mainfile(filepath=str(main)) == {"FINISHED"}
    try:
        with bpy.data.libraries.load(str(library), link=True, relative=True) as (_, linked):
            linked.objects, linked.meshes = ["Libby"], ["Libby"]
        bpy.context.scene.collection.objects.link(linked.objects[0])
        local = bpy.data.objects.new("Local", linked.meshes[0])
        bpy.context.scene.collection.objects.link(local)
        assert bpy.ops.wm.save_as_mainfile(filepath=str(main)) == {"FINISHED"}
        library.rename(tmp_path / "moved.blend")
        assert bpy.ops.wm.open_mainfile(filepath=str(main)) == {"FINISHED"}
        relink = ("is linked from a missing library: relink lib.blend in the Outliner's "
                  f"Blender File view (right-click it > Relocate); it was at {library}")
        libby, local = bpy.data.objects["Libby"], bpy.data.objects["Local"]
        assert libby.type == "EMPTY"  # what it was refused as before: an empty
        for obj, what in ((libby, "Libby"), (local, "Local's data 'Libby'")):
            activate(obj)
            # A script's poll error cuts the line at 200 characters: the advice comes first.
            assert f"poll() {what} {relink}"[:200] in fit_poll_message()
            with pytest.raises(UserErrorType(addon)) as refused:
                addon.addon.operators.check_fit(bpy.context, obj)
            assert str(refused.value) == f"{what} {relink}"
    finally:
        bpy.ops.wm.read_homefile(use_empty=True)  # unsaved again, for the other tests


def test_a_hidden_object_whose_shape_has_instances_is_refused_and_fitted_once_shown(
        addon, blank_scene):
    # Blender lists nothing of an object hidden in the viewport (H) as instances: fitted,
    # only its own mesh would be (or nothing, for a shape made of instances alone).
    fit_input = addon.addon.source

    def on_grid(tree, geometry, keep_own=False):
        grid = tree.nodes.new("GeometryNodeMeshGrid")
        on_points = tree.nodes.new("GeometryNodeInstanceOnPoints")
        tree.links.new(grid.outputs["Mesh"], on_points.inputs["Points"])
        tree.links.new(geometry, on_points.inputs["Instance"])
        if not keep_own:
            return on_points.outputs["Instances"]
        join = tree.nodes.new("GeometryNodeJoinGeometry")
        tree.links.new(geometry, join.inputs[0])
        tree.links.new(on_points.outputs["Instances"], join.inputs[0])
        return join.outputs[0]

    only = monkey("Only")
    only.modifiers.new("grid", "NODES").node_group = _instancer("grid", on_grid)
    mixed = monkey("Mixed")
    mixed.modifiers.new("grid", "NODES").node_group = _instancer(
        "grid and own", lambda tree, geometry: on_grid(tree, geometry, keep_own=True))
    emitter, instanced = cube("Emitter"), cube("Particle")
    settings = emitter.modifiers.new("particles", "PARTICLE_SYSTEM").particle_system.settings
    settings.count, settings.frame_start, settings.frame_end = 3, 1, 1
    settings.render_type, settings.instance_object = "OBJECT", instanced
    parent, child = cube("Parent"), monkey("Child")
    child.parent, parent.instance_type = parent, "VERTS"
    plain = monkey("Plain")
    bpy.context.scene.frame_set(1)
    shown = {obj.name: fit_input.evaluated_face_count(bpy.context, obj)
             for obj in (only, mixed, emitter, parent)}
    one = len(plain.data.polygons)
    assert shown == {"Only": 9 * one, "Mixed": 10 * one, "Emitter": 6 + 3 * 6,
                     "Parent": 6 + 8 * one}
    for obj in (only, mixed, emitter, parent, plain):
        obj.hide_set(True)
    bpy.context.view_layer.update()
    for obj, makers in ((only, "geometry nodes"), (mixed, "geometry nodes"),
                        (emitter, "particles"), (parent, "instancing")):
        activate(obj)
        expected = (f"{obj.name} is hidden, so the instances made by its {makers} are not "
                    "evaluated and the fit would leave them out; unhide it (Alt+H, or its "
                    "eye icon in the Outliner) to fit them")
        with pytest.raises(UserErrorType(addon)) as refused:
            fit_input.source_mesh(bpy.context, obj)
        assert str(refused.value) == expected
        with pytest.raises(RuntimeError, match=r"is hidden, so the instances made by"):
            bpy.ops.object.curriculum_sdf_fit()
    # Without instances, hidden is no matter: its own mesh is all of it.
    activate(plain)
    assert bpy.ops.object.curriculum_sdf_fit.poll()
    assert len(fit_input.source_mesh(bpy.context, plain).faces) >= one
    assert fit_input.evaluated_face_count(bpy.context, plain) == one
    for obj in (only, mixed, emitter, parent):
        obj.hide_set(False)
    bpy.context.view_layer.update()
    assert {obj.name: len(fit_input.source_mesh(bpy.context, obj).faces) > 0
            for obj in (only, mixed, emitter, parent)} == dict.fromkeys(shown, True)
    assert {obj.name: fit_input.evaluated_face_count(bpy.context, obj)
            for obj in (only, mixed, emitter, parent)} == shown
    assert not bpy.data.collections  # the refusals made nothing
