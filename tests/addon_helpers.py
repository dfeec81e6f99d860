"""What the Blender tests share: scene objects made without operators, the add-on's progress
entries, its timer ticked by hand, and its panel drawn into a stub layout.

bpy as a module has no event loop: timers never fire and panels are never drawn, so the
tests call ``jobs.tick`` themselves and read what a panel would show from the stub.
"""

from __future__ import annotations

import time
from pathlib import Path
from types import ModuleType, SimpleNamespace

import numpy as np
import pytest

from .conftest import ADDON_MODULE

bpy = pytest.importorskip("bpy")
bmesh = pytest.importorskip("bmesh")  # bpy makes it


class StubLayout:
    """Records what a draw() call puts on screen; every sub-layout is another stub."""

    def __init__(self, texts: list[str] | None = None) -> None:
        self.texts = [] if texts is None else texts

    def __getattr__(self, name: str):
        def call(*args, **kwargs):
            text = kwargs.get("text")
            if text:
                self.texts.append(text)
            return StubLayout(self.texts)

        return call


def draw_panel(addon: ModuleType) -> list[str]:
    layout = StubLayout()
    addon.addon.panel.VIEW3D_PT_curriculum_sdf.draw(SimpleNamespace(layout=layout), bpy.context)
    return layout.texts


def source_vertices(obj) -> np.ndarray:
    co = np.empty(len(obj.data.vertices) * 3)
    obj.data.vertices.foreach_get("co", co)
    return co


def progress(name: str):
    """The progress entry of the job of the source named ``name`` (entries are keyed by a
    session id, so that a rename does not lose the job)."""
    return next(i for i in bpy.context.window_manager.curriculum_sdf.jobs if i.label == name)


def result(name: str):
    return bpy.data.objects.get(name)


def tick_until(addon: ModuleType, done, timeout: float = 120.0) -> None:
    """Call the add-on's timer function like Blender would, until ``done()``."""
    deadline = time.monotonic() + timeout
    while not done():
        assert time.monotonic() < deadline, "timed out waiting for the worker"
        addon.addon.jobs.tick()
        time.sleep(0.05)


def set_training_python(addon: ModuleType, path: str) -> None:
    prefs = bpy.context.preferences.addons[ADDON_MODULE].preferences
    prefs.python_path = path  # its update callback forgets the cached status


def monkey(name: str, collection=None) -> bpy.types.Object:
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_monkey(bm)
    bm.to_mesh(mesh)
    bm.free()
    obj = bpy.data.objects.new(name, mesh)
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


def activate(obj) -> None:
    bpy.context.view_layer.objects.active = obj


def fake_final(source_name: str, model: Path) -> bpy.types.Object:
    """A result object as a fit leaves it, without fitting."""
    obj = monkey(f"{source_name} · final")
    obj["curriculum_sdf_source"], obj["curriculum_sdf_stage"] = source_name, 2
    obj["curriculum_sdf_final"], obj["curriculum_sdf_model"] = True, str(model)
    return obj


def curve_with_depth(name: str) -> bpy.types.ID:
    """A 3D Bézier curve with a bevel depth (a tube), not linked to any object."""
    data = bpy.data.curves.new(name, "CURVE")
    data.dimensions, data.bevel_depth = "3D", 0.3
    spline = data.splines.new("BEZIER")
    spline.bezier_points.add(1)
    spline.bezier_points[1].co = (2.0, 0.5, 0.5)
    for point in spline.bezier_points:
        point.handle_left_type = point.handle_right_type = "AUTO"
    return data


def text_with_depth(name: str) -> bpy.types.ID:
    """Text "Hi", extruded."""
    data = bpy.data.curves.new(name, "FONT")
    data.body, data.extrude = "Hi", 0.2
    return data


def capsule_metaball(name: str) -> bpy.types.ID:
    """A metaball of one capsule element."""
    data = bpy.data.metaballs.new(name)
    element = data.elements.new(type="CAPSULE")
    element.radius, element.size_x = 0.6, 1.0
    return data


def UserErrorType(addon):
    return addon.core.errors.UserError


def mesh_object(name: str, vertices, faces, edges=()) -> bpy.types.Object:
    """A linked, active, selected mesh object."""
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(v) for v in vertices], list(edges), [tuple(f) for f in faces])
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    return obj


def cube(name: str, size: float = 2.0) -> bpy.types.Object:
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=size)
    bm.to_mesh(mesh)
    bm.free()
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def save_preset(name: str) -> str:
    """The report of Save Preset: its INFO line, or its error's."""
    from contextlib import redirect_stdout
    from io import StringIO

    said = StringIO()
    try:
        with redirect_stdout(said):  # bpy.ops echoes an operator's reports to stdout
            assert bpy.ops.scene.curriculum_sdf_preset_save(name=name) == {"FINISHED"}
    except RuntimeError as exc:
        return str(exc).strip()
    return said.getvalue().strip()


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    from curriculum_sdf.core.ply import write_ply as write

    write(path, vertices, faces)


def tetra(path: Path) -> str:
    write_ply(path, np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]),
              np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    return str(path)


def feed(run, ply: str, *stages: int, final: bool = False) -> None:
    """The worker's events for finished stages (and the final mesh)."""
    for k in stages:
        run.apply({"event": "stage_finished", "stage": k, "stages": 2, "mesh": ply,
                   "chamfer_x1e3": float(k)})
    if final:
        run.apply({"event": "finished", "final_mesh": ply, "model": ply, "report": ply,
                   "final": {"resolution": 32}})


def fitted(addon: ModuleType, source, ply: str) -> None:
    """A finished two-stage fit of ``source``, its worker's events fed by hand."""
    run = addon.addon.results.FitRun(source, bpy.context.scene, "OVERLAY")
    feed(run, ply, 1, 2, final=True)
    run.close("", cancelled=False)


def marked_names(addon: ModuleType) -> list[str]:
    is_result = addon.addon.results.is_result
    return sorted(d.name for d in (*bpy.data.objects, *bpy.data.collections) if is_result(d))
