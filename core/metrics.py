"""Surface metrics of DeepSDF and the paper: Chamfer ×10³, mesh accuracy, EMD.

Both meshes are in the normalised frame. Samples come from generators seeded with ``seed``,
the same on both sides, so the numbers are reproducible and identical meshes score zero.
The input is sampled only where it bounds the solid the fit learns (``bounding_points``):
a face buried inside another part is no surface any fit can have.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import TriangleTree
from .mesh import Mesh
from .samples import surface_points

CHAMFER_POINTS = 30_000
ACCURACY_POINTS = 1_000
ACCURACY_QUANTILE = 0.9
EMD_POINTS = 500
# How far off its face a sample's two sides are looked at, in the normalised frame (the
# mesh within the unit sphere): far below any part's thickness that a fit can resolve.
SIDE_OFFSET = 1e-5
# Below this share of a draw outside, no surface bounds the solid (see bounding_points).
MIN_BOUNDING_SHARE = 0.01
# Each metric draws from its own generator, [seed, metric] (see _rng).
_CHAMFER, _ACCURACY, _EMD = 0, 1, 2


def sample_surface(mesh: Mesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform over the mesh's area (zero-area faces never drawn), (n, 3)."""
    return surface_points(mesh.vertices, mesh.faces, n, rng)[0]


def bounding_points(mesh: Mesh, n: int, rng: np.random.Generator,
                    tree: TriangleTree | None = None) -> np.ndarray:
    """``n`` points uniform over the part of the mesh's surface that is not inside its own
    solid: points with a winding number above 1/2 on both sides, and above 3/2 on one (in
    another part), are drawn again.

    Those are faces of overlapping parts that lie inside one another (two spheres joined,
    crossing boxes: a quarter of their area), which the winding-number sign, and so the
    fit, unites into one solid. Sampled too, they made a perfect fit score 20 to 100 times
    its noise floor. The rest is kept: a closed mesh's whole surface, a cavity's walls, an
    open sheet (outside on both sides, which the fit wraps in a thin shell). Where nothing
    is inside, the first ``n`` draws are all kept, so a mesh measured against itself still
    scores zero. ``tree``: the mesh's, if built already.
    """
    tree = tree or TriangleTree(mesh.vertices, mesh.faces)
    tri = mesh.triangles
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)

    def draw(count: int) -> tuple[np.ndarray, np.ndarray]:
        """``count`` points, and which of them are outside on at least one side."""
        points, face = surface_points(mesh.vertices, mesh.faces, count, rng)
        step = SIDE_OFFSET * normal[face]
        sides = tree.winding_number(np.concatenate([points + step, points - step]))
        front, back = sides[:count], sides[count:]
        # Buried: inside on both sides, and inside another solid on one (about 1 and 2). A
        # point near a concave crease of one solid also steps inside from both sides, to
        # about 1 each: it bounds the solid all the same.
        buried = (np.minimum(front, back) > 0.5) & (np.maximum(front, back) > 1.5)
        return points, ~buried

    points, bounding = draw(n)
    share = float(bounding.mean())
    if share < MIN_BOUNDING_SHARE:
        # Next to nothing bounds a solid (a mesh whose winding number says inside on both
        # sides of its faces): measured against all of it, as there is nothing better.
        return points
    found = [points[bounding]]
    count = len(found[0])
    while count < n:
        more, more_bounding = draw(int((n - count) / share * 1.2) + 64)
        found.append(more[more_bounding])
        count += len(found[-1])
    return np.concatenate(found)[:n]


@dataclass(frozen=True)
class Reference:
    """An input mesh as the metrics measure against it: the tree of its faces, which mesh
    accuracy measures distances to, and its samples for Chamfer and EMD
    (``bounding_points``), built and drawn once with ``seed`` for every mesh of a fit."""

    tree: TriangleTree
    seed: int
    chamfer_points: np.ndarray
    emd_points: np.ndarray

    @classmethod
    def of(cls, mesh: Mesh, seed: int = 0) -> Reference:
        tree = TriangleTree(mesh.vertices, mesh.faces)
        return cls(tree, seed,
                   bounding_points(mesh, CHAMFER_POINTS, _rng(seed, _CHAMFER), tree),
                   bounding_points(mesh, EMD_POINTS, _rng(seed, _EMD), tree))


def _rng(seed: int, metric: int, *more: int) -> np.random.Generator:
    # One generator per metric, the same on both sides: equal meshes get equal samples.
    return np.random.default_rng([seed, metric, *more])


def surface_metrics(reference: Mesh | Reference, reconstruction: Mesh, seed: int = 0
                    ) -> dict[str, float]:
    """``chamfer_x1e3``, ``mesh_accuracy`` and ``emd`` of ``reconstruction`` vs ``reference``
    (a Reference's own seed wins over ``seed``)."""
    if isinstance(reference, Mesh):
        reference = Reference.of(reference, seed)

    def draw(n: int, metric: int) -> np.ndarray:
        return sample_surface(reconstruction, n, _rng(reference.seed, metric))

    return {
        "chamfer_x1e3": chamfer(reference.chamfer_points, draw(CHAMFER_POINTS, _CHAMFER)) * 1e3,
        "mesh_accuracy": mesh_accuracy(reference.tree, draw(ACCURACY_POINTS, _ACCURACY)),
        "emd": emd(reference.emd_points, draw(EMD_POINTS, _EMD)),
    }


def noise_floor(mesh: Mesh, seed: int = 0) -> dict[str, float]:
    """The metrics of a perfect fit of ``mesh``: its Reference with ``seed`` against another
    draw of the same surface, independent of the first, as a reconstruction's is.

    Chamfer and EMD compare finite samples, so even the input scores above zero; a fit
    near these figures is as close as the metrics can tell.
    """
    reference = Reference.of(mesh, seed)

    def again(n: int, metric: int) -> np.ndarray:
        return bounding_points(mesh, n, _rng(seed, metric, 1), reference.tree)

    return {
        "chamfer_x1e3": chamfer(reference.chamfer_points, again(CHAMFER_POINTS, _CHAMFER)) * 1e3,
        # Points drawn on the input lie on it: distance 0 up to rounding.
        "mesh_accuracy": 0.0,
        "emd": emd(reference.emd_points, again(EMD_POINTS, _EMD)),
    }


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Sum of the two mean squared nearest-neighbour distances between point sets."""
    from scipy.spatial import cKDTree

    # One thread: scipy's worker threads crash the process when Ctrl+C lands during a
    # query (seen as a segfault in _ckdtree); threads would save 30 ms here.
    a_to_b = cKDTree(b).query(a)[0]
    b_to_a = cKDTree(a).query(b)[0]
    return float(np.mean(a_to_b**2) + np.mean(b_to_a**2))


def mesh_accuracy(reference: TriangleTree, points: np.ndarray) -> float:
    """Distance to the reference surface (its tree) within which 90% of ``points`` lie."""
    squared = reference.closest(points)[0]
    return float(np.quantile(np.sqrt(squared), ACCURACY_QUANTILE))


def emd(a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance of the optimal one-to-one matching of two equal-size point sets."""
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    cost = cdist(a, b)
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].mean())
