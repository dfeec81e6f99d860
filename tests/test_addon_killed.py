"""A fit's worker killed where it cannot say so (SIGKILL, as the out-of-memory killer does):
the add-on, which sees it end, marks its report.json failed with the reason the panel shows,
so that whoever reads the file does not wait for a fit that is gone."""

from __future__ import annotations

import json
import os
import signal
import sys

import pytest

from .addon_helpers import draw_panel, progress, result, set_training_python, tick_until
from .helpers import live_children, temporaries

bpy = pytest.importorskip("bpy")

pytestmark = [pytest.mark.blender,
              pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="POSIX signals")]


def test_a_worker_killed_mid_fit_leaves_a_failed_report_and_its_stages(
        addon, suzanne, slow_preset, tmp_path):
    from curriculum_sdf.core.fileutil import fit_status

    out = tmp_path / "job"
    # As the Fit button starts it; the test ticks the timer as Blender would.
    job = addon.addon.jobs.start(addon.addon.operators.start_fit(
        bpy.context, suzanne, preset=str(slow_preset), output_dir=str(out), device="CPU"))
    tick_until(addon, lambda: result("Suzanne · stage 1") is not None)
    assert json.loads((out / "report.json").read_text(encoding="utf-8"))["status"] == "running"
    os.kill(job.process.pid, signal.SIGKILL)
    tick_until(addon, lambda: not progress("Suzanne").running, timeout=30)

    item = progress("Suzanne")
    assert item.status == "Failed"
    assert item.error.startswith("the worker was killed (signal 9)") and "\n" not in item.error
    assert item.error in draw_panel(addon)  # the panel's line under Fit
    report = json.loads((out / "report.json").read_text(encoding="utf-8"))
    assert report["status"] == "failed" == fit_status(out)
    assert report["error"] == item.error
    # What it had done stays, in the folder and in the scene.
    assert len(report["stages"]) == 1 and (out / "stage_1.ply").is_file()
    assert len(result("Suzanne · stage 1").data.polygons) > 100
    assert result("Suzanne · final") is None
    assert not live_children() and not temporaries(out)


def test_a_report_is_marked_only_where_it_still_runs_and_the_folder_is_free(addon, tmp_path):
    from curriculum_sdf.core import fileutil

    def report(status: str) -> dict:
        (tmp_path / "report.json").write_text(json.dumps({"status": status, "stages": []}),
                                              encoding="utf-8")
        return json.loads((tmp_path / "report.json").read_text(encoding="utf-8"))

    # A fit that ended itself said how: that stays its word.
    for status in ("complete", "cancelled", "failed"):
        before = report(status)
        fileutil.mark_ended(tmp_path, "failed", "the worker was killed (signal 9)")
        assert json.loads((tmp_path / "report.json").read_text(encoding="utf-8")) == before
    # A fit holding the folder (a retry that took it meanwhile) writes there now.
    before = report("running")
    with fileutil.hold_folder(tmp_path):
        fileutil.mark_ended(tmp_path, "failed", "the worker was killed (signal 9)")
    assert json.loads((tmp_path / "report.json").read_text(encoding="utf-8")) == before
    fileutil.mark_ended(tmp_path, "failed", "the worker was killed (signal 9)")
    assert json.loads((tmp_path / "report.json").read_text(encoding="utf-8")) == {
        "status": "failed", "stages": [], "error": "the worker was killed (signal 9)"}
    fileutil.mark_ended(tmp_path / "gone", "failed", "x")  # a folder that went: nothing to mark


@pytest.fixture
def wrapped_python(addon, tmp_path):
    """A training Python that runs the real one, except for ``-m core fit``, which does what
    the file ``fit.sh`` beside it says; returns that file."""
    fit = tmp_path / "fit.sh"
    fit.write_text("", encoding="utf-8")
    python = tmp_path / "python"
    python.write_text(f'#!/bin/sh\nif [ "$1" = "-m" ] && [ "$3" = "fit" ]; then . "{fit}"; fi\n'
                      f'exec "{sys.executable}" "$@"\n', encoding="utf-8")
    python.chmod(0o755)
    set_training_python(addon, str(python))
    try:
        assert addon.addon.deps.status(wait=True).ok
        yield fit
    finally:
        set_training_python(addon, "")


def new_job_folders(addon, fit) -> list[tuple[str, ...]]:
    """What the job folders made by ``fit()`` (a Fit that fails) hold."""
    root = addon.addon.deps.user_folder("jobs")
    before = set(root.iterdir())
    with pytest.raises(RuntimeError):
        fit()
    return [tuple(sorted(p.name for p in folder.iterdir()))
            for folder in set(root.iterdir()) - before]


def test_a_crashed_worker_keeps_its_job_folder_a_refusing_one_does_not(addon, suzanne,
                                                                       wrapped_python):
    fit = bpy.ops.object.curriculum_sdf_fit
    wrapped_python.write_text('echo "Traceback (most recent call last):" >&2\n'
                              'echo "RuntimeError: CUDA error: an illegal memory access" >&2\n'
                              "exit 1\n", encoding="utf-8")
    # Before, it went with the traceback its log held. It ended before any report of its
    # own: the folder gets one that says how (before, it had none).
    [kept] = new_job_folders(addon, fit)
    assert kept == ("input.ply", "report.json", "worker.log")
    assert progress("Suzanne").error == ("the worker stopped with exit status 1: RuntimeError: "
                                         "CUDA error: an illegal memory access")
    # The command line's own refusal of the input (its exit status for a user's mistake).
    wrapped_python.write_text('echo "error: Suzanne: the mesh encloses no volume" >&2\nexit 2\n',
                              encoding="utf-8")
    assert new_job_folders(addon, fit) == []
    assert progress("Suzanne").error == "Suzanne: the mesh encloses no volume"


def test_a_worker_that_cannot_start_leaves_no_job_folder(addon, suzanne, wrapped_python):
    # The Python goes between its check and Fit: the job folder was refused by this
    # process's own lock on it, and stayed.
    python = wrapped_python.parent / "python"
    python.unlink()
    assert new_job_folders(addon, bpy.ops.object.curriculum_sdf_fit) == []
    assert progress("Suzanne").error == f"cannot start {python}: No such file or directory"
