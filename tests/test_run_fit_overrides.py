"""run_fit's schedule options (--set, --stage-resolution, --precision) and --threads taken as
`python -m core fit` takes them, and an object whose name starts with "-".

The fits run at the same time, and so do the refusals (which only import bpy).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("bpy")

from core.modelfile import load_model  # noqa: E402

from .test_run_fit import (  # noqa: E402
    MICRO_PRESET,
    ROOT,
    SCRIPT,
    TIMEOUT,
    blender_style,
    python,
    run_at_once,
    sphere,
    write_obj,
)

pytestmark = pytest.mark.blender

CPUS = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()

# A scene of two meshes whose own settings differ from the micro preset's: its resolutions
# (16 and 32) and Steps × 1.
MAKE_SCENE = """\
import sys, bpy, bmesh
sys.path.insert(0, sys.argv[2])
import run_fit
bpy.ops.wm.read_homefile(use_empty=True)
run_fit.extension_package()
for name, make in (("Ball", lambda bm: bmesh.ops.create_icosphere(bm, subdivisions=2,
                                                                  radius=1.0)),
                   ("Box", lambda bm: bmesh.ops.create_cube(bm, size=1.5))):
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    make(bm)
    bm.to_mesh(mesh)
    bpy.context.scene.collection.objects.link(bpy.data.objects.new(name, mesh))
