"""The object being fitted, read from Blender: its evaluated mesh (modifiers, shape keys and
geometry-node instances applied, in its local frame), checked before any worker starts.

Only read: nothing here changes the source object or its mesh.
"""

from __future__ import annotations

import re
from collections.abc import Iterator

import bmesh
import bpy
import numpy as np
from mathutils import Matrix

from ..core.errors import UserError
from ..core.mesh import Mesh, check_mesh, is_flat
from .results import find_source, in_edit_mode, is_result, source_of


def type_phrase(obj: bpy.types.Object) -> str:
    """The object's type as Blender names it, with its article: "a camera", "an empty"."""
    name = obj.bl_rna.properties["type"].enum_items[obj.type].name.lower()
    return f"{'an' if name[0] in 'aeiou' else 'a'} {name}"


# The object types whose evaluated geometry can have faces: a mesh, and those Blender turns
# into one (a curve with depth, a surface, text, a metaball). Volumes, point clouds and the
# new curves can too, through geometry nodes, but their own data has none: not offered.
FITTABLE_TYPES = ("MESH", "CURVE", "SURFACE", "FONT", "META")
_FITTABLE = "a mesh, curve, surface, text or metaball"


def refusal(obj: bpy.types.Object | None) -> str:
    """Why ``obj`` cannot be fitted, as far as it shows without reading its geometry (one
    line), or "": for the Fit button's poll, which runs on every redraw, and its execute.
    """
    if obj is None:
        return f"Select {_FITTABLE} to fit"
    missing = missing_library(obj)
    if missing:
        return missing
    if obj.type not in FITTABLE_TYPES:
        instanced = obj.instance_collection if obj.instance_type == "COLLECTION" else None
        if instanced is not None:
            # It shows a surface, but only its collection's objects have one.
            return (f"{obj.name} instances collection '{instanced.name}'; fit one of its "
                    "objects, or use Object > Apply > Make Instances Real first")
        return f"{obj.name} is {type_phrase(obj)}, which has no surface; select {_FITTABLE}"
    if is_result(obj):
        name, library = source_of(obj)
        if find_source(name, library) is None:
            return (f"{obj.name} is a result of fitting {name}, which is no longer in this "
                    "file (deleted or renamed)")
        return f"{obj.name} is a result of fitting {name}; select {name} to fit it again"
    disabled = not_evaluated(obj, bpy.context.view_layer)
    if disabled:
        return disabled
    editing = in_edit_mode(*source_of(obj))
    if editing is not None:
        # A refit replaces it, and Blender cannot free an object's edit data from here.
        return f"{editing.name} is in Edit Mode; leave Edit Mode first, a refit replaces it"
    hidden = hidden_in_edit_mode(obj)
    if hidden:
        names = ", ".join(f"'{m.name}'" for m in hidden)
        these = "them" if len(hidden) > 1 else "it"
        return (f"{obj.name} is in Edit Mode, where its {names} "
                f"{'modifiers are' if len(hidden) > 1 else 'modifier is'} hidden, so the fit "
                f"would leave {these} out; leave Edit Mode, or show {these} in Edit Mode "
                "(the modifier's Edit Mode button, where it has one)")
    return ""


def missing_library(obj: bpy.types.Object) -> str:
    """Why ``obj`` cannot be fitted if it, or its data, is linked from a library file that
    is gone (moved or renamed), or "".

    Blender keeps such an object as a placeholder: an empty, or a mesh without faces, which
    the user did not make and cannot fix where it is but by relinking the library.
    """
    for block in (obj, obj.data):
        if block is None or not block.is_missing or block.library is None:
            continue
        library = block.library
        # Relative to the file that links it: the .blend, or a library linking another.
        path = bpy.path.abspath(library.filepath, library=library.parent)
        what = obj.name if block == obj else f"{obj.name}'s data '{block.name}'"
        # The file last: a long path must not push the advice past what a tooltip, or a
        # script's poll error (200 characters), shows.
        return (f"{what} is linked from a missing library: relink {library.name} in the "
                f"Outliner's Blender File view (right-click it > Relocate); it was at {path}")
    return ""


