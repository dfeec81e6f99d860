"""The benchmark's own parts: its reference network and its arithmetic."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from bench.training import PlainSDFNetwork, schedule_floor_seconds, step_gflop
from core.network import SDFNetwork
from core.schedule import NetworkSettings, load_preset

from .helpers import ROOT, TINY


def test_reference_network_is_the_same_function():
    # Only the dropout's implementation differs, so without dropout both compute the same.
    x = torch.rand(200, 3) * 2 - 1
    for dropout, mode in ((0.2, "eval"), (0.0, "train")):
        settings = NetworkSettings(width=64, dropout=dropout)
        ours = SDFNetwork(settings)
        plain = PlainSDFNetwork(settings)
        plain.load_state_dict(ours.state_dict())
        getattr(ours, mode)()
        getattr(plain, mode)()
        assert torch.equal(ours(x), plain(x))


def test_step_arithmetic_counts_the_active_layers():
    settings = load_preset("paper").network
    full = step_gflop(settings, 8, 16384)
    # About 1.84 M weights (REFERENCE.md), six flops per weight and point per step.
    assert 0.99 < full / (6 * 16384 * 1.84e6 / 1e9) < 1.01
    assert step_gflop(settings, 5, 16384) < step_gflop(settings, 6, 16384) < full
    paper = load_preset("paper")
    assert schedule_floor_seconds(paper, 2 * full) < paper.total_steps / 2


def test_a_mesh_that_cannot_be_read_stops_the_benchmark_with_one_line(tmp_path):
    result = subprocess.run([sys.executable, "bench/run.py", "--mesh", str(tmp_path / "no.obj")],
                            cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1].endswith("no.obj: no such file")
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize("options, message", [
    (["--only", "extraction", "--model", "{tmp}/none.pt"], "--model {tmp}/none.pt: no such file"),
    (["--only", "extraction", "--model", "{tiny}"], "not a Curriculum SDF model"),
    (["--only", "sampling", "--model", "{tmp}/none.pt"],
     "--model is timed in the extraction section, which --only leaves out"),
    (["--only", "sampling", "--json", "{tmp}/no/such/b.json"], "{tmp}/no/such: no such folder"),
    (["--only", "sampling", "--json", "{tmp}/b.txt"], "name it *.json"),
    (["--only", "sampling,extract"], "--only: unknown section 'extract'"),
], ids=["missing model", "not a model", "model without extraction", "json folder missing",
        "json suffix", "unknown section"])
def test_a_bad_option_stops_the_benchmark_before_it_measures(tmp_path, options, message):
    fill = {"tmp": tmp_path, "tiny": TINY}
    argv = [option.format(**fill) for option in options]
    # A timeout, not minutes of measuring first: the options are checked before anything runs.
    result = subprocess.run([sys.executable, "bench/run.py", "--mesh", "builtin:torus", *argv],
                            cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert lines == [lines[0]] and lines[0].startswith("error: "), result.stderr
    assert message.format(**fill) in lines[0]
    assert result.stdout == ""  # not even the environment table


def test_a_trained_network_is_timed_in_the_number_format_it_was_meshed_in(
        tmp_path, monkeypatch):
    import bench.extraction as extraction
    from core.modelfile import load_model, save_model
    from core.network import sdf_field
    from core.samples import Normalization

    schedule = load_preset(TINY)
    torch.manual_seed(0)
    net = SDFNetwork(schedule.network)
    save_model(tmp_path / "model.pt", net, schedule,
               Normalization(center=np.zeros(3), scale=1.0), 3, precision="bf16")
    timed = []
    monkeypatch.setattr(extraction, "bench_extraction",
                        lambda field, device: timed.append(field) or [{"resolution": 8}])
    rows = extraction.bench_trained(load_model(tmp_path / "model.pt"), torch.device("cpu"))
    assert rows == [{"precision": "bf16", "resolution": 8}]
    points = torch.rand(500, 3) * 2 - 1
    bf16 = sdf_field(net, 3, torch.device("cpu"), "bf16")(points)
    assert torch.equal(timed[0](points), bf16)
    assert not torch.equal(bf16, sdf_field(net, 3, torch.device("cpu"))(points))


def test_a_fit_s_peak_memory_is_its_own_not_the_benchmark_s():
    # The benchmark holds gigabytes by the time its fits run; a child started straight from
    # it reported that as its own peak.
    from bench.run import timed_subprocess

    held = np.ones(400 * 2**20 // 8)  # 400 MB in this process, touched
    small = timed_subprocess([sys.executable, "-c", "pass"])
    big = timed_subprocess([sys.executable, "-c", "import numpy; a = numpy.ones(2**25)"])
    assert held.sum() > 0
    assert small["status"] == 0 and small["peak_rss_mb"] < 150
    assert 250 < big["peak_rss_mb"] < 400  # 256 MB of its own
    assert timed_subprocess([sys.executable, "-c", "raise SystemExit(3)"])["status"] == 3


def test_a_fit_row_carries_its_final_chamfer_from_the_report(tmp_path):
    from bench.run import final_chamfer
    from core.fileutil import write_json

    assert final_chamfer(tmp_path) == {"final_chamfer_x1e3": None}
    (tmp_path / "Suzanne").mkdir()
    write_json(tmp_path / "Suzanne" / "report.json", {"final": {"chamfer_x1e3": 0.43}})
    assert final_chamfer(tmp_path) == {"final_chamfer_x1e3": 0.43}


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_the_gpu_script_refuses_a_python_without_cuda_before_it_makes_anything(tmp_path):
    out = tmp_path / "gpu"
    result = subprocess.run(["bash", str(ROOT / "bench" / "gpu.sh"), str(out)],
                            env={"PATH": "/usr/bin:/bin", "PYTHON": sys.executable},
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.splitlines() == [
        f"error: {sys.executable} has no torch that sees a CUDA device (set PYTHON to one "
        "that has)"]
    assert not out.exists()
