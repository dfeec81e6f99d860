"""Trainer throughput against a plain fp32 PyTorch DeepSDF step, in the same process.

The reference is what a straightforward implementation does with the official settings:
8×512 with weight norm, ReLU then ``nn.functional.dropout`` 0.2, batch 16384, Adam,
clamped L1, fp32, eager. The project's number is its own Trainer with the precision
``auto`` picks on this machine.

Next to the ratio the benchmark prints the machine's own matmul rate and what it implies:
the seconds a step cannot go below at that rate (its matmuls alone), and so the largest
ratio any trainer could reach here without doing less arithmetic.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from core.device import resolve_device, resolve_precision
from core.extraction import extract_surface
from core.loss import curriculum_loss
from core.mesh import Mesh
from core.metrics import surface_metrics
from core.network import SDFNetwork
from core.samples import Normalization, SampleSet
from core.schedule import NetworkSettings, Schedule, Stage, load_preset, replace_settings
from core.trainer import Trainer


class PlainSDFNetwork(SDFNetwork):
    """The same decoder with torch's own ReLU and dropout: the reference implementation."""

    def _activate(self, y: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.dropout(torch.relu(y), self.settings.dropout, self.training)


class PlainTrainer(Trainer):
    network_class = PlainSDFNetwork


def _random_samples(n: int, seed: int = 0) -> SampleSet:
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    sdf = (np.linalg.norm(points, axis=1) - 0.5).astype(np.float32)
    return SampleSet(points=points, sdf=sdf, normalization=Normalization(np.zeros(3), 1.0))


def _median_seconds(step: Callable[[], object], warmup: int, repeats: int,
                    device: torch.device) -> float:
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
    net = PlainSDFNetwork(NetworkSettings()).to(device).train()
    optimizer = torch.optim.Adam(net.parameters(), lr=5e-4)
    x = torch.rand(batch, 3, device=device) * 2 - 1
    y = x.norm(dim=1) - 0.5

    def step() -> None:
        loss = curriculum_loss(net(x), y, epsilon=0.0, lam=0.0)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return _median_seconds(step, 1, repeats, device)


def trainer_step_seconds(device: torch.device, precision: str, repeats: int = 5) -> float:
    """One full-depth stage of the paper preset through the real Trainer.

    Timed between its progress events, which read the loss (a sync on a GPU) at most every
    0.2 s: a GPU's few milliseconds a step need hundreds of steps for several intervals.
    """
    steps = max(8, repeats + 2) if device.type == "cpu" else 400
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


def matmul_gflops(device: torch.device, precision: str, batch: int = 16384,
                  width: int = 512) -> float:
    """This machine's rate on the hidden layers' matmul shape, at ``precision``."""
    a = torch.randn(batch, width, device=device)
    b = torch.randn(width, width, device=device)
    if precision == "bf16":
        a, b = a.bfloat16(), b.bfloat16()
    seconds = _median_seconds(lambda: a @ b, 1, 5, device)
    return 2 * batch * width * width / seconds / 1e9


def step_gflop(settings: NetworkSettings, layers: int, batch: int) -> float:
    """Matmul arithmetic of one training step: forward, and backward's two products."""
    net = SDFNetwork(dataclasses.replace(settings, weight_norm=False))
    weights = [layer.weight for layer in net.hidden[:layers]] + [net.output.weight]
    return 3 * 2 * batch * sum(w.numel() for w in weights) / 1e9


def schedule_floor_seconds(schedule: Schedule, gflops: float) -> float:
    """The seconds a schedule's training cannot go below at ``gflops``."""
    batch = schedule.training.batch
    work = sum(stage.steps * step_gflop(schedule.network, stage.layers, batch)
               for stage in schedule.stages)
    return work / gflops


def bench_training(device_name: str = "auto", repeats: int = 5) -> dict:
    device = resolve_device(device_name)
    precision = resolve_precision("auto", device)
    paper = load_preset("paper")
    batch = paper.training.batch
    # The reference first: the trainer's keep_freed_memory lasts for the whole process.
    ref = reference_step_seconds(device, batch, repeats)
    ours = trainer_step_seconds(device, "auto", repeats)
    gflops = matmul_gflops(device, precision, batch)
    floor = step_gflop(paper.network, paper.network.depth, batch) / gflops
    return {"device": str(device), "precision": precision, "batch": batch,
            "reference_seconds_per_step": ref, "reference_points_per_second": batch / ref,
            "trainer_seconds_per_step": ours, "trainer_points_per_second": batch / ours,
            "ratio": ref / ours, "matmul_gflops": gflops, "matmul_floor_seconds": floor,
            "largest_possible_ratio": ref / floor,
            "paper_floor_minutes": schedule_floor_seconds(paper, gflops) / 60}


def quality_check(mesh_spec: str = "builtin:torus", preset: str = "preview",
                  device_name: str = "auto", seeds: int = 6,
                  dropout: float | None = None) -> dict:
    """Mean final Chamfer of the trainer against the plain fp32 reference.

    Same schedule, samples and seeds on both sides. One fit's Chamfer moves by 20-30%
    from seed to seed (measured on the torus with ``preview``), so it takes several seeds
    on each side, and the spread is printed with the means. ``dropout`` replaces the
    preset's (``preview`` has none), so that the trainer's own dropout takes part.
    """
    from core.cli import load_input
    from core.samples import sample_sdf

    device = resolve_device(device_name)
    fast = resolve_precision("auto", device)
    schedule = load_preset(preset)
    if dropout is not None:
        schedule = replace_settings(schedule, "network", dropout=dropout)
    mesh = load_input(mesh_spec)
    samples = sample_sdf(mesh, schedule.sampling, 0)
    reference = Mesh(samples.normalization.to_unit(mesh.vertices), mesh.faces)

    def chamfers(trainer_class: type[Trainer], precision: str) -> list[float]:
        values = []
        for seed in range(seeds):
            trainer = trainer_class(samples, schedule, device=str(device), seed=seed,
                                    precision=precision)
            for _ in trainer.run():
                pass
            surface = extract_surface(trainer.field(), schedule.extraction.final_resolution,
                                      device=device)
            if surface is None:  # shows as nan in the means, rather than ending the benchmark
                values.append(math.nan)
                continue
            fitted = Mesh(surface.vertices, surface.faces)
            values.append(surface_metrics(reference, fitted, seed=seed)["chamfer_x1e3"])
        return values

    plain = chamfers(PlainTrainer, "fp32")
    ours = chamfers(Trainer, fast)
    return {"mesh": mesh_spec, "preset": preset, "dropout": schedule.network.dropout,
            "seeds": seeds, "precision": fast,
            "chamfer_reference_fp32": statistics.mean(plain),
            "reference_stdev": statistics.stdev(plain),
            "chamfer_trainer": statistics.mean(ours), "trainer_stdev": statistics.stdev(ours),
            "ratio": statistics.mean(ours) / statistics.mean(plain)}


if __name__ == "__main__":
    for key, value in (bench_training() | quality_check()).items():
        print(f"{key:>28}: {value:,.3f}" if isinstance(value, float) else f"{key:>28}: {value}")
