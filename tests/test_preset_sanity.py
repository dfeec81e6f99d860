"""Presets that do not load, or make no sense, say so: in the add-on's menu, and in one line
naming the key wherever a preset is read."""

from __future__ import annotations

import time

import pytest

from core.errors import UserError
from core.schedule import list_presets, load_preset

from .conftest import ROOT, tiny_schedule_toml

BAD = "[[stages]]\nsteps = 0\nlayers = 8\n"  # a stage of no steps
BROKEN = "[[stages]\nsteps = 10\n"  # not TOML


@pytest.fixture
def user_presets(addon, blank_scene):
    """The add-on's presets folder holding a valid ``mine``, ``bad`` and ``broken``."""
    folder = addon.addon.presets.user_dir()
    files = {"mine": tiny_schedule_toml(), "bad": BAD, "broken": BROKEN}
    for name, text in files.items():
        (folder / f"{name}.toml").write_text(text, encoding="utf-8")
    yield folder
    for name in files:
        (folder / f"{name}.toml").unlink(missing_ok=True)


@pytest.mark.blender
def test_the_menu_marks_a_preset_that_does_not_load_and_fit_refuses_it_with_why(
        addon, user_presets, suzanne):
    import bpy

    presets = addon.addon.presets
    settings = bpy.context.scene.curriculum_sdf
    items = {item[0]: item for item in presets.enum_items(settings.preset)}
    bad, broken = items["bad"], items["broken"]
    assert bad[1] == "bad (user, invalid)" and broken[1] == "broken (user, invalid)"
    assert bad[2].startswith("(invalid: ") and "stage 1: steps: must be 1..10000000" in bad[2]
    assert "not valid TOML" in broken[2]
    assert bad[3] == broken[3] == "ERROR"
    assert items["mine"][1:4] == ("mine (user)", "tests: 2 stages on a 4x32 network", "NONE")
    assert items["preview"][1] == "preview" and items["preview"][3] == "NONE"
    # Blender's number for each entry is its place, which the menu's get returns.
    assert [item[4] for item in presets.enum_items(settings.preset)] == list(range(len(items)))

    # Still choosable (an entry cannot be disabled): the panel says why, and Fit refuses.
    settings.preset_menu = "bad"
    assert settings.preset == "bad" and settings.preset_menu == "bad"
    with pytest.raises(RuntimeError, match=r"bad\.toml: stage 1: steps: must be 1\.\.") as no:
        bpy.ops.object.curriculum_sdf_fit()
    assert "Traceback" not in str(no.value)

    # Fixed, with a file of the same size, it is the preset chosen, no longer marked.
    fixed = BAD.replace("steps = 0", "steps = 9")
    assert len(fixed) == len(BAD)
    (user_presets / "bad.toml").write_text(fixed, encoding="utf-8")
    items = {item[0]: item for item in presets.enum_items(settings.preset)}
    assert items["bad"][1] == "bad (user)" and items["bad"][3] == "NONE"
    assert settings.preset_menu == "bad"


@pytest.mark.blender
def test_the_menu_lists_fifty_presets_quickly_on_each_redraw(addon, blank_scene):
    import bpy

    presets = addon.addon.presets
    folder = presets.user_dir()
    paths = [folder / f"p{k:02}.toml" for k in range(50)]
    text = (ROOT / "presets" / "paper.toml").read_text(encoding="utf-8")
    for path in paths:
        path.write_text(text, encoding="utf-8")
    settings = bpy.context.scene.curriculum_sdf
    try:
        def redraw() -> float:
            # What a redraw asks: the items, and the entry chosen.
            start = time.perf_counter()
            assert len(presets.enum_items(settings.preset)) == 56
            assert settings.preset_menu == "preview"
            return time.perf_counter() - start

        redraw()
        # Parsing every file each time took 150-300 ms here; a stat per file, a few.
        assert min(redraw() for _ in range(5)) < 0.03
    finally:
        for path in paths:
            path.unlink()


def preset_file(tmp_path, text: str, name: str = "mine"):
    path = tmp_path / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    return path


STAGES = "[[stages]]\nsteps = 30\nlayers = 5\n[[stages]]\nsteps = 30\nlayers = 7\n"


@pytest.mark.parametrize(("line", "message"), [
    ("name = 5", "mine.toml: name: must be a string (got 5)"),
    ("name = [1]", "mine.toml: name: must be a string (got [1])"),
    ("description = 5", "mine.toml: description: must be a string (got 5)"),
])
def test_a_name_or_description_that_is_no_string_is_refused_by_its_key(tmp_path, line,
                                                                         message):
    with pytest.raises(UserError) as refused:
        load_preset(preset_file(tmp_path, f"{line}\n{STAGES}"))
    assert str(refused.value).endswith(message)
    # A string is checked, not used: a preset is named by its file.
    assert load_preset(preset_file(tmp_path, f'name = "other"\n{STAGES}')).name == "mine"