def hidden_in_edit_mode(obj: bpy.types.Object) -> list[bpy.types.Modifier]:
    """The modifiers that the viewport shows in Object Mode but leaves out while ``obj`` is
    in Edit Mode: its evaluated mesh lacks them there.

    Refused, not fitted without them: the object's shape is its Object Mode one (a Mirror's
    other half; a Boolean, hidden in Edit Mode by default), and evaluating that from here
    would mean changing the user's mode or modifiers.
    """
    if obj.mode != "EDIT":
        return []
    return [m for m in obj.modifiers if m.show_viewport and not m.show_in_editmode
            and m.type not in _SHAPELESS_MODIFIERS]


# Hidden in Edit Mode by default, and without an Edit Mode button, but they only read the
# mesh (for physics and particles): the shape is the same without them.
_SHAPELESS_MODIFIERS = frozenset({"COLLISION", "SURFACE", "PARTICLE_SYSTEM"})


# The smallest singular value of a transform, relative to its largest, that is still
# invertible in Blender's single-precision matrices.
SINGULAR_RATIO = 1e-6
# The scales Blender's single-precision matrices hold: setting a result's matrix squares its
# scale (1e20 became infinite), and inverting the source's cubes it (1e-20 had none).
SCALE_RANGE = (1e-12, 1e12)


def check_transform(source: bpy.types.Object) -> None:
    """Refuse a world matrix that cannot be inverted (instances are placed through its
    inverse): one that is singular or not finite, or scales beyond SCALE_RANGE. Small scales
    are fine: relative to its largest, not absolute, so a 1e-4 object (nested 0.01 FBX
    scales) fits like a 1 m one.
    """
    m = np.array(source.matrix_world, dtype=np.float64)
    if not np.isfinite(m).all():
        raise UserError(f"{source.name}: its transform holds infinite or NaN values")
    singular = np.linalg.svd(m[:3, :3], compute_uv=False)
    if singular[0] == 0.0 or singular[-1] < SINGULAR_RATIO * singular[0]:
        raise UserError(f"{source.name} has zero scale, or almost (below "
                        f"{SINGULAR_RATIO:g} of its largest), on at least one axis; "
                        "give it a scale on every axis")
    low, high = SCALE_RANGE
    if not low <= singular[-1] <= singular[0] <= high:
        scale = singular[0] if singular[0] > high else singular[-1]
        raise UserError(f"{source.name}'s scale ({scale:.3g}) is beyond what Blender's "
                        f"transforms hold ({low:g} to {high:g}); apply its scale (Object > "
                        "Apply > Scale) to fit it")


def source_mesh(context: bpy.types.Context, source: bpy.types.Object) -> Mesh:
    """The evaluated mesh (modifiers applied, triangulated, local space), checked.

    Raises UserError, in one line, for anything that cannot be fitted; the source object
    and its mesh are only read.
    """
    problem = refusal(source)
    if problem:
        raise UserError(problem)
    check_transform(source)
    # Empty to begin with: an unbevelled curve has no part at all.
    vertices, faces, offset = [np.empty((0, 3))], [np.empty((0, 3), dtype=np.int64)], 0
    for mesh, matrix in _evaluated_parts(context, source):
        mesh.calc_loop_triangles()
        co = np.empty(len(mesh.vertices) * 3, dtype=np.float64)
        mesh.vertices.foreach_get("co", co)
        tris = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int64)
        mesh.loop_triangles.foreach_get("vertices", tris)
        co = co.reshape(-1, 3)
        if matrix is not None:
            m = np.array(matrix)
            co = co @ m[:3, :3].T + m[:3, 3]
        vertices.append(co)
        faces.append(tris.reshape(-1, 3) + offset)
        offset += len(co)
    vertices, faces = np.concatenate(vertices), np.concatenate(faces)
    # check_mesh would speak of points, loose edges or a Solidify modifier, which are not
    # what the user of a curve or a metaball can change.
    if source.type in ("CURVE", "FONT") and (
            not len(faces) or is_flat(vertices[np.unique(faces)])):
        raise UserError(f"{source.name} is {type_phrase(source)} without depth; give it an "
                        "Extrude or Bevel Depth (Object Data Properties > Geometry) to fit it")
    if source.type == "META" and not len(faces):
        raise UserError(_surfaceless_metaball(context, source))
    return check_mesh(vertices, faces, source.name)


