"""One lookup of a preset name everywhere: the built-ins, then the folder
CURRICULUM_SDF_USER_PRESETS names, then the add-on's own; the first file of the name wins.

The command line, the add-on (its menu, Save Preset, Fit) and run_fit (--preset, and the
name a .blend stores) all look up through core.schedule, and each says, in one line, which
folders it looked in when a name is in none of them.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from core import cli
from core.schedule import BUILTIN_DIR, list_presets, load_preset, preset_folders

from .conftest import tiny_schedule_toml
from .helpers import ROOT

VARIABLE = "CURRICULUM_SDF_USER_PRESETS"
TIMEOUT = 240


def stages_toml(steps: int) -> str:
    return f'description = "{steps} steps"\n[[stages]]\nsteps = {steps}\nlayers = 8\n'


@pytest.fixture
def folders(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, Path]:
    """The variable's folder (mine: 5 steps, a copy of paper) and an own folder, as the
    add-on's (mine: 7 steps, own), with the variable set."""
    env, own = tmp_path / "env", tmp_path / "own"
    env.mkdir()
    own.mkdir()
    (env / "mine.toml").write_text(stages_toml(5))
    (env / "paper.toml").write_text(stages_toml(6))
    (own / "mine.toml").write_text(stages_toml(7))
    (own / "own.toml").write_text(stages_toml(8))
    monkeypatch.setenv(VARIABLE, str(env))
    return env, own


def test_the_built_ins_then_the_variable_s_folder_then_the_own_folder_win(folders):
    env, own = folders
    assert preset_folders(own) == [BUILTIN_DIR, env, own]
    assert preset_folders(env) == [BUILTIN_DIR, env]  # the same folder is looked in once
    assert load_preset("paper", own).total_steps == 2000
    assert load_preset("mine", own).total_steps == 5
    assert load_preset("own", own).total_steps == 8
    listed = {p["path"]: p for p in list_presets(own)}
    hidden = listed[str(own / "mine.toml")]
    assert not hidden["usable"] and hidden["hidden_by"] == str(env / "mine.toml")
    assert hidden["description"] == (f"(ignored: {env / 'mine.toml'}, found first, has this "
                                     "name; rename mine.toml)")
    assert listed[str(env / "mine.toml")]["usable"]
    assert listed[str(env / "paper.toml")]["hidden_by"] == str(BUILTIN_DIR / "paper.toml")


def test_the_command_line_names_the_folders_it_looked_in(folders, monkeypatch, capsys):
    env, _ = folders
    assert cli.main(["presets", "show", "nope"]) == 2
    error = capsys.readouterr().err
    assert error.startswith(f"error: unknown preset 'nope' (no nope.toml in {BUILTIN_DIR} "
                            f"(built-in) or {env} ({VARIABLE}); available: ")
    assert error.count("\n") == 1
    monkeypatch.setenv(VARIABLE, str(env / "gone"))
    assert cli.main(["fit", "builtin:sphere", "--preset", "nope"]) == 2
    assert f"or {env / 'gone'} ({VARIABLE}, not a folder); available" in capsys.readouterr().err
    monkeypatch.delenv(VARIABLE)
    assert cli.main(["presets", "show", "nope"]) == 2
    assert capsys.readouterr().err.startswith(
        f"error: unknown preset 'nope' (no nope.toml in {BUILTIN_DIR} (built-in); {VARIABLE} "
        "is not set; available: ")


@pytest.mark.blender
def test_the_add_on_lists_saves_and_fits_by_the_same_lookup(addon, suzanne, folders):
    import bpy

    from .addon_helpers import save_preset

    env, _ = folders
    presets = addon.addon.presets
    own = presets.user_dir()
    (own / "mine.toml").write_text(stages_toml(7))
    try:
        items = presets.enum_items("preview")
        labels = {item[1]: item[0] for item in items}
        assert labels["mine (user)"] == "mine"
        hidden = labels[f"mine (user, hidden by {env / 'mine.toml'})"]
        assert labels["paper (user, hidden by the built-in)"] != hidden
        assert len(items) == len({item[0] for item in items})
        assert presets.chosen(hidden) == "mine"
        assert presets.load("mine").total_steps == 5
        assert presets.hidden_copy("paper") == env / "paper.toml"
        # Saved in the add-on's folder, it would be hidden by the variable's file.
        settings = bpy.context.scene.curriculum_sdf
        settings.preset = "preview"
        assert save_preset("mine") == (f"Error: 'mine' is your preset {env / 'mine.toml'} "
                                       f"({VARIABLE}), which is found first; choose another "
                                       "name")
        assert (own / "mine.toml").read_text() == stages_toml(7)
        settings.preset = "nope"
        with pytest.raises(RuntimeError) as refused:
            bpy.ops.object.curriculum_sdf_fit()
        assert str(refused.value).strip() == (
            f"Error: preset 'nope' not found: no nope.toml in {BUILTIN_DIR} (built-in), {env} "
            f"({VARIABLE}) or {own}")
    finally:
        (own / "mine.toml").unlink()


