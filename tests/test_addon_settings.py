"""The panel's settings in Blender: Steps × (the worker's --scale-steps) from the panel to the
worker, the schedule shown and the preset saved."""

from __future__ import annotations

import pytest

from .addon_helpers import draw_panel, progress, result, save_preset
from .conftest import TINY_STEPS

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender


def test_steps_scale_trains_longer_and_the_panel_shows_the_scaled_schedule(
        addon, suzanne, tiny_preset, tmp_path):
    settings = bpy.context.scene.curriculum_sdf
    assert settings.steps_scale == 1.0
    settings.preset = str(tiny_preset)
    assert "4×32 network, 80 steps" in draw_panel(addon)
    settings.steps_scale = 1.5
    texts = draw_panel(addon)
    assert "4×32 network, 120 steps (preset × 1.5)" in texts
    assert "60" in texts and str(TINY_STEPS) not in texts  # the stage table's steps

    assert bpy.ops.object.curriculum_sdf_fit(device="CPU", output_dir=str(tmp_path / "job")
                                             ) == {"FINISHED"}
    assert progress("Suzanne").total_steps == 120
    assert [result(f"Suzanne · stage {k}")["steps"] for k in (1, 2)] == [60, 60]


def test_a_steps_scale_out_of_range_is_refused(addon, suzanne, tiny_preset):
    for value in (-1.0, 101.0):
        # In the panel's words, not the command line's --scale-steps.
        with pytest.raises(RuntimeError, match=r"Steps × must be in \(0, 100\]"):
            bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), steps_scale=value)
    assert not addon.addon.jobs.running() and not bpy.data.collections
    # The setting's single precision does not reach the worker: 0.3 stays 0.3.
    bpy.context.scene.curriculum_sdf.steps_scale = 0.3
    assert bpy.context.scene.curriculum_sdf.steps_scale != 0.3
    plan = addon.addon.operators.check_fit(bpy.context, bpy.context.active_object,
                                           preset=str(tiny_preset))
    assert plan.steps_scale == 0.3
    # The panel's stage table and Save Preset scale by the same 0.3.
    assert addon.addon.properties.as_typed(bpy.context.scene.curriculum_sdf.steps_scale) == 0.3


def test_save_preset_holds_the_scaled_steps_and_steps_scale_goes_back_to_1(addon,
                                                                           blank_scene):
    presets = addon.addon.presets
    settings = bpy.context.scene.curriculum_sdf
    settings.preset, settings.steps_scale = "preview", 0.5
    shown = draw_panel(addon)
    said = save_preset("short")
    try:
        assert said.startswith("Info: Saved preset short (")
        assert said.endswith(") with its steps × 0.5; Steps × is back to 1")
        preview = presets.load("preview")
        saved = presets.load("short")
        assert [s.steps for s in saved.stages] == [round(s.steps / 2) for s in preview.stages]
        # Choosing it gives what ran: the panel shows the same schedule, scaled once.
        assert settings.preset == "short" and settings.steps_scale == 1.0
        total = f"{saved.total_steps} steps"
        assert any(total in t for t in shown) and any(total in t for t in draw_panel(addon))
    finally:
        presets.delete("short")
