"""Sample generation speed and correctness against libigl, in the same process.

Per mesh (and a cylinder of slivers, as CAD tools export one): the project's ``sample_sdf``
(DeepSDF's 500k samples, exact distance and winding-number sign) against libigl's
``point_mesh_squared_distance`` + ``fast_winding_number`` on the same points; signs checked
against libigl's exact ``winding_number`` and distances against ``point_mesh_squared_distance``
on a subset. The first call in a process loads the numba cache; ``cold_compile_seconds``
measures the compile a fresh install pays once.
Run alone with ``python -m bench.sampling`` from the repository root.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import ROOT, child_env
from core.mesh import Mesh, check_mesh, load_mesh
from core.samples import sample_sdf
from core.schedule import SamplingSettings

MESHES = ROOT.parent / "shared" / "meshes"
CHECKED = 20_000  # exact winding numbers cost about 0.1 ms per point on the bunny


def bench_sampling(meshes: list[tuple[str, Mesh]], repeats: int = 3) -> list[dict]:
    import igl  # only this section needs the reference, so the others run without it

    settings = SamplingSettings()
    rows = []
    for name, mesh in meshes:
        t0 = time.perf_counter()
        samples = sample_sdf(mesh, settings, 0)
        first = time.perf_counter() - t0
        times = []
        for seed in range(1, repeats + 1):
            t0 = time.perf_counter()
            sample_sdf(mesh, settings, seed)
            times.append(time.perf_counter() - t0)
        seconds = statistics.median(times)

        vertices = samples.normalization.to_unit(mesh.vertices)
        faces = mesh.faces
        points = samples.points.astype(np.float64)
        t0 = time.perf_counter()
        igl.point_mesh_squared_distance(points, vertices, faces)
        igl.fast_winding_number(vertices, faces, points)
        libigl = time.perf_counter() - t0

        pick = np.random.default_rng(0).choice(len(points), min(CHECKED, len(points)),
                                               replace=False)
        d2, _, _ = igl.point_mesh_squared_distance(points[pick], vertices, faces)
        inside = igl.winding_number(vertices, faces, points[pick]) > 0.5
        ours = samples.sdf[pick].astype(np.float64)
        rows.append({
            "mesh": name, "faces": len(faces), "samples": len(samples.sdf),
            "seconds": seconds, "samples_per_second": len(samples.sdf) / seconds,
            "first_call_seconds": first,
            "libigl_seconds": libigl, "speedup_vs_libigl": libigl / seconds,
            "sign_agreement": float(np.mean((ours < 0) == inside)),
            # sdf is stored as float32, so agreement is to float32 rounding of the distance.
            "max_distance_error": float(np.abs(np.abs(ours) - np.sqrt(d2)).max()),
        })
    return rows


def cold_compile_seconds(mesh_path: str) -> float:
    """Time of a first sample_sdf with an empty numba cache (a fresh install)."""
    code = ("import time; from core.mesh import load_mesh; from core.samples import sample_sdf; "
            f"from core.schedule import SamplingSettings; m = load_mesh({mesh_path!r}); "
            "t = time.perf_counter(); sample_sdf(m, SamplingSettings(points=1000), 0); "
            "print(time.perf_counter() - t)")
    with tempfile.TemporaryDirectory() as cache:
        out = subprocess.run([sys.executable, "-c", code], env=child_env(NUMBA_CACHE_DIR=cache),
                             cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout
    return float(out.strip().splitlines()[-1])


def sliver_cylinder() -> tuple[str, Mesh]:
    """A cylinder as CAD tools export one: 5000 sides as long as it is tall and caps fanned from
    their centres (20k faces), slivers that leave no node of a winding-number tree far from a
    query unless they are cut."""
    import trimesh.creation as tc

    shape = tc.cylinder(radius=0.5, height=1.5, sections=5000)
    return "cylinder of 5000 slivers", check_mesh(shape.vertices, shape.faces, "cylinder")


def default_meshes() -> list[str]:
    """The two scanned meshes beside the repository, where they are."""
    names = ("stanford-bunny.obj", "spot.obj")
    return [str(MESHES / n) for n in names if (MESHES / n).is_file()]


if __name__ == "__main__":
    paths = default_meshes()
    if not paths:
        sys.exit(f"no meshes in {MESHES}")
    meshes = [(Path(p).name, load_mesh(p)) for p in paths]
    rows = bench_sampling([*meshes, sliver_cylinder()])
    columns = list(rows[0])
    print(" | ".join(f"{c:>18}" for c in columns))
    for row in rows:
        print(" | ".join(f"{row[c]:>18.6g}" if isinstance(row[c], float) else f"{row[c]:>18}"
                         for c in columns))
    print(f"cold compile (empty numba cache), first sample_sdf: "
          f"{cold_compile_seconds(paths[0]):.1f} s")
