"""Sparse extraction against dense marching cubes of the same field, in the same process.

Per resolution: seconds and field evaluations of ``extract_surface`` and ``extract_dense``,
and the Chamfer ×10³ between their meshes (DeepSDF's definition; 0 means the same mesh).
Dense extraction of the 8×512 network costs a CPU minutes at 128³ and most of an hour at
256³, so it only runs up to ``dense_up_to``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch

from core.extraction import Surface, extract_dense, extract_surface
from core.mesh import Mesh
from core.metrics import surface_metrics

if TYPE_CHECKING:
    from core.modelfile import SavedModel


def bench_extraction(net_sdf: Callable[[torch.Tensor], torch.Tensor], device: torch.device | str,
                     resolutions: tuple[int, ...] = (128, 256), dense_up_to: int = 128,
                     repeats: int = 3) -> list[dict]:
    """Sparse seconds are the median of ``repeats`` runs; dense runs once, being minutes."""
    rows = []
    for resolution in resolutions:
        runs = [_timed(extract_surface, net_sdf, resolution, device) for _ in range(repeats)]
        sparse, _, sparse_calls = runs[0]
        sparse_seconds = statistics.median(seconds for _, seconds, _ in runs)
        row = {"resolution": resolution, "sparse_seconds": sparse_seconds,
               "sparse_evaluations": sparse_calls,
               "faces": 0 if sparse is None else len(sparse.faces),
               "dense_seconds": None, "dense_evaluations": resolution**3,
               "chamfer_x1e3": None}
        if resolution <= dense_up_to:
            dense, row["dense_seconds"], _ = _timed(extract_dense, net_sdf, resolution, device)
            row["chamfer_x1e3"] = _chamfer(sparse, dense)
        rows.append(row)
    return rows


def _timed(extract, sdf, resolution: int, device) -> tuple[Surface | None, float, int]:
    calls = 0

    def counted(points: torch.Tensor) -> torch.Tensor:
        nonlocal calls
        calls += len(points)
        return sdf(points)

    t0 = time.perf_counter()
    surface = extract(counted, resolution, device=device)
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()
    return surface, time.perf_counter() - t0, calls


def _chamfer(a: Surface | None, b: Surface | None) -> float:
    if a is None or b is None:
        return 0.0 if a is b else math.inf
    return surface_metrics(Mesh(b.vertices, b.faces), Mesh(a.vertices, a.faces))["chamfer_x1e3"]


def stand_in_field(device: torch.device) -> Callable[[torch.Tensor], torch.Tensor]:
    """The 8×512 DeepSDF network with geometric initialisation: a ball of radius about 0.5.

    Atzmon & Lipman's initialisation makes an untrained ReLU network approximate the
    distance to a sphere, so the field has a realistic surface without a training run.
    """
    from core.network import SDFNetwork, sdf_field
    from core.schedule import NetworkSettings

    torch.manual_seed(0)
    net = SDFNetwork(NetworkSettings())
    with torch.no_grad():
        for layer in net.hidden:
            fan_out = layer.weight.shape[0]
            layer.weight = torch.randn_like(layer.weight) * math.sqrt(2.0 / fan_out)
            layer.bias.zero_()
        width = net.output.weight.shape[1]
        net.output.weight.normal_(math.sqrt(math.pi / width), 1e-6)
        net.output.bias.fill_(-0.5)
    net.to(device)
    return sdf_field(net, net.settings.depth, device)


def bench_trained(model: SavedModel, device: torch.device) -> list[dict]:
    """Extraction of a fit's saved network (``model.pt``), against dense at 128³ (2 minutes).

    In the number format the fit meshed in, as ``python -m core extract`` does, so the time
    is that of the fit's own meshes; each row names it. The stand-in ball has little surface
    and is exactly 1-Lipschitz, so it flatters the sparse extraction; a trained network of a
    scanned mesh needs several times the evaluations at the same resolution, and is steeper
    than an SDF near its surface.
    """
    from core.device import resolve_precision
    from core.network import sdf_field

    precision = resolve_precision(model.precision, device)
    field = sdf_field(model.net, model.active_layers, device, precision)
    return [{"precision": precision, **row} for row in bench_extraction(field, device)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--resolutions", type=int, nargs="+", default=[128, 256])
    parser.add_argument("--dense-up-to", type=int, default=128)
    args = parser.parse_args()
    device = torch.device(args.device)
    rows = bench_extraction(stand_in_field(device), device, tuple(args.resolutions),
                            args.dense_up_to)
    print(f"{'res':>5} {'sparse s':>9} {'evals':>9} {'dense s':>9} {'evals':>10} "
          f"{'fraction':>9} {'chamfer x1e3':>13} {'faces':>8}")
    for r in rows:
        dense = "-" if r["dense_seconds"] is None else f"{r['dense_seconds']:.2f}"
        chamfer = "-" if r["chamfer_x1e3"] is None else f"{r['chamfer_x1e3']:.2e}"
        print(f"{r['resolution']:>5} {r['sparse_seconds']:>9.2f} {r['sparse_evaluations']:>9,} "
              f"{dense:>9} {r['dense_evaluations']:>10,} "
              f"{r['sparse_evaluations'] / r['dense_evaluations']:>9.2%} {chamfer:>13} "
              f"{r['faces']:>8,}")


if __name__ == "__main__":
    main()
