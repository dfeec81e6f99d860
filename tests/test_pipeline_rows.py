"""A fit's meshes and report.json agree however it ends: a stop (SIGTERM, Ctrl+C) that lands
while a mesh is written waits for the report's row of it, a failure is recorded with its
reason, and a disk too full for a new report still gets its end over the running one."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import tempfile
from pathlib import Path

import pytest

from core import cli, fileutil, pipeline
from core.cli import READER_GONE, build_parser
from core.schedule import load_preset
from core.shapes import builtin_mesh

from .helpers import ROOT, cli_argv, cli_env

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGTERM"), reason="POSIX signals")

NO_SPACE = os.strerror(errno.ENOSPC)


def fit(out: Path, preset: Path, **options) -> list[dict]:
    return list(pipeline.run_fit(builtin_mesh("builtin:sphere"), load_preset(str(preset)),
                                 out, device="cpu", overwrite=True, **options))


def report_of(out: Path) -> dict:
    return json.loads((out / "report.json").read_text(encoding="utf-8"))


def an_earlier_fit(out: Path) -> None:
    """What a complete earlier fit leaves (its meshes stand in as empty files)."""
    out.mkdir()
    for name in ("stage_1.ply", "stage_2.ply", "final.ply", "model.pt"):
        (out / name).write_bytes(b"earlier")
    (out / "report.json").write_text(json.dumps({
        "status": "complete", "stages": [{"mesh": "stage_1.ply"}, {"mesh": "stage_2.ply"}],
        "final": {"mesh": "final.ply"}, "earlier_meshes": []}), encoding="utf-8")


def assert_true_to_the_folder(out: Path) -> None:
    """Every mesh in ``out`` is one its report lists, as this fit's or an earlier one's, and
    every one it lists is there; an earlier fit's is still that fit's file."""
    report = report_of(out)
    own = {row["mesh"] for row in [*report["stages"], report["final"] or {}] if row.get("mesh")}
    earlier = set(report["earlier_meshes"])
    assert not own & earlier, report
    assert {p.name for p in out.glob("*.ply")} == own | earlier, report
    for name in own:
        assert (out / name).read_bytes() != b"earlier", name
    for name in earlier:
        assert (out / name).read_bytes() == b"earlier", name


@pytest.fixture
def sigterm_stops():
    """SIGTERM raises KeyboardInterrupt, as the command line makes it."""
    with cli._signals_stop():
        yield


@pytest.mark.parametrize("mesh", ["stage_1.ply", "final.ply"])
def test_a_stop_landing_as_a_mesh_is_written_waits_for_its_row(tmp_path, tiny_preset,
                                                               monkeypatch, sigterm_stops, mesh):
    out = tmp_path / "out"
    an_earlier_fit(out)
    write_ply = pipeline.write_ply

    def write_then_stop(path, vertices, faces):
        write_ply(path, vertices, faces)
        if Path(path).name == mesh:
            os.kill(os.getpid(), signal.SIGTERM)  # a farm's stop, just after the mesh

    monkeypatch.setattr(pipeline, "write_ply", write_then_stop)
    with pytest.raises(KeyboardInterrupt):
        fit(out, tiny_preset)
    # Before, stage_1.ply (or final.ply) was this fit's while the report, cancelled, still
    # called it the earlier fit's.
    assert_true_to_the_folder(out)
    report = report_of(out)
    assert report["status"] == "cancelled" and "error" not in report
    if mesh == "final.ply":  # the stop came once everything was written
        assert report["final"]["mesh"] == "final.ply" and report["earlier_meshes"] == []
        assert (out / "model.pt").read_bytes() != b"earlier"
    else:
        assert [row["mesh"] for row in report["stages"]] == ["stage_1.ply"]
        assert report["earlier_meshes"] == ["final.ply", "stage_2.ply"]
        assert not (out / "model.pt").exists()  # it matches the earlier meshes no more


def disk_full_in(folder: Path, monkeypatch) -> None:
    """From now on no new file can be made in ``folder``, as on a full disk (the atomic writes
    of meshes and reports each make one)."""
    mkstemp = tempfile.mkstemp

    def full(*args, **kwargs):
        if Path(kwargs.get("dir", "")).resolve() == folder.resolve():
            raise OSError(errno.ENOSPC, NO_SPACE)
        return mkstemp(*args, **kwargs)

    monkeypatch.setattr(tempfile, "mkstemp", full)


def test_a_mesh_the_disk_has_no_room_for_fails_the_fit_with_its_reason(tmp_path, tiny_preset,
                                                                       monkeypatch):
    out = tmp_path / "out"
    write_ply = pipeline.write_ply

    def full_at_stage_2(path, vertices, faces):
        if Path(path).name == "stage_2.ply":
            raise OSError(errno.ENOSPC, NO_SPACE, str(path))
        write_ply(path, vertices, faces)

    monkeypatch.setattr(pipeline, "write_ply", full_at_stage_2)
    with pytest.raises(OSError, match=NO_SPACE):
        fit(out, tiny_preset)
    report = report_of(out)
    # Before, "failed" without saying why: the reason was only in the command line's output.
    assert report["status"] == "failed"
    assert report["error"] == f"{out.resolve() / 'stage_2.ply'}: {NO_SPACE}"
    assert_true_to_the_folder(out)


def test_a_disk_full_after_a_mesh_leaves_a_failed_report_that_lists_what_is_there(
        tmp_path, tiny_preset, monkeypatch):
    out = tmp_path / "out"
    write_ply = pipeline.write_ply

    def then_full(path, vertices, faces):
        write_ply(path, vertices, faces)
        if Path(path).name == "stage_2.ply":  # its report, and any later one, has no room
            disk_full_in(out, monkeypatch)

    monkeypatch.setattr(pipeline, "write_ply", then_full)
    with pytest.raises(OSError, match=NO_SPACE):
        fit(out, tiny_preset)
    report = report_of(out)  # still JSON
    # Before, "running" (as if the fit went on), and a stage_2.ply it did not list.
    assert report["status"] == "failed" == fileutil.fit_status(out)
    assert [row["mesh"] for row in report["stages"]] == ["stage_1.ply"]
    assert_true_to_the_folder(out)
    assert not list(out.glob(".*.tmp"))


def test_mark_ended_writes_only_an_end_and_gets_it_onto_a_full_disk(tmp_path, monkeypatch):
    report = {"status": "running", "stages": [{"mesh": "stage_1.ply"}]}
    fileutil.write_json(tmp_path / "report.json", report)
    for status in ("complete", "running", "Failed"):
        with pytest.raises(ValueError, match="status must be one of failed, cancelled"):
            fileutil.mark_ended(tmp_path, status)
    assert report_of(tmp_path) == report
    disk_full_in(tmp_path, monkeypatch)
    for status, error in (("cancelled", None), ("failed", "the worker was killed (signal 9)")):
        (tmp_path / "report.json").write_text(json.dumps(report, indent=2) + "\n",
                                              encoding="utf-8")
        fileutil.mark_ended(str(tmp_path), status, error)  # a script's path may be a str
        # Its status in place of "running", the rest as it was (no room for the reason).
        assert report_of(tmp_path) == report | {"status": status}


def test_the_advice_to_train_longer_names_the_callers_setting(tmp_path, tiny_preset,
                                                              monkeypatch):
    from core.extraction import extract_surface

    def inside_at_the_edge(field, resolution: int, device):  # as a fit too short leaves it
        return extract_surface(lambda p: p.norm(dim=1) - 1.2, resolution, device=device)

    monkeypatch.setattr(pipeline, "extract_surface", inside_at_the_edge)
    events = fit(tmp_path / "out", tiny_preset, scale_option="Steps ×")
    # Before, every front end said "(a larger --scale-steps, Steps × in Blender, or …)".
    assert [e["message"] for e in events if e["event"] == "warning"] == [
        pipeline.open_at_bounds_warning("Steps ×")]
    assert pipeline.open_at_bounds_warning("Steps ×").endswith(
        "train longer (a larger Steps ×, or another preset)")
    args = build_parser().parse_args(["fit", "x.obj", "--scale-steps-name=Steps ×"])
    assert args.scale_steps_name == "Steps ×"
    assert build_parser().parse_args(["fit", "x.obj"]).scale_steps_name == "--scale-steps"


def test_a_worker_whose_reader_went_away_records_why_it_failed(tmp_path, slow_preset):
    out = tmp_path / "out"
    # As the add-on runs it: events read from stdout, cancel written to stdin.
    worker = subprocess.Popen(cli_argv("fit", "builtin:sphere", "--preset", slow_preset,
                                       "--out", out, "--events", "--device", "cpu"),
                              env=cli_env(), cwd=ROOT, stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in worker.stdout:
            if json.loads(line)["event"] == "stage_finished":
                break
        # Its parent killed (kill -9): both of its pipes close at once.
        worker.stdin.close()
        worker.stdout.close()
        assert worker.wait(timeout=60) == 1
    finally:
        worker.kill()
    assert worker.stderr.read().splitlines()[-1] == f"error: {READER_GONE}"
    report = report_of(out)
    # Before, "failed" with no reason: it was only in the worker's log.
    assert report["status"] == "failed" and report["error"] == READER_GONE


def test_a_loss_that_rose_in_stages_too_short_to_train_blames_them_not_the_learning_rate():
    from core.schedule import apply_overrides

    preview = load_preset("preview")
    rose, cause, remedy = pipeline._loss_rose(0.01, 0.02, preview, "Steps ×")
    note = "(training.lr is 0.001; the presets use 5e-4 to 1e-3)"
    assert rose.endswith(f"a learning rate too high does this, and leaves no surface at any "
                         f"resolution {note}")
    assert cause == "its training loss rose, as the warning said"
    assert remedy == f"fit again with a lower learning rate {note}"
    # A preset's own short stage (a warm-up) in a long schedule is no reason.
    warmed = apply_overrides(preview, ["stages.1.steps=5"])
    assert "a learning rate too high" in pipeline._loss_rose(0.01, 0.02, warmed, "x")[0]
    short = apply_overrides(preview, [], scale_steps=0.005)
    assert short.total_steps < 10 * len(short.stages)
    assert pipeline._loss_rose(0.01, 0.02, short, "Steps ×") == (
        "the training loss rose (from 0.01 at the first step to 0.02 at the end) in "
        f"{short.total_steps} steps, too few to train; train longer (a larger Steps ×)",
        "its training loss rose, as the warning said",
        "fit again with more steps (a larger Steps ×)")
    assert pipeline._loss_rose(0.02, 0.01, short, "Steps ×") is None
    # A learning rate far above the presets' is blamed however short the fit.
    wild = apply_overrides(preview, ["training.lr=1e30"], scale_steps=0.005)
    assert pipeline._loss_rose(0.01, 0.02, wild, "Steps ×").remedy == (
        "fit again with a lower learning rate (training.lr is 1e+30; the presets use 5e-4 to "
        "1e-3)")
    # A part thinner than a cell, warned of before training, is the likelier cause at a
    # learning rate near the presets': its warning says what to do, and nothing is added.
    assert pipeline._loss_rose(0.01, 0.02, preview, "Steps ×", thin_part=True) is None
    assert pipeline._loss_rose(0.01, 0.02, wild, "Steps ×", thin_part=True) is not None
