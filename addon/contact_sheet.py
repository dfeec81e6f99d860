"""Contact sheet: the source and every curriculum stage side by side, rendered by Blender.

Everything happens in a temporary scene holding copies of the objects (copies share the
mesh data, so nothing is duplicated in memory), a camera, labels and a world; the scene and
all of it are removed afterwards, so the user's scene, objects, transforms and visibility
are exactly as they were. Workbench renders headless (no window, no GPU needed).

Layout: one row per source; columns are the source, then stage 1..N. Labels are Text
objects under each mesh: rendered by Blender itself, with its own font (ε, λ and ³ included),
which is more dependable than rasterising text with whatever Python packages Blender has.
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path

import bpy
import numpy as np
from mathutils import Euler, Matrix, Vector

from ..core.errors import UserError
from ..core.fileutil import atomic_path
from . import results
from .source import evaluated_face_count, evaluated_mesh

# Nothing to register: run_fit.py calls render() directly.
CLASSES: list[type] = []

# What Blender prints on stderr while Workbench renders on a machine without a display,
# the sheet rendered all the same: a first run's only output that looked like a failure.
_HARMLESS_NOISE = b"EGL Error (0x3009): EGL_BAD_MATCH"

WIDTH = 1600  # pixels for up to MAX_COLUMNS panels; more panels get MIN_PANEL_WIDTH each
MAX_COLUMNS = 8
MIN_PANEL_WIDTH = WIDTH // MAX_COLUMNS
PANEL_ASPECT = 1.3  # panel height / width: the mesh plus four lines of label
MAX_PANEL_HEIGHT = 800

# Seen from the front (-Y, where Blender's Suzanne looks), a little from above and the right:
# a pure front view hides depth, which is what the later stages add.
VIEW = Euler((math.radians(75.0), 0.0, math.radians(25.0)), "XYZ")
BACKGROUND = (0.96, 0.96, 0.95)
SOURCE_COLOR = (0.62, 0.62, 0.62, 1.0)
STAGE_COLOR = (0.85, 0.52, 0.25, 1.0)
TEXT_COLOR = (0.08, 0.08, 0.08, 1.0)
MARGIN = 1.18  # panel width / widest mesh, as seen by the camera
LABEL_SIZE = 0.075  # text height / panel width
LABEL_LINES = 4
# The last 12 bytes of every PNG: the empty IEND chunk and its CRC.
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"


@dataclass(frozen=True)
class Panel:
    obj: bpy.types.Object | None  # None: a stage that found no surface
    label: str
    color: tuple[float, float, float, float]


def sheet_size(rows: int, columns: int) -> tuple[int, int]:
    """Image size in pixels: 1600 wide for up to 8 panels a row, panels 1.3 times as tall."""
    width = max(WIDTH, MIN_PANEL_WIDTH * columns)
    panel_height = min(round(width / columns * PANEL_ASPECT), MAX_PANEL_HEIGHT)
    return width, 2 * ((rows * panel_height + 1) // 2)


def _number(value: object, spec: str = "g") -> str:
    return "–" if value is None else format(value, spec)


def stage_label(obj: bpy.types.Object | None, info: dict, stages: int) -> str:
    """Stage k/N, ε and λ, layers, Chamfer ×10³ (the result object's custom properties)."""
    values = {**info, **({key: obj.get(key) for key in results.STAGE_KEYS} if obj else {})}
    lines = [
        f"stage {info['index']}/{stages}",
        f"ε {_number(values.get('epsilon'))} · λ {_number(values.get('lambda'))}",
        f"{values.get('layers')} layers",
        "no surface" if obj is None
        else f"Chamfer×10³ {_number(values.get('chamfer_x1e3'), '.3f')}",
    ]
    return "\n".join(lines)


def panels_of(source: bpy.types.Object | str) -> list[Panel]:
    """The source (an object, or a local object's name), then one panel per stage of its
    latest fit (from report.json when known)."""
    if isinstance(source, str):
        name = source
        source = results.find_source(name)
        if source is None:
            raise UserError(f"contact sheet: no object named {name!r}")
    ref = results.source_of(source)
    source_name = source.name
    # The faces the fit used: a Subdivision modifier's, not the base mesh's.
    faces = evaluated_face_count(bpy.context, source)
    panels = [Panel(source, f"source\n{source_name}\n{faces:,} faces", SOURCE_COLOR)]
    objects = {o[results.STAGE_KEY]: o for o in results.result_objects(*ref)}
    final = results.final_object(*ref)
    report = results.stored_path(final, results.REPORT_KEY) if final else None
    if report is not None and report.is_file():
        # The report also lists stages that found no surface (and so made no object).
        stages = json.loads(report.read_text(encoding="utf-8"))["stages"]
    else:
        stages = [{"index": k} for k in sorted(objects)]
    if not stages:
        raise UserError(f"contact sheet: {source_name} has no fitted stages")
    for info in stages:
        obj = objects.get(info["index"])
        panels.append(Panel(obj, stage_label(obj, info, len(stages)), STAGE_COLOR))
    return panels


def _extent(mesh: bpy.types.Mesh, basis: Matrix, right: Vector, up: Vector
            ) -> tuple[Vector, float, float]:
    """Centre (object space) of the box around the vertices faces use, and its width and
    height as the camera sees them. A loose vertex is no part of what was fitted (Blender's
    STL import leaves one for each zero-area triangle it drops), and one far off made every
    panel a dot."""
    index = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", index)
    positions = np.empty(3 * len(mesh.vertices))
    mesh.vertices.foreach_get("co", positions)
    positions = positions.reshape(-1, 3)
    # A mesh with no faces (a source edited since its fit) is framed on what it has.
    used = positions[np.unique(index)] if len(index) else positions
    lo, hi = (used.min(axis=0), used.max(axis=0)) if len(used) else (np.zeros(3), np.zeros(3))
    corners = [basis @ Vector((x, y, z)) for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
               for z in (lo[2], hi[2])]
    xs = [c.dot(right) for c in corners]
    ys = [c.dot(up) for c in corners]
    return Vector((lo + hi) / 2.0), max(xs) - min(xs), max(ys) - min(ys)


def render(sources: Sequence[bpy.types.Object | str], path: str | Path,
           stopped: Callable[[], bool] = lambda: False) -> tuple[int, int]:
    """Render the contact sheet of ``sources`` (one row each) to PNG ``path``.

    Returns the image size. The file is written atomically; the user's data is untouched.
    ``stopped`` is asked once the image is written, before it replaces ``path``: a stop
    asked for meanwhile (which a caller defers while Blender runs Python of its own) raises
    KeyboardInterrupt there, and leaves ``path`` as it was.
    """
    rows = [panels_of(source) for source in sources]
    columns = max(len(row) for row in rows)
    width, height = sheet_size(len(rows), columns)
    scene = bpy.data.scenes.new("Curriculum SDF contact sheet")
    made: list[bpy.types.ID] = []
    try:
        _build(scene, rows, columns, width / height, made)
        _setup_render(scene, width, height, made)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            with _without_lines(_HARMLESS_NOISE):
                bpy.ops.render.render(scene=scene.name)
        except RuntimeError as exc:
            raise UserError(f"contact sheet: Blender could not render: "
                            f"{str(exc).strip().splitlines()[-1]}") from None
        with atomic_path(path) as tmp:
            # save_render: the scene's PNG settings, and no "Saved: <temporary name>" line.
            bpy.data.images["Render Result"].save_render(tmp, scene=scene)
            # It reports no error for a file a write cut short (a full disk, a file size
            # limit); a PNG ends with its IEND chunk.
            with open(tmp, "rb") as png:
                png.seek(max(0, os.path.getsize(tmp) - len(_PNG_END)))
                if png.read() != _PNG_END:
                    raise UserError("the image came out cut short; is the disk full?")
            if stopped():  # the temporary file goes, not in its place
                raise KeyboardInterrupt
    finally:
        _remove(scene, made)
    return width, height


def _build(scene: bpy.types.Scene, rows: list[list[Panel]], columns: int, aspect: float,
           made: list[bpy.types.ID]) -> None:
    """Copies laid out on a grid in the camera's image plane, labels below, the camera."""
    view = VIEW.to_matrix()
    right, up, back = view.col[0], view.col[1], view.col[2]
    copies = [[_copy(p) if p.obj else None for p in row] for row in rows]
    made += [id_ for row in copies for copy in row if copy for id_ in (copy, copy.data)]
    # Every copy keeps its object's rotation, scale and shear, so it looks as in the scene.
    extents = [[_extent(copy.data, p.obj.matrix_world.to_3x3(), right, up) if copy else None
                for p, copy in zip(row, row_copies, strict=True)]
               for row, row_copies in zip(rows, copies, strict=True)]
    sizes = [e for row in extents for e in row if e]
    panel_w = MARGIN * max(max(w, h / PANEL_ASPECT) for _, w, h in sizes)
    mesh_h = max(h for _, _, h in sizes)
    text_size = LABEL_SIZE * panel_w
    gap = 0.15 * text_size * LABEL_LINES
    row_h = mesh_h + gap + 1.25 * text_size * LABEL_LINES + gap
    for r, (row, row_copies, row_extents) in enumerate(zip(rows, copies, extents,
                                                           strict=True)):
        for c, (panel, copy, extent) in enumerate(zip(row, row_copies, row_extents,
                                                      strict=True)):
            # Mesh centres on a line per row; labels hang below the tallest mesh's bottom.
            centre = right * (c * panel_w) - up * (r * row_h)
            if copy is not None:
                copy.color = panel.color
                basis = panel.obj.matrix_world.to_3x3()
                # A mesh of its own: a sheared source's shear, which an unparented object
                # cannot hold, goes into it as into the results' (results.place).
                results.place(copy,
                              Matrix.Translation(centre - basis @ extent[0]) @ basis.to_4x4())
                scene.collection.objects.link(copy)
            _label(scene, panel.label, centre - up * (mesh_h / 2 + gap), view, text_size,
                   made)
    cols_w, rows_h = columns * panel_w, len(rows) * row_h
    middle = (right * ((columns - 1) * panel_w / 2)
              - up * ((len(rows) - 1) * row_h / 2 + (row_h - mesh_h) / 2 - gap / 2))
    camera_data = bpy.data.cameras.new("Curriculum SDF contact sheet")
    made.append(camera_data)
    camera_data.type = "ORTHO"
    camera_data.sensor_fit = "HORIZONTAL"
    camera_data.ortho_scale = max(cols_w, rows_h * aspect)
    distance = 10.0 * max(cols_w, rows_h)
    camera_data.clip_start, camera_data.clip_end = distance / 100.0, distance * 2.0
    camera = bpy.data.objects.new("Curriculum SDF contact sheet camera", camera_data)
    made.append(camera)
    camera.matrix_world = Matrix.Translation(middle + back * distance) @ view.to_4x4()
    scene.collection.objects.link(camera)
    scene.camera = camera


def _copy(panel: Panel) -> bpy.types.Object:
    """A new, unparented object with a new mesh that shows ``panel``'s object."""
    if panel.color is SOURCE_COLOR:
        # What was fitted, as a mesh whatever the source's type (a curve, text or metaball
        # cannot take a shear), and without the modifiers: on a moved copy they would be
        # evaluated again against operands that stay put (a Boolean's cutter).
        name = panel.obj.name
        return bpy.data.objects.new(name, evaluated_mesh(bpy.context, panel.obj, name))
    copy = panel.obj.copy()
    # Marching-cubes facets shaded flat read as noise; the smooth normals go on a temporary
    # copy of the mesh, never on the result itself.
    copy.data = panel.obj.data.copy()
    copy.data.shade_smooth()
    copy.parent = None
    copy.constraints.clear()
    copy.animation_data_clear()
    copy.hide_render = copy.hide_viewport = False
    return copy


def _label(scene: bpy.types.Scene, text: str, top: Vector, view: Matrix, size: float,
           made: list[bpy.types.ID]) -> None:
    curve = bpy.data.curves.new("Curriculum SDF label", type="FONT")
    made.append(curve)
    curve.body = text
    curve.size = size
    curve.align_x, curve.align_y = "CENTER", "TOP"
    label = bpy.data.objects.new("Curriculum SDF label", curve)
    made.append(label)
    label.color = TEXT_COLOR
    # Facing the camera: the text's plane is the camera's image plane.
    label.matrix_world = Matrix.Translation(top) @ view.to_4x4()
    scene.collection.objects.link(label)


@contextmanager
def _without_lines(prefix: bytes) -> Iterator[None]:
    """Pass on what this process writes to its stderr (fd 2, which Blender's C code writes
    to) during the block, less the lines that start with ``prefix``."""
    with suppress(AttributeError, OSError, ValueError):  # none (2>&-), or its reader gone
        sys.stderr.flush()
    try:
        stderr = os.dup(2)
    except OSError:  # no stderr at all: nothing to filter
        yield
        return
    read, write = os.pipe()
    os.dup2(write, 2)
    os.close(write)

    def pass_on() -> None:
        gone = False
        with open(read, "rb") as lines:
            for line in lines:
                if not (gone or line.startswith(prefix)):
                    try:
                        os.write(stderr, line)
                    except OSError:  # stderr's reader went away: read on, or writers wait
                        gone = True

    # A daemon: should a child of the render hold the pipe open, this process still ends.
    passer = threading.Thread(target=pass_on, daemon=True)
    passer.start()
    try:
        yield
    finally:
        with suppress(AttributeError, OSError, ValueError):
            sys.stderr.flush()
        os.dup2(stderr, 2)  # the pipe's last writer closed: pass_on reads to its end
        passer.join(timeout=5)
        os.close(stderr)


def _setup_render(scene: bpy.types.Scene, width: int, height: int,
                  made: list[bpy.types.ID]) -> None:
    world = bpy.data.worlds.new("Curriculum SDF contact sheet")
    made.append(world)
    world.color = BACKGROUND
    scene.world = world
    render_settings = scene.render
    render_settings.engine = "BLENDER_WORKBENCH"
    render_settings.resolution_x, render_settings.resolution_y = width, height
    render_settings.resolution_percentage = 100
    render_settings.film_transparent = False
    render_settings.image_settings.file_format = "PNG"
    render_settings.image_settings.color_mode = "RGB"
    # "Standard" keeps the background and the colours as given (AgX would wash them out).
    scene.view_settings.view_transform = "Standard"
    shading = scene.display.shading
    shading.light = "STUDIO"
    shading.color_type = "OBJECT"
    # No cavity: on marching-cubes triangles its ridges and valleys read as wood grain.
    shading.show_object_outline = True


def _remove(scene: bpy.types.Scene, made: list[bpy.types.ID]) -> None:
    """Delete the temporary scene and everything made for it (objects before their data)."""
    bpy.data.scenes.remove(scene)
    for datablock in made:
        if isinstance(datablock, bpy.types.Object):
            bpy.data.objects.remove(datablock)
    for datablock in made:
        if isinstance(datablock, bpy.types.Curve):
            bpy.data.curves.remove(datablock)
        elif isinstance(datablock, bpy.types.Camera):
            bpy.data.cameras.remove(datablock)
        elif isinstance(datablock, bpy.types.Mesh):
            bpy.data.meshes.remove(datablock)
        elif isinstance(datablock, bpy.types.World):
            bpy.data.worlds.remove(datablock)
