"""The panel's settings in Blender: Steps × (the worker's --scale-steps) from the panel to the
worker, the schedule shown and the preset saved; the Fits Folder fits are written under."""

from __future__ import annotations

from pathlib import Path

import pytest

from .addon_helpers import activate, draw_panel, fake_final, monkey, progress, result, save_preset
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


def test_the_fits_folder_holds_each_objects_fit_in_its_own_subfolder(
        addon, suzanne, tiny_preset, tmp_path):
    operators, results = addon.addon.operators, addon.addon.results
    settings = bpy.context.scene.curriculum_sdf
    prop = settings.bl_rna.properties["fits_folder"]
    assert (prop.name, prop.subtype, settings.fits_folder) == ("Fits Folder", "DIR_PATH", "")
    # Empty: a new job folder per fit, in the extension's user folder, as before.
    jobs = addon.addon.deps.user_folder("jobs")
    assert operators.check_fit(bpy.context, suzanne, preset=str(tiny_preset)).folder is None

    fits = tmp_path / "fits"
    settings.fits_folder = str(fits)
    settings.preset = str(tiny_preset)
    before = set(jobs.iterdir())
    assert bpy.ops.object.curriculum_sdf_fit(device="CPU") == {"FINISHED"}
    assert progress("Suzanne").status == "Finished", progress("Suzanne").error
    final = results.final_object("Suzanne")
    assert results.stored_path(final, results.MODEL_KEY) == fits / "Suzanne" / "model.pt"
    assert [p.name for p in fits.iterdir()] == ["Suzanne"]
    assert (fits / "Suzanne" / "report.json").is_file() and set(jobs.iterdir()) == before
    # A refit goes into the same folder: its own earlier fit there is no refusal.
    assert operators.check_fit(bpy.context, suzanne).folder == fits / "Suzanne"
    # One setting serves every object: each its own subfolder, named as file names allow.
    other = monkey("Rock: big")
    assert operators.check_fit(bpy.context, other).folder == fits / "Rock_big"
    # The Output Folder a script gives still wins.
    assert operators.check_fit(bpy.context, other, output_dir=str(tmp_path / "mine")
                               ).folder == tmp_path / "mine"


def test_a_fits_folder_that_cannot_take_the_fit_is_refused_in_one_line(
        addon, blank_scene, tiny_preset, tmp_path):
    from curriculum_sdf.core.fileutil import hold_folder

    settings = bpy.context.scene.curriculum_sdf
    settings.preset = str(tiny_preset)
    activate(monkey("Rock"))
    file = tmp_path / "file"
    file.write_text("mine", encoding="utf-8")

    def refusal(folder: str) -> str:
        settings.fits_folder = folder
        with pytest.raises(RuntimeError) as refused:
            bpy.ops.object.curriculum_sdf_fit(device="CPU")
        message = str(refused.value).strip()
        assert "Traceback" not in message and "\n" not in message, message
        return message.removeprefix("Error: ")

    assert refusal(str(file)) == f"{file / 'Rock'}: cannot be made, {file} is a file"
    if Path("/proc").is_dir():
        assert refusal("/proc") == "/proc/Rock: cannot write in /proc (it takes no new files)"
    assert not bpy.data.filepath
    assert refusal("//fits") == ("Fits Folder //fits: relative to the .blend ('//'), but this "
                                 "file is not saved yet; save it first or give an absolute "
                                 "folder")
    fits = tmp_path / "fits"
    (fits / "Rock").mkdir(parents=True)
    with hold_folder(fits / "Rock"):  # another Blender's, or run_fit's, fit of a Rock
        assert refusal(str(fits)) == (f"{fits / 'Rock'}: another fit is writing to this "
                                      "folder; wait for it or choose another Fits Folder")
    (fits / "Rock" / "notes.txt").write_text("mine", encoding="utf-8")
    assert refusal(str(fits)) == (
        f"{fits / 'Rock'}: already holds files and is not an earlier job folder of this "
        "add-on (the fit would replace any final.ply, model.pt, report.json or stage_N.ply "
        "there); choose another Fits Folder, or move them elsewhere")
    # An object whose name makes the same folder name: the folder holds the other's fit.
    fake_final("Rock a", fits / "Rock_a" / "model.pt")
    activate(monkey("Rock_a"))
    assert refusal(str(fits)) == (f"{fits / 'Rock_a'}: holds the fit of Rock a; choose "
                                  "another Fits Folder")
    assert not addon.addon.jobs.running() and not bpy.data.collections
    assert sorted(p.name for p in fits.iterdir()) == ["Rock"]


def test_a_fits_folder_relative_to_the_blend_is_taken_from_its_folder(
        addon, blank_scene, tiny_preset, tmp_path):
    blend = tmp_path / "scene" / "scene.blend"
    blend.parent.mkdir()
    try:
        assert bpy.ops.wm.save_as_mainfile(filepath=str(blend)) == {"FINISHED"}
        settings = bpy.context.scene.curriculum_sdf
        settings.fits_folder = "//fits/"
        plan = addon.addon.operators.check_fit(bpy.context, monkey("Rock"),
                                               preset=str(tiny_preset))
        assert plan.folder == tmp_path / "scene" / "fits" / "Rock"
    finally:
        bpy.ops.wm.read_homefile(use_empty=True)  # unsaved again, for the other tests
