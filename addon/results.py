"""A fit's results in Blender: worker events become stage objects, marked as the source's.

No bpy references are kept between events: the user may delete things while a fit runs,
and a stale reference crashes Blender where a lookup just misses. The source is found by
its ``session_uid`` (stable across renames and undo, unlike its name, which a linked
object may even share with a local one); result objects and their collection by the
markers they carry, never by re-deriving a name Blender may have truncated.

A marker is a pointer to the source object, which follows it through renames, undo, saving
and reopening, plus the source's name and library as last seen. Lookups take a source as
(name, library), which names one object; a result belongs to the one its pointer leads to.
A result whose pointer is None (its source deleted: Blender sets it so) belongs to no object:
its siblings find it by the deleted source's (name, library) of ``deleted_ref``, which no
object has, so one that later takes the name does not take over its results. Only a result
without the pointer at all (from an add-on version before it) belongs to the object its
recorded name names.

Lookups by source run on every redraw (the panel, the polls), so they do not walk every
object: a walk finds where the marked data are (_Marks), and the lookups reuse it until
something may have changed them.

A result object's own transform is location, rotation and scale; what else the source's
world matrix holds (shear) is baked into its mesh: see place.
"""

from __future__ import annotations

import enum
import hashlib
import json
import os
import re
import uuid
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import suppress
from itertools import chain
from pathlib import Path
from typing import Any

import bpy
import numpy as np
from mathutils import Matrix

from ..core.errors import UserError, no_surface
from ..core.fileutil import LOCK_NAME, file_stamp, hold_folder, remove_if_empty
from ..core.ply import read_ply
from . import properties

# Custom property keys on result objects (the contract's names); of them, what measures the
# object's own mesh, which a re-extracted mesh has not been measured by.
METRIC_KEYS = ("chamfer_x1e3",)
STAGE_KEYS = ("layers", "epsilon", "lambda", "steps", "loss", *METRIC_KEYS)
SOURCE_KEY = "curriculum_sdf_source"  # also on the result collection
# Only where the source is linked: the library's file path, so a local object with the
# same name keeps results of its own.
SOURCE_LIBRARY_KEY = "curriculum_sdf_source_library"
# The source object itself (an ID property), also on the collection. Each one is a user of
# the source: see _held_only_by_pointers.
SOURCE_OBJECT_KEY = "curriculum_sdf_source_object"
STAGE_KEY = "curriculum_sdf_stage"
FINAL_KEY = "curriculum_sdf_final"
MODEL_KEY = "curriculum_sdf_model"
REPORT_KEY = "curriculum_sdf_report"
# On every object a fit creates, and on a collection it made: which run made it. A refit
# removes the source's results that carry another run's id, found anew for every object it
# adds: undo brings back objects (and kills the references to them) at any moment.
RUN_KEY = "curriculum_sdf_run"
# The name the add-on gave a result object or collection (Blender's, after its ".001"). One
# that no longer has it was renamed by the user: a refit keeps such an object as the user's
# own, and renames only a collection that still has its given name.
NAME_KEY = "curriculum_sdf_name"
# On the scene, while a fit runs: {run id: the objects it has made, by _delivery}. An undo
# loads a state with its own record: what the fit made after that state is put back, and
# what the state had and lacks now the user deleted (FitRun.restore). The entry goes before
# the fit's own undo step is made, so a state holding the entry of a fit that has ended
# predates that step, and its objects there go (_after_undo).
DELIVERED_KEY = "curriculum_sdf_delivered"
# Keys holding file paths: relative to the .blend in a saved file (see _paths_for_save).
PATH_KEYS = (MODEL_KEY, REPORT_KEY)
# On a final object: the SHA-256 of the model.pt its fit wrote, taken as the fit finished.
# A later fit into the same folder (an Output or Fits Folder used again) rewrites that file,
# and an undo or an older saved .blend brings back a final it is no longer the model of:
# Re-extract compares the file with it. Finals of earlier versions have none.
MODEL_DIGEST_KEY = "curriculum_sdf_model_sha256"
# Only where the source's world matrix has a part an object's transform cannot hold (shear):
# that part, 16 numbers by rows, baked into the object's mesh and into a Re-extract's mesh.
MESH_MATRIX_KEY = "curriculum_sdf_mesh_matrix"
# A few vertices of a final's mesh (indices, positions) as it was delivered: a Re-extract
# finds from them the map the user's Apply > All Transforms or Set Origin made of the mesh
# since (its data moved, the object's matrix the other way) and maps the new mesh by it.
ANCHOR_KEY = "curriculum_sdf_anchors"
# How far (of the mesh's size) the anchors may miss one affine map: beyond, the mesh was
# edited, not transformed, and the new one replaces it as extracted.
ANCHOR_TOLERANCE = 1e-4
# How far an object's transform may miss the source's matrix, relative to the length of each
# of its axes, and leave the mesh as extracted: above what Blender's own float32 decomposition
# misses by (1e-6; more near a 90° Euler pitch, where baking is as right), below any visible
# shear.
PLACEMENT_TOLERANCE = 1e-5
# Starts the library part of a deleted source's (name, library): library_of never returns
# such a string (an absolute path, or ""), so no object's lookup finds a deleted one's results.
DELETED_PREFIX = "deleted:"


def max_name_bytes(version: tuple[int, ...]) -> int:
    """How many bytes (UTF-8) of an ID's name Blender ``version`` keeps; it silently cuts
    the rest. Blender 5.0 raised MAX_ID_NAME from 66 to 258 (two bytes of ID code, one NUL):
    the manifest allows 4.2, whose names hold 63 bytes."""
    return 255 if tuple(version[:2]) >= (5, 0) else 63


MAX_NAME_BYTES = max_name_bytes(bpy.app.version)
# Blender makes a taken name unique with ".001"; where that does not fit, it cuts the name's
# end instead, which is the suffix's. (The 1000th copy's ".1000" needs one byte more.)
DEDUPE_BYTES = len(".001")


def _fitted_name(prefix: str, source_name: str, suffix: str) -> str:
    """``prefix + source_name + suffix`` within Blender's limit, with room for its ".001":
    the source part is cut (at a character boundary), so " · stage 2" and " · final"
    always survive, also in the second object of that name."""
    room = MAX_NAME_BYTES - DEDUPE_BYTES - len(prefix.encode()) - len(suffix.encode())
    source = source_name.encode()[:max(room, 0)].decode("utf-8", "ignore")
    return f"{prefix}{source}{suffix}"


def collection_name(source_name: str) -> str:
    return _fitted_name("Curriculum SDF: ", source_name, "")


def stage_object_name(source_name: str, stage: int | None) -> str:
    return _fitted_name("", source_name, " · final" if stage is None else f" · stage {stage}")


def library_of(obj: bpy.types.ID) -> str:
    """The file a linked ID comes from, as an absolute path; "" for local data.

    Absolute: saving makes Blender's own path relative to the .blend ("//lib.blend"), and a
    recorded library must still match after that.
    """
    return "" if obj.library is None else _library_path(obj.library)


def _library_path(library: bpy.types.Library) -> str:
    return os.path.normpath(bpy.path.abspath(library.filepath, library=library.parent))


def _object_named(name: str, library: str) -> bpy.types.Object | None:
    """The object of that name from that file ("": local), looked up by Blender rather than
    searched for: names are unique within a file."""
    if not library:
        return bpy.data.objects.get((name, None))
    linked = next((lib for lib in bpy.data.libraries if _library_path(lib) == library), None)
    return None if linked is None else bpy.data.objects.get((name, linked.filepath))


def source_key(source: bpy.types.Object) -> str:
    """The key of ``source``'s job and progress entry: the same after a rename."""
    return f"uid:{source.session_uid}"


def find_by_uid(uid: int, seen: tuple[str, str] = ("", "")) -> bpy.types.Object | None:
    """The object of session ``uid``; ``seen`` is its (name, library) when last seen, looked
    up first: every object is walked only where it changed (renamed, or gone)."""
    found = _object_named(*seen) if seen[0] else None
    if found is not None and found.session_uid == uid:
        return found
    return next((o for o in bpy.data.objects if o.session_uid == uid), None)