settings = bpy.context.scene.curriculum_sdf
# After the preset, which brings its own resolutions.
settings.preset = sys.argv[3]
settings.stage_resolution, settings.resolution, settings.steps_scale = 10, 12, 0.5
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
"""
SETS = ["network.width=16", "stages.2.lambda=0.25", "training.lr_decay_every=40",
        "extraction.resolution=20", "extraction.final_resolution=20"]
BUILTIN_SETS = ["--set=network.width=32", "--set=stages.steps=30", "--set=training.lr=0.002",
                "--set=training.batch=2048", "--set=sampling.points=20000"]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("run-fit-overrides")
    (folder / "micro.toml").write_text(MICRO_PRESET, encoding="utf-8")
    write_obj(folder / "-dash.obj", *sphere(0.8, (0.0, 0.0, 0.0)))
    result = python("-c", MAKE_SCENE, folder / "scene.blend", ROOT, folder / "micro.toml")
    assert result.returncode == 0, result.stderr
    return folder


@pytest.fixture(scope="module")
def runs(workdir: Path) -> dict[str, subprocess.CompletedProcess]:
    micro = workdir / "micro.toml"
    sets = [f"--set={text}" for text in SETS]
    argvs = {
        # The command line's options win over --set, as in `python -m core fit`.
        "preset": [SCRIPT, "--demo", "--preset", micro, *sets, "--stage-resolution", "12",
                   "--resolution", "16", "--scale-steps", "0.5", "--precision", "fp32",
                   "--threads", "1", "--out", workdir / "preset"],
        # The scene's preset, resolutions and Steps ×; two objects.
        "scene": blender_style(workdir / "scene.blend", "--object", "Ball", "--object", "Box",
                               "--set", "network.width=16", "--precision", "fp32",
                               "--out", workdir / "scene"),
        # A factor below what the operator's float32 property holds (it read as 0, "the
        # scene's", and the whole schedule ran): one step a stage.
        "tiny scale": [SCRIPT, "--demo", "--preset", micro, "--scale-steps", "1e-300",
                       "--stage-resolution", "12", "--resolution", "16",
                       "--export-dir", workdir / "tiny scale"],
        # A built-in preset made as small as the micro one.
        "builtin": [SCRIPT, "--demo", "--preset", "preview", *BUILTIN_SETS,
                    "--stage-resolution", "16", "--resolution", "16",
                    "--export-dir", workdir / "builtin"],
    }
    # From the folder that holds it, so that even the path starts with "-" (run_fit hands it
    # to the engine's reading); the object is named "-dash".
    dash = subprocess.Popen([sys.executable, SCRIPT, "--mesh=-dash.obj", "--preset", micro,
                             "--resolution", "16", "--export-dir", workdir / "dash"],
                            cwd=workdir, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=os.environ.copy())
    done = run_at_once(argvs)
    stdout, stderr = dash.communicate(timeout=TIMEOUT)
    return {**done, "dash": subprocess.CompletedProcess(dash.args, dash.returncode, stdout,
                                                        stderr)}


def report_of(folder: Path) -> dict:
    return json.loads((folder / "report.json").read_text(encoding="utf-8"))


def assert_ok(result: subprocess.CompletedProcess) -> None:
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Traceback" not in result.stdout + result.stderr


def test_set_runs_the_schedule_the_command_line_runs(runs: dict, workdir: Path) -> None:
    assert_ok(runs["preset"])
    folder = workdir / "preset" / "meshes"
    report = report_of(folder)
    shown = python("-m", "core", "presets", "show", workdir / "micro.toml",
                   *[f"--set={text}" for text in SETS], "--scale-steps", "0.5", "--json")
    assert shown.returncode == 0, shown.stderr
    # Its warning of stages scaled too short, word for word, as Fit gives it (the worker is
    # handed the steps scaled already, and gives none).
    [warning] = [line for line in shown.stderr.splitlines() if line.startswith("warning: ")]
    assert "--scale-steps 0.5 leaves 1 of 3 stages" in warning
    said = (runs["preset"].stdout + runs["preset"].stderr).splitlines()
    assert said.count(warning) == 1
    expected = json.loads(shown.stdout)
    # What `python -m core fit` records for --stage-resolution, --resolution, --precision.
    expected["extraction"] = {"resolution": 12, "final_resolution": 16}
    expected["training"]["precision"] = "fp32"
    assert report["schedule"] == expected
    # --scale-steps 0.5 keeps the decay period --set gave: only above 1 does it stretch it.
    assert (expected["network"]["width"], expected["stages"][1]["lambda"],
            expected["training"]["lr_decay_every"]) == (16, 0.25, 40)
    # Named as the preset, as the command line names it, with its own file (before, a
    # temporary copy that run_fit had deleted); what ran is what the model holds.
    assert report["preset"] == "micro" and report["precision"] == "fp32"
    assert report["preset_file"] == str((workdir / "micro.toml").resolve())
    assert report["threads"] == {"torch": 1, "numba": 1}  # --threads 1 reached the worker
    assert [row["resolution"] for row in report["stages"]] == [12] * len(expected["stages"])
    assert report["final"]["resolution"] == 16
    model = load_model(folder / "model.pt", "cpu")
    assert model.schedule.network.width == 16 and model.schedule.stages[1].lam == 0.25
    assert model.schedule.extraction.resolution == 12


def test_a_scale_too_small_for_blender_still_scales_every_stage_to_one_step(
        runs: dict, workdir: Path) -> None:
    assert_ok(runs["tiny scale"])
    stages = report_of(workdir / "tiny scale")["schedule"]["stages"]
    assert [stage["steps"] for stage in stages] == [1] * len(stages)


def test_set_keeps_the_scenes_settings_it_does_not_change(runs: dict, workdir: Path) -> None:
    result = runs["scene"]
    assert_ok(result)
    micro = json.loads(python("-m", "core", "presets", "show", workdir / "micro.toml",
                              "--json").stdout)
    for name in ("Ball", "Box"):
        report = report_of(workdir / "scene" / "meshes" / name)
        schedule = report["schedule"]
        assert schedule["network"]["width"] == 16 and schedule["training"]["precision"] == "fp32"
        # The scene's Preview and Final Resolution and its Steps ×, as without --set.
        assert schedule["extraction"] == {"resolution": 10, "final_resolution": 12}
        assert [s["steps"] for s in schedule["stages"]] == [
            max(1, round(s["steps"] * 0.5)) for s in micro["stages"]]
        assert report["preset"] == "micro"
        assert report["preset_file"] == str((workdir / "micro.toml").resolve())
    # The scene's Steps × leaves its last stage 2 of 5 steps: said for each fit, as without
    # --set, in the panel's name; naming its object, as two are fitted.
    for name in ("Ball", "Box"):
        assert result.stderr.count(f"warning: {name}: Steps × 0.5 leaves 1 of 3 stages") == 1


def test_set_on_a_built_in_preset_records_no_preset_file(runs: dict, workdir: Path) -> None:
    result = runs["builtin"]
    assert_ok(result)
    report = report_of(workdir / "builtin")
    # The built-in itself ran, changed by --set (before, a temporary copy of it, which
    # report.json named as its preset_file and run_fit deleted).
    assert report["preset"] == "preview" and report["preset_file"] is None
    schedule = report["schedule"]
    assert schedule["network"]["width"] == 32 and schedule["training"]["batch"] == 2048
    assert [stage["steps"] for stage in schedule["stages"]] == [30, 30, 30, 30]
    assert schedule["extraction"] == {"resolution": 16, "final_resolution": 16}


def test_several_objects_end_with_each_ones_folder(runs: dict, workdir: Path) -> None:
    result = runs["scene"]
    assert_ok(result)
    meshes = workdir / "scene" / "meshes"
    assert result.stdout.splitlines()[-2:] == [
        f"meshes and report.json of Ball: {meshes / 'Ball'}",
        f"meshes and report.json of Box: {meshes / 'Box'}"]
    assert all((meshes / name / "report.json").is_file() for name in ("Ball", "Box"))
    assert not (meshes / "report.json").exists()


def test_an_object_named_like_an_option_is_fitted(runs: dict, workdir: Path) -> None:
    # Its name reaches the worker's command line (--mesh-name), where "-dash" must not be
    # read as an option.
    result = runs["dash"]
    assert_ok(result)
    assert result.stdout.splitlines()[0] == "-dash: fitting with preset micro"
    assert report_of(workdir / "dash")["status"] == "complete"
    assert (workdir / "dash" / "final.ply").is_file()


def test_fit_takes_overrides_one_a_line_for_its_worker(addon, suzanne, tiny_preset: Path,
                                                        tmp_path: Path) -> None:
    import bpy

    # What run_fit hands the operator: checked as `python -m core fit --set` checks it, blank
    # lines skipped (a script's triple-quoted text), nothing made for a refused one.
    with pytest.raises(RuntimeError, match=r"tiny.toml \(\+ overrides\): \[training\] batch: "):
        bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), output_dir=str(tmp_path),
                                          overrides="\nnetwork.width=16\ntraining.batch=0\n")
    assert not list(tmp_path.iterdir())
    operators = addon.addon.operators
    plan = operators.check_fit(bpy.context, suzanne, preset=str(tiny_preset), steps_scale=2.0,
                               overrides=["network.width=16", "stages.2.steps=30"])
    # The worker is given the overrides, then the steps they leave, scaled.
    assert operators.schedule_argv(plan) == [
        "--set=network.width=16", "--set=stages.2.steps=30", "--set=stages.1.steps=80",
        "--set=stages.2.steps=60", "--set=training.lr_decay_every=1000"]


# name: (run_fit's option, its value); each refused as `python -m core fit` refuses it.
REFUSED = {
    "out of range": ("--set", "training.batch=0"),
    "no key": ("--set", "nope"),
    "unknown section": ("--set", "foo.bar=1"),
    "no such stage": ("--set", "stages.9.lambda=0.1"),
    "unknown key": ("--set", "network.widht=3"),
    "stage resolution": ("--stage-resolution", "7"),
    "precision": ("--precision", "fp16"),
    "no threads": ("--threads", "0"),
    "more threads than CPUs": ("--threads", str(CPUS + 1)),
}


@pytest.fixture(scope="module")
def refusals(workdir: Path) -> dict[str, tuple[subprocess.CompletedProcess, ...]]:
    micro = workdir / "micro.toml"
    argvs = {}
    for name, (option, value) in REFUSED.items():
        argvs[name] = [SCRIPT, "--demo", "--preset", micro, f"{option}={value}",
                       "--out", workdir / "refused" / name]
        argvs[f"core {name}"] = ["-m", "core", "fit", "builtin:sphere", "--preset", micro,
                                 f"{option}={value}", "--out", workdir / "refused" / name]
    done = run_at_once(argvs)
    return {name: (done[name], done[f"core {name}"]) for name in REFUSED}


@pytest.mark.parametrize("case", list(REFUSED))
def test_bad_schedule_options_are_refused_as_the_cli_refuses_them(
        case: str, refusals: dict, workdir: Path) -> None:
    result, cli = refusals[case]
    assert result.returncode == cli.returncode == 2, result.stdout + result.stderr
    # One line, before anything is made or fitted: no stage line, no folder.
    [line] = [text for text in (result.stdout + result.stderr).splitlines() if text.strip()]
    # Word for word; the command line's argparse adds where its help is.
    assert cli.stderr.splitlines()[-1].removesuffix(" (see python -m core fit --help)") == line
    assert not (workdir / "refused").exists()


# Two objects whose names clean up to one folder name, in a scene with a Fits Folder.
MAKE_CLASHING_SCENE = """\
import sys, bpy, bmesh
sys.path.insert(0, sys.argv[2])
import run_fit
bpy.ops.wm.read_homefile(use_empty=True)
run_fit.extension_package()
for name in ("a b", "a_b"):
    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    bm.to_mesh(mesh)
    bpy.context.scene.collection.objects.link(bpy.data.objects.new(name, mesh))
bpy.context.scene.curriculum_sdf.fits_folder = sys.argv[3]
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
"""


def test_objects_sharing_a_fits_folder_subfolder_are_refused_before_any_fit(
        tmp_path: Path) -> None:
    fits = tmp_path / "fits"
    made = python("-c", MAKE_CLASHING_SCENE, tmp_path / "clash.blend", ROOT, fits)
    assert made.returncode == 0, made.stderr
    result = python(*blender_style(tmp_path / "clash.blend", "--object", "a b", "--object",
                                   "a_b", "--preset", "preview"))
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr and "stage" not in result.stdout
    # One line, besides Blender's own "Read blend" as it opens the file (on stderr: stdout
    # is the run's lines alone).
    assert "Read blend" not in result.stdout
    [line] = [said for said in result.stderr.strip().splitlines() if "Read blend" not in said]
    assert line.startswith(f"error: a b and a_b: both would fit into {fits / 'a_b'}")
    assert not fits.exists()  # nothing trained, nothing made
