"""The "SDF" sidebar tab: preset and schedule, settings, Fit/Cancel, progress, results."""

from __future__ import annotations

import textwrap

import bpy

from ..core.errors import UserError
from ..core.schedule import scaled_schedule
from . import deps, jobs, operators, presets, properties, results

# Average width of a character of Blender's interface font, in pixels at UI scale 1.
_CHAR_PIXELS = 7.0


def _paragraph(layout: bpy.types.UILayout, text: str, icon: str = "NONE") -> None:
    """``text`` as labels that fit the sidebar's width: a label does not wrap, and a long
    message (a warning with its advice) would lose its end past the edge."""
    region = bpy.context.region  # None where drawn without a window (a script's, a test's)
    width = region.width / bpy.context.preferences.system.ui_scale if region else None
    column = layout.column(align=True)
    for k, line in enumerate(wrapped(text, width)):
        column.label(text=line, icon=icon if k == 0 else "BLANK1")


def wrapped(text: str, width: float | None) -> list[str]:
    """``text`` in lines that fit ``width`` pixels of the interface at scale 1 (None: one)."""
    if width is None:
        return [text]
    return textwrap.wrap(text, max(20, int(width / _CHAR_PIXELS) - 4)) or [text]


def _eta(seconds: float) -> str:
    minutes, secs = divmod(int(seconds), 60)
    return f"{minutes}:{secs:02d}"


class VIEW3D_PT_curriculum_sdf(bpy.types.Panel):
    bl_label = "Curriculum SDF"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "SDF"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        settings = context.scene.curriculum_sdf
        _draw_dependencies(layout)

        row = layout.row(align=True)
        row.prop(settings, "preset_menu", text="")
        row.operator(operators.SCENE_OT_curriculum_sdf_preset_save.bl_idname, text="",
                     icon="ADD")
        row.operator(operators.SCENE_OT_curriculum_sdf_preset_delete.bl_idname, text="",
                     icon="REMOVE")
        hidden = presets.hidden_copy(settings.preset)
        if hidden is not None:
            _paragraph(layout, f"This is the built-in {settings.preset}: your preset file "
                               f"{hidden} has the same name and is never used; rename the "
                               "file to use it", icon="ERROR")
        layout.prop(settings, "steps_scale")
        _draw_schedule(layout, settings)

        col = layout.column(align=True)
        for name in ("stage_resolution", "resolution", "device", "seed", "layout",
                     "fits_folder"):
            col.prop(settings, name)

        key = results.job_key(context.active_object)
        item = properties.progress(key) if key else None
        row = layout.row(align=True)
        row.scale_y = 1.4
        row.operator(operators.OBJECT_OT_curriculum_sdf_fit.bl_idname, icon="PLAY")
        if jobs.get(key) is not None:
            row.operator(operators.OBJECT_OT_curriculum_sdf_cancel.bl_idname, icon="CANCEL")
        if item is not None:
            _draw_progress(layout, item)
        _draw_results(layout, context.active_object)


def _draw_dependencies(layout: bpy.types.UILayout) -> None:
    status = deps.status()
    if status.ok:
        return
    if status.checking:
        layout.label(text=status.problem, icon="SORTTIME")
        return
    box = layout.box()
    box.alert = True
    box.label(text="Training is not available", icon="ERROR")
    for part in status.problem.split(": ", 1):
        box.label(text=part)
    op = box.operator("preferences.addon_show", text="Open Preferences", icon="PREFERENCES")
    op.module = deps.EXTENSION_PACKAGE


def _draw_schedule(layout: bpy.types.UILayout,
                   settings: properties.CurriculumSDFSettings) -> None:
    """The stages a Fit trains: the preset's, with their steps times Steps ×, and under
    Steps × the warning the worker gives when that leaves stages too short to train."""
    scale = properties.as_typed(settings.steps_scale)
    try:
        preset = presets.load(settings.preset)
        schedule, warning = scaled_schedule(preset, [], scale, "Steps ×")
    except UserError as exc:
        _paragraph(layout, str(exc), icon="ERROR")
        return
    if warning:  # as the worker gives it
        _paragraph(layout, warning, icon="ERROR")
    net = schedule.network
    scaled = f" (preset × {settings.steps_scale:g})" if settings.steps_scale != 1.0 else ""
    layout.label(text=f"{net.depth}×{net.width} network, {schedule.total_steps} steps{scaled}")
    grid = layout.grid_flow(row_major=True, columns=5, even_columns=True, align=True)
    for heading in ("Stage", "Layers", "ε", "λ", "Steps"):
        grid.label(text=heading)
    for k, stage in enumerate(schedule.stages, 1):
        layers = f"{stage.layers}{'+' if stage.fade_in else ''}"
        for cell in (str(k), layers, f"{stage.epsilon:g}", f"{stage.lam:g}",
                     str(stage.steps)):
            grid.label(text=cell)


def _draw_progress(layout: bpy.types.UILayout,
                   item: properties.CurriculumSDFJobProgress) -> None:
    if item.running and item.kind == "fit" and item.total_steps:
        text = (f"Stage {item.stage}/{item.stages} · step {item.step}/{item.steps} · "
                f"loss {item.loss:.4f} · {_eta(item.eta_seconds)} left")
        layout.progress(factor=item.factor, type="BAR", text=text)
    elif item.running:
        layout.label(text=item.status, icon="SORTTIME")
    elif item.error:
        col = layout.column()
        col.alert = True
        _paragraph(col, item.error, icon="ERROR")
    else:
        layout.label(text=item.status, icon="INFO")
    if item.warning and not item.error:
        _paragraph(layout, item.warning, icon="ERROR")


def _draw_results(layout: bpy.types.UILayout, active: bpy.types.Object | None) -> None:
    stages = [o for o in results.result_objects(*results.source_of(active))
              if "chamfer_x1e3" in o]
    if stages:
        box = layout.box()
        box.label(text="Chamfer ×10³ per stage (lower is better)")
        worst = max(o["chamfer_x1e3"] for o in stages) or 1.0
        for obj in stages:
            row = box.row()
            row.label(text=f"Stage {obj[results.STAGE_KEY]}")
            row.progress(factor=obj["chamfer_x1e3"] / worst, type="BAR",
                         text=f"{obj['chamfer_x1e3']:.3f}")
    if results.final_for(active) is not None:
        # Resolution 0: the "Final Resolution" field above.
        layout.operator(operators.OBJECT_OT_curriculum_sdf_reextract.bl_idname,
                        icon="MESH_ICOSPHERE")


CLASSES = [VIEW3D_PT_curriculum_sdf]
