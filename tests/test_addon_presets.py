"""Presets in Blender: kept by name, saved, loaded, deleted, refused before anything is written."""

from __future__ import annotations

import pytest

from .addon_helpers import draw_panel, save_preset

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender


def test_preset_is_kept_by_name_and_a_missing_one_is_named(addon, suzanne):
    settings = bpy.context.scene.curriculum_sdf
    for name in ("alpha", "beta", "gamma"):
        assert bpy.ops.scene.curriculum_sdf_preset_save(name=name) == {"FINISHED"}
    settings.preset = "beta"
    settings.preset = "alpha"
    assert bpy.ops.scene.curriculum_sdf_preset_delete() == {"FINISHED"}
    settings.preset = "beta"
    assert bpy.ops.scene.curriculum_sdf_preset_delete.poll()
    assert settings.preset_menu == "beta"  # the menu follows the name, not a position
    settings.preset_menu = "gamma"
    assert settings.preset == "gamma"

    settings.preset = "beta"
    (addon.addon.presets.user_dir() / "beta.toml").unlink()  # gone from disk
    assert settings.preset == "beta"
    with pytest.raises(RuntimeError, match="preset 'beta' not found"):
        bpy.ops.object.curriculum_sdf_fit()
    assert settings.preset_menu == addon.addon.presets.MISSING
    assert any(t.startswith("preset 'beta' not found: no beta.toml in ") for t in draw_panel(addon))
    def labels():
        return {item[0]: item[1] for item in addon.addon.presets.enum_items(settings.preset)}

    assert labels()[addon.addon.presets.MISSING] == "beta (not found)"
    # A preset file given by path (as a script or run_fit gives it) fits: it is shown as
    # the file it is, not as missing.
    settings.preset = str(addon.addon.presets.user_dir() / "gamma.toml")
    assert labels()[addon.addon.presets.MISSING] == "gamma.toml (file)"

    # A typed ".toml" is not part of the name: the preset saved loads, and saves again.
    settings.preset = "preview"
    assert bpy.ops.scene.curriculum_sdf_preset_save(name="x.toml") == {"FINISHED"}
    assert settings.preset == "x"
    assert (addon.addon.presets.user_dir() / "x.toml").is_file()
    assert not (addon.addon.presets.user_dir() / "x.toml.toml").exists()
    assert bpy.ops.scene.curriculum_sdf_preset_save(name="y") == {"FINISHED"}
    for name in ("gamma", "x", "y"):
        addon.addon.presets.delete(name)


def test_save_preset_refuses_before_writing_and_reports_write_errors(addon, blank_scene):
    presets = addon.addon.presets
    folder = presets.user_dir()
    before = set(folder.iterdir())
    bpy.context.scene.curriculum_sdf.preset = "preview"
    for name, message in (("x" * 300, "at most 64 characters"),
                          ("\U0001d400" * 64, "and 200 bytes"),  # 4 bytes each in UTF-8
                          ("x.toml.toml", "leave out the .toml")):
        with pytest.raises(RuntimeError, match=message) as refused:
            bpy.ops.scene.curriculum_sdf_preset_save(name=name)
        assert "Traceback" not in str(refused.value)
        assert set(folder.iterdir()) == before  # nothing the menu would list and not load
    # A write that fails (here: a folder where the file goes) is a report too.
    (folder / "clash.toml").mkdir()
    try:
        with pytest.raises(RuntimeError, match="cannot write preset .*clash.toml") as failed:
            bpy.ops.scene.curriculum_sdf_preset_save(name="clash")
        assert "Traceback" not in str(failed.value)
    finally:
        (folder / "clash.toml").rmdir()
    assert bpy.ops.scene.curriculum_sdf_preset_save(name="x" * 64) == {"FINISHED"}
    assert presets.load("x" * 64).name == "x" * 64
    (folder / f"{'x' * 64}.toml").unlink()


