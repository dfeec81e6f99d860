"""Surface metrics of DeepSDF and the paper: Chamfer ×10³, mesh accuracy, EMD.

Both meshes are in the normalised frame. Samples come from generators seeded with ``seed``,
the same on both sides, so the numbers are reproducible and identical meshes score zero.
"""

from __future__ import annotations

import numpy as np

from .geometry import TriangleTree
from .mesh import Mesh
from .samples import surface_points

CHAMFER_POINTS = 30_000
ACCURACY_POINTS = 1_000
ACCURACY_QUANTILE = 0.9
EMD_POINTS = 500


def sample_surface(mesh: Mesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform over the mesh's area (zero-area faces never drawn), (n, 3)."""
    return surface_points(mesh.vertices, mesh.faces, n, rng)[0]


def surface_metrics(reference: Mesh, reconstruction: Mesh, seed: int = 0) -> dict[str, float]:
    """``chamfer_x1e3``, ``mesh_accuracy`` and ``emd`` of ``reconstruction`` vs ``reference``."""
    # One generator per metric, the same on both sides: equal meshes get equal samples.
    def draw(mesh: Mesh, n: int, metric: int) -> np.ndarray:
        return sample_surface(mesh, n, np.random.default_rng([seed, metric]))

    return {
        "chamfer_x1e3": chamfer(draw(reference, CHAMFER_POINTS, 0),
                                draw(reconstruction, CHAMFER_POINTS, 0)) * 1e3,
        "mesh_accuracy": mesh_accuracy(reference, draw(reconstruction, ACCURACY_POINTS, 1)),
        "emd": emd(draw(reference, EMD_POINTS, 2), draw(reconstruction, EMD_POINTS, 2)),
    }


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Sum of the two mean squared nearest-neighbour distances between point sets."""
    from scipy.spatial import cKDTree

    # One thread: scipy's worker threads crash the process when Ctrl+C lands during a
    # query (seen as a segfault in _ckdtree); threads would save 30 ms here.
    a_to_b = cKDTree(b).query(a)[0]
    b_to_a = cKDTree(a).query(b)[0]
    return float(np.mean(a_to_b**2) + np.mean(b_to_a**2))


def mesh_accuracy(reference: Mesh, points: np.ndarray) -> float:
    """Distance to the reference surface within which 90% of ``points`` lie."""
    squared = TriangleTree(reference.vertices, reference.faces).closest(points)[0]
    return float(np.quantile(np.sqrt(squared), ACCURACY_QUANTILE))


def emd(a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance of the optimal one-to-one matching of two equal-size point sets."""
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    cost = cdist(a, b)
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].mean())
