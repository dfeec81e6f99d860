"""Extracted meshes stay manifold where grid values are zero or nearly so (bf16 networks)."""

import numpy as np
import pytest
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from torch import nn

from core.extraction import OFF_ZERO, Surface, _Grid, extract_dense, extract_surface

RADIUS = 0.6


class Bf16Sphere(nn.Module):
    """A sphere's SDF whose last layer runs in bf16, as a network's does under autocast.

    bf16 keeps 8 bits, so the layer's output steps by 2^-8 near the surface and is exactly 0
    at many grid points. ``residual`` stands for the float32 rest the network's other terms
    leave: it turns most of those zeros into values of either sign, ten thousand times
    smaller than their neighbours'.
    """

    def __init__(self, residual: float) -> None:
        super().__init__()
        self.layer = nn.Linear(1, 1)
        with torch.no_grad():
            self.layer.weight.fill_(1.0)
            self.layer.bias.fill_(-RADIUS)
        self.residual = residual

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        radius = points.norm(dim=1, keepdim=True)
        return self.layer(radius).squeeze(1).float() + self.residual * points[:, 0]


def _values_at_grid_points(field: nn.Module, resolution: int) -> torch.Tensor:
    axis = torch.arange(resolution)
    points = _Grid(resolution, torch.device("cpu")).points(torch.cartesian_prod(axis, axis, axis))
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        return field(points).float()


def _welded(surface: Surface) -> dict:
    """What the mesh becomes once equal positions are one vertex, as when a float32 file holds
    it and a reader or Blender welds it: vertices merged, zero-area faces, faces per edge
    (each once), parts joined across edges, Euler characteristic."""
    positions, weld = np.unique(surface.vertices.astype(np.float32), axis=0,
                                return_inverse=True)
    faces = weld.ravel()[surface.faces]
    corner = positions.astype(np.float64)[faces]
    area = 0.5 * np.linalg.norm(np.cross(corner[:, 1] - corner[:, 0],
                                         corner[:, 2] - corner[:, 0]), axis=1)
    sides = np.sort(np.stack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], 1), 2)
    edges, edge_of_side, uses = np.unique(sides.reshape(-1, 2), axis=0, return_inverse=True,
                                          return_counts=True)
    face_of_side = np.repeat(np.arange(len(faces)), 3)
    link = coo_matrix((np.ones(len(face_of_side)), (face_of_side, edge_of_side.ravel())))
    parts, _ = connected_components(link @ link.T, directed=False)
    return {"merged": len(surface.vertices) - len(positions),
            "zero_area": int((area == 0).sum()), "uses": set(uses.tolist()), "parts": parts,
            "euler": len(positions) - len(edges) + len(faces)}


@pytest.mark.parametrize("extract", [extract_surface, extract_dense], ids=["sparse", "dense"])
@pytest.mark.parametrize("resolution", [41, 64])
def test_zero_and_near_zero_grid_values_give_a_closed_manifold_sphere(extract, resolution):
    field = Bf16Sphere(residual=1e-7)
    values = _values_at_grid_points(field, resolution)
    # The field does what this test is about: exact zeros (x = 0 is a grid plane at odd
    # resolutions) and values of both signs a thousandth of a spacing or less.
    tiny = values[(values != 0) & (values.abs() < 1e-3 * 2 / (resolution - 1))]
    assert (values == 0).any() == (resolution % 2 == 1)
    assert (tiny > 0).sum() > 10 and (tiny < 0).sum() > 10
    surface = extract(field, resolution, device="cpu", precision="bf16")
    welded = _welded(surface)
    # Apart, every face with area, every edge between two faces, one piece, a sphere.
    assert welded == {"merged": 0, "zero_area": 0, "uses": {2}, "parts": 1, "euler": 2}
    spacing = 2 / (resolution - 1)
    tri = surface.vertices[surface.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    # A vertex is at least OFF_ZERO / (OFF_ZERO + 1) of an edge from a grid point here, so a
    # face is at least about that squared (times h²): no sliver a weld tolerance would eat.
    assert area.min() > 0.1 * OFF_ZERO**2 * spacing**2


@pytest.mark.parametrize("resolution", [41, 64])
def test_sparse_and_dense_give_the_same_mesh_of_near_zero_values(resolution):
    # Once, scikit-image dropped faces whose float32 vertices were equal, which depended on
    # where the marched box began: the sparse extraction kept slivers the dense one dropped.
    field = Bf16Sphere(residual=1e-7)
    sparse = extract_surface(field, resolution, device="cpu", precision="bf16")
    dense = extract_dense(field, resolution, device="cpu", precision="bf16")
    np.testing.assert_array_equal(sparse.faces, dense.faces)
    np.testing.assert_allclose(sparse.vertices, dense.vertices, atol=1e-6)


def test_a_surface_through_grid_points_moves_by_at_most_off_zero_of_a_spacing():
    # The plane x = 0 holds a plane of grid points, all exactly zero.
    resolution = 33
    spacing = 2 / (resolution - 1)
    surface = extract_surface(lambda p: p[:, 0], resolution, device="cpu")
    assert np.abs(surface.vertices[:, 0]).max() <= OFF_ZERO * spacing * 1.001
    welded = _welded(surface)
    assert welded["merged"] == 0 and welded["zero_area"] == 0 and welded["parts"] == 1
