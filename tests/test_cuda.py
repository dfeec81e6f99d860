"""The CUDA path, on a machine that has a GPU: the sample set, training, the mask of dropout
and the extraction grid on the device, and a whole fit with ``--device cuda``. Skipped where
torch sees no CUDA device (the CPU path is what the rest of the suite tests)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from core.dropout import dropout_mask, relu_dropout
from core.extraction import extract_dense, extract_surface
from core.metrics import chamfer
from core.network import SDFNetwork, sdf_field
from core.samples import sample_sdf
from core.schedule import load_preset
from core.shapes import builtin_mesh
from core.trainer import Trainer

from .helpers import TINY, run_cli

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")

CUDA = torch.device("cuda")


@pytest.fixture(scope="module")
def trained() -> tuple[Trainer, list[dict]]:
    schedule = load_preset(TINY)
    samples = sample_sdf(builtin_mesh("builtin:torus"), schedule.sampling, seed=0)
    trainer = Trainer(samples, schedule, device="cuda", seed=0)
    return trainer, list(trainer.run())


def test_the_sample_set_and_the_network_live_on_the_gpu(trained):
    trainer, _ = trained
    assert trainer.points.device.type == trainer.sdf.device.type == "cuda"
    assert all(p.device.type == "cuda" for p in trainer.net.parameters())
    # bf16 only from Ampere on: before, torch makes bf16 tensors but emulates their matmuls.
    assert trainer.precision == ("bf16" if torch.cuda.get_device_capability() >= (8, 0)
                                 else "fp32")


def test_a_gpu_the_machine_does_not_have_is_one_line():
    from core.device import resolve_device
    from core.errors import UserError

    count = torch.cuda.device_count()
    with pytest.raises(UserError, match=f"--device cuda:{count}: this machine has {count} "):
        resolve_device(f"cuda:{count}")
    assert resolve_device(f"cuda:{count - 1}").index == count - 1


def test_training_on_the_gpu_lowers_the_loss(trained):
    losses = [e["losses"] for e in trained[1] if e["event"] == "stage_trained"]
    first = np.mean(losses[0][:5])
    last = np.mean(losses[-1][-5:])
    assert np.isfinite(losses[-1]).all() and last < 0.5 * first


def test_the_gpu_extraction_matches_dense_and_the_cpu_one_of_the_same_network(trained):
    trainer, _ = trained
    field = trainer.field()
    on_gpu = extract_surface(field, 64, device=CUDA, precision=trainer.precision)
    assert on_gpu is not None and len(on_gpu.faces) > 100
    dense = extract_dense(field, 64, device=CUDA, precision=trainer.precision)
    assert chamfer(on_gpu.vertices, dense.vertices) * 1e3 < 1e-3
    cpu_net = SDFNetwork(trainer.net.settings)
    cpu_net.load_state_dict({k: v.cpu() for k, v in trainer.net.state_dict().items()})
    on_cpu = extract_surface(sdf_field(cpu_net, trainer.active_layers, torch.device("cpu")),
                             64, device="cpu")
    # The GPU's number format against fp32 on the CPU: one surface, to within rounding
    # (a 64³ cell is 0.03 across; its square, ×10³, is 1).
    assert chamfer(on_gpu.vertices, on_cpu.vertices) * 1e3 < 0.05


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_the_dropout_mask_on_the_gpu_keeps_one_minus_p_of_the_positive_values(dtype):
    torch.manual_seed(0)
    y = torch.randn(4096, 512, device=CUDA, dtype=dtype)
    mask = dropout_mask(y, 0.2)
    assert mask.device.type == "cuda" and mask.dtype == dtype
    scale = torch.tensor(1 / 0.8, dtype=dtype).item()
    assert set(torch.unique(mask.float()).tolist()) == {0.0, scale}
    assert not mask[y <= 0].any()
    kept = (mask[y > 0] > 0).float().mean().item()
    assert abs(kept - 0.8) < 0.005
    torch.manual_seed(0)
    assert torch.equal(dropout_mask(torch.randn_like(y), 0.2), mask)  # seeded: repeatable
    # Backward passes the gradient through the kept elements, scaled as forward was.
    x = y.clone().requires_grad_()
    out = relu_dropout(x, 0.2)
    out.sum().backward()
    assert torch.equal(x.grad * y, out.detach())


def test_a_fit_with_device_cuda_runs_there_end_to_end(tmp_path, tiny_preset):
    out = tmp_path / "fit"
    result = run_cli("fit", "builtin:torus", "--preset", tiny_preset, "--device", "cuda",
                     "--out", out, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads((out / "report.json").read_text())
    assert report["device"] == "cuda" and report["status"] == "complete"
    # A tiny schedule's torus: how close it comes depends on the seed's draws, which differ
    # on a GPU; that it has a surface does not.
    assert report["final"]["faces"] > 100 and report["final"]["chamfer_x1e3"] is not None
    assert (out / "final.ply").exists() and (out / "model.pt").exists()
