"""Chamfer, mesh accuracy and EMD against values known in closed form."""

import numpy as np
import pytest
import trimesh.creation

from core.mesh import Mesh
from core.metrics import emd, sample_surface, surface_metrics


def icosphere(radius, subdivisions=5):
    shape = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return Mesh(np.asarray(shape.vertices, dtype=np.float64), np.asarray(shape.faces, np.int64))


def square(z, half=1.0, x0=0.0):
    vertices = np.array([[x0 - half, -half, z], [x0 + half, -half, z],
                         [x0 + half, half, z], [x0 - half, half, z]])
    return Mesh(vertices, np.array([[0, 1, 2], [0, 2, 3]]))


def merge(*meshes):
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(np.concatenate([m.vertices for m in meshes]),
                np.concatenate([m.faces + o for m, o in zip(meshes, offsets, strict=True)]))


def test_identical_meshes_score_zero():
    mesh = icosphere(0.5, 3)
    metrics = surface_metrics(mesh, mesh, seed=3)
    assert set(metrics) == {"chamfer_x1e3", "mesh_accuracy", "emd"}
    assert metrics["chamfer_x1e3"] == pytest.approx(0.0, abs=1e-12)
    assert metrics["mesh_accuracy"] == pytest.approx(0.0, abs=1e-9)
    assert metrics["emd"] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("a,b", [(0.5, 0.55), (0.6, 0.5)])
def test_chamfer_of_concentric_spheres_is_twice_the_squared_gap(a, b):
    # Each point of one sphere is |a - b| from the other, both ways: 2 (a - b)^2, then x 10^3.
    metrics = surface_metrics(icosphere(a), icosphere(b))
    assert metrics["chamfer_x1e3"] == pytest.approx(2 * (a - b) ** 2 * 1e3, rel=0.02)


def test_chamfer_sees_a_missing_part():
    sphere = icosphere(0.4, 3)
    blob = Mesh(icosphere(0.1, 3).vertices + [0.7, 0.0, 0.0], icosphere(0.1, 3).faces)
    with_blob = merge(sphere, blob)
    assert surface_metrics(with_blob, sphere)["chamfer_x1e3"] > 1.0
    assert surface_metrics(sphere, sphere)["chamfer_x1e3"] < 1e-9


def test_mesh_accuracy_is_the_90th_percentile_of_the_offset():
    reference = square(0.0, half=4.0)
    assert surface_metrics(reference, square(0.03))["mesh_accuracy"] == pytest.approx(0.03)
    # 80% of the area 0.01 away and 20% 0.05 away: the 90th percentile is in the far part,
    # with 95% / 5% it is in the near one.
    near_far = merge(square(0.01, half=0.5, x0=-0.5), square(0.01, half=0.5, x0=0.5),
                     square(0.01, half=0.5, x0=1.5), square(0.01, half=0.5, x0=2.5),
                     square(0.05, half=0.5, x0=-1.5))
    assert surface_metrics(reference, near_far)["mesh_accuracy"] == pytest.approx(0.05)
    mostly_near = merge(square(0.01, half=0.5 * np.sqrt(19)), square(0.05, half=0.5, x0=5.0))
    wide_reference = square(0.0, half=10.0)
    assert surface_metrics(wide_reference, mostly_near)["mesh_accuracy"] == pytest.approx(0.01)


def test_mesh_accuracy_measures_to_the_surface_not_to_samples():
    # A flat reference: point-to-triangle distance is exactly the offset, while sampled
    # reference points would add their spacing.
    metrics = surface_metrics(square(0.0, half=1.0), square(0.002, half=0.9))
    assert metrics["mesh_accuracy"] == pytest.approx(0.002, rel=1e-6)


def test_emd_of_a_translated_point_set_is_the_translation_length():
    points = sample_surface(icosphere(0.5, 3), 500, np.random.default_rng(0))
    shift = np.array([0.03, -0.02, 0.01])
    assert emd(points, points + shift) == pytest.approx(np.linalg.norm(shift), rel=1e-9)
    # Shuffled, the optimal matching still finds the translation.
    shuffled = (points + shift)[np.random.default_rng(1).permutation(500)]
    assert emd(points, shuffled) == pytest.approx(np.linalg.norm(shift), rel=1e-9)


def test_emd_is_below_the_length_of_a_worse_matching():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(size=(2, 200, 3))
    assert emd(a, b) < np.linalg.norm(a - b, axis=1).mean()


