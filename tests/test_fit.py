"""End to end through the engine: a tiny schedule on a small closed shape."""

import json

import numpy as np
import pytest
import torch

from core.errors import Cancelled, UserError
from core.extraction import extract_dense, extract_surface
from core.modelfile import load_model
from core.network import sdf_field
from core.pipeline import run_fit
from core.ply import read_ply
from core.schedule import load_preset, replace_settings
from core.shapes import builtin_mesh

from .helpers import TINY, run_here


@pytest.fixture(scope="module")
def torus_fit(tmp_path_factory):
    out = tmp_path_factory.mktemp("fit")
    mesh = builtin_mesh("builtin:torus")
    events = list(run_fit(mesh, load_preset(TINY), out, device="cpu", seed=3))
    return mesh, out, events


def test_event_stream_order(torus_fit):
    _, out, events = torus_fit
    kinds = [e["event"] for e in events]
    assert kinds[0] == "started" and kinds[1] == "sampled" and kinds[-1] == "finished"
    assert kinds.count("stage_started") == kinds.count("stage_finished") == 3
    stages = [e["stage"] for e in events if e["event"] == "stage_finished"]
    assert stages == [1, 2, 3]
    progress = [e for e in events if e["event"] == "progress"]
    assert progress[-1]["done_steps"] == progress[-1]["total_steps"] == 210
    json.dumps(events)  # every event is plain JSON


def test_quality_improves_through_the_stages(torus_fit):
    _, out, _ = torus_fit
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "complete"
    chamfers = [s["chamfer_x1e3"] for s in report["stages"]]
    assert all(c is not None for c in chamfers)
    assert chamfers[-1] < chamfers[0]
    assert report["final"]["chamfer_x1e3"] < 5.0  # a torus, recognisably (×10³ units)
    for key in ("index", "steps", "layers", "epsilon", "lambda", "loss", "train_seconds",
                "points_per_second", "extract_seconds", "resolution", "vertices", "faces",
                "chamfer_x1e3", "mesh_accuracy", "emd"):
        assert key in report["stages"][0], key
    for key in ("preset", "device", "samples", "sampling_seconds", "total_seconds"):
        assert report[key] is not None, key


def test_meshes_are_in_input_coordinates(torus_fit):
    mesh, out, _ = torus_fit
    vertices, faces = read_ply(out / "final.ply")
    assert len(faces) > 100
    # The torus (major 0.6, minor 0.25) spans ±0.85 in x and y, ±0.25 in z.
    extent = vertices.max(axis=0) - vertices.min(axis=0)
    assert np.allclose(extent, mesh.vertices.max(0) - mesh.vertices.min(0), atol=0.12)
    for k in (1, 2, 3):
        assert (out / f"stage_{k}.ply").is_file()


def test_saved_model_reproduces_the_field(torus_fit):
    mesh, out, _ = torus_fit
    model = load_model(out / "model.pt")
    assert model.active_layers == 4
    # Points on the input surface, mapped to the unit frame, sit near the zero level.
    surface = model.normalization.to_unit(mesh.vertices[::10])
    with torch.no_grad():
        values = model.net(torch.as_tensor(surface, dtype=torch.float32), 4)
    assert values.abs().median() < 0.02


def test_sparse_extraction_of_the_trained_network_equals_dense(torus_fit):
    # A trained network is only roughly Lipschitz, unlike the analytic fields of
    # test_extraction: the sparse extraction must still find every cell dense marching does.
    _, out, _ = torus_fit
    model = load_model(out / "model.pt")
    field = sdf_field(model.net, model.active_layers, torch.device("cpu"))
    dense = extract_dense(field, 64, device="cpu")
    sparse = extract_surface(field, 64, device="cpu")
    assert len(dense.faces) > 1000
    np.testing.assert_array_equal(sparse.faces, dense.faces)
    np.testing.assert_allclose(sparse.vertices, dense.vertices, atol=1e-6)

def test_seeded_runs_are_reproducible(tmp_path):
    mesh = builtin_mesh("builtin:sphere")
    schedule = load_preset(TINY)
    losses = []
    for name in ("a", "b"):
        events = run_fit(mesh, schedule, tmp_path / name, device="cpu", seed=7)
        losses.append([e["loss"] for e in events if e["event"] == "stage_finished"])
    assert losses[0] == losses[1]


def test_cancel_stops_between_steps_and_says_so(tmp_path):
    calls = {"n": 0}

    def cancel():
        calls["n"] += 1
        return calls["n"] > 40

    with pytest.raises(Cancelled):
        for _ in run_fit(builtin_mesh("builtin:sphere"), load_preset(TINY), tmp_path,
                         device="cpu", cancel=cancel):
            pass
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["status"] == "cancelled"
    assert len(report["stages"]) == 1  # stage 1 (30 steps) finished, stage 2 did not
    assert not (tmp_path / "model.pt").exists()


