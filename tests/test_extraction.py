"""Marching cubes on the DeepSDF grid: convention, orientation, and sparse == dense."""

import itertools

import numpy as np
import pytest
import torch

from core.extraction import _AMBIGUOUS, _read_by_marching, extract_dense, extract_surface
from core.mesh import Mesh
from core.metrics import chamfer, sample_surface

CENTRE = torch.tensor([0.1234, -0.0567, 0.0311])


def sphere(radius=0.5, centre=CENTRE):
    return lambda p: (p - centre).norm(dim=1) - radius


def torus(major=0.55, minor=0.2):
    def sdf(p):
        ring = torch.stack([p[:, :2].norm(dim=1) - major, p[:, 2]], dim=1)
        return ring.norm(dim=1) - minor
    return sdf


def box(p, centre, half):
    q = (p - torch.as_tensor(centre, dtype=p.dtype)).abs() - torch.as_tensor(half, dtype=p.dtype)
    return q.clamp(min=0).norm(dim=1) + q.amax(dim=1).clamp(max=0)


def thin_parts(resolution):
    """A plate and a rod thinner than two fine spacings, and blobs between coarse samples."""
    h = 2.0 / (resolution - 1)
    blobs = torch.tensor([[0.53, 0.47, 0.51], [-0.61, 0.58, -0.43], [0.37, -0.66, 0.62]])

    def sdf(p):
        parts = [box(p, (0.0, 0.0, -0.3), (0.6, 0.6, 0.7 * h)),
                 (p[:, [0, 2]] - torch.tensor([-0.4, 0.2])).norm(dim=1) - 0.8 * h,
                 *((p - b).norm(dim=1) - 1.3 * h for b in blobs)]
        return torch.stack(parts).amin(0)
    return sdf


def counting(sdf, limit=None):
    calls = []

    def wrapped(p):
        assert p.dtype == torch.float32 and p.ndim == 2 and p.shape[1] == 3
        assert limit is None or len(p) <= limit
        assert p.abs().max() <= 1.0
        calls.append(len(p))
        return sdf(p)
    return wrapped, calls


def test_sphere_vertices_lie_on_the_surface_and_the_centre_is_exact():
    n = 41
    surface = extract_surface(sphere(), n, device="cpu")
    radius = np.linalg.norm(surface.vertices - CENTRE.numpy(), axis=1)
    assert np.abs(radius - 0.5).max() < 2.0 / (n - 1) * 0.1
    # Off-grid centre: an index/coordinate mix-up (axis swap, half-cell shift) moves it.
    centroid = _area_centroid(surface.vertices, surface.faces)
    assert np.abs(centroid - CENTRE.numpy()).max() < 1e-3


def test_planes_land_exactly_where_the_field_is_zero():
    for axis, offset in [(0, 0.3), (1, -0.2), (2, 0.0123)]:
        surface = extract_surface(lambda p, a=axis, o=offset: p[:, a] - o, 37, device="cpu")
        np.testing.assert_allclose(surface.vertices[:, axis], offset, atol=1e-6)
        assert surface.vertices.min() == pytest.approx(-1.0)
        assert surface.vertices.max() == pytest.approx(1.0)


def test_torus_vertices_within_a_voxel():
    n = 48
    surface = extract_surface(torus(), n, device="cpu")
    distance = torus()(torch.from_numpy(surface.vertices)).numpy()
    assert np.abs(distance).max() < 2.0 / (n - 1)
    assert surface.vertices.dtype == np.float64 and surface.faces.dtype == np.int64