def is_result(obj: bpy.types.ID | None) -> bool:
    return obj is not None and isinstance(obj.get(SOURCE_KEY), str)


def _marked() -> Iterator[bpy.types.ID]:
    """Every object and collection that carries a source marker or pointer."""
    return (d for d in chain(bpy.data.objects, bpy.data.collections)
            if SOURCE_KEY in d or SOURCE_OBJECT_KEY in d)


def _pointer(data: bpy.types.ID) -> bpy.types.Object | None:
    """The source ``data`` points at; None where it has no pointer or its source was
    deleted (Blender then sets the pointer to None)."""
    source = data.get(SOURCE_OBJECT_KEY)
    return source if isinstance(source, bpy.types.Object) else None


def deleted_ref(source_name: str, library: str) -> tuple[str, str]:
    """What the results of a deleted source of that name and library are found by."""
    return source_name, DELETED_PREFIX + library


def _owner(data: bpy.types.ID) -> tuple[str, str]:
    """(name, library) of the source a result belongs to: its pointer's current ones, else
    the recorded ones, as a deleted source's where the pointer is None."""
    source = _pointer(data)
    if source is not None:
        return source.name, library_of(source)
    library = data.get(SOURCE_LIBRARY_KEY, "")
    # Made absolute as library_of does: an earlier version recorded Blender's own path.
    if library:
        library = os.path.normpath(bpy.path.abspath(library, library=data.library))
    if SOURCE_OBJECT_KEY in data:
        return deleted_ref(data[SOURCE_KEY], library)
    return data[SOURCE_KEY], library


def _mark(data: bpy.types.ID, source_name: str, library: str,
          source: bpy.types.Object | None) -> None:
    """Mark ``data`` as a result of ``source``, or of the deleted source of that name and
    library where it is None."""
    _forget_marks()
    data[SOURCE_KEY] = source_name
    if library:
        data[SOURCE_LIBRARY_KEY] = library
    else:
        data.pop(SOURCE_LIBRARY_KEY, None)
    data[SOURCE_OBJECT_KEY] = source


def _held_only_by_pointers(obj: bpy.types.Object, pointers: int | None = None) -> bool:
    """Whether nothing but results' pointers (``pointers`` of them; None: count them) keeps
    ``obj``: the user deleted it.

    Each pointer is a user of the source, and Blender's Delete removes an object only where
    it has one user: from a fitted source it just unlinks it from the scene, and the
    pointers would keep it, invisible, in the file.
    """
    if pointers is None:
        uid = obj.session_uid
        pointers = len(_walked(lambda marks, walked: _read(
            marks.pointing.get(uid, ()), lambda d: _pointer(d) == obj, walked)))
    return obj.users <= pointers  # a collection holding it would be one more


# How a result is found again without a walk: (collection or object, the collection that
# holds the object or None, its name, its library's file path as Blender keeps it or None,
# session_uid). Blender finds a name by comparing it with every name there: in the holding
# collection (the result collection, as a rule) that is a few, in bpy.data.objects all.
_Entry = tuple[bool, str | None, str, str | None, int]


class _Marks:
    """Where the marked data are: one walk over every object and collection. A lookup checks
    that what it lists is still there and still so (_read); what it cannot see (a result
    copied, a source renamed) _marks_changed does."""

    def __init__(self) -> None:
        # Results by what they belong to (_owner); all that points at a source (results,
        # copies kept by deleting their marker), by the source's session_uid.
        self.by_owner: dict[tuple[str, str], list[_Entry]] = {}
        self.pointing: dict[int, list[_Entry]] = {}
        # The owner of every marked datum (None: not a result), by its session_uid, and the
        # name of every source pointed at.
        self.owners: dict[int, tuple[str, str] | None] = {}
        self.sources: dict[int, str] = {}
        # The newest datum's session_uid: Blender numbers data in the order it makes them,
        # so an object or collection made since (a result copied, appended) has a higher
        # one, which _marks_changed tells without looking at every datum an update lists.
        self.newest = max((d.session_uid for d in chain(bpy.data.objects,
                                                         bpy.data.collections)), default=0)
        holders = _holders()
        for data in _marked():
            owner = _owner(data) if is_result(data) else None
            self.owners[data.session_uid] = owner
            entry = _entry(data, holders)
            if owner is not None:
                self.by_owner.setdefault(owner, []).append(entry)
            source = _pointer(data)
            if source is not None:
                self.sources[source.session_uid] = source.name
                self.pointing.setdefault(source.session_uid, []).append(entry)


def _holders() -> dict[int, bpy.types.Collection]:
    """The first local collection holding each object, by the object's session_uid: one pass
    over every collection's objects, where asking each marked object's collections
    (users_collection, or a lookup in every collection) costs a pass per object."""
    holders: dict[int, bpy.types.Collection] = {}
    for collection in bpy.data.collections:
        if collection.library is None:
            for obj in collection.objects:
                holders.setdefault(obj.session_uid, collection)
    return holders


def _entry(data: bpy.types.ID, holders: dict[int, bpy.types.Collection]) -> _Entry:
    is_collection = isinstance(data, bpy.types.Collection)
    library = None if data.library is None else data.library.filepath
    # Only a local object is looked for in a collection, whose objects know no library; and
    # only where its name finds it there, not a linked object of the same name.
    held = None if is_collection or library is not None else holders.get(data.session_uid)
    holder = held.name if held is not None and held.objects.get(data.name) == data else None
    return is_collection, holder, data.name, library, data.session_uid


def _datum(entry: _Entry) -> bpy.types.ID | None:
    """What ``entry`` names, if it is still there (its name and place unchanged)."""
    is_collection, holder, name, library, uid = entry
    if is_collection:
        data = bpy.data.collections.get((name, library))
    else:
        held = bpy.data.collections.get(holder) if holder is not None else None
        data = (held.objects.get(name) if held is not None
                else bpy.data.objects.get((name, library)))
    return data if data is not None and data.session_uid == uid else None


_marks: _Marks | None = None
# Whether lookups reuse the last walk. Only a Blender with a window redraws, and it evaluates
# the depsgraph after every change and before every redraw, so _marks_changed sees what the
# user changed. A script in background Blender (run_fit.py, the tests) changes data with no
# evaluation in between: there every lookup walks.
REUSE_MARKS = not bpy.app.background


def _forget_marks() -> None:
    """Marked data may have changed: the next lookup walks every object again."""
    global _marks
    _marks = None


def _walked(read: Callable[[_Marks, bool], list[bpy.types.ID] | None], fresh: bool = False
            ) -> list[bpy.types.ID]:
    """What ``read`` finds in the walk, given whether it was just made; walked anew when
    ``fresh``, and when ``read`` finds the walk out of date (None)."""
    global _marks
    while True:
        walked = fresh or not REUSE_MARKS or _marks is None
        if walked:
            _marks = _Marks()
        found = read(_marks, walked)
        if found is not None:
            return found
        fresh = True


def _read(entries: list[_Entry], still: Callable[[bpy.types.ID], bool], walked: bool
          ) -> list[bpy.types.ID] | None:
    """The data of ``entries`` for which ``still`` holds; None where one is gone, renamed,
    moved or no longer so, unless the walk was just made (then the entry is left out)."""
    found = []
    for entry in entries:
        data = _datum(entry)
        if data is not None and still(data):
            found.append(data)
        elif not walked:
            return None
    return found


def _results(source_name: str, library: str, fresh: bool = False) -> list[bpy.types.ID]:
    """Every object and collection that is a result of the source (name, library), in the
    order of a walk (bpy.data's: by name). ``fresh``: walked now, whatever was walked."""
    owner = (source_name, library)

    def read(marks: _Marks, walked: bool) -> list[bpy.types.ID] | None:
        # A deleted source's results were another's until Blender cleared their pointers,
        # which _marks_changed does not see: a lookup that finds none walks once more.
        if not walked and owner not in marks.by_owner and library.startswith(DELETED_PREFIX):
            return None
        return _read(marks.by_owner.get(owner, ()), lambda d: _belongs_to(d, *owner), walked)

    return _walked(read, fresh)


def _belongs_to(data: bpy.types.ID, source_name: str, library: str) -> bool:
    return is_result(data) and _owner(data) == (source_name, library)