def test_metrics_are_deterministic_given_the_seed():
    reference, reconstruction = icosphere(0.5, 3), icosphere(0.52, 2)
    first = surface_metrics(reference, reconstruction, seed=7)
    assert surface_metrics(reference, reconstruction, seed=7) == first
    assert surface_metrics(reference, reconstruction, seed=8) != first


def test_sampling_is_area_weighted_and_skips_zero_area_faces():
    # Two unit squares of area 4 and 1, plus a degenerate face far away.
    big, small = square(0.0, half=1.0), square(1.0, half=0.5)
    mesh = merge(big, small)
    mesh = Mesh(np.vstack([mesh.vertices, [[9.0, 9.0, 9.0]]]),
                np.vstack([mesh.faces, [[8, 8, 8]]]))
    points = sample_surface(mesh, 50_000, np.random.default_rng(0))
    assert np.abs(points).max() < 1.5
    assert np.mean(points[:, 2] == 1.0) == pytest.approx(0.2, abs=0.01)


def moved(mesh, offset):
    return Mesh(mesh.vertices + offset, mesh.faces)


def test_faces_inside_the_solid_are_not_measured_against():
    from core.metrics import CHAMFER_POINTS, Reference, bounding_points

    # Two spheres overlapping: the fit learns their union, whose surface has no part of
    # either sphere that lies inside the other (a quarter of their area here).
    left, right = moved(icosphere(0.5, 4), [-0.25, 0, 0]), moved(icosphere(0.5, 4), [0.25, 0, 0])
    joined = merge(left, right)
    points = bounding_points(joined, 20_000, np.random.default_rng(0))
    assert len(points) == 20_000
    inside_other = ((np.linalg.norm(points - [-0.25, 0, 0], axis=1) < 0.49)
                    | (np.linalg.norm(points - [0.25, 0, 0], axis=1) < 0.49))
    assert not inside_other.any()
    import torch

    from core.extraction import extract_surface

    centres = torch.tensor([[-0.25, 0.0, 0.0], [0.25, 0.0, 0.0]])
    union = extract_surface(lambda p: (torch.cdist(p, centres).amin(1) - 0.5), 128,
                            device="cpu")
    fit = Mesh(union.vertices, union.faces)  # a perfect fit, but for the grid
    assert surface_metrics(joined, fit)["chamfer_x1e3"] < 0.4  # the floor, not 20 times it
    # A closed mesh, a star prism's concave creases (a step off them lands inside from
    # both sides) and an open sheet keep every draw: the same points as a plain sample.
    for mesh in (icosphere(0.5, 3), star_prism(), square(0.0)):
        for seed in range(4):
            reference = Reference.of(mesh, seed=seed)
            plain = sample_surface(mesh, CHAMFER_POINTS, np.random.default_rng([seed, 0]))
            np.testing.assert_array_equal(reference.chamfer_points, plain)


def star_prism(points=40):
    """A closed prism over a star of ``points`` tips: 80 concave edges down its sides."""
    angle = np.linspace(0, 2 * np.pi, 2 * points, endpoint=False)
    radius = np.where(np.arange(2 * points) % 2, 0.5, 1.0)
    ring = np.c_[radius * np.cos(angle), radius * np.sin(angle)]
    n = len(ring)
    vertices = np.r_[np.c_[ring, np.full(n, -0.15)], np.c_[ring, np.full(n, 0.15)],
                     [[0, 0, -0.15], [0, 0, 0.15]]]
    faces = [face for i in range(n) for j in [(i + 1) % n]
             for face in ((i, j, n + j), (i, n + j, n + i), (2 * n, j, i),
                          (2 * n + 1, n + i, n + j))]
    return Mesh(vertices, np.array(faces))


def test_a_mesh_that_next_to_nothing_bounds_is_measured_against_all_of_it():
    from core.metrics import bounding_points

    class InsideEverywhere:  # a winding number above 1/2 on both sides of every face
        def winding_number(self, points):
            return np.ones(len(points))

    # Drawing again could never fill the set: the plain draw is kept instead.
    mesh = icosphere(0.5, 2)
    points = bounding_points(mesh, 2000, np.random.default_rng(5), tree=InsideEverywhere())
    np.testing.assert_array_equal(points, sample_surface(mesh, 2000, np.random.default_rng(5)))