def test_skip_layer_out_of_range_is_told_as_the_range(tmp_path):
    for depth, skip, allowed in ((8, -1, "0 (off) or 1..7, below depth 8"), (8, 8, "0 (off) "
                                 "or 1..7, below depth 8"), (1, 1, "0 (off) at depth 1")):
        text = f"[network]\ndepth = {depth}\nskip_layer = {skip}\n{STAGES}"
        with pytest.raises(UserError) as refused:
            load_preset(preset_file(tmp_path, text))
        assert str(refused.value).endswith(
            f"[network] skip_layer: must be {allowed} (got {skip})")


def test_a_stage_adding_two_layers_at_once_warns_where_the_schedule_is_read(tmp_path, capsys):
    from core import cli
    from core.schedule import scaled_schedule

    jump = preset_file(tmp_path, STAGES)  # 5 → 7, which no fade-in can blend in
    expected = ("stage 2 adds 2 layers at once (5 → 7), which start at full strength from "
                "random weights; to grow gently, add one layer a stage with fade_in = true")
    assert scaled_schedule(load_preset(jump), [], 1.0, "--scale-steps")[1] == expected
    assert cli.main(["presets", "show", str(jump)]) == 0
    assert capsys.readouterr().err == f"warning: {expected}\n"
    # With the short-stage warning: both, in its one line.
    warning = scaled_schedule(load_preset(jump), [], 0.1, "--scale-steps")[1]
    assert warning.startswith(f"{expected}; --scale-steps 0.1 leaves 2 of 2 stages with under")
    # One layer a stage, faded in or not, and a fade-in over two, refused as before.
    one = load_preset(preset_file(tmp_path, STAGES.replace("7", "6"), "one"))
    assert scaled_schedule(one, [], 1.0, "--scale-steps")[1] is None
    with pytest.raises(UserError, match="stage 2: fade_in: a fade-in needs exactly one new"):
        load_preset(preset_file(tmp_path, STAGES + "fade_in = true\n", "faded"))


def test_the_readme_example_preset_loads_without_a_warning(tmp_path):
    # Its depth, 8 by default, is above its deepest stage's 6 layers: fine, and unremarked.
    from core.schedule import scaled_schedule

    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    example = readme.split("## Presets", 1)[1].split("```toml\n", 1)[1].split("```", 1)[0]
    schedule = load_preset(preset_file(tmp_path, example))
    assert schedule.network.depth == 8 and schedule.stages[-1].layers == 6
    assert scaled_schedule(schedule, [], 1.0, "--scale-steps")[1] is None


def test_a_listed_preset_is_read_again_when_its_file_changes(tmp_path, monkeypatch):
    monkeypatch.setenv("CURRICULUM_SDF_USER_PRESETS", str(tmp_path))
    path = preset_file(tmp_path, BAD)

    def listed() -> dict:
        return next(p for p in list_presets() if p["name"] == "mine")

    assert not listed()["valid"] and listed()["description"].startswith("(invalid: ")
    path.write_text(BAD.replace("steps = 0", "steps = 9"), encoding="utf-8")  # same size
    assert listed()["valid"]
    path.unlink()
    path.write_text(BROKEN, encoding="utf-8")
    assert "not valid TOML" in listed()["description"]




@pytest.mark.blender
def test_save_preset_checks_the_name_before_the_chosen_preset_that_does_not_load(
        addon, user_presets):
    import bpy

    from .addon_helpers import save_preset

    settings = bpy.context.scene.curriculum_sdf
    settings.preset = "broken"
    for name, message in (("CON", "Windows keeps this name for a device"),
                          ("a:b", "':' cannot be in a file name"),
                          ("paper", "'paper' is a built-in preset")):
        assert message in save_preset(name)
    # A name that would do: then why the chosen preset cannot be saved.
    assert "broken.toml: not valid TOML" in save_preset("fine")
    assert not (user_presets / "fine.toml").exists()




def test_the_panel_warns_of_a_stage_adding_two_layers(addon, blank_scene):
    import bpy

    from .addon_helpers import draw_panel

    path = addon.addon.presets.user_dir() / "jump.toml"
    path.write_text(STAGES, encoding="utf-8")
    try:
        bpy.context.scene.curriculum_sdf.preset = "jump"
        assert any(t.startswith("stage 2 adds 2 layers at once (5 → 7)")
                   for t in draw_panel(addon))
    finally:
        path.unlink()


def test_a_preset_saved_with_a_byte_order_mark_loads(tmp_path, monkeypatch):
    # Windows Notepad starts UTF-8 files with one; it is no part of the TOML.
    path = tmp_path / "notepad.toml"
    path.write_bytes(b"\xef\xbb\xbf" + 'description = "é"\n'.encode() + STAGES.encode())
    schedule = load_preset(path)
    assert [s.layers for s in schedule.stages] == [5, 7]
    monkeypatch.setenv("CURRICULUM_SDF_USER_PRESETS", str(tmp_path))
    [listed] = [p for p in list_presets() if p["name"] == "notepad"]
    assert listed["valid"] and listed["description"] == "é"