def _result_objects(source_name: str, library: str, fresh: bool = False
                    ) -> list[bpy.types.Object]:
    return [d for d in _results(source_name, library, fresh)
            if isinstance(d, bpy.types.Object)]


def source_of(obj: bpy.types.Object | None) -> tuple[str, str]:
    """(name, library) of the source ``obj`` belongs to: itself, or a result's source."""
    if obj is None:
        return "", ""
    if is_result(obj):
        return _owner(obj)
    marks = _marks
    if marks is not None and marks.sources.get(obj.session_uid, obj.name) != obj.name:
        _forget_marks()  # renamed since the walk, which lists its results by its old name
    return obj.name, library_of(obj)


def find_source(source_name: str, library: str = "") -> bpy.types.Object | None:
    """The source object itself: by name *and* library, as names alone may be shared; None
    where it is deleted, also where only its results' pointers still keep it."""
    # Its results point at it: no lookup by name, which compares it with every object's.
    found = next((p for p in map(_pointer, _results(source_name, library)) if p is not None),
                 None) or _object_named(source_name, library)
    return (None if found is None or is_result(found) or _held_only_by_pointers(found)
            else found)


def in_edit_mode(source_name: str, library: str = "") -> bpy.types.Object | None:
    """A result object of this source that is in Edit Mode, if any.

    Its mesh must be neither replaced nor removed: Blender writes the edit data back over
    the object's mesh when Edit Mode ends, and frees it only then, so a swapped mesh is lost
    and a removed object leaks it.
    """
    return next((o for o in _result_objects(source_name, library) if o.mode == "EDIT"), None)


def result_collection(source_name: str, library: str = "") -> bpy.types.Collection | None:
    """The collection a fit of this source put its results in (found by its marker)."""
    return next((c for c in _results(source_name, library)
                 if isinstance(c, bpy.types.Collection)), None)


def job_key(obj: bpy.types.Object | None) -> str:
    """The key of the job ``obj`` belongs to (as source or result); "" for None.

    A result of a deleted source still leads to the job that is making it.
    """
    if obj is None:
        return ""
    if not is_result(obj):
        return source_key(obj)
    ref = source_of(obj)
    source = find_source(*ref)
    if source is not None:
        return source_key(source)
    return next((key for key, run in _runs.items() if run.owner() == ref), f"gone:{ref}")


def mesh_from_ply(path: str | Path, name: str) -> bpy.types.Mesh:
    vertices, faces = read_ply(path)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", vertices.astype(np.float32).ravel())
    mesh.loops.add(faces.size)
    mesh.loops.foreach_set("vertex_index", faces.astype(np.int32).ravel())
    mesh.polygons.add(len(faces))
    mesh.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
    mesh.update()
    return mesh


def place(obj: bpy.types.Object, matrix: Matrix) -> None:
    """Put ``obj`` (no parent, a mesh of its own) where ``matrix`` maps its mesh in the world,
    whatever the matrix holds.

    An object's transform is location, rotation and scale: Blender drops the shear of a
    matrix set on it, which the source's has under a rotated parent scaled unevenly (rigs,
    FBX imports). The rest of ``matrix`` goes into the mesh, and into MESH_MATRIX_KEY for
    Re-extract's. Blender's scale takes the sign of the matrix's determinant, so the rest
    never mirrors: the faces keep their winding, and a mirrored source's results show as it
    does.
    """
    obj.matrix_basis = matrix
    basis = np.array(obj.matrix_basis, dtype=np.float64)
    wanted = np.array(matrix, dtype=np.float64)
    miss = np.linalg.norm(wanted[:3, :3] - basis[:3, :3], axis=0)
    # Beyond that, not an ordinary transform (else the mesh stays as extracted).
    if (miss > PLACEMENT_TOLERANCE * np.linalg.norm(wanted[:3, :3], axis=0)).any():
        rest = np.linalg.solve(basis, wanted)
        _bake(obj.data, rest)
        obj[MESH_MATRIX_KEY] = rest.ravel().tolist()
    # Its world matrix now, not at the depsgraph's next evaluation: what reads it meanwhile
    # (a script in background Blender, which evaluates nothing by itself) sees it in place.
    # Setting it decomposes it again, which moves the transform by a rounding: set anew.
    obj.matrix_world = Matrix(basis.tolist())
    obj.matrix_basis = matrix


def _bake(mesh: bpy.types.Mesh, matrix: np.ndarray) -> None:
    """Map ``mesh``'s vertices by the 4 x 4 ``matrix`` (in double precision)."""
    vertices = _vertices(mesh) @ matrix[:3, :3].T + matrix[:3, 3]
    mesh.vertices.foreach_set("co", vertices.astype(np.float32).ravel())
    mesh.update()