def test_a_caller_that_fails_and_says_so_marks_the_report_failed(tmp_path):
    events = run_fit(builtin_mesh("builtin:sphere"), load_preset(TINY), tmp_path, device="cpu")
    with pytest.raises(ValueError):
        for event in events:
            if event["event"] == "stage_finished":
                events.throw(ValueError("the caller's own bug"))
    assert json.loads((tmp_path / "report.json").read_text())["status"] == "failed"


def test_a_refit_stopped_part_way_leaves_no_model_of_the_earlier_fit(tmp_path):
    sphere, tiny = builtin_mesh("builtin:sphere"), load_preset(TINY)
    for _ in run_fit(sphere, tiny, tmp_path, device="cpu"):
        pass
    assert (tmp_path / "model.pt").is_file()
    calls = {"n": 0}

    def cancel():
        calls["n"] += 1
        return calls["n"] > 40  # after stage 1 (30 steps)

    with pytest.raises(Cancelled):
        for _ in run_fit(sphere, tiny, tmp_path, device="cpu", cancel=cancel, overwrite=True):
            pass
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["status"] == "cancelled" and len(report["stages"]) == 1
    assert not (tmp_path / "model.pt").exists()


def test_a_stop_between_events_marks_the_report_cancelled(tmp_path):
    # Ctrl+C (or SIGTERM) lands while the caller handles an event, outside the generator,
    # which then only sees itself closed: the fit was stopped, not failed.
    with pytest.raises(KeyboardInterrupt):
        for event in run_fit(builtin_mesh("builtin:sphere"), load_preset(TINY), tmp_path,
                             device="cpu"):
            if event["event"] == "stage_finished":
                raise KeyboardInterrupt
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["status"] == "cancelled"


def test_a_fit_that_finished_into_the_folder_meanwhile_is_not_overwritten(tmp_path):
    # The command line finds --out empty, then samples; another fit may finish into the
    # folder meanwhile. Without overwrite, the fit must still refuse it once it holds it.
    events = run_fit(builtin_mesh("builtin:sphere"), load_preset(TINY), tmp_path / "out",
                     device="cpu")
    assert [next(events)["event"], next(events)["event"]] == ["started", "sampled"]
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "report.json").write_text('{"status": "complete"}')
    with pytest.raises(UserError, match="already holds files"):
        next(events)
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["report.json"]


def test_bf16_training_with_dropout_keeps_the_fp32_quality(tmp_path):
    # The fast paths: fused ReLU + dropout everywhere, bf16 autocast where `auto` picks it.
    # bf16 is only emulated on some CPUs (slow there) but rounds the same way everywhere.
    schedule = replace_settings(load_preset(TINY), "network", dropout=0.2)
    mesh = builtin_mesh("builtin:sphere")
    final = {}
    for precision in ("fp32", "bf16"):
        events = list(run_fit(mesh, schedule, tmp_path / precision, device="cpu", seed=1,
                              precision=precision))
        assert events[-1]["event"] == "finished"
        final[precision] = events[-1]["final"]["chamfer_x1e3"]
    assert final["fp32"] < 3.0
    assert final["bf16"] < 1.5 * final["fp32"]
    # The model remembers its number format: extracting it again at the same resolution
    # gives the fit's own final mesh, not an fp32 one a few faces off.
    out = tmp_path / "bf16"
    resolution = events[-1]["final"]["resolution"]
    again = run_here("extract", out / "model.pt", "--resolution", resolution, "--device", "cpu",
                     "--out", tmp_path / "again.ply")
    assert again.returncode == 0, again.stderr
    for fitted, extracted in zip(read_ply(out / "final.ply"), read_ply(tmp_path / "again.ply"),
                                 strict=True):
        np.testing.assert_array_equal(fitted, extracted)


def test_a_final_mesh_open_at_the_grid_bounds_is_warned_about(torus_fit, tmp_path,
                                                               monkeypatch):
    import core.pipeline

    _, out, events = torus_fit
    report = json.loads((out / "report.json").read_text())
    assert report["final"]["open_at_grid_bounds"] is False
    assert not [e for e in events if e["event"] == "warning"]
    # A field that is inside at the grid's edge, as a fit too short to settle leaves it.
    def inside_at_the_edge(field, resolution: int, device):
        return extract_surface(lambda p: p.norm(dim=1) - 1.2, resolution, device=device)

    monkeypatch.setattr(core.pipeline, "extract_surface", inside_at_the_edge)
    events = list(run_fit(builtin_mesh("builtin:sphere"), load_preset(TINY), tmp_path / "o",
                          device="cpu"))
    warnings = [e["message"] for e in events if e["event"] == "warning"]
    assert warnings == [core.pipeline.open_at_bounds_warning("--scale-steps")]
    assert [e["event"] for e in events][-2:] == ["warning", "finished"]
    assert events[-1]["final"]["open_at_grid_bounds"] is True