def _surfaceless_metaball(context: bpy.types.Context, source: bpy.types.Object) -> str:
    """Why the metaball ``source`` has no faces to fit.

    Blender meshes a family of metaballs (their names the same up to a trailing ".N")
    into the one of them with the lowest number, no number lowest of all: the others have
    none of their own.
    """
    family = _family_of(source.name)[0]
    members = [o for o in context.scene.objects  # in every view layer, as Blender finds them
               if o.type == "META" and _family_of(o.name)[0] == family]
    basis = min(members, key=lambda o: _family_of(o.name)[1], default=source)
    if basis != source:
        return (f"{source.name} makes no surface of its own: Blender builds its family's into "
                f"'{basis.name}'; fit that one")
    return (f"{source.name} makes no surface: its elements (with those of its family, "
            f"metaballs named {family}.001 and so on) enclose nothing; add an element, or "
            "give them a larger Radius or Stiffness")


def _family_of(name: str) -> tuple[str, int]:
    """A metaball's family and its number in it (-1 for none): "Blob.v2.003" is ("Blob.v2",
    3)."""
    match = re.fullmatch(r"(.*)\.(\d+)", name)
    return (match[1], int(match[2])) if match else (name, -1)


def _evaluated_parts(context: bpy.types.Context, source: bpy.types.Object
                     ) -> Iterator[tuple[bpy.types.Mesh, Matrix | None]]:
    """The meshes a fit of ``source`` is made of, each once, with its matrix relative to the
    source (None: the source's own frame): its evaluated mesh, and the instances that its
    geometry nodes, particles or instancing make.

    Instances are not part of the object's own mesh: without them a field of instanced
    geometry would look empty. A generator, each mesh valid only until the next is asked
    for: an instance's object is only valid while the depsgraph iteration stands on it.
    """
    # Also here, not only in refusal(): the contact sheet reads a source it did not check.
    problem = not_evaluated(source, context.view_layer)
    if problem:
        raise UserError(problem)
    depsgraph = context.evaluated_depsgraph_get()
    evaluated = source.evaluated_get(depsgraph)
    # Blender lists the evaluated mesh of a curve, surface, text or metaball as an instance
    # of the object, as it lists the instances: taken from there, not from the object too.
    # An object hidden in the viewport (H) is not listed at all, nor is anything of it:
    # its mesh is then the object's own, and one that makes instances is refused (fitted
    # without them, its shape would silently be another).
    holds_its_mesh, listed = source.type == "MESH", False
    if holds_its_mesh:
        yield from _mesh_of(evaluated, None)
    inverse = source.matrix_world.inverted()
    for instance in depsgraph.object_instances:
        if not instance.is_instance:
            listed = listed or instance.object.original == source
        elif (instance.parent is not None and instance.parent.original == source
              and instance.object.type == "MESH"):
            # At the source's own matrix (its evaluated mesh, say) it is in its frame as it
            # is: through the inverse its vertices would move by float32 rounding.
            same = instance.matrix_world == evaluated.matrix_world
            yield from _mesh_of(instance.object,
                                None if same else inverse @ instance.matrix_world)
    if not listed and _makes_instances(evaluated):
        makers = " and ".join(_instance_makers(source)) or "modifiers"
        raise UserError(f"{source.name} is hidden, so the instances made by its {makers} "
                        "are not evaluated and the fit would leave them out; unhide it "
                        "(Alt+H, or its eye icon in the Outliner) to fit them")
    if not (holds_its_mesh or listed):
        yield from _mesh_of(evaluated, None)


def _makes_instances(evaluated: bpy.types.Object) -> bool:
    """Whether the evaluated object's geometry holds instances (of geometry nodes, particles
    or instancing), also where the depsgraph lists none of them (a hidden object)."""
    geometry = getattr(evaluated, "evaluated_geometry", None)
    if geometry is None:  # Blender 4.2 has no GeometrySet in Python: what could make them
        return bool(_instance_makers(evaluated))
    return bool(geometry().instance_references())


def _instance_makers(obj: bpy.types.Object) -> list[str]:
    """What of ``obj`` can make instances, as the user set it up: "geometry nodes", say."""
    shown = {m.type for m in obj.modifiers if m.show_viewport}
    return [what for what, present in (("geometry nodes", "NODES" in shown),
                                       ("particles", "PARTICLE_SYSTEM" in shown),
                                       ("instancing", obj.instance_type != "NONE"))
            if present]


def _mesh_of(obj: bpy.types.Object, matrix: Matrix | None
             ) -> Iterator[tuple[bpy.types.Mesh, Matrix | None]]:
    """``obj``'s evaluated mesh with ``matrix``, freed once the caller asks for more; nothing
    for an object without one (a curve whose geometry nodes leave only instances)."""
    mesh = obj.to_mesh()
    try:
        if mesh is not None:
            yield mesh, matrix
    finally:
        obj.to_mesh_clear()


