"""The fit's progress lines: one per stage and one for the final mesh, with its own metrics."""

from __future__ import annotations

import io

from core.progress import ProgressBar


def mesh_row(resolution: int, chamfer: float | None) -> dict:
    """The measurements of one mesh, as core.pipeline's _extract reports them."""
    found = chamfer is not None
    return {"resolution": resolution, "extract_seconds": 0.5, "vertices": 600 if found else 0,
            "faces": 1200 if found else 0, "chamfer_x1e3": chamfer,
            "mesh_accuracy": 0.0123 if found else None, "emd": 0.0456 if found else None,
            "mesh": "final.ply" if found else None}


def shown(final: dict, fade_in: bool = False) -> list[str]:
    stream = io.StringIO()
    bar = ProgressBar(stream)
    bar.show({"event": "stage_finished", "stage": 2, "stages": 2, "layers": 4, "fade_in": fade_in,
              "epsilon": 0.0, "lambda": 0.1, "loss": 0.01, "train_seconds": 1.0,
              "points_per_second": 5000.0, "index": 2, "steps": 40, "no_surface": False,
              **mesh_row(128, 0.930)})
    bar.show({"event": "finished", "out_dir": "out/fit", "report": "out/fit/report.json",
              "model": "out/fit/model.pt", "final_mesh": final["mesh"],
              "no_surface": final["mesh"] is None, "total_seconds": 62.0, "final": final})
    return stream.getvalue().splitlines()


def test_the_final_mesh_gets_its_own_line_with_its_own_metrics():
    stage, final, done = shown(mesh_row(256, 0.951))
    assert stage.startswith("stage 2/2: 40 steps, 4 layers, eps 0, lambda 0.1,")
    assert "chamfer x1e3 0.9300 at 128^3" in stage
    assert final == ("final mesh at 256^3: 1,200 faces, chamfer x1e3 0.9510, "
                     "mesh accuracy 0.01230, emd 0.04560")
    assert done == "done in 1m02s: out/fit"


def test_a_stage_that_grows_the_network_says_so():
    stage, _, _ = shown(mesh_row(256, 0.951), fade_in=True)
    assert stage.startswith("stage 2/2: 40 steps, 4 layers (last fading in), eps 0,")


def test_a_final_field_without_surface_says_so_on_the_final_line():
    _, final, done = shown(mesh_row(256, None))
    assert final == "final mesh at 256^3: no surface"
    assert done.startswith("trained, with no final mesh,")


def test_it_writes_to_the_stderr_of_when_it_is_made(monkeypatch):
    stream = io.StringIO()
    monkeypatch.setattr("sys.stderr", stream)  # as a host (or a test's capture) swaps it
    ProgressBar().show({"event": "warning", "message": "mind the gap"})
    assert stream.getvalue() == "warning: mind the gap\n"


def test_a_log_gets_a_line_of_progress_a_minute_where_a_terminal_gets_the_bar(monkeypatch):
    from core import progress

    clock = iter([1000.0, 1030.0, 1061.0, 1062.0, 1100.0])
    monkeypatch.setattr(progress.time, "monotonic", lambda: next(clock))
    stream = io.StringIO()  # no terminal: a log file, a farm's collector
    bar = ProgressBar(stream)
    for step in (10, 20, 30):
        bar.show({"event": "progress", "stage": 7, "step": step, "steps": 800,
                  "done_steps": 1200 + step, "total_steps": 2000, "loss": 0.0123,
                  "eta_seconds": 600.0})
    # Silent for its first minute, then a line, and the next only a minute after that one.
    assert stream.getvalue().splitlines() == [
        "progress: stage 7 step 20/800 loss 0.01230 10m00s left"]
