"""Blender data in and out: the source mesh to a file, worker events to objects.

Only names are kept between events, never bpy references: the user may delete or rename
things while a fit runs, and a stale reference crashes Blender where a name lookup just
misses.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import bpy
import numpy as np
from mathutils import Matrix, Vector

from ..core.errors import UserError
from ..core.mesh import Mesh, check_mesh
from ..core.ply import read_ply
from . import properties

# Custom property keys on result objects (the contract's names).
STAGE_KEYS = ("layers", "epsilon", "lambda", "steps", "loss", "chamfer_x1e3")
SOURCE_KEY = "curriculum_sdf_source"
STAGE_KEY = "curriculum_sdf_stage"
FINAL_KEY = "curriculum_sdf_final"
MODEL_KEY = "curriculum_sdf_model"
REPORT_KEY = "curriculum_sdf_report"
# Keys holding file paths: relative to the .blend in a saved file (see _paths_for_save).
PATH_KEYS = (MODEL_KEY, REPORT_KEY)
# What the final object's own mesh is measured by; a re-extracted mesh has no measurement.
METRIC_KEYS = ("chamfer_x1e3",)


def collection_name(source_name: str) -> str:
    return f"Curriculum SDF: {source_name}"


def stage_object_name(source_name: str, stage: int | None) -> str:
    return f"{source_name} · final" if stage is None else f"{source_name} · stage {stage}"


def type_phrase(obj: bpy.types.Object) -> str:
    """The object's type as Blender names it, with its article: "a camera", "an empty"."""
    name = obj.bl_rna.properties["type"].enum_items[obj.type].name.lower()
    return f"{'an' if name[0] in 'aeiou' else 'a'} {name}"


def source_mesh(context: bpy.types.Context, source: bpy.types.Object) -> Mesh:
    """The evaluated mesh (modifiers applied, triangulated, local space), checked.

    Raises UserError, in one line, for anything that cannot be fitted; the source object
    and its mesh are only read.
    """
    if source.type != "MESH":
        raise UserError(f"{source.name} is {type_phrase(source)}, not a mesh")
    if abs(source.matrix_world.determinant()) < 1e-12:
        raise UserError(f"{source.name} has zero scale")
    evaluated = source.evaluated_get(context.evaluated_depsgraph_get())
    mesh = evaluated.to_mesh()
    try:
        mesh.calc_loop_triangles()
        vertices = np.empty(len(mesh.vertices) * 3, dtype=np.float64)
        mesh.vertices.foreach_get("co", vertices)
        faces = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int64)
        mesh.loop_triangles.foreach_get("vertices", faces)
    finally:
        evaluated.to_mesh_clear()
    return check_mesh(vertices.reshape(-1, 3), faces.reshape(-1, 3), source.name)


def evaluated_face_count(context: bpy.types.Context, source: bpy.types.Object) -> int:
    """Faces of the mesh a fit uses (modifiers applied), not of the base mesh."""
    return len(source.evaluated_get(context.evaluated_depsgraph_get()).data.polygons)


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