# A .blend of a mesh "Blob" whose scene stores the preset name "studio", set in the add-on
# as a user picks it; prints the add-on's own presets folder.
MAKE_SCENE = """\
import json, sys, bpy, bmesh
sys.path.insert(0, sys.argv[2])
import run_fit
bpy.ops.wm.read_homefile(use_empty=True)
package = run_fit.extension_package()
mesh = bpy.data.meshes.new("Blob")
bm = bmesh.new()
bmesh.ops.create_icosphere(bm, subdivisions=2, radius=1.0)
bm.to_mesh(mesh)
bpy.context.scene.collection.objects.link(bpy.data.objects.new("Blob", mesh))
bpy.context.scene.curriculum_sdf.preset = "studio"
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
print("JSON" + json.dumps(str(sys.modules[package + ".addon.presets"].user_dir())))
"""


def python(argv: list, env: dict[str, str], cwd: Path = ROOT) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *map(str, argv)], cwd=cwd, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def environment(user: Path, presets: Path | None) -> dict[str, str]:
    """This process's environment with Blender's user folder ``user`` and the variable set
    to ``presets`` (None: not set)."""
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(user)}
    env.pop(VARIABLE, None)
    return env | ({VARIABLE: str(presets)} if presets else {})


@pytest.mark.blender
def test_run_fit_takes_the_blend_s_preset_and_preset_from_the_variable_s_folder(tmp_path):
    pytest.importorskip("bpy")
    studio, blend = tmp_path / "studio", tmp_path / "scene.blend"
    studio.mkdir()
    (studio / "studio.toml").write_text(tiny_schedule_toml(), encoding="utf-8")
    clash, bare = tmp_path / "user-clash", tmp_path / "user-bare"
    made = python(["-c", MAKE_SCENE, blend, ROOT], environment(clash, None))
    stdout, stderr = made.communicate(timeout=TIMEOUT)
    assert made.returncode == 0, stderr
    own = Path(json.loads(next(line for line in stdout.splitlines()
                               if line.startswith("JSON")).removeprefix("JSON")))
    # The add-on's own "studio" (one that does not load), hidden by the variable's: a fit
    # must not take it.
    (own / "studio.toml").write_text(stages_toml(0), encoding="utf-8")
    script = ROOT / "run_fit.py"
    runs = {
        # Relative to run_fit's working folder: the worker, handed the file, runs in the
        # extension's.
        "stored": python([script, blend, "--object", "Blob", "--out", tmp_path / "stored"],
                         environment(clash, Path("studio")), cwd=tmp_path),
        # Refused by a --set after the preset is loaded: the message names its file.
        "--preset": python([script, blend, "--object", "Blob", "--preset", "studio",
                            "--set", "network.width=0"], environment(bare, studio)),
        "unset": python([script, blend, "--object", "Blob"], environment(bare, None)),
        "nope": python([script, blend, "--object", "Blob", "--preset", "nope"],
                       environment(clash, studio)),
    }
    done = {name: (run.communicate(timeout=TIMEOUT), run.returncode)
            for name, run in runs.items()}
    (_, stderr), returncode = done["stored"]
    assert returncode == 0, stderr
    report = json.loads((tmp_path / "stored" / "meshes" / "report.json").read_text())
    assert (report["preset"], report["preset_file"]) == ("studio", str(studio / "studio.toml"))
    assert done["--preset"][1] == 2
    assert done["--preset"][0][1].endswith(f"error: {studio / 'studio.toml'} (+ overrides): "
                                           "[network] width: must be 8..4096 (got 0)\n")
    bare_own = bare / own.relative_to(clash)
    assert done["unset"][1] == 2
    assert done["unset"][0][1].endswith(
        f"error: preset 'studio' not found: no studio.toml in {BUILTIN_DIR} (built-in) or "
        f"{bare_own} (not a folder); {VARIABLE} is not set\n")
    assert done["nope"][1] == 2
    assert done["nope"][0][1].endswith(
        f"error: preset 'nope' not found: no nope.toml in {BUILTIN_DIR} (built-in), {studio} "
        f"({VARIABLE}) or {own}\n")
