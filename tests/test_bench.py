"""The benchmark's own parts: its reference network and its arithmetic."""

import subprocess
import sys

import torch

from bench.training import PlainSDFNetwork, schedule_floor_seconds, step_gflop
from core.network import SDFNetwork
from core.schedule import NetworkSettings, load_preset

from .helpers import ROOT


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