def test_presets_save_load_delete(addon, blank_scene):
    settings = bpy.context.scene.curriculum_sdf
    settings.preset = "preview"
    settings.stage_resolution, settings.resolution = 48, 64
    assert not bpy.ops.scene.curriculum_sdf_preset_delete.poll()  # a built-in
    assert bpy.ops.scene.curriculum_sdf_preset_save(name="mine") == {"FINISHED"}
    assert settings.preset == "mine"
    from curriculum_sdf.core.schedule import load_preset

    path = addon.addon.presets.user_dir() / "mine.toml"
    schedule = load_preset(path)
    assert (schedule.extraction.resolution, schedule.extraction.final_resolution) == (48, 64)
    assert schedule.stages == load_preset("preview").stages
    with pytest.raises(RuntimeError, match="built-in"):
        bpy.ops.scene.curriculum_sdf_preset_save(name="paper")
    settings.stage_resolution, settings.resolution = 16, 20
    assert bpy.ops.scene.curriculum_sdf_preset_delete() == {"FINISHED"}
    assert not path.exists() and settings.preset == "preview"
    # Back to the default preset, not to its resolutions: the user's stay.
    assert (settings.stage_resolution, settings.resolution) == (16, 20)


def test_a_preset_a_starting_fit_reads_is_neither_deleted_nor_replaced(addon, blank_scene,
                                                                       slow_preset):
    from .addon_helpers import activate, cube

    jobs, operators = addon.addon.jobs, addon.addon.operators
    settings = bpy.context.scene.curriculum_sdf
    settings.preset = str(slow_preset)
    assert bpy.ops.scene.curriculum_sdf_preset_save(name="racey") == {"FINISHED"}
    box = cube("Box", size=1.0)
    activate(box)
    job = jobs.start(operators.start_fit(bpy.context, box, device="CPU"))  # as Fit does
    try:
        # Its worker reads the file a second or so later: before, it found it gone.
        assert not bpy.ops.scene.curriculum_sdf_preset_delete.poll()
        assert save_preset("racey").startswith("Error: a running fit reads preset racey")
        # And Fit itself says why it cannot run again meanwhile.
        with pytest.raises(RuntimeError, match="Box: already fitting"):
            bpy.ops.object.curriculum_sdf_fit()
    finally:
        job.cancel()
    assert bpy.ops.scene.curriculum_sdf_preset_delete() == {"FINISHED"}


def test_delete_leaves_the_presets_of_the_variables_folder_alone(addon, blank_scene,
                                                                   tiny_preset, tmp_path,
                                                                   monkeypatch):
    # A studio's folder (CURRICULUM_SDF_USER_PRESETS): read by the add-on, never changed.
    studio = tmp_path / "studio"
    studio.mkdir()
    shared = studio / "shared.toml"
    shared.write_text(tiny_preset.read_text(encoding="utf-8"), encoding="utf-8")
    monkeypatch.setenv("CURRICULUM_SDF_USER_PRESETS", str(studio))
    settings = bpy.context.scene.curriculum_sdf
    settings.preset = "shared"
    try:
        assert not bpy.ops.scene.curriculum_sdf_preset_delete.poll()
        with pytest.raises(addon.core.errors.UserError,
                           match=f"'shared' is {shared}, in the folder "
                                 "CURRICULUM_SDF_USER_PRESETS names, which the add-on only "
                                 "reads; delete it there"):
            addon.addon.presets.delete("shared")
        assert shared.is_file()
        # The variable naming the add-on's own folder through a link: its presets are its own.
        own = addon.addon.presets.user_dir()
        (own / "mine.toml").write_text(tiny_preset.read_text(encoding="utf-8"),
                                       encoding="utf-8")
        (tmp_path / "link").symlink_to(own)
        monkeypatch.setenv("CURRICULUM_SDF_USER_PRESETS", str(tmp_path / "link"))
        settings.preset = "mine"
        assert bpy.ops.scene.curriculum_sdf_preset_delete() == {"FINISHED"}
        assert not (own / "mine.toml").exists()
    finally:
        settings.preset = "preview"


