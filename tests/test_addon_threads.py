"""The CPU threads a fit's or Re-extract's worker runs on: the preference Training Threads, the
operators' ``threads`` override, given to the worker as ``--threads=N``, and a number above
the CPUs this process may use refused when Fit is pressed, not by the worker."""

from __future__ import annotations

import json
import os
import re
from contextlib import contextmanager
from types import SimpleNamespace

import pytest

from .addon_helpers import StubLayout, fake_final, result
from .conftest import ADDON_MODULE

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender

CPUS = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
PREFERENCES = "Preferences > Add-ons > Curriculum SDF"


@contextmanager
def preferred_threads(threads: int):
    prefs = bpy.context.preferences.addons[ADDON_MODULE].preferences
    prefs.threads = threads
    try:
        yield prefs
    finally:
        prefs.threads = 0


def test_a_fit_and_its_re_extract_run_on_the_threads_asked_for(addon, suzanne, tiny_preset,
                                                               tmp_path):
    out = tmp_path / "job"
    # The override wins over the preference (all CPUs).
    assert bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), device="CPU",
                                             output_dir=str(out), threads=1) == {"FINISHED"}
    report = json.loads((out / "report.json").read_text(encoding="utf-8"))
    assert report["status"] == "complete"
    assert report["threads"] == {"torch": 1, "numba": 1}

    # Re-extract's worker computes too: it is given the same option, and takes it.
    job = addon.addon.operators.start_reextract(result("Suzanne · final"), 16, 1)
    assert "--threads=1" in job.process.args
    job.run()
    assert not job.error and (out / "final_16.ply").is_file()


def test_the_preference_sets_the_threads_and_0_leaves_them_unlimited(addon, suzanne,
                                                                     tiny_preset):
    operators = addon.addon.operators

    def plan(**kwargs):
        return operators.check_fit(bpy.context, suzanne, preset=str(tiny_preset), **kwargs)

    assert plan().threads == 0 and operators.threads_argv(0) == []
    with preferred_threads(1):
        assert plan().threads == 1 and operators.threads_argv(1) == ["--threads=1"]
        assert plan(threads=0).threads == 0  # the override's 0: every CPU


def test_threads_above_the_cpus_are_refused_when_fit_is_pressed(addon, suzanne, tiny_preset,
                                                                tmp_path, monkeypatch):
    out = tmp_path / "job"
    for threads in (CPUS + 1, -2):
        with pytest.raises(RuntimeError, match=rf"threads must be -1\.\.{CPUS}, the CPUs this "
                                               rf"process may use \(got {threads}\)"):
            bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), output_dir=str(out),
                                              threads=threads)
    with preferred_threads(CPUS + 1) as prefs:
        refusal = (f"Training Threads must be 0..{CPUS}, the CPUs this process may use (got "
                   f"{CPUS + 1}); set it in {PREFERENCES} (0: all of them)")
        with pytest.raises(RuntimeError, match=f"Error: {re.escape(refusal)}$"):
            bpy.ops.object.curriculum_sdf_fit(preset=str(tiny_preset), output_dir=str(out))
        # The preferences say so under the setting, before any Fit.
        layout = StubLayout()
        type(prefs).draw(SimpleNamespace(layout=layout), bpy.context)
        assert refusal in layout.texts
        # Re-extract asks the same, before it looks for the model.
        final = fake_final("Suzanne", tmp_path / "model.pt")
        bpy.context.view_layer.objects.active = final
        with pytest.raises(RuntimeError, match="Training Threads must be"):
            bpy.ops.object.curriculum_sdf_reextract(resolution=16)
        # Inside run_fit.py, its own option is the advice.
        monkeypatch.setattr(addon.addon.deps, "threads_option", "--threads N")
        with pytest.raises(addon.core.errors.UserError, match=r"\(got \d+\); pass --threads N$"):
            addon.addon.operators.worker_threads()
    assert not out.exists() and not addon.addon.jobs.running()
