"""The panel's settings in Blender: Steps × (the worker's --scale-steps) from the panel to the
worker, the schedule shown and the preset saved; the Fits Folder fits are written under, and
the extension's user folder, where they go without one."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from .addon_helpers import activate, draw_panel, fake_final, monkey, progress, result, save_preset
from .conftest import ADDON_MODULE, ROOT, TINY_STEPS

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


def test_a_steps_scale_that_leaves_stages_too_short_is_warned_of_under_it(addon, blank_scene,
                                                                          tiny_preset):
    settings = bpy.context.scene.curriculum_sdf
    settings.preset, settings.steps_scale = str(tiny_preset), 0.25  # 10 steps a stage
    assert not any("too few to train" in text for text in draw_panel(addon))
    settings.steps_scale = 0.1
    texts = draw_panel(addon)
    # The command line's warning for --scale-steps, in the panel's words.
    warning = ("Steps × 0.1 leaves 2 of 2 stages with under 10 steps (stage 1: 4 of "
               f"{TINY_STEPS}, stage 2: 4 of {TINY_STEPS}), too few to train; Steps × 0.25 or "
               "more avoids it")
    assert warning in texts
    assert texts.index(warning) < texts.index("4×32 network, 8 steps (preset × 0.1)")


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
        # Its description tells of its own steps, not of preview's 600.
        assert saved.description == f"preview with its steps × 0.5 ({saved.total_steps} steps)"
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


def test_objects_that_would_share_a_fits_folder_subfolder_are_refused_together(
        addon, blank_scene, tmp_path):
    operators, UserError = addon.addon.operators, addon.core.errors.UserError
    settings = bpy.context.scene.curriculum_sdf
    spaced, underscored, other = monkey("Rock a"), monkey("Rock_a"), monkey("Stone")
    # No Fits Folder: each fit gets a job folder of its own.
    operators.check_fits_folder_names(bpy.context, [spaced, underscored])
    fits = tmp_path / "fits"
    settings.fits_folder = str(fits)
    operators.check_fits_folder_names(bpy.context, [spaced, other])
    # Checked one by one both pass while the folder is empty; the second was then refused
    # as holding the first's fit, after that one had trained.
    with pytest.raises(UserError) as refused:
        operators.check_fits_folder_names(bpy.context, [spaced, other, underscored])
    assert str(refused.value) == (
        f"Rock a and Rock_a: both would fit into {fits / 'Rock_a'}, the Fits Folder's "
        "subfolder named for each (names that clean up alike, or differ only in case, make "
        "one folder name); rename one, or pass --out DIR, which gives each its own")
    with pytest.raises(UserError, match=r"^Stone and stone: both would fit into "):
        operators.check_fits_folder_names(bpy.context, [other, monkey("stone")])
    assert not fits.exists()


# Run in a Blender of its own: bpy reads its user folders once, at import.
_NO_USER_FOLDER = """
import sys
import bpy
import addon_utils
sys.path.insert(0, sys.argv[1])
addon_utils.enable("curriculum_sdf", default_set=True, handle_error=print)
ops, settings = bpy.ops, bpy.context.scene.curriculum_sdf
from curriculum_sdf.addon import operators, presets

def said(call, **kwargs):
    try:
        call(**kwargs)
    except RuntimeError as exc:
        print("REFUSED", str(exc).strip())

mesh = bpy.data.meshes.new("Rock")
mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)], [],
                 [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)])
rock = bpy.data.objects.new("Rock", mesh)
bpy.context.scene.collection.objects.link(rock)
bpy.context.view_layer.objects.active = rock
settings.preset = sys.argv[2]
said(ops.object.curriculum_sdf_fit, device="CPU")
said(ops.scene.curriculum_sdf_preset_save, name="mine")
said(ops.preferences.curriculum_sdf_check)
bpy.context.preferences.system.use_online_access = True
said(ops.preferences.curriculum_sdf_install)
print("BUILTINS", sorted(p["name"] for p in presets.available()) == sorted(
    p.stem for p in presets.core_schedule.BUILTIN_DIR.glob("*.toml")))