def world_width(source: bpy.types.Object) -> float:
    """Extent of the source's world-space bounding box along X (the side-by-side spacing)."""
    xs = [(source.matrix_world @ Vector(corner)).x for corner in source.bound_box]
    return max(xs) - min(xs)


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

    ``error`` is the worker's own one-line message when it sent one.
    """

    def __init__(self, source: bpy.types.Object, scene: bpy.types.Scene, layout: str) -> None:
        self.source_name = source.name
        self.scene_name = scene.name
        self.layout = layout
        # Last known transform: objects created after the source is deleted still line up.
        self.matrix = source.matrix_world.copy()
        self.width = world_width(source)
        self.stages: dict[int, dict[str, Any]] = {}
        self.error = ""
        self.finished = False
        self.cancelled = False
        item = properties.progress(self.source_name, create=True)
        item.kind, item.running, item.error, item.status = "fit", True, "", "Starting…"
        item.done_steps = item.total_steps = item.stage = item.stages = 0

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
        item = properties.progress(self.source_name, create=True)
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
                push_undo(self._add_object(event["stage"], event["mesh"], event).name)
            else:  # an early, coarse stage may not have found the zero level yet
                item.status = f"Stage {event['stage']}: no surface yet"
        elif kind == "finished":
            self.finished = True
            item.done_steps = item.total_steps
            if event.get("final_mesh"):
                # The last stage's settings, with the final mesh's own resolution and metrics.
                last = self.stages[max(self.stages)] if self.stages else {}
                info = {**last, **event.get("final", {})}
                final = self._add_object(None, event["final_mesh"], info)
                final["resolution"] = info["resolution"]
                final[MODEL_KEY] = event["model"]
                final[REPORT_KEY] = event["report"]
                push_undo(final.name)
        elif kind == "cancelled":  # the worker was stopped by a signal of its own (Ctrl+C)
            self.cancelled = True
        elif kind == "error":
            self.error = event.get("message", "unknown error")

    def close(self, error: str, cancelled: bool) -> None:
        """The worker has exited: leave a one-line outcome in the progress entry."""
        item = properties.progress(self.source_name, create=True)
        item.running = False
        if cancelled or self.cancelled:
            item.status, item.error = "Cancelled", ""
        elif self.error or error:
            item.status, item.error = "Failed", self.error or error
        else:
            item.status, item.error = "Finished" if self.finished else "Stopped", ""

    def _collection(self) -> bpy.types.Collection:
        name = collection_name(self.source_name)
        collection = bpy.data.collections.get(name) or bpy.data.collections.new(name)
        scene = bpy.data.scenes.get(self.scene_name) or bpy.context.scene
        if collection.name not in scene.collection.children:
            scene.collection.children.link(collection)
        return collection

    def _placement(self, stage: int | None) -> Matrix:
        source = bpy.data.objects.get(self.source_name)
        if source is not None:
            self.matrix = source.matrix_world.copy()
        if self.layout != "SIDE_BY_SIDE":
            return self.matrix
        k = stage if stage is not None else max(self.stages, default=0) + 1
        return Matrix.Translation((self.width * k, 0.0, 0.0)) @ self.matrix

    def _add_object(self, stage: int | None, ply: str, info: dict[str, Any]) -> bpy.types.Object:
        """Create (or replace a previous run's) result object for ``stage`` (None = final)."""
        name = stage_object_name(self.source_name, stage)
        collection = self._collection()
        old = bpy.data.objects.get(name)
        if old is not None and old.get(SOURCE_KEY) == self.source_name:
            remove_object(old)
        obj = bpy.data.objects.new(name, mesh_from_ply(ply, name))
        collection.objects.link(obj)
        obj.matrix_world = self._placement(stage)
        obj[SOURCE_KEY] = self.source_name
        obj[STAGE_KEY] = int(info.get("stage", stage or 0))
        for key in STAGE_KEYS:
            if info.get(key) is not None:
                obj[key] = info[key]
        if stage is None:
            obj[FINAL_KEY] = True
        return obj


def push_undo(what: str) -> None:
    """Make an import its own undo step.

    Objects added from a timer belong to no step, so undoing anything done after them
    would go back to a state before them, and imported stages would silently vanish.
    """
    if bpy.ops.ed.undo_push.poll():  # no undo stack in some background sessions
        bpy.ops.ed.undo_push(message=f"Curriculum SDF: {what}")


def remove_object(obj: bpy.types.Object) -> None:
    mesh = obj.data
    bpy.data.objects.remove(obj)
    if mesh is not None and mesh.users == 0:
        bpy.data.meshes.remove(mesh)


def replace_mesh(obj: bpy.types.Object, ply: str | Path, resolution: int) -> None:
    """Swap ``obj``'s mesh for the one in ``ply`` (Re-extract), keeping object and transform."""
    old = obj.data
    obj.data = mesh_from_ply(ply, obj.name)
    obj["resolution"] = resolution
    for key in METRIC_KEYS:  # they measured the mesh just replaced
        if key in obj:
            del obj[key]
    if old.users == 0:
        bpy.data.meshes.remove(old)


def result_objects(source_name: str) -> list[bpy.types.Object]:
    """This source's stage objects (final excluded), in stage order."""
    found = [o for o in bpy.data.objects
             if o.get(SOURCE_KEY) == source_name and not o.get(FINAL_KEY)
             and o.get(STAGE_KEY) is not None]
    return sorted(found, key=lambda o: o[STAGE_KEY])


def final_object(source_name: str) -> bpy.types.Object | None:
    return next((o for o in bpy.data.objects
                 if o.get(SOURCE_KEY) == source_name and o.get(FINAL_KEY)), None)


def stored_path(obj: bpy.types.Object, key: str) -> Path | None:
    """A path kept on a result object; a relative one ("//…") is to the open .blend."""
    value = obj.get(key)
    return Path(bpy.path.abspath(value)) if isinstance(value, str) and value else None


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


_HANDLERS = ((bpy.app.handlers.save_pre, _paths_for_save),
             (bpy.app.handlers.save_post, _paths_after_save),
             (bpy.app.handlers.save_post_fail, _paths_after_save))


def register() -> None:
    for handlers, handler in _HANDLERS:
        if handler not in handlers:
            handlers.append(handler)


def unregister() -> None:
    for handlers, handler in _HANDLERS:
        if handler in handlers:
            handlers.remove(handler)


def source_name_of(obj: bpy.types.Object | None) -> str:
    """The source an object belongs to: itself, or the one a result object came from."""
    if obj is None:
        return ""
    return obj.get(SOURCE_KEY) or obj.name


class ExtractRun:
    """Re-extract: when the worker succeeds, the final object's mesh is swapped in place."""

    def __init__(self, final: bpy.types.Object, out: Path, resolution: int) -> None:
        self.object_name = final.name
        self.source_name = final[SOURCE_KEY]
        self.out = out
        self.resolution = resolution
        self.error = ""
        item = properties.progress(self.source_name, create=True)
        item.kind, item.running, item.error = "extract", True, ""
        item.status = f"Re-extracting at {resolution}³…"

    def handle_line(self, line: str) -> None:
        event = parse_event(line)
        if event is not None and event["event"] == "error":
            self.error = event.get("message", "unknown error")

    def close(self, error: str, cancelled: bool) -> None:
        item = properties.progress(self.source_name, create=True)
        item.running = False
        obj = bpy.data.objects.get(self.object_name)
        if not (cancelled or self.error or error) and obj is not None and self.out.is_file():
            replace_mesh(obj, self.out, self.resolution)
            push_undo(f"{obj.name} at {self.resolution}³")
            item.status, item.error = f"Re-extracted at {self.resolution}³", ""
        elif cancelled:
            item.status, item.error = "Cancelled", ""
        else:
            self.error = self.error or error or f"{self.object_name} is gone"
            item.status, item.error = "Failed", self.error
