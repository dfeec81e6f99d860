"""What the Fit and Re-extract operators report: a fit's status line together with its warning,
the range of their ``threads`` as it is, and the worker told how its caller scales the steps,
so that its advice to train longer names the setting the user has."""

from __future__ import annotations

import os
import re
from contextlib import redirect_stdout
from io import StringIO

import pytest

from .addon_helpers import activate, fake_final, fitted, monkey, result, tetra

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender

CPUS = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def test_a_refit_with_a_warning_reports_its_status_too(addon, suzanne, tiny_preset, tmp_path):
    fitted(addon, suzanne, tetra(tmp_path / "earlier.ply"))  # stages 1, 2 and the final
    result("Suzanne · final").name = "Keeper"
    activate(suzanne)
    said = StringIO()
    with redirect_stdout(said):  # bpy.ops echoes an operator's reports to stdout
        assert bpy.ops.object.curriculum_sdf_fit(
            preset=str(tiny_preset), device="CPU", output_dir=str(tmp_path / "job"),
        ) == {"FINISHED"}
    # Before, only the warning: the line that says what the refit replaced was dropped.
    status, warning = said.getvalue().splitlines()
    assert status == "Info: Suzanne: Finished; replaced 2 earlier results"
    # Last, so that the status bar, which shows the last report, shows it (after any warning
    # of the worker's: a tiny fit's mesh may be open at the grid's edge).
    assert warning.startswith("Warning: ") and warning.endswith(
        "Keeper stayed as your own (renamed by you, so not replaced), no longer a result")


def test_threads_out_of_range_are_refused_with_the_range_they_have(addon, blank_scene,
                                                                   tmp_path):
    source = monkey("Src")
    model = tmp_path / "model.pt"
    model.write_bytes(b"")
    meaning = "-1: the preference's Training Threads, 0: not limited"
    for threads in (-2, CPUS + 1):
        # Before, "threads must be 0..N" also for -1, the default.
        refusal = re.escape(f"threads must be -1..{CPUS}, the CPUs this process may use (got "
                            f"{threads}); {meaning}")
        activate(fake_final("Src", model))
        with pytest.raises(RuntimeError, match=rf"^Error: {refusal}\n$"):
            bpy.ops.object.curriculum_sdf_reextract(resolution=12, threads=threads)
        activate(source)
        with pytest.raises(RuntimeError, match=rf"^Error: {refusal}\n$"):
            bpy.ops.object.curriculum_sdf_fit(threads=threads)
    assert not addon.addon.jobs.running() and not list(tmp_path.glob("extract_*.log"))
    assert meaning in addon.addon.operators.THREADS_DESCRIPTION


def test_the_worker_is_told_what_its_caller_scales_the_steps_with(addon, suzanne, tiny_preset,
                                                                   tmp_path, monkeypatch):
    operators = addon.addon.operators

    def worker_argv(out: str) -> list[str]:
        job = operators.start_fit(bpy.context, suzanne, preset=str(tiny_preset),
                                  output_dir=str(tmp_path / out), device="CPU")
        job.cancel()  # only its command line matters
        job.run()
        return job.process.args

    # The panel's and a script's Fit: the panel's name.
    assert "--scale-steps-name=Steps ×" in worker_argv("panel")
    monkeypatch.setattr(operators, "steps_scale_option", "--scale-steps")  # as run_fit sets it
    assert "--scale-steps-name=--scale-steps" in worker_argv("run_fit")