def not_evaluated(obj: bpy.types.Object, view_layer: bpy.types.ViewLayer) -> str:
    """Why Blender does not evaluate ``obj`` in ``view_layer``, in one line, or "".

    Disabled in viewports (its monitor icon, or that of every collection it is in, or their
    exclusion from the view layer), an object is left out of the depsgraph: nothing of it is
    evaluated, neither its shape (modifiers, shape keys, a curve's mesh) nor its placement
    (its world matrix is the identity in a file just opened, so its results would go to the
    origin). Read from these switches, as Blender's depsgraph does: ``is_evaluated`` does
    not tell, since an object that a custom property points at (a result's source) has an
    evaluated copy whose geometry and matrix were never evaluated. A hidden object (H) is
    evaluated, only not drawn.
    """
    why = "so Blender does not evaluate its placement or shape"
    if obj.hide_viewport:
        return (f"{obj.name} is disabled in viewports, {why}; enable it (its monitor icon in "
                "the Outliner, or Object Properties > Visibility) to fit it")
    root = view_layer.layer_collection
    if _links(root.collection, obj):  # the scene's own collection, never disabled
        return ""
    holders = obj.users_collection
    blocked = None  # where one path to it is disabled: all of them must be for Blender
    for layer, block in _layer_paths(root):
        if layer.collection in holders:
            if block is None:
                return ""
            blocked = blocked or block
    if blocked is None:
        return (f"{obj.name} is not in view layer '{view_layer.name}' of scene "
                f"'{view_layer.id_data.name}', {why}; link it to a collection of this scene "
                "to fit it")
    name = blocked.collection.name
    if blocked.exclude:
        return (f"{obj.name} is in collection '{name}', excluded from view layer "
                f"'{view_layer.name}', {why}; tick its checkbox in the Outliner to fit it")
    # A collection's icon is another switch in another place (the Outliner shows it only
    # once its filter enables it): the message names the one that is off. Short enough for
    # a script's poll error (cut at about 200 characters) to keep the advice.
    return (f"{obj.name} is in collection '{name}', disabled in viewports, {why}; enable its "
            "monitor icon (Outliner > Filter > Restriction Toggles) to fit it")


def _links(collection: bpy.types.Collection, obj: bpy.types.Object) -> bool:
    """Whether ``obj`` is directly in ``collection``: looked up by name, and only where
    that finds another object (a linked one of the same name) by going through them all."""
    found = collection.objects.get(obj.name)
    return found is not None and (found == obj or any(o == obj for o in collection.objects))


def _layer_paths(layer: bpy.types.LayerCollection,
                 block: bpy.types.LayerCollection | None = None
                 ) -> Iterator[tuple[bpy.types.LayerCollection, bpy.types.LayerCollection | None]]:
    """Every layer collection under ``layer`` (one per path: a collection in two parents
    has two), with the first on its path that is excluded or disabled in viewports."""
    for child in layer.children:
        here = block
        if here is None and (child.exclude or child.collection.hide_viewport):
            here = child
        yield child, here
        yield from _layer_paths(child, here)


def evaluated_mesh(context: bpy.types.Context, source: bpy.types.Object, name: str
                   ) -> bpy.types.Mesh:
    """A new mesh of what a fit of ``source`` uses (modifiers applied, instances in place,
    the source's local frame): for a copy that must look like it without its modifiers,
    whose operands (a Boolean's cutter) stay where the original is."""
    bm = bmesh.new()
    try:
        for part, matrix in _evaluated_parts(context, source):
            start = len(bm.verts)
            bm.from_mesh(part)  # appends to what bm holds
            if matrix is not None:
                bm.verts.ensure_lookup_table()
                bmesh.ops.transform(bm, matrix=matrix, verts=bm.verts[start:])
        mesh = bpy.data.meshes.new(name)
        bm.to_mesh(mesh)
    finally:
        bm.free()
    return mesh


def evaluated_face_count(context: bpy.types.Context, source: bpy.types.Object) -> int:
    """Faces of the mesh a fit uses (modifiers applied, instances too), not of the base mesh."""
    # A curve's faces exist only in its evaluated mesh.
    return sum(len(mesh.polygons) for mesh, _ in _evaluated_parts(context, source))
