"""A cancelled fit whose worker does not stop within the grace period, so that Cancel (or
run_fit's Ctrl+C or SIGTERM) kills it: it never writes its end, and the add-on, which sees
it go, marks its report.json cancelled, as the worker says of a cancel it heeds.

The worker is stopped (SIGSTOP) before the cancel: it then reads no "cancel", handles no
SIGTERM, and only the SIGKILL that ends the grace ends it.
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest

from core import fileutil

from .addon_helpers import progress, result, tick_until
from .helpers import live_children, temporaries
from .test_run_fit import TIMEOUT, demo_at_first_stage, worker_of

bpy = pytest.importorskip("bpy")

pytestmark = [pytest.mark.blender,
              pytest.mark.skipif(not hasattr(signal, "SIGSTOP"), reason="POSIX signals")]


def read(folder: Path) -> dict:
    return json.loads((folder / "report.json").read_text(encoding="utf-8"))


def test_a_cancel_the_worker_ignores_until_killed_leaves_a_cancelled_report(
        addon, suzanne, slow_preset, tmp_path):
    out = tmp_path / "job"
    # As the Fit button starts it; the test ticks the timer as Blender would.
    job = addon.addon.jobs.start(addon.addon.operators.start_fit(
        bpy.context, suzanne, preset=str(slow_preset), output_dir=str(out), device="CPU"))
    tick_until(addon, lambda: result("Suzanne · stage 1") is not None)
    assert read(out)["status"] == "running"
    os.kill(job.process.pid, signal.SIGSTOP)
    assert bpy.ops.object.curriculum_sdf_cancel() == {"FINISHED"}
    tick_until(addon, lambda: not progress("Suzanne").running, timeout=30)

    assert job.process.returncode == -signal.SIGKILL  # it never saw the cancel
    item = progress("Suzanne")
    assert item.status == "Cancelled" and not item.error
    report = read(out)
    # Before, it still said running (fit_status: interrupted).
    assert report["status"] == "cancelled" == fileutil.fit_status(out)
    assert "error" not in report  # as the worker's own cancel writes it
    assert len(report["stages"]) == 1 and (out / "stage_1.ply").is_file()
    assert result("Suzanne · stage 1") is not None  # what was imported stays
    assert not live_children() and not temporaries(out)


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux's /proc")
def test_run_fit_stopped_while_its_worker_ignores_it_leaves_a_cancelled_report(
        slow_preset, tmp_path):
    # run_fit fits through the add-on's operator: SIGTERM (a farm's timeout) cancels the
    # job it waits for, whose worker is then killed.
    out = tmp_path / "out"
    process = demo_at_first_stage(out, slow_preset)
    os.kill(worker_of(process.pid), signal.SIGSTOP)
    process.send_signal(signal.SIGTERM)
    stdout, stderr = process.communicate(timeout=TIMEOUT)
    assert process.returncode == 130, stdout + stderr
    assert stderr.splitlines()[-1] == "cancelled", stderr
    report = read(out / "meshes")
    assert report["status"] == "cancelled" == fileutil.fit_status(out / "meshes")
    assert "error" not in report and len(report["stages"]) == 1
    assert [p.name for p in out.iterdir()] == ["meshes"]  # no scene, no contact sheet


def test_a_cancelled_end_is_marked_only_where_the_report_still_runs(tmp_path):
    def report(status: str) -> dict:
        (tmp_path / "report.json").write_text(json.dumps({"status": status, "stages": []}),
                                              encoding="utf-8")
        return read(tmp_path)

    # A fit that ended itself said how: that stays its word.
    for status in ("complete", "cancelled", "failed"):
        before = report(status)
        fileutil.mark_ended(tmp_path, "cancelled")
        assert read(tmp_path) == before
    # A fit holding the folder (a retry that took it meanwhile) writes there now.
    before = report("running")
    with fileutil.hold_folder(tmp_path):
        fileutil.mark_ended(tmp_path, "cancelled")
    assert read(tmp_path) == before
    fileutil.mark_ended(tmp_path, "cancelled")
    assert read(tmp_path) == {"status": "cancelled", "stages": []}
    fileutil.mark_ended(tmp_path / "gone", "cancelled")  # a folder that went: nothing to mark


def test_a_quick_cancel_leaves_an_earlier_fits_report_as_it_was(addon, suzanne, tiny_preset,
                                                                tmp_path):
    operators = addon.addon.operators
    out = tmp_path / "job"

    def fit() -> object:
        return addon.addon.jobs.start(operators.start_fit(
            bpy.context, suzanne, preset=str(tiny_preset), output_dir=str(out), device="CPU"))

    fit()
    tick_until(addon, lambda: not progress("Suzanne").running)
    report = json.loads((out / "report.json").read_text())
    report["status"] = "running"  # as a Blender that crashed mid-fit leaves it
    (out / "report.json").write_text(json.dumps(report))
    fit().cancel()  # at once: before its worker writes a report of its own
    tick_until(addon, lambda: not progress("Suzanne").running)
    assert json.loads((out / "report.json").read_text())["status"] == "running"
    assert fileutil.fit_status(out) == fileutil.INTERRUPTED