settings.fits_folder = sys.argv[3]
print("FOLDER", operators.check_fit(bpy.context, rock, device="CPU").folder)
"""


def test_a_user_folder_that_cannot_be_made_is_refused_where_needed_never_the_working_one(
        tmp_path, tiny_preset):
    # A folder below a regular file can never be made, whoever runs the test (root too).
    blocker = tmp_path / "file"
    blocker.write_text("", encoding="utf-8")
    (tmp_path / "addons").mkdir()
    (tmp_path / "addons" / ADDON_MODULE).symlink_to(ROOT, target_is_directory=True)
    work = tmp_path / "work"  # the working folder, where jobs/, presets/ and logs/ went
    work.mkdir()
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(blocker / "x"), PIP_NO_INDEX="1")
    done = subprocess.run(
        [sys.executable, "-c", _NO_USER_FOLDER, str(tmp_path / "addons"), str(tiny_preset),
         str(tmp_path / "fits")],
        env=env, cwd=work, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    user = blocker / "x" / "datafiles" / ADDON_MODULE
    cannot = "cannot make the extension's user folder {} (Not a directory)"
    assert [line.removeprefix("REFUSED Error: ") for line in done.stdout.splitlines()
            if line.startswith("REFUSED")] == [
        cannot.format(user / "jobs") + "; set a Fits Folder in the sidebar (run_fit: --out DIR)",
        "cannot save preset mine: " + cannot.format(user / "presets"),
        "Check failed: " + cannot.format(user / "logs"),
        "Install failed: " + cannot.format(user / "site-packages"),
    ]
    # The built-in presets still load, and a fit with a Fits Folder needs no user folder.
    assert "BUILTINS True" in done.stdout
    assert f"FOLDER {tmp_path / 'fits' / 'Rock'}" in done.stdout
    assert list(work.iterdir()) == []
    assert "Traceback" not in done.stderr, done.stderr[-3000:]


@contextmanager
def immutable(folder: Path) -> Iterator[None]:
    """``folder`` takes no new files while inside, for root too (as a read-only home)."""
    chattr = shutil.which("chattr")
    if chattr is None or subprocess.run([chattr, "+i", str(folder)],
                                        capture_output=True).returncode != 0:
        pytest.skip("cannot make a folder immutable here (chattr +i)")
    try:
        yield
    finally:
        subprocess.run([chattr, "-i", str(folder)], check=True)


def test_a_user_folder_that_takes_no_files_is_refused_before_the_fit(
        addon, suzanne, tiny_preset):
    jobs = addon.addon.deps.user_folder("jobs")
    before = set(jobs.iterdir())
    with immutable(jobs), pytest.raises(RuntimeError) as refused:
        bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), device="CPU")
    message = str(refused.value).strip().removeprefix("Error: ")
    assert message == (f"{jobs}: cannot write in {jobs} (Operation not permitted); set a Fits "
                       "Folder in the sidebar (run_fit: --out DIR)")
    assert set(jobs.iterdir()) == before
    assert not addon.addon.jobs.running() and not bpy.data.collections


def test_check_and_install_whose_log_cannot_be_written_say_so(addon, monkeypatch, tmp_path):
    logs = addon.addon.deps.user_folder("logs")
    for name in ("check.log", "install.log"):  # an earlier test's would still take writes
        (logs / name).unlink(missing_ok=True)
    monkeypatch.setenv("PIP_NO_INDEX", "1")  # were pip to run, it would fail at once
    system = bpy.context.preferences.system
    system.use_online_access = True
    try:
        with immutable(logs):
            for call, what in ((bpy.ops.preferences.curriculum_sdf_check, "Check"),
                               (bpy.ops.preferences.curriculum_sdf_install, "Install")):
                with pytest.raises(RuntimeError) as refused:
                    call()
                assert str(refused.value).strip() == (
                    f"Error: {what} failed: {logs}: cannot write here (Operation not "
                    "permitted)")
    finally:
        system.use_online_access = False
    assert not addon.addon.jobs.running()
