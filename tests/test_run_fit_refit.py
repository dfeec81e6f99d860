"""Fitting a source again, with run_fit.py and with the Fit operator: the run's outcome is
decided by how it ended, not by its status line ("Finished; replaced 3 earlier results");
and the warning of stages scaled too short names what scaled them (run_fit's --scale-steps,
else the scene's Steps ×, as the panel names it).

The run_fit runs are subprocesses, two at a time; the operator's fits run in this process.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from .addon_helpers import activate, fitted, monkey, progress, tetra
from .conftest import TINY_STEPS, tiny_schedule_toml
from .test_run_fit import ROOT, SCRIPT, assert_ok, run_at_once

bpy = pytest.importorskip("bpy")
pytestmark = pytest.mark.blender

# A saved scene whose Steps × is 0.1: Suzanne, selected, and nothing fitted yet.
MAKE_SCALED_SCENE = """\
import sys, bpy
sys.path.insert(0, sys.argv[2])
import run_fit
bpy.ops.wm.read_homefile(use_empty=True)
run_fit.extension_package()
bpy.ops.mesh.primitive_monkey_add()
bpy.context.scene.curriculum_sdf.steps_scale = 0.1
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[1])
"""


def short_stages(option: str, scale: float, steps: int, enough: str) -> str:
    """The warning of both tiny stages scaled to ``steps`` by ``option`` ``scale``."""
    return (f"warning: {option} {scale:g} leaves 2 of 2 stages with under 10 steps (stage 1: "
            f"{steps} of {TINY_STEPS}, stage 2: {steps} of {TINY_STEPS}), too few to train; "
            f"{option} {enough} or more avoids it")


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    """A demo fit and a scene with Steps × 0.1; then, at once, a refit of the demo's saved
    scene and two fits of the scaled scene, by its Steps × and by --scale-steps."""
    folder = tmp_path_factory.mktemp("run-fit-refit")
    tiny = folder / "tiny.toml"
    tiny.write_text(tiny_schedule_toml(), encoding="utf-8")
    first = run_at_once({
        "demo": [SCRIPT, "--demo", "--preset", tiny, "--out", folder / "x1"],
        "scene": ["-c", MAKE_SCALED_SCENE, folder / "scaled.blend", ROOT],
    })
    assert_ok(first["demo"])
    assert first["scene"].returncode == 0, first["scene"].stderr
    second = run_at_once({
        "refit": [SCRIPT, folder / "x1" / "scene.blend", "--preset", tiny, "--out",
                  folder / "x2"],
        "scene's": [SCRIPT, folder / "scaled.blend", "--preset", tiny, "--export-dir",
                    folder / "scaled-by-scene"],
        "option": [SCRIPT, folder / "scaled.blend", "--preset", tiny, "--scale-steps", "0.2",
                   "--export-dir", folder / "scaled-by-option"],
    })
    return {**first, **second}, folder


def test_a_refit_of_a_saved_scene_succeeds_and_says_what_it_replaced(runs: tuple) -> None:
    done, folder = runs
    result = done["refit"]
    assert_ok(result)
    out = folder / "x2"
    assert sorted(p.name for p in out.iterdir()) == ["contact_sheet.png", "meshes",
                                                     "scene.blend"]
    assert (f"Suzanne: 2 stage objects + final in collection 'Curriculum SDF: Suzanne'; job "
            f"folder {out / 'meshes'}; replaced 3 earlier results") in result.stdout.splitlines()
    assert "error" not in result.stderr


def test_run_fit_names_the_scenes_steps_scale_as_the_panel_does(runs: tuple) -> None:
    result = runs[0]["scene's"]
    said = (result.stdout + result.stderr).splitlines()
    assert "Traceback" not in result.stdout + result.stderr
    assert said.count(short_stages("Steps ×", 0.1, 4, "0.25")) == 1, said
    assert not [line for line in said if "--scale-steps 0.1" in line]


def test_run_fit_names_its_scale_steps_where_that_scaled_them(runs: tuple) -> None:
    result = runs[0]["option"]
    said = (result.stdout + result.stderr).splitlines()
    assert "Traceback" not in result.stdout + result.stderr
    # --scale-steps wins over the scene's Steps × 0.1, and is named.
    assert said.count(short_stages("--scale-steps", 0.2, 8, "0.25")) == 1, said
    assert not [line for line in said if "Steps × 0." in line]
    report = json.loads((runs[1] / "scaled-by-option" / "report.json").read_text("utf-8"))
    assert [stage["steps"] for stage in report["schedule"]["stages"]] == [8, 8]


def test_fit_names_the_panels_steps_scale_in_its_warning(addon, suzanne, tiny_preset,
                                                         tmp_path) -> None:
    settings = bpy.context.scene.curriculum_sdf
    settings.preset, settings.steps_scale = str(tiny_preset), 0.05
    job = tmp_path / "job"
    # Two steps a stage: it may end without a surface, which is a warning too.
    assert bpy.ops.object.curriculum_sdf_fit(device="CPU", output_dir=str(job)) == {"FINISHED"}
    warning = progress("Suzanne").warning
    assert short_stages("Steps ×", 0.05, 2, "0.25").removeprefix("warning: ") in warning
    assert "--scale-steps 0.05" not in warning
    # The worker trained the scaled steps, with the preset's decay period (only above 1
    # does scaling stretch it).
    report = json.loads((job / "report.json").read_text(encoding="utf-8"))
    assert [stage["steps"] for stage in report["schedule"]["stages"]] == [2, 2]
    assert report["schedule"]["training"]["lr_decay_every"] == 500


def test_a_refit_cancelled_after_it_replaced_results_is_cancelled(addon, blank_scene,
                                                                  slow_preset, tmp_path) -> None:
    jobs, results = addon.addon.jobs, addon.addon.results
    source = monkey("Rock")
    fitted(addon, source, tetra(tmp_path / "tetra.ply"))  # 2 stages and a final

    def stop_after_a_stage(event: dict) -> None:  # as Ctrl+C in run_fit, or Esc
        if event["event"] == "stage_finished":
            jobs.request_stop()

    activate(source)
    results.listeners.append(stop_after_a_stage)
    try:
        outcome = bpy.ops.object.curriculum_sdf_fit(preset=str(slow_preset), device="CPU",
                                                    output_dir=str(tmp_path / "job"))
    finally:
        results.listeners.remove(stop_after_a_stage)
    # Its first stage replaced the earlier results, which the status line says: still a
    # cancel, which run_fit reads from the operator as Ctrl+C.
    assert progress("Rock").status == "Cancelled; replaced 3 earlier results"
    assert outcome == {"CANCELLED"}
    assert [o.name for o in results.result_objects("Rock")] == ["Rock · stage 1"]