def test_a_built_in_name_in_another_case_is_refused(addon, blank_scene):
    # On a case-insensitive disk Paper.toml would be found for "paper", and "paper" always
    # means the built-in: the saved preset could never be loaded.
    with pytest.raises(RuntimeError, match="'Paper' is a built-in preset"):
        bpy.ops.scene.curriculum_sdf_preset_save(name="Paper")
    assert not (addon.addon.presets.user_dir() / "Paper.toml").exists()


def test_preset_names_of_any_script_are_saved_and_only_unsafe_ones_refused(addon,
                                                                           blank_scene):
    presets = addon.addon.presets
    folder = presets.user_dir()
    before = set(folder.iterdir())
    bpy.context.scene.curriculum_sdf.preset = "preview"
    for name, message in (("a/b", "'/' cannot be in a file name"),
                          ("a\\b", "'\\\\' cannot be in a file name"),
                          ("why?", "'?' cannot be in a file name"),
                          ("tab\there", "'\\t' cannot be in a file name"),
                          (".hidden", "must not start with '.'"),
                          ("CON", "Windows keeps this name for a device"),
                          ("nul", "Windows keeps this name for a device"),
                          ("com1.fast", "Windows keeps this name for a device"),
                          ("COM¹", "Windows keeps this name for a device"),
                          ("CONIN$", "Windows keeps this name for a device")):
        assert message in save_preset(name), name
    assert set(folder.iterdir()) == before
    for name in ("grün", "été fin", "नमस्ते", "控制"):
        bpy.context.scene.curriculum_sdf.preset = "preview"
        assert save_preset(name).startswith(f"Info: Saved preset {name} ("), name
        assert presets.load(name).name == name
        presets.delete(name)


def test_saving_over_a_preset_says_so_and_another_case_is_refused(addon, blank_scene):
    presets = addon.addon.presets
    settings = bpy.context.scene.curriculum_sdf
    settings.preset = "preview"
    assert save_preset("mine").startswith("Info: Saved preset mine (")
    settings.preset, settings.resolution = "mine", 48
    assert save_preset("mine").startswith("Info: Replaced preset mine (")  # Blender's way
    assert presets.load("mine").extraction.final_resolution == 48
    # On a disk that ignores case MINE.toml would overwrite mine.toml.
    message = save_preset("MINE")
    assert "your preset 'mine' differs only in case" in message
    assert sorted(p.name for p in presets.user_dir().iterdir()) == ["mine.toml"]
    presets.delete("mine")


def test_a_user_file_named_like_a_built_in_is_shown_hidden_by_it_with_the_fix(
        addon, suzanne, tiny_preset):
    # An artist copies paper.toml into the user presets folder to edit it. "paper" means
    # the built-in wherever the name goes (the scene, the worker's --preset, report.json),
    # so the copy is listed as hidden, under an identifier of its own, and the panel says
    # how to use it.
    presets, operators = addon.addon.presets, addon.addon.operators
    settings = bpy.context.scene.curriculum_sdf
    copy = presets.user_dir() / "paper.toml"
    copy.write_text(tiny_preset.read_text(encoding="utf-8"), encoding="utf-8")
    try:
        items = presets.enum_items(settings.preset)
        identifiers = [item[0] for item in items]
        assert len(identifiers) == len(set(identifiers))  # Blender would merge two "paper"
        hidden = next(item for item in items if item[0] != "paper" and "paper" in item[0])
        assert hidden[1] == "paper (user, hidden by the built-in)"
        assert "rename paper.toml" in hidden[2]
        assert "hidden" not in " ".join(draw_panel(addon))  # preview: nothing hides it
        settings.preset_menu = hidden[0]  # chosen, it is what its name means: the built-in
        assert settings.preset == "paper" and settings.preset_menu == "paper"
        assert (f"This is the built-in paper: your preset file {copy} has the same name "
                "and is never used; rename the file to use it") in draw_panel(addon)
        plan = operators.check_fit(bpy.context, suzanne)
        assert plan.preset == str(addon.core.schedule.BUILTIN_DIR / "paper.toml")
        assert presets.load("paper").total_steps == 2000  # not the copy's 80
    finally:
        copy.unlink()
    assert "hidden" not in " ".join(draw_panel(addon))
