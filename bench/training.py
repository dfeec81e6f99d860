"""Trainer throughput against a plain fp32 PyTorch DeepSDF step, in the same process.

The reference is what a straightforward implementation does with the official settings:
8×512 with weight norm and dropout 0.2, batch 16384, Adam, clamped L1, fp32, eager.
The project's number is its own Trainer with the precision ``auto`` picks on this machine.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import numpy as np
import torch

from core.device import resolve_device, resolve_precision
from core.loss import curriculum_loss
from core.network import SDFNetwork
from core.samples import Normalization, SampleSet
from core.schedule import NetworkSettings, Stage, load_preset
from core.trainer import Trainer


def _random_samples(n: int, seed: int = 0) -> SampleSet:
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    sdf = (np.linalg.norm(points, axis=1) - 0.5).astype(np.float32)
    return SampleSet(points=points, sdf=sdf, normalization=Normalization(np.zeros(3), 1.0))


def _median_step(step, warmup: int, repeats: int, device: torch.device) -> float:
    for _ in range(warmup):
        step()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def reference_step_seconds(device: torch.device, batch: int = 16384, repeats: int = 5) -> float:
    torch.manual_seed(0)
    net = SDFNetwork(NetworkSettings()).to(device).train()
    optimizer = torch.optim.Adam(net.parameters(), lr=5e-4)
    x = torch.rand(batch, 3, device=device) * 2 - 1
    y = x.norm(dim=1) - 0.5

    def step() -> None:
        loss = curriculum_loss(net(x), y, epsilon=0.0, lam=0.0)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return _median_step(step, 1, repeats, device)


def trainer_step_seconds(device: torch.device, precision: str, repeats: int = 5) -> float:
    """One full-depth stage of the paper preset through the real Trainer."""
    steps = max(8, repeats + 2)
    schedule = dataclasses.replace(load_preset("paper"), name="bench",
                                   stages=(Stage(steps=steps, layers=8, lam=0.5),))
    trainer = Trainer(_random_samples(500_000), schedule, device=str(device),
                      precision=precision)
    times, last, last_step = [], None, 0
    for event in trainer.run():
        if event["event"] == "progress":
            now = time.perf_counter()
            if last is not None:
                times.append((now - last) / max(1, event["step"] - last_step))
            last, last_step = now, event["step"]
    return statistics.median(times[1:] or times)


def bench_training(device_name: str = "auto", repeats: int = 5) -> dict:
    device = resolve_device(device_name)
    precision = resolve_precision("auto", device)
    batch = load_preset("paper").training.batch
    ref = reference_step_seconds(device, batch, repeats)
    ours = trainer_step_seconds(device, "auto", repeats)
    return {"device": str(device), "precision": precision, "batch": batch,
            "reference_seconds_per_step": ref, "reference_points_per_second": batch / ref,
            "trainer_seconds_per_step": ours, "trainer_points_per_second": batch / ours,
            "ratio": ref / ours}


if __name__ == "__main__":
    result = bench_training()
    for key, value in result.items():
        print(f"{key:>28}: {value:,.3f}" if isinstance(value, float) else f"{key:>28}: {value}")


def quality_check(mesh_spec: str = "builtin:torus", preset: str = "preview",
                  device_name: str = "auto") -> dict:
    """Final Chamfer of the fast path against fp32 on the same schedule, samples and seed."""
    import tempfile

    from core.cli import load_input
    from core.pipeline import run_fit
    from core.samples import sample_sdf

    device = resolve_device(device_name)
    fast = resolve_precision("auto", device)
    result = {"mesh": mesh_spec, "preset": preset, "fast_precision": fast}
    if fast == "fp32":
        return result | {"note": "auto is fp32 on this machine: one path, nothing to compare"}
    schedule = load_preset(preset)
    mesh = load_input(mesh_spec)
    samples = sample_sdf(mesh, schedule.sampling, 0)
    for precision in ("fp32", fast):
        with tempfile.TemporaryDirectory() as out:
            events = list(run_fit(mesh, schedule, out, device=str(device), precision=precision,
                                  samples=samples))
        result[f"chamfer_{precision}"] = events[-1]["final"]["chamfer_x1e3"]
    result["ratio"] = result[f"chamfer_{fast}"] / result["chamfer_fp32"]
    return result