def test_faces_wind_outwards():
    surface = extract_surface(sphere(), 40, device="cpu")
    tri = surface.vertices[surface.faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    outward = np.einsum("ij,ij->i", normal, tri.mean(axis=1) - CENTRE.numpy())
    assert (outward > 0).all()
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    assert volume == pytest.approx(4 / 3 * np.pi * 0.5**3, rel=0.01)


@pytest.mark.parametrize("resolution", [33, 64, 100])
@pytest.mark.parametrize("name", ["sphere", "torus", "thin", "union"])
def test_sparse_equals_dense(name, resolution):
    fields = {"sphere": sphere(0.71), "torus": torus(), "thin": thin_parts(resolution),
              "union": lambda p: torch.minimum(torus()(p), thin_parts(resolution)(p))}
    sdf = fields[name]
    dense = extract_dense(sdf, resolution, device="cpu")
    sparse_sdf, calls = counting(sdf)
    sparse = extract_surface(sparse_sdf, resolution, device="cpu")
    assert sum(calls) < 0.5 * resolution**3
    assert len(sparse.faces) == len(dense.faces)
    rng = np.random.default_rng(0)
    gap = chamfer(sample_surface(Mesh(dense.vertices, dense.faces), 20_000, rng),
                  sample_surface(Mesh(sparse.vertices, sparse.faces), 20_000, rng))
    # The samples differ, so this is sampling noise; a missing part would dominate it.
    assert gap * 1e3 < _self_chamfer(dense) * 1.5
    np.testing.assert_array_equal(sparse.faces, dense.faces)
    np.testing.assert_allclose(sparse.vertices, dense.vertices, atol=1e-6)


def steep_sheet(p):
    """A wavy sheet 0.02 thick whose field is 8 times steeper than a distance, as a network
    fitted to an open, zero-thickness surface is near it: beyond the Lipschitz margin."""
    wave = 0.2 * torch.sin(3 * p[:, 0]) * torch.cos(2 * p[:, 1])
    across = (p[:, 2] - wave).abs() - 0.01
    beyond = (p[:, :2].abs() - 0.7).clamp(min=0).norm(dim=1)
    return 8 * torch.where(beyond > 0, (beyond**2 + across.clamp(min=0) ** 2).sqrt(), across)


@pytest.mark.parametrize("resolution", [97, 128])
def test_a_field_steeper_than_the_margin_is_meshed_whole_where_its_surface_was_found(
        resolution):
    # Pruned by the margin, most of the sheet's cells were left out: the mesh had holes
    # (1500 open edges at 128³). Followed from the cells found, it is the dense mesh.
    dense = extract_dense(steep_sheet, resolution, device="cpu")
    sdf, calls = counting(steep_sheet)
    sparse = extract_surface(sdf, resolution, device="cpu")
    assert sum(calls) < 0.25 * resolution**3
    np.testing.assert_array_equal(sparse.faces, dense.faces)
    np.testing.assert_allclose(sparse.vertices, dense.vertices, atol=1e-6)
    edges = np.sort(sparse.faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    assert (np.unique(edges, axis=0, return_counts=True)[1] == 2).all()  # closed


@pytest.mark.parametrize("centre, radius, half", [
    ((0.0864, -0.0770, 0.0458), 0.6556, 0.0693),  # a bound of the wrong sign, evaluated
    ((-0.21, 0.13, 0.05), 0.52, 0.04),
    ((0.11, 0.02, -0.17), 0.71, 0.09),
])
def test_a_steep_shell_is_meshed_exactly_as_dense(centre, radius, half):
    # A shell 10 times steeper than a distance: bounds of the wrong sign get evaluated while
    # the surface is followed, and each new sign change needs exact values at both ends.
    c = torch.tensor(centre)

    def shell(p):
        return 10 * (((p - c).norm(dim=1) - radius).abs() - half)

    dense = extract_dense(shell, 48, device="cpu")
    sparse = extract_surface(shell, 48, device="cpu")
    np.testing.assert_array_equal(sparse.faces, dense.faces)
    np.testing.assert_allclose(sparse.vertices, dense.vertices, atol=1e-6)


def test_thin_parts_survive_where_coarse_samples_miss_them():
    n = 64
    surface = extract_surface(thin_parts(n), n, device="cpu")
    blobs = np.array([[0.53, 0.47, 0.51], [-0.61, 0.58, -0.43], [0.37, -0.66, 0.62]])
    for blob in blobs:
        assert (np.linalg.norm(surface.vertices - blob, axis=1) < 0.05).any()


def test_sparse_evaluates_few_more_points_than_marching_cubes_sees_in_bounded_batches():
    n = 129
    sdf, calls = counting(sphere(), limit=5000)
    surface = extract_surface(sdf, n, device="cpu", batch_points=5000)
    assert surface is not None
    axis = torch.arange(n, dtype=torch.float64) * (2.0 / (n - 1)) - 1.0
    inside = (sphere()(torch.cartesian_prod(axis, axis, axis).float()) <= 0).view(n, n, n)
    corners = torch.stack([inside[i:n - 1 + i, j:n - 1 + j, k:n - 1 + k]
                           for i, j, k in itertools.product((0, 1), repeat=3)])
    crossing = corners.any(0) & ~corners.all(0)
    seen = torch.zeros_like(inside)
    for (i, j, k) in itertools.product((0, 1), repeat=3):
        seen[i:n - 1 + i, j:n - 1 + j, k:n - 1 + k] |= crossing
    # Proving the rest of the grid empty costs something, but far less than the 3x of
    # evaluating every corner of the refined cells.
    assert sum(calls) < 1.5 * seen.sum()


def test_a_field_near_zero_all_over_is_evaluated_densely():
    # A fit barely trained: every cell may hold surface, so refining would keep them all, at
    # many times a grid point's memory each; past stride 8 the grid is evaluated whole.
    n = 257

    def faint(p: torch.Tensor) -> torch.Tensor:
        return 1e-4 * torch.sin(20 * p[:, 0]) + 1e-5

    sdf, calls = counting(faint)
    sparse = extract_surface(sdf, n, device="cpu")
    dense = extract_dense(faint, n, device="cpu")
    # The coarse lattice and its one refinement to stride 8, then the grid: no more.
    assert sum(calls) < 1.02 * n**3
    np.testing.assert_array_equal(sparse.faces, dense.faces)
    np.testing.assert_array_equal(sparse.vertices, dense.vertices)


def test_marching_cubes_reads_edge_ends_and_every_corner_of_ambiguous_cells():
    def needed(positive_corners):
        values = -torch.ones(1, 2, 2, 2)
        for corner in positive_corners:
            values[(0, *corner)] = 1.0
        return _read_by_marching(values)[0]

    one = needed([(0, 0, 0)])
    assert one.sum() == 4 and one[0, 0, 0] and one[1, 0, 0] and one[0, 1, 0] and one[0, 0, 1]
    edge = needed([(0, 0, 0), (0, 0, 1)])
    assert edge.sum() == 6 and not edge[1, 1, 0] and not edge[1, 1, 1]
    face = needed([(0, 0, 0), (0, 1, 0), (0, 0, 1), (0, 1, 1)])
    assert face.all()  # every corner is the end of a crossing edge
    for ambiguous in ([(0, 0, 0), (1, 1, 1)], [(0, 0, 0), (0, 1, 1)]):
        assert needed(ambiguous).all()
    # Swapping inside and outside keeps a case ambiguous or not.
    assert torch.equal(_AMBIGUOUS, _AMBIGUOUS.flip(0))


@pytest.mark.parametrize("value", [0.25, -0.25])
def test_no_zero_crossing_gives_none(value):
    for extract in (extract_surface, extract_dense):
        assert extract(lambda p: torch.full((len(p),), value), 32, device="cpu") is None
    # A sphere larger than the cube: every grid point is inside.
    assert extract_surface(sphere(2.0, torch.zeros(3)), 32, device="cpu") is None


def test_bf16_precision_runs_the_field_under_autocast():
    seen = []

    def sdf(p):
        seen.append(torch.is_autocast_enabled("cpu"))
        return sphere()(p)
    extract_surface(sdf, 17, device="cpu", precision="bf16")
    assert all(seen) and seen
    seen.clear()
    extract_surface(sdf, 17, device="cpu", precision="fp32")
    assert not any(seen)


def test_rejects_a_wrong_output_shape():
    with pytest.raises(ValueError, match="shape"):
        extract_surface(lambda p: sphere()(p)[:, None], 17, device="cpu")


def _area_centroid(vertices, faces):
    tri = vertices[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return (tri.mean(axis=1) * area[:, None]).sum(0) / area.sum()


def _self_chamfer(surface):
    mesh = Mesh(surface.vertices, surface.faces)
    a = sample_surface(mesh, 20_000, np.random.default_rng(1))
    b = sample_surface(mesh, 20_000, np.random.default_rng(2))
    return chamfer(a, b) * 1e3


def test_a_surface_that_runs_into_the_grid_bounds_is_told_apart():
    closed = extract_surface(sphere(0.5), 32, device="cpu")
    # Radius 1.2: past the cube's faces (1) but inside its corners (√3), so open there.
    cut = extract_surface(sphere(1.2, torch.zeros(3)), 32, device="cpu")
    assert not closed.reaches_grid_bounds()
    assert cut.reaches_grid_bounds()