def _vertices(mesh: bpy.types.Mesh) -> np.ndarray:
    vertices = np.empty(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", vertices)
    return vertices.reshape(-1, 3)


def anchors(mesh: bpy.types.Mesh) -> dict[str, Any]:
    """ANCHOR_KEY's record of ``mesh`` as extracted (placed, before any map of the user's):
    its extreme vertices along each axis (never all in one plane on a mesh with volume) and
    a few spread through it."""
    vertices = _vertices(mesh)
    spread = np.linspace(0, len(vertices) - 1, 7).astype(np.int64)
    index = np.unique(np.concatenate([vertices.argmin(0), vertices.argmax(0), spread]))
    return {"count": len(vertices), "index": index.tolist(),
            "at": vertices[index].ravel().tolist()}


def _moved_since_delivered(obj: bpy.types.Object) -> np.ndarray | None:
    """The 4 x 4 affine map that takes ``obj``'s mesh from where it was extracted to where it
    is now; None where it did not move, was edited (no one map fits), or has no anchors."""
    record = obj.get(ANCHOR_KEY)
    try:
        if record is None or len(obj.data.vertices) != record["count"]:
            return None
        index = np.array(record["index"], dtype=np.int64)
        before = np.array(record["at"], dtype=np.float64).reshape(len(index), 3)
        now = _vertices(obj.data)[index]
        if index.ndim != 1 or (index < 0).any():
            raise ValueError(index)
    except (KeyError, TypeError, ValueError, IndexError):
        before = np.empty((0, 3))
    if len(before) < 4 or not np.isfinite(before).all():
        # Edited in Custom Properties: no record of where the mesh was, as if deleted.
        return None
    homogeneous = np.c_[before, np.ones(len(before))]
    solution = np.linalg.lstsq(homogeneous, now, rcond=None)[0]  # now ≈ homogeneous @ it
    size = float(np.ptp(before, axis=0).max())
    if np.abs(homogeneous @ solution - now).max() > ANCHOR_TOLERANCE * max(size, 1e-30):
        return None
    moved = np.eye(4)
    moved[:3, :3], moved[:3, 3] = solution[:3].T, solution[3]
    return None if np.allclose(moved, np.eye(4), atol=1e-6) else moved


# Side by Side leaves this share of the fitted mesh's width between stages: a stage as wide
# as the mesh touched the next, and a coarse one that bulges out overlapped it.
SIDE_BY_SIDE_GAP = 0.25


def world_width(matrix: Matrix, points: np.ndarray) -> float:
    """Extent along the world's X of ``points`` (N x 3, in the source's frame) placed by
    ``matrix``: the Side by Side spacing."""
    m = np.array(matrix, dtype=np.float64)
    xs = np.asarray(points, dtype=np.float64) @ m[0, :3] + m[0, 3]
    return float(xs.max() - xs.min())


def _renamed(data: bpy.types.ID) -> bool:
    """Whether the user renamed ``data``, a result or its collection: it no longer has the
    name the add-on gave it, give or take the number Blender gives a copy. Data of an earlier
    version, which did not record the name, counts as not renamed."""
    given = data.get(NAME_KEY)
    return isinstance(given, str) and _unnumbered(data.name) != _unnumbered(given)


def _unnumbered(name: str) -> str:
    """``name`` without the ".001" Blender adds to make a name unique (Shift+D's)."""
    return re.sub(r"\.\d{3,}$", "", name)


def _delivery(stage: int | None) -> int:
    """How DELIVERED_KEY records an object of ``stage``: its number, 0 for the final."""
    return 0 if stage is None else stage


def discard_job_folder(folder: Path) -> None:
    """Remove ``folder``, a job folder made for one fit alone that ended before anything came
    of it: every file in it is that fit's (its input, log and report). Left as it is while
    another fit holds it (someone chose it as Output Folder meanwhile)."""
    try:
        with hold_folder(folder):
            for entry in folder.iterdir():
                if entry.name != LOCK_NAME and entry.is_file():
                    entry.unlink()
    except (UserError, OSError):
        return
    remove_if_empty(folder)


def parse_event(line: str) -> dict[str, Any] | None:
    """One protocol event, or None for anything else a worker printed."""
    try:
        event = json.loads(line)
    except ValueError:
        return None
    return event if isinstance(event, dict) and "event" in event else None


# Called with every worker event after the add-on applied it; run_fit.py prints progress
# from here, so the terminal shows exactly what became objects.
listeners: list[Callable[[dict[str, Any]], None]] = []


class FitRun:
    """Applies one fit's events: progress for the panel, one object per finished stage.

    ``error`` is the worker's own one-line message when it sent one; ``warning`` says
    that the fit completed without a final surface. The earlier fits' result objects of
    this source are removed when an object of this fit arrives, not before: a refit that
    fails or is cancelled before producing anything leaves them as they were, and one that
    produced something leaves no stale stage of the old one, also after an undo brought
    them back. Earlier results the user renamed or is editing stay, as the user's own.

    The whole fit is one undo step, pushed when it ends, or where the user is back in the
    undo history then, once a redo reaches its top (see close and restore).
    """

    def __init__(self, source: bpy.types.Object, scene: bpy.types.Scene, layout: str,
                 vertices: np.ndarray | None = None, job_folder: Path | None = None) -> None:
        """``vertices``: the fitted mesh's, in the source's frame, which Side by Side spaces
        the stages by (without them, the source's bounding box, which leaves out instances);
        ``job_folder``: the folder made for this fit alone, removed if it ends before
        anything came of it (None for a folder the user chose)."""
        self.key = source_key(source)
        self.uid = source.session_uid
        self.ref = (source.name, library_of(source))  # (name, library), as results are marked
        self.scene_uid = scene.session_uid  # not its name: the user may rename it meanwhile
        self.layout = layout
        # The transform the mesh was taken with (now): every object of this fit is placed by
        # it, however the source moves meanwhile (or its animation, as the frame changes),
        # also once it is deleted, so the stages line up with each other and the mesh fitted.
        self.matrix = source.matrix_world.copy()
        self.width = world_width(self.matrix, np.array(source.bound_box)
                                 if vertices is None else vertices)
        self.job_folder = job_folder
        self.stages: dict[int, dict[str, Any]] = {}
        self.stepped = False  # whether take_step has run
        self.run_id = uuid.uuid4().hex  # unique also against runs saved in a .blend
        self.error = self.warning = ""
        # The objects this run made, in order: (stage or None, mesh file, stage info, what
        # the final object carries besides), so that restore can make them again.
        self.imported: list[tuple[int | None, str, dict[str, Any], dict[str, Any]]] = []
        self.replaced: set[str] = set()  # earlier results removed, by name
        self.kept: list[str] = []  # earlier results left alone: they were in Edit Mode
        self.renamed: list[str] = []  # earlier results left alone: the user renamed them
        self.changed = False  # whether this run changed the file: an undo step at the end
        self.notes: list[str] = []  # the worker's warnings (parts too thin for the grid)
        self.finished = False
        self.cancelled = False
        # Whether the state an undo or redo loaded lacks the source: what this run makes
        # waits for a state that has it (restore), kept out of a scene taken back to before
        # the source (or to its deletion).
        self.absent = False
        self.outcome: Outcome | None = None  # once it has ended (close)
        self.failure = ""  # once it has ended: the one line it failed with
        _runs[self.key] = self
        _ended.pop(self.key, None)
        # An earlier fit of this source still waiting for its step would put back its
        # objects, which this one replaces, at every undo: it is over.
        _unstepped.pop(self.key, None)
        item = properties.progress(self.key, create=True)
        item.label = source.name
        item.kind, item.running, item.error, item.status = "fit", True, "", "Starting…"
        item.warning = ""
        item.done_steps = item.total_steps = item.stage = item.stages = 0

    def owner(self) -> tuple[str, str]:
        """What this run's results are found by, as ``source_of`` one of them says."""
        return self._owner(find_by_uid(self.uid, self.ref))

    def _owner(self, source: bpy.types.Object | None) -> tuple[str, str]:
        """:meth:`owner`, given the source as just found by its uid."""
        if source is None:  # removed: Blender has set the results' pointers to None
            return deleted_ref(*self.ref)
        return source.name, library_of(source)

    def handle_line(self, line: str) -> None:
        event = parse_event(line)
        if event is not None:
            self.apply(event)

    def apply(self, event: dict[str, Any]) -> None:
        self._apply(event)
        for listener in listeners:
            listener(event)

    def _apply(self, event: dict[str, Any]) -> None:
        kind = event.get("event")
        item = properties.progress(self.key, create=True)
        if kind == "started":
            item.stages, item.total_steps = event["stages"], event["total_steps"]
            item.status = f"Sampling on {event['device']}…"
        elif kind == "sampled":
            item.status = f"Sampled {event['samples']:,} points"
        elif kind == "stage_started":
            item.stage, item.steps, item.step = event["stage"], event["steps"], 0
            item.status = f"Stage {event['stage']}/{event['stages']}"
        elif kind == "progress":
            item.stage, item.step, item.steps = event["stage"], event["step"], event["steps"]
            item.done_steps, item.total_steps = event["done_steps"], event["total_steps"]
            item.loss, item.eta_seconds = event["loss"], event["eta_seconds"]
        elif kind == "stage_finished":
            self.stages[event["stage"]] = event
            if event.get("mesh"):
                self._import(event["stage"], event["mesh"], event, {})
            else:  # an early, coarse stage may not have found the zero level yet
                item.status = f"Stage {event['stage']}: no surface yet"
        elif kind == "finished":
            self.finished = True
            item.done_steps = item.total_steps
            if event.get("no_surface"):
                self._follow_source()
                self.warning = no_surface_message(self.ref[0], event)
                self._forget_replaced_model(event["model"])
            elif event.get("final_mesh"):
                # The last stage's settings, with the final mesh's own resolution and metrics.
                last = self.stages[max(self.stages)] if self.stages else {}
                info = {**last, **event.get("final", {})}
                extra = {"resolution": info["resolution"], MODEL_KEY: event["model"],
                         REPORT_KEY: event["report"]}
                digest = model_digest(event["model"])
                if digest is not None:  # else Re-extract finds it missing
                    extra[MODEL_DIGEST_KEY] = digest
                self._import(None, event["final_mesh"], info, extra)
        elif kind == "warning":  # shown while it trains: the fit may be worth stopping
            self.notes.append(event["message"])
            self._show_running(item)
        elif kind == "cancelled":  # the worker was stopped by a signal of its own (Ctrl+C)
            self.cancelled = True
        elif kind == "error":
            self.error = event.get("message", "unknown error")

    def _import(self, stage: int | None, ply: str, info: dict[str, Any],
                extra: dict[str, Any]) -> None:
        self.imported.append((stage, ply, info, extra))
        if not self.absent:
            self._add_object(stage, ply, info, extra)

    def ended(self) -> bool:
        """Whether the worker said how the fit ended (finished, or cancelled by a signal)."""
        return self.finished or self.cancelled

    def close(self, error: str, cancelled: bool) -> None:
        """The worker has exited: leave a one-line outcome in the progress entry, make what
        the fit did one undo step, and remove its own job folder if nothing came of it.

        Where the user is back in the undo history, a step now would delete their redo
        steps (and with them, maybe, the source): the fit waits for its step in _unstepped,
        its objects put back at every undo and redo as while it ran, until a redo reaches
        the top (_after_undo) or a step of the user's takes them (_before_undo).
        """
        _runs.pop(self.key, None)
        _ended[self.key] = self
        self._record(None)
        self.failure = self.error or error
        if cancelled or self.cancelled:
            self.outcome = Outcome.CANCELLED
        elif self.failure or not self.finished:
            self.outcome = Outcome.FAILED
            self.failure = self.failure or "the worker ended without reporting a result"
        elif self.warning:
            self.outcome = Outcome.NO_SURFACE
        else:
            self.outcome = Outcome.FINISHED
        self.take_step()
        self._show_end()
        if self.job_folder is not None and not (self.imported or self.finished):
            discard_job_folder(self.job_folder)

    def take_step(self) -> None:
        """Make what the fit did an undo step, or have it wait for one (see close), once:
        objects added from a timer belong to no step, and the next undo would take them."""
        if self.stepped:
            return
        self.stepped = True
        if redo_available() and (self.changed or self.imported):
            _unstepped[self.key] = self
        elif self.changed and not self.absent:
            push_undo(f"fit of {self.ref[0]}")

    def _show_end(self) -> None:
        """The progress entry of the ended run: its outcome and what happened on the way."""
        item = properties.progress(self.key, create=True)
        item.running = False
        item.status = self.outcome.value
        item.error = self.failure if self.outcome is Outcome.FAILED else ""
        item.warning = self.warning if self.outcome is Outcome.NO_SURFACE else ""
        if self.replaced:
            item.status += f"; {self.replaced_note()}"
        notes = [*self.notes, *self._surfaceless_note(), *self.kept_notes(),
                 *self._absent_note()]
        if notes and not item.error:
            item.warning = "; ".join([item.warning, *notes] if item.warning else notes)

    def _surfaceless_note(self) -> list[str]:
        """What the panel says of stages that found no surface, so made no object."""
        empty = [k for k, event in sorted(self.stages.items()) if not event.get("mesh")]
        if not empty:
            return []
        which = (f"stage {empty[0]}" if len(empty) == 1
                 else "stages " + ", ".join(map(str, empty)))
        return [f"{which} found no surface yet at {self.stages[empty[0]]['resolution']}³, so "
                f"{'it has' if len(empty) == 1 else 'they have'} no object"]

    def kept_notes(self) -> list[str]:
        """What this run says of the earlier results it left as the user's own, one note
        for each kind (in Edit Mode, renamed)."""
        notes = []
        if self.kept:
            notes.append(f"{', '.join(self.kept)} stayed as your own (in Edit Mode when this "
                         "fit's results arrived), no longer a result")
        if self.renamed:
            notes.append(f"{', '.join(self.renamed)} stayed as your own (renamed by you, so "
                         "not replaced), no longer a result")
        return notes

    def _show_running(self, item: properties.CurriculumSDFJobProgress) -> None:
        """The warnings of the running fit's progress entry ``item``."""
        item.warning = "; ".join([*self.notes, *self._absent_note()])

    def _absent_note(self) -> list[str]:
        """What the panel says of results held back from a state without the source."""
        if not (self.absent and self.imported):
            return []
        waits = _runs.get(self.key) is self or _unstepped.get(self.key) is self
        fate = "wait for a redo that brings it back" if waits else "were not added"
        return [f"{self.ref[0]} is gone with an undo, so its results {fate} (their meshes are "
                f"in {Path(self.imported[0][1]).parent})"]

    def replaced_note(self) -> str:
        """How many earlier results this run replaced, as its status says it; "" for none."""
        count = len(self.replaced)
        return f"replaced {count} earlier result{'s' if count > 1 else ''}" if count else ""

    def restore(self) -> None:
        """After an undo or redo while the worker runs, or before this ended fit has its
        step: the objects of this fit that the state Blender loaded predates are made again
        (from their files), which removes the earlier results it brought back. So Ctrl+Z
        meanwhile undoes the user's own last step, not a stage, and loses none. An object
        the loaded state had received (DELIVERED_KEY) and lacks, the user deleted: it stays
        deleted. A state without the source gets none: they wait for one with it."""
        delivered = set(self._record(()))
        absent = find_by_uid(self.uid, self.ref) is None
        if not absent:
            for stage, ply, info, extra in self.imported:
                if _delivery(stage) not in delivered:
                    # Its file deleted meanwhile: nothing to make it from.
                    with suppress(OSError):
                        self._add_object(stage, ply, info, extra)
        if _unstepped.get(self.key) is self:
            # Ended: a step of the user's that takes these objects must not hold the record,
            # or an undo to that step would take them away (_after_undo).
            self._record(None)
        if absent != self.absent:
            self.absent = absent
            if _runs.get(self.key) is self:
                self._show_running(properties.progress(self.key, create=True))
            else:
                self._show_end()

    def _scene(self) -> bpy.types.Scene:
        """The scene Fit was pressed in, also after a rename (another may take its old name);
        the current scene once it is deleted."""
        return next((s for s in bpy.data.scenes if s.session_uid == self.scene_uid),
                    bpy.context.scene)

    def _record(self, delivered: tuple[int, ...] | None) -> list[int]:
        """This run's entry of the scene's DELIVERED_KEY before ``delivered`` is added to it;
        None removes it (the fit is over: a saved file does not keep it)."""
        scene = self._scene()
        record = scene.get(DELIVERED_KEY)
        # Edited in Custom Properties: a record that no longer reads is no record (another
        # run's entries stay where only this one's is damaged).
        if record is not None and not (hasattr(record, "get") and hasattr(record, "pop")):
            record = None
            if scene.library is None:
                del scene[DELIVERED_KEY]
        try:
            before = list(record.get(self.run_id, ())) if record is not None else []
        except TypeError:
            before = []
            if scene.library is None:
                record.pop(self.run_id)
        if scene.library is not None:  # linked: not written from here
            return before
        if delivered is None:
            if record is not None:
                record.pop(self.run_id, None)
                if not record:
                    del scene[DELIVERED_KEY]
        elif delivered:
            if record is None:  # or a damaged one, replaced
                scene[DELIVERED_KEY] = {}
                record = scene[DELIVERED_KEY]
            record[self.run_id] = [*before, *delivered]
        return before

    def _follow_source(self) -> bpy.types.Object | None:
        """Take the source's current name and library (the user may rename it mid-fit) and
        return the source; None where it is deleted (it keeps its last name).

        What points at the source, and what its old name marks without a pointer (an
        earlier version's results), is this source's and is marked anew, so it stays
        together: found by the panel, Re-extract and the next refit, replaced by this one.
        """
        source = find_by_uid(self.uid, self.ref)
        if source is None:
            return None
        ref = (source.name, library_of(source))
        if ref == self.ref:
            return source
        for data in list(_marked()):
            pointer = _pointer(data)
            # Not by the old name where a pointer says otherwise: another object may have
            # just taken that name. (A deleted source's results are not found by it.)
            # Not what only the pointer marks: a copy the user kept by deleting its marker.
            if is_result(data) and (pointer == source
                                    or (pointer is None and _belongs_to(data, *self.ref))):
                _mark(data, *ref, source)
        self.ref = ref
        properties.progress(self.key, create=True).label = source.name
        return source

    def _collection(self, source: bpy.types.Object | None, owner: tuple[str, str]
                    ) -> bpy.types.Collection:
        """The source's result collection, found by its marker (``owner``): still the same
        one after the user renamed it, and left where the user moved it. Not renamed by the
        user, it takes the source's current name."""
        collection = result_collection(*owner)
        if collection is None:
            # An unmarked one of that name: made by an add-on version before the marker,
            # unless it holds objects of the user's own (then it is theirs).
            name = collection_name(self.ref[0])
            found = bpy.data.collections.get(name)
            if (found is None or found.library is not None or SOURCE_KEY in found
                    or not all(map(is_result, found.all_objects))):
                found = bpy.data.collections.new(name)
                found[RUN_KEY] = self.run_id  # an undo past this run's step takes it
            collection = found
            given = collection.name  # the source's, as Blender made it unique
        else:
            # An earlier version's collection has no NAME_KEY: given the name of the source
            # it records.
            given = collection.get(NAME_KEY, collection_name(collection.get(SOURCE_KEY, "")))
        if _unnumbered(collection.name) == _unnumbered(given):
            if _unnumbered(collection.name) != collection_name(self.ref[0]):
                collection.name = collection_name(self.ref[0])
            collection[NAME_KEY] = collection.name
        # Also one found by name alone (an earlier version's): it gets the pointer.
        _mark(collection, *self.ref, source)
        scene = self._scene()
        if (collection != scene.collection
                and collection not in scene.collection.children_recursive):
            scene.collection.children.link(collection)
        return collection

    def _placement(self, stage: int | None) -> Matrix:
        if self.layout != "SIDE_BY_SIDE":
            return self.matrix
        k = stage if stage is not None else max(self.stages, default=0) + 1
        return Matrix.Translation((self.spacing * k, 0.0, 0.0)) @ self.matrix

    @property
    def spacing(self) -> float:
        """Side by Side: each stage this far along world X from the one before."""
        return self.width * (1.0 + SIDE_BY_SIDE_GAP)

    def _forget_replaced_model(self, model: str) -> None:
        """Earlier results that this run left (it made no object) lose their model and
        report paths where it has just replaced those files (a refit into the same Output
        Folder): Re-extract would mesh the new, surface-less field as theirs."""
        replaced = Path(model).resolve()
        for old in [o for o in _result_objects(*self.owner(), fresh=True)
                    if o.get(RUN_KEY) != self.run_id]:
            path = stored_path(old, MODEL_KEY)
            if path is not None and path.resolve() == replaced:
                for key in (*PATH_KEYS, MODEL_DIGEST_KEY):
                    old.pop(key, None)
                self.changed = True

    def _add_object(self, stage: int | None, ply: str, info: dict[str, Any],
                    extra: dict[str, Any]) -> bpy.types.Object:
        """Create the result object for ``stage`` (None = final), replacing every result
        of the source that this run did not make; ``extra``: more properties it carries."""
        source = self._follow_source()  # found once: collection, placement and owner take it
        owner = self._owner(source)
        # Fresh: what it removes must be what is there now.
        for old in [o for o in _result_objects(*owner, fresh=True)
                    if o.get(RUN_KEY) != self.run_id]:
            if old.mode == "EDIT":
                # The user is editing it (Fit refuses to start then; this one entered Edit
                # Mode mid-fit): removing it would leak its edit data. It becomes the
                # user's object, like a copy whose mark they deleted.
                unmark(old)
                self.kept.append(old.name)
            elif _renamed(old):
                # A name of the user's says they mean to keep it.
                unmark(old)
                self.renamed.append(old.name)
            else:
                self.replaced.add(old.name)
                remove_object(old)
        name = stage_object_name(self.ref[0], stage)
        collection = self._collection(source, owner)
        obj = bpy.data.objects.new(name, mesh_from_ply(ply, name))
        collection.objects.link(obj)
        place(obj, self._placement(stage))
        _mark(obj, *self.ref, source)
        obj[NAME_KEY] = obj.name
        obj[RUN_KEY] = self.run_id
        obj[STAGE_KEY] = int(info.get("stage", stage or 0))
        for key in STAGE_KEYS:
            if info.get(key) is not None:
                obj[key] = info[key]
        if stage is None:
            obj[FINAL_KEY] = True
            obj[ANCHOR_KEY] = anchors(obj.data)
        for key, value in extra.items():
            obj[key] = value
        self._record((_delivery(stage),))
        self.changed = True
        return obj


def no_surface_message(name: str, finished: dict[str, Any], option: str = "Final Resolution"
                       ) -> str:
    """What a fit that completed without a final surface (event ``finished``) says.
    ``option`` is the setting to raise."""
    resolution = finished.get("final", {}).get("resolution", "?")
    remedy = finished.get("remedy") or f"fit again with a larger {option}"
    return (f"{name}: {no_surface(resolution, finished.get('cause'))}, so there is no final "
            f"object; {remedy} (the model and report are in {finished.get('out_dir', '?')})")


# The runs whose worker is running, by job key: a result whose source was deleted still
# finds the job making it (job_key).
_runs: dict[str, FitRun | ExtractRun] = {}
# The run of each job key that ended last, until the next one starts.
_ended: dict[str, FitRun | ExtractRun] = {}
# The fits that ended while the user was back in the undo history, by job key, in the order
# they ended: their objects have no undo step yet (see FitRun.close).
_unstepped: dict[str, FitRun] = {}


class Outcome(enum.Enum):
    """How a run ended: what callers (the operators, run_fit.py) decide by, where the
    progress entry's status is a line for people that carries notes ("Finished; replaced 3
    earlier results"). Each value is a fit's status line."""

    FINISHED = "Finished"
    NO_SURFACE = "Finished without a final surface"
    CANCELLED = "Cancelled"
    FAILED = "Failed"


def ended_run(key: str) -> FitRun | ExtractRun | None:
    """The last run of job ``key`` to end, with its ``outcome``; None while one runs, or
    where none has."""
    return _ended.get(key)


def abandon(run: FitRun | ExtractRun, message: str) -> None:
    """End ``run`` as failed with ``message`` where its close raised: its progress entry must
    not go on saying it runs, nor its key stay taken."""
    _runs.pop(run.key, None)
    _ended[run.key] = run
    run.error = run.error or message
    run.outcome = Outcome.FAILED
    item = properties.progress(run.key, create=True)
    item.running, item.status, item.error = False, "Failed", message
    if isinstance(run, FitRun):
        with suppress(Exception):  # what close did not get to; nothing more to try after it
            run.take_step()


def push_undo(what: str) -> None:
    """Make what the add-on just changed (a fit's objects, a Re-extract's mesh) an undo step.

    Objects added from a timer belong to no step, so undoing anything done after them
    would go back to a state before them, and they would silently vanish.
    """
    if bpy.ops.ed.undo_push.poll():  # no undo stack in some background sessions
        bpy.ops.ed.undo_push(message=f"Curriculum SDF: {what}")


def redo_available() -> bool:
    """Whether the user has undone steps that Redo would bring back: a step pushed now
    would delete them, as a step of the user's own does."""
    return bpy.ops.ed.redo.poll()


def unmark(obj: bpy.types.Object) -> None:
    """Make a result object an ordinary one: no fit finds, replaces or re-extracts it."""
    _forget_marks()
    for key in (SOURCE_KEY, SOURCE_LIBRARY_KEY, SOURCE_OBJECT_KEY, RUN_KEY, STAGE_KEY,
                FINAL_KEY, MESH_MATRIX_KEY, ANCHOR_KEY, NAME_KEY, MODEL_DIGEST_KEY, *PATH_KEYS):
        obj.pop(key, None)


def remove_object(obj: bpy.types.Object) -> None:
    _forget_marks()
    mesh = obj.data
    bpy.data.objects.remove(obj)
    if mesh is not None and mesh.users == 0:
        bpy.data.meshes.remove(mesh)


def mesh_matrix(obj: bpy.types.Object) -> np.ndarray | None:
    """The 4 x 4 map that place baked into ``obj``'s mesh (MESH_MATRIX_KEY), None where it
    baked none; UserError where the record is damaged (edited in Custom Properties)."""
    record = obj.get(MESH_MATRIX_KEY)
    if record is None:
        return None
    try:
        matrix = np.array(record, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        matrix = np.full((4, 4), np.nan)
    if not np.isfinite(matrix).all():
        raise UserError(f"{obj.name}: its custom property {MESH_MATRIX_KEY} (where its mesh "
                        "is placed) is damaged, so no new mesh can be placed where it was; fit "
                        "again")
    return matrix


def replace_mesh(obj: bpy.types.Object, ply: str | Path, resolution: int) -> None:
    """Swap ``obj``'s mesh for the one in ``ply`` (Re-extract), keeping object, transform and
    alignment (what place baked into the old mesh goes into the new one, and so does what the
    user's Apply Transforms or Set Origin made of it since), and what the user gave the mesh:
    its name, materials, custom properties and smooth shading."""
    old, name = obj.data, obj.data.name
    baked = mesh_matrix(obj)
    moved = _moved_since_delivered(obj)
    mesh = mesh_from_ply(ply, name)
    if baked is not None:
        _bake(mesh, baked)
    obj[ANCHOR_KEY] = anchors(mesh)
    if moved is not None:
        _bake(mesh, moved)
    _keep_dressing(old, mesh)
    obj.data = mesh
    obj["resolution"] = resolution
    for key in METRIC_KEYS:  # they measured the mesh just replaced
        if key in obj:
            del obj[key]
    if old.users == 0:
        bpy.data.meshes.remove(old)
        mesh.name = name  # free now; it got a ".001" while the old one had it


def _keep_dressing(old: bpy.types.Mesh, new: bpy.types.Mesh) -> None:
    """Give ``new`` what the user gave ``old``: its material slots (so that the object's
    slots linked to the object stay too: Blender sizes them by the mesh's), its custom
    properties and its shading: flat where most of its faces were (a new mesh is smooth)."""
    for material in old.materials:
        new.materials.append(material)
    for key in old.keys():
        new[key] = old[key]
    sharp = old.attributes.get("sharp_face")
    if sharp is not None and sharp.domain == "FACE" and len(sharp.data):
        values = np.empty(len(sharp.data), dtype=bool)
        sharp.data.foreach_get("value", values)
        if values.mean() > 0.5:
            new.shade_flat()


def result_objects(source_name: str, library: str = "") -> list[bpy.types.Object]:
    """This source's stage objects (final excluded), in stage order."""
    found = [o for o in _result_objects(source_name, library)
             if not o.get(FINAL_KEY) and o.get(STAGE_KEY) is not None]
    return sorted(found, key=lambda o: o[STAGE_KEY])


def final_object(source_name: str, library: str = "") -> bpy.types.Object | None:
    return next((o for o in _result_objects(source_name, library) if o.get(FINAL_KEY)), None)


def final_for(obj: bpy.types.Object | None) -> bpy.types.Object | None:
    """What Re-extract acts on: ``obj`` itself when it is a final result (a duplicate of
    one too), else its source's final object."""
    if obj is not None and is_result(obj) and obj.get(FINAL_KEY):
        return obj
    return final_object(*source_of(obj)) if obj is not None else None


def stored_path(obj: bpy.types.Object, key: str) -> Path | None:
    """A path kept on a result object; a relative one ("//…") is to the open .blend."""
    value = obj.get(key)
    return Path(bpy.path.abspath(value)) if isinstance(value, str) and value else None


def model_digest(path: str | Path) -> str | None:
    """The SHA-256 of the file ``path`` (MODEL_DIGEST_KEY); None where it cannot be read.
    Of the contents, not the size or time: a refit rewrites a model of the same size, and
    a copied folder keeps its models."""
    try:
        with open(path, "rb") as f:
            return hashlib.file_digest(f, "sha256").hexdigest()
    except OSError:
        return None


def replaced_model(final: bpy.types.Object, model: Path) -> bool:
    """Whether ``model``, the file ``final`` names as its model, is no longer the one its
    fit wrote. A final without the record (an earlier version's) is taken at its word."""
    recorded = final.get(MODEL_DIGEST_KEY)
    return isinstance(recorded, str) and model_digest(model) != recorded


# (object name, key, absolute path) of the values _paths_for_save changed, to put back.
_saved_paths: list[tuple[str, str, str]] = []


@bpy.app.handlers.persistent
def _paths_for_save(filepath: str, *_args: object) -> None:
    """save_pre: in the file, paths inside the .blend's folder become relative to it.

    So a moved project folder (the .blend with its job folders) keeps Re-extract working.
    Paths elsewhere (a job in Blender's user folder) stay absolute: they do not move with
    the .blend. In memory every path stays absolute; see _paths_after_save.
    """
    folder = Path(filepath).resolve().parent
    for obj in bpy.data.objects:
        if obj.library is not None:  # linked from another file: not written into this one
            continue
        for key in PATH_KEYS:
            path = stored_path(obj, key)
            if path is None:
                continue
            path = path.resolve()
            _saved_paths.append((obj.name, key, str(path)))
            # bpy.path.abspath above resolved a relative value against the file it came
            # from; a Save As to another folder rebases it here.
            obj[key] = (bpy.path.relpath(str(path), start=str(folder))
                        if path.is_relative_to(folder) else str(path))


@bpy.app.handlers.persistent
def _paths_after_save(*_args: object) -> None:
    """save_post and save_post_fail: the session keeps absolute paths.

    After a "Save Copy" the session's own file is elsewhere, so a path relative to the copy
    would point at the wrong place in memory.
    """
    for name, key, path in _saved_paths:
        obj = bpy.data.objects.get(name)
        if obj is not None:
            obj[key] = path
    _saved_paths.clear()


def _update_marks(for_saving: bool) -> None:
    """Every marker brought up to date with its source.

    A rename writes nothing on the results, so here the recorded name and library become
    the source's current ones: what a result is found by once its source is deleted. A
    result of an earlier version, marked by name alone, gets the pointer to the source its
    name finds, so that renaming the source no longer loses it. ``for_saving``: a pointer to
    a source that only pointers keep (deleted: see _held_only_by_pointers) is None in the
    file, as deleting the source outright would leave it, so the file does not keep the
    deleted object; the session keeps it (see _pointers_after_save).
    """
    _forget_marks()  # a file just opened has data of its own
    marked = list(_marked())
    held = Counter(p.session_uid for p in map(_pointer, marked) if p is not None)
    for data in marked:
        if data.library is not None:  # linked from another file: not written into this one
            continue
        source = _pointer(data)
        if source is None:
            found = (find_source(*_owner(data))
                     if is_result(data) and SOURCE_OBJECT_KEY not in data else None)
            if found is not None:
                _mark(data, found.name, library_of(found), found)
        elif _held_only_by_pointers(source, held[source.session_uid]):
            if for_saving:
                _cleared_pointers.append((data.session_uid, source.session_uid))
                if is_result(data):
                    _mark(data, source.name, library_of(source), None)
                else:  # a kept copy whose marker the user deleted: only its pointer is left
                    _forget_marks()
                    data[SOURCE_OBJECT_KEY] = None
        elif is_result(data):
            _mark(data, source.name, library_of(source), source)


# (session_uid of the result or collection, which another save handler's rename keeps; of
# its source) of the pointers _marks_for_save cleared in the file, to put back. Blender
# numbers the IDs of every type from one counter, so one uid names one object or collection.
_cleared_pointers: list[tuple[int, int]] = []


@bpy.app.handlers.persistent
def _marks_for_save(*_args: object) -> None:
    """save_pre: the markers in the file, up to date (_update_marks)."""
    _update_marks(for_saving=True)


@bpy.app.handlers.persistent
def _pointers_after_save(*_args: object) -> None:
    """save_post and save_post_fail: the session keeps the pointers to a deleted source.

    Changed outside any undo step, a cleared pointer would stay cleared when an undo brings
    the source back (memory undo keeps the blocks it sees unchanged), and the results would
    no longer be its own.
    """
    if _cleared_pointers:
        _forget_marks()
        by_uid = {d.session_uid: d for d in chain(bpy.data.objects, bpy.data.collections)}
    for data_uid, uid in _cleared_pointers:
        data = by_uid.get(data_uid)
        if data is not None and SOURCE_OBJECT_KEY in data:
            data[SOURCE_OBJECT_KEY] = by_uid.get(uid)
    _cleared_pointers.clear()


@bpy.app.handlers.persistent
def _marks_after_load(*_args: object) -> None:
    """load_post: the opened file's markers, up to date (_update_marks); no record of a fit
    that ran when it was saved (no fit outlives a load)."""
    _update_marks(for_saving=False)
    _unstepped.clear()  # a file opened has no undo history to redo
    for scene in bpy.data.scenes:
        if scene.library is None:
            scene.pop(DELIVERED_KEY, None)


@bpy.app.handlers.persistent
def _before_undo(*_args: object) -> None:
    """undo_pre: at the top of the history, where fits that ended with redo steps to keep
    still wait for their step (_unstepped), the user has made a step since, which took the
    fits' objects: theirs now, they are no longer put back."""
    if _unstepped and not redo_available():
        _end_unstepped()


@bpy.app.handlers.persistent
def _after_undo(*_args: object) -> None:
    """undo_post and redo_post: Blender loaded another state, with data of its own.

    Fits that have ended since it was made: their record goes, as their close removed it
    (a saved file would keep it), and so do their objects in it, which predate their step
    (DELIVERED_KEY): Ctrl+Z past a fit's step takes all of its objects, also those that
    arrived before the step of another fit or of the user. The running fits, and those that
    ended while the user was back in the history, put back what the state predates
    (FitRun.restore); at the top, the latter get their step.

    The markers are brought up to date first (_update_marks): Blender keeps in memory only
    the data it sees unchanged since the state was made, and reads the rest as it was then,
    with the source's name recorded then (a save's, or an older one).
    """
    _update_marks(for_saving=False)
    fits = [*(run for run in _runs.values() if isinstance(run, FitRun)), *_unstepped.values()]
    live = {run.run_id for run in fits}
    ended: set[str] = set()
    for scene in bpy.data.scenes:
        record = scene.get(DELIVERED_KEY) if scene.library is None else None
        if record is not None:
            for run_id in set(record.keys()) - live:
                del record[run_id]
                ended.add(run_id)
            if not record:
                del scene[DELIVERED_KEY]
    if ended:
        _remove_made_by(ended)
    for run in fits:
        run.restore()
    if _unstepped and not redo_available():
        _step_unstepped()


def _remove_made_by(run_ids: set[str]) -> None:
    """Remove the objects these runs made, and the collections they made that are left
    empty; not one the user renamed or is editing (see FitRun._add_object), their own."""
    def made(data: bpy.types.ID) -> bool:
        run_id = data.get(RUN_KEY)
        return data.library is None and isinstance(run_id, str) and run_id in run_ids

    for obj in [o for o in bpy.data.objects if made(o)]:
        if obj.mode != "EDIT" and not _renamed(obj):
            remove_object(obj)
    for collection in [c for c in bpy.data.collections if made(c)]:
        if not collection.all_objects and not collection.children:
            _forget_marks()
            bpy.data.collections.remove(collection)


def _end_unstepped() -> list[FitRun]:
    """Empty _unstepped and return what it held; the panel says that the results held back
    from a state without their source (FitRun.absent) no longer wait."""
    fits = list(_unstepped.values())
    _unstepped.clear()
    for run in fits:
        if run.absent:
            run._show_end()
    return fits


def _step_unstepped() -> None:
    """The fits that ended while the user was back in the undo history get their steps, in
    the order they ended, now that the history's top is reached. Each step holds the record
    of the fits whose steps follow, so that an undo to it takes their objects (_after_undo).
    """
    fits = [run for run in _end_unstepped() if run.changed and not run.absent]
    for run in fits[1:]:
        run._record(tuple(_delivery(stage) for stage, *_ in run.imported))
    for run in fits:
        run._record(None)
        push_undo(f"fit of {run.ref[0]}")


@bpy.app.handlers.persistent
def _marks_changed(_scene: bpy.types.Scene, depsgraph: bpy.types.Depsgraph) -> None:
    """depsgraph_update_post: the walk is forgotten where an update shows what a lookup
    cannot: a marked object or collection made since (a copy of a result), a marked one
    whose owner changed, or a source renamed. The others that existed then (the ones a
    scene is full of, moved, edited) are not looked at: they would cost every update for
    the rest of the session."""
    marks = _marks
    if marks is None:
        return
    for update in depsgraph.updates:
        data = update.id.original  # the evaluated copy has a session_uid of its own: 0
        uid = data.session_uid  # unique among all data, not only among one type's
        if uid > marks.newest:  # made since the walk
            changed = (isinstance(data, (bpy.types.Object, bpy.types.Collection))
                       and (SOURCE_KEY in data or SOURCE_OBJECT_KEY in data))
        elif uid in marks.owners:
            changed = (_owner(data) if is_result(data) else None) != marks.owners[uid]
        else:
            changed = False
        if changed or marks.sources.get(uid, data.name) != data.name:
            _forget_marks()
            return


_HANDLERS = ((bpy.app.handlers.save_pre, _paths_for_save),
             (bpy.app.handlers.save_pre, _marks_for_save),
             (bpy.app.handlers.save_post, _paths_after_save),
             (bpy.app.handlers.save_post, _pointers_after_save),
             (bpy.app.handlers.save_post_fail, _paths_after_save),
             (bpy.app.handlers.save_post_fail, _pointers_after_save),
             (bpy.app.handlers.load_post, _marks_after_load),
             (bpy.app.handlers.undo_pre, _before_undo),
             (bpy.app.handlers.undo_post, _after_undo),
             (bpy.app.handlers.redo_post, _after_undo),
             (bpy.app.handlers.depsgraph_update_post, _marks_changed))


def register() -> None:
    for handlers, handler in _HANDLERS:
        if handler not in handlers:
            handlers.append(handler)


def unregister() -> None:
    for handlers, handler in _HANDLERS:
        if handler in handlers:
            handlers.remove(handler)
    _unstepped.clear()


class ExtractRun:
    """Re-extract: when the worker succeeds, the final object's mesh is swapped in place, as
    one undo step; not where that step would delete the user's redo steps (see close)."""

    def __init__(self, final: bpy.types.Object, out: Path, resolution: int) -> None:
        self.object_name = final.name
        self.seen = (final.name, library_of(final))
        self.uid = final.session_uid
        self.ref = source_of(final)
        self.key = job_key(final)
        self.out = out
        # An earlier Re-extract's mesh at this resolution, left there: no sign of this one.
        self.found = file_stamp(out)
        self.resolution = resolution
        self.error = ""
        self.outcome: Outcome | None = None  # once it has ended (close)
        _runs[self.key] = self
        _ended.pop(self.key, None)
        item = properties.progress(self.key, create=True)
        item.label = self.ref[0]
        item.kind, item.running, item.error, item.warning = "extract", True, "", ""
        item.status = f"Re-extracting at {resolution}³…"

    def owner(self) -> tuple[str, str]:
        """What the results of the final object's source are found by (see FitRun.owner)."""
        final = find_by_uid(self.uid, self.seen)
        return self.ref if final is None else source_of(final)

    def handle_line(self, line: str) -> None:
        event = parse_event(line)
        if event is not None and event["event"] == "error":
            self.error = event.get("message", "unknown error")

    def ended(self) -> bool:
        """Whether the worker wrote its mesh (its only way of saying it finished)."""
        return self.out.is_file() and file_stamp(self.out) != self.found

    def close(self, error: str, cancelled: bool) -> None:
        _runs.pop(self.key, None)
        _ended[self.key] = self
        item = properties.progress(self.key, create=True)
        item.running = False
        obj = find_by_uid(self.uid, self.seen)
        self.outcome = Outcome.FAILED
        ready = not (cancelled or self.error or error) and obj is not None
        if ready and obj.mode == "EDIT":
            # It entered Edit Mode while the worker ran: leaving it would write the old mesh
            # back over the new one, under the new resolution's label.
            self.error = (f"{obj.name} is in Edit Mode, so its mesh is unchanged; the "
                          f"{self.resolution}³ mesh is in {self.out} (leave Edit Mode and "
                          "Re-extract again to use it)")
            item.status, item.error = "Not applied", self.error
        elif ready and self.ended() and redo_available():
            # The user is back in the undo history: the swap's step would delete their redo
            # steps, and a swap without one would vanish at the next undo or redo. A fit's
            # objects wait for their step (FitRun.close), as training is long to redo;
            # meshing again is not.
            self.error = (f"{obj.name}'s mesh is unchanged, so that your redo steps stay (you "
                          "went back in the undo history while it re-extracted); the "
                          f"{self.resolution}³ mesh is in {self.out} (Re-extract again to use "
                          "it)")
            item.status, item.error = "Not applied", self.error
        elif ready and self.ended():
            replace_mesh(obj, self.out, self.resolution)
            push_undo(f"{obj.name} at {self.resolution}³")
            self.outcome = Outcome.FINISHED
            item.status, item.error = f"Re-extracted at {self.resolution}³", ""
        elif cancelled:
            self.outcome = Outcome.CANCELLED
            item.status, item.error = "Cancelled", ""
        else:
            self.error = (self.error or error or (f"{self.object_name} is gone" if obj is None
                                                   else "the worker wrote no mesh"))
            item.status, item.error = "Failed", self.error
