"""Sample generation: exact distances, winding-number signs, normalisation, the sample set."""

from __future__ import annotations

import dataclasses

import igl
import numpy as np
import pytest
import trimesh.creation as tc

from core.errors import UserError
from core.geometry import normalization_for, signed_distance, winding_number
from core.mesh import Mesh, check_mesh
from core.samples import sample_sdf, save_samples
from core.schedule import SamplingSettings


def _points(n: int, lo: float = -1.5, hi: float = 1.5, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(lo, hi, (n, 3))


def _box_sdf(p: np.ndarray, half: np.ndarray) -> np.ndarray:
    q = np.abs(p) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return outside + np.minimum(q.max(axis=1), 0.0)


def _torus_sdf(p: np.ndarray, major: float, minor: float) -> np.ndarray:
    ring = np.hypot(p[:, 0], p[:, 1]) - major
    return np.hypot(ring, p[:, 2]) - minor


def _check_against(mesh, analytic: np.ndarray, points: np.ndarray, tol: float) -> None:
    sdf = signed_distance(mesh.vertices, mesh.faces, points)
    assert np.abs(sdf - analytic).max() < tol
    clear = np.abs(analytic) > tol  # away from the surface the sign must be exact
    assert clear.sum() > 0.5 * len(points)
    np.testing.assert_array_equal(np.sign(sdf[clear]), np.sign(analytic[clear]))


def test_sphere_matches_analytic_sdf():
    sphere = tc.icosphere(subdivisions=4, radius=1.0)
    p = _points(4000)
    # The mesh lies inside the sphere by at most its sagitta (~1e-3 at this subdivision).
    _check_against(sphere, np.linalg.norm(p, axis=1) - 1.0, p, tol=3e-3)


def test_box_matches_analytic_sdf_exactly():
    half = np.array([0.6, 0.4, 0.25])
    box = tc.box(extents=2 * half)
    p = _points(4000, -1.0, 1.0)
    # A box mesh is the box: distances agree to rounding, not just to a tolerance.
    _check_against(box, _box_sdf(p, half), p, tol=1e-9)


def test_torus_matches_analytic_sdf():
    torus = tc.torus(major_radius=1.0, minor_radius=0.3, major_sections=64, minor_sections=32)
    p = _points(4000, -1.4, 1.4)
    _check_against(torus, _torus_sdf(p, 1.0, 0.3), p, tol=6e-3)


def test_distance_equals_libigl():
    torus = tc.torus(major_radius=1.0, minor_radius=0.3, major_sections=40, minor_sections=20)
    p = _points(3000)
    d2, _, _ = igl.point_mesh_squared_distance(p, torus.vertices, torus.faces)
    sdf = signed_distance(torus.vertices, torus.faces, p)
    np.testing.assert_allclose(np.abs(sdf), np.sqrt(d2), rtol=0, atol=1e-12)


def _open_box() -> tuple[np.ndarray, np.ndarray]:
    box = tc.box(extents=(1.0, 1.0, 1.0))
    top = box.face_normals[:, 2] > 0.5  # remove the +z side: a box open at the top
    assert top.sum() == 2
    return np.asarray(box.vertices), np.asarray(box.faces[~top])


def test_open_box_keeps_inside_and_outside():
    vertices, faces = _open_box()
    rng = np.random.default_rng(1)
    inside = np.column_stack([rng.uniform(-0.4, 0.4, (500, 2)), rng.uniform(-0.45, 0.0, 500)])
    outside = np.concatenate([
        rng.uniform(-0.4, 0.4, (300, 3)) + [0.0, 0.0, -1.0],  # below the closed end
        rng.uniform(-0.4, 0.4, (300, 3)) + [1.0, 0.0, 0.0],  # beside it
        rng.uniform(-0.4, 0.4, (300, 3)) + [0.0, 0.0, 1.2],  # above the opening
    ])
    assert (signed_distance(vertices, faces, inside) < 0).all()
    assert (signed_distance(vertices, faces, outside) > 0).all()
    # Ray parity would call these "outside" whenever the ray leaves through the opening.
    w = winding_number(vertices, faces, inside)
    assert ((w > 0.5) & (w < 1.0)).all()


def test_overlapping_spheres_union_is_inside():
    a = tc.icosphere(subdivisions=3, radius=0.5)
    b = tc.icosphere(subdivisions=3, radius=0.5)
    vertices = np.concatenate([a.vertices - [0.3, 0, 0], b.vertices + [0.3, 0, 0]])
    faces = np.concatenate([a.faces, b.faces + len(a.vertices)])
    p = _points(5000, -1.0, 1.0, seed=2)
    da = np.linalg.norm(p + [0.3, 0, 0], axis=1) - 0.5
    db = np.linalg.norm(p - [0.3, 0, 0], axis=1) - 0.5
    union = np.minimum(da, db)
    sdf = signed_distance(vertices, faces, p)
    clear = np.abs(union) > 0.02
    assert ((union < 0) & clear).sum() > 200
    np.testing.assert_array_equal(sdf[clear] < 0, union[clear] < 0)
    # The overlap lies inside both parts: its winding number is 2, still "inside".
    overlap = (da < -0.05) & (db < -0.05)
    assert overlap.sum() > 20
    # (Far from 1/2 the fast winding number is only made accurate enough to decide the side.)
    np.testing.assert_allclose(winding_number(vertices, faces, p[overlap]), 2.0, atol=0.15)


def test_winding_number_agrees_with_exact_on_open_multipart_mesh():
    torus = tc.torus(major_radius=0.7, minor_radius=0.25, major_sections=48, minor_sections=24)
    c = torus.triangles_center
    keep = ~((c[:, 0] > 0) & (c[:, 1] > 0) & (c[:, 2] > 0))  # a big hole in one quadrant
    vertices = np.concatenate([torus.vertices, tc.icosphere(2, radius=0.4).vertices])
    sphere_faces = tc.icosphere(2, radius=0.4).faces + len(torus.vertices)
    faces = np.concatenate([torus.faces[keep], sphere_faces])
    p = _points(3000, -1.1, 1.1, seed=4)
    exact = igl.winding_number(vertices, faces, p)
    fast = winding_number(vertices, faces, p)
    assert np.abs(exact - 0.5).min() < 0.2  # the holes make some points genuinely ambiguous
    assert np.abs(fast - exact).max() < 0.15
    near_half = np.abs(exact - 0.5) < 0.3
    assert np.abs(fast - exact)[near_half].max() < 0.03
    decided = np.abs(exact - 0.5) > 0.03
    np.testing.assert_array_equal(fast[decided] > 0.5, exact[decided] > 0.5)


def _cylinder(segments: int, decimals: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder whose sides are slivers as long as it is tall, its caps halved
    n-gons, its corners rounded as a file's ``%f`` rounds them."""
    from core.geometry import triangulate

    angle = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.c_[np.cos(angle), np.sin(angle)]
    vertices = np.round(np.r_[np.c_[ring, -np.ones(segments)], np.c_[ring, np.ones(segments)]],
                        decimals)
    k = np.arange(segments)
    nxt = (k + 1) % segments
    caps = triangulate(vertices, np.r_[k[::-1], k + segments], [segments, segments])
    sides = np.r_[np.c_[k, nxt, nxt + segments], np.c_[k, nxt + segments, k + segments]]
    return vertices, np.r_[caps, sides]


def test_long_triangles_are_cut_for_the_winding_number_with_the_same_signs():
    from core.geometry import TriangleTree

    vertices, faces = _cylinder(400)
    tree = TriangleTree(vertices, faces)
    p = _points(20000, -1.3, 1.3, seed=5)
    cut = tree.winding_number(p)
    assert tree._winder is not tree and tree._winder.faces > 4 * len(faces)
    whole = TriangleTree(vertices, faces, cut_long=False).winding_number(p)
    decided = np.abs(whole - 0.5) > 0.05
    np.testing.assert_array_equal(cut[decided] > 0.5, whole[decided] > 0.5)
    inside = (np.hypot(p[:, 0], p[:, 1]) < 0.99) & (np.abs(p[:, 2]) < 0.99)
    outside = (np.hypot(p[:, 0], p[:, 1]) > 1.01) | (np.abs(p[:, 2]) > 1.01)
    assert (cut[inside] > 0.5).all() and (cut[outside] < 0.5).all()
    # Triangles all about one size (a sphere's) are queried as they are.
    sphere = tc.icosphere(3)
    round_tree = TriangleTree(sphere.vertices, sphere.faces)
    round_tree.winding_number(p[:10])
    assert round_tree._winder is round_tree


def _solid_angles(corners: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Van Oosterom and Strackee's solid angle of each triangle seen from each point, (P, T)."""
    a, b, c = (corners[None, :, k] - p[:, None] for k in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
    det = np.einsum("ptk,ptk->pt", a, np.cross(b, c))
    dot = lambda x, y: np.einsum("ptk,ptk->pt", x, y)  # noqa: E731
    return 2 * np.arctan2(det, la * lb * lc + dot(a, b) * lc + dot(a, c) * lb + dot(b, c) * la)


def test_long_triangles_are_cut_into_pieces_that_tile_them():
    # Needles, flat triangles with the apex near the middle of the long edge, fat ones and
    # ones of no area: each triangle's pieces wind as it does, add up to its area, lie in it,
    # are no longer than the limit, and subtend its solid angle from anywhere.
    from core.geometry import _cut_into_pieces, _piece_counts

    rng = np.random.default_rng(11)
    corners = rng.normal(size=(400, 3, 3)) * rng.uniform(0.05, 3.0, (400, 1, 1))
    corners[:150, 2] = corners[:150, 1] + rng.normal(size=(150, 3)) * 1e-4
    corners[150:250, 2] = (0.5 * (corners[150:250, 0] + corners[150:250, 1])
                           + rng.normal(size=(100, 3)) * 1e-4)
    corners[250:255, 2] = corners[250:255, 1]
    limit = 0.25
    counts = _piece_counts(corners, limit).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)])
    pieces = _cut_into_pieces(corners, limit, starts)
    assert len(pieces) > 10 * len(corners)
    probes = rng.uniform(-3, 3, (40, 3))
    for t, (a, b, c) in enumerate(corners):
        own = pieces[starts[t]:starts[t + 1]]
        normal = np.cross(b - a, c - a)
        if not np.linalg.norm(normal):
            assert len(own) == 0
            continue
        edges = np.linalg.norm(own - np.roll(own, 1, axis=1), axis=2)
        assert edges.max() <= limit * (1 + 1e-9)
        crosses = np.cross(own[:, 1] - own[:, 0], own[:, 2] - own[:, 0])
        assert (crosses @ normal > 0).all()
        np.testing.assert_allclose(np.linalg.norm(crosses, axis=1).sum(),
                                   np.linalg.norm(normal), rtol=1e-9)
        weights = np.linalg.lstsq(np.c_[b - a, c - a], (own - a).reshape(-1, 3).T,
                                  rcond=None)[0]
        assert (weights >= -1e-6).all() and (weights.sum(0) <= 1 + 1e-6).all()
        np.testing.assert_allclose(_solid_angles(own, probes).sum(1),
                                   _solid_angles(corners[t:t + 1], probes)[:, 0], atol=1e-9)


def test_a_sliver_billions_of_limits_long_is_counted_without_overflow():
    # One stray vertex 1e17 away makes a sliver 1e9 and more limits long: an integer count of
    # its pieces wrapped round (negative, or 0 while the cut wrote 2^64 pieces past its array).
    from core.geometry import TriangleTree, _cut_plan

    long = 2.0 ** 32 - 0.5
    pieces = _cut_plan(np.array([[[0, 0, 0], [long, 0, 0], [long / 2, 0.1, 0]]]), 0, 1.0)[5]
    assert pieces > 1e9 and np.isfinite(pieces)
    sphere = tc.icosphere(3)
    for far in (1e17, 1e30):
        vertices = np.concatenate([sphere.vertices, [[2, 0, 0], [far, 0, 0], [2, 1, 0]]])
        faces = np.concatenate([sphere.faces, [[len(vertices) - 3, len(vertices) - 2,
                                                len(vertices) - 1]]])
        w = TriangleTree(vertices, faces).winding_number(np.array([[0.0, 0, 0], [0, 0, 3]]))
        assert w[0] > 0.5 > w[1]
    # Edges too long to square in floats (the source frame of a mesh 1e155 across): no cut.
    slivers = [[[0, y, 0], [1e6, y, 0], [5e5, y + 1e-6, 0]] for y in range(0, 10_000, 10)]
    corners = np.array([[[0, 0, 0], [1e155, 0, 0], [0, 1e-150, 0]], *slivers])
    tree = TriangleTree(corners.reshape(-1, 3), np.arange(3 * len(corners)).reshape(-1, 3))
    assert abs(tree.winding_number(np.array([[0.0, 0, 1]]))[0]) < 0.5
    # A long triangle is cut beside a long one of no area (which is no piece at all).
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0.4, 0.2, 0], [0, 5, 0], [3, 5, 0], [1.5, 5, 0.0]])
    beside = TriangleTree(vertices, np.array([[0, 1, 2], [3, 4, 5]]))
    assert beside._cut_where_long() is not beside


def test_a_cylinder_of_slivers_with_fanned_caps_has_the_right_sign_everywhere():
    # 3000 sides as long as the cylinder and caps fanned from their centres, where the tips of
    # all the fan's pieces meet: a cylinder as CAD tools export it.
    from core.geometry import TriangleTree

    segments = 3000
    angle = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.c_[np.cos(angle), np.sin(angle)]
    vertices = np.r_[np.c_[ring, -np.ones(segments)], np.c_[ring, np.ones(segments)],
                     [[0, 0, -1], [0, 0, 1]]]
    k, nxt = np.arange(segments), (np.arange(segments) + 1) % segments
    faces = np.r_[np.c_[k, nxt, nxt + segments], np.c_[k, nxt + segments, k + segments],
                  np.c_[np.full(segments, 2 * segments), nxt, k],
                  np.c_[np.full(segments, 2 * segments + 1), k + segments, nxt + segments]]
    rng = np.random.default_rng(2)
    near_centres = np.c_[rng.normal(0, 0.01, (2000, 2)), rng.choice([-1, 1], 2000)
                         + rng.normal(0, 0.01, 2000)]
    p = np.r_[_points(6000, -1.3, 1.3, seed=4), near_centres]
    tree = TriangleTree(vertices, faces)
    w = tree.winding_number(p)
    assert tree._winder.faces > 4 * len(faces)
    radius, height = np.hypot(p[:, 0], p[:, 1]), np.abs(p[:, 2])
    inside = (radius < 0.999) & (height < 0.999)
    outside = (radius > 1.001) | (height > 1.001)
    assert inside.sum() > 1500 and outside.sum() > 3000
    assert (w[inside] > 0.5).all() and (w[outside] < 0.5).all()


def test_a_many_cornered_caps_nearly_straight_rim_is_measured():
    # The rim triangles of a 50 000-gon, its corners rounded to 6 decimals: nearly straight,
    # their Gram determinant cancelled to zero and the tree's build divided by it.
    from core.geometry import TriangleTree

    vertices, faces = _cylinder(50_000, decimals=6)
    unit = normalization_for(vertices)  # the frame samples are drawn in
    points = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.5], [0.5, 0.0, -0.9], [1.0, 0.0, 0.0]])
    squared, _ = TriangleTree(unit.to_unit(vertices), faces).closest(unit.to_unit(points))
    np.testing.assert_allclose(np.sqrt(squared) / unit.scale, [1.0, 0.5, 0.1, 0.0], atol=1e-6)


def test_queries_go_in_chunks_of_a_fraction_of_a_second():
    # A kernel holds the interpreter: Ctrl+C waits for the chunk it is in, no longer.
    import time

    from core import geometry

    points = _points(200_000, seed=6)
    took = []

    def slow(chunk: np.ndarray) -> tuple[np.ndarray]:
        began = time.perf_counter()
        time.sleep(5e-6 * len(chunk))  # 1 s for them all
        took.append(time.perf_counter() - began)
        return (points[chunk, 0] * 2,)

    [doubled] = geometry._in_chunks(points, slow)
    np.testing.assert_array_equal(doubled, points[:, 0] * 2)
    assert len(took) > 3 and max(took) < 4 * geometry.CHUNK_SECONDS


def test_degenerate_faces_change_nothing():
    sphere = tc.icosphere(subdivisions=2, radius=1.0)
    f = np.asarray(sphere.faces)
    # Zero-area faces lying on existing edges and vertices: the point set of the surface is
    # unchanged, so the signed distance must be too (and nothing may become NaN).
    degenerate = np.column_stack([f[:50, 0], f[:50, 0], f[:50, 1]])
    collapsed = np.column_stack([f[50:60, 2]] * 3)
    faces = np.concatenate([degenerate, f, collapsed])
    p = _points(2000)
    expected = signed_distance(sphere.vertices, f, p)
    got = signed_distance(sphere.vertices, faces, p)
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_single_triangle():
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    faces = np.array([[0, 1, 2]])
    p = np.array([[0.25, 0.25, 0.5], [0.25, 0.25, -0.5], [2.0, 0.0, 0.0], [-1.0, -1.0, 0.0]])
    sdf = signed_distance(vertices, faces, p)
    np.testing.assert_allclose(sdf, [0.5, 0.5, 1.0, np.sqrt(2.0)], atol=1e-12)


def test_hints_do_not_change_distances():
    torus = tc.torus(major_radius=1.0, minor_radius=0.3, major_sections=32, minor_sections=16)
    p = _points(2000)
    rng = np.random.default_rng(5)
    # Any face is a valid upper bound, even a far one; the answer stays the exact distance.
    hints = rng.integers(-1, len(torus.faces), len(p))
    np.testing.assert_array_equal(
        signed_distance(torus.vertices, torus.faces, p, hint_faces=hints),
        signed_distance(torus.vertices, torus.faces, p),
    )


def test_normalisation_round_trip():
    v = np.random.default_rng(6).normal(size=(500, 3)) * [3.0, 1.0, 0.5] + [10.0, -4.0, 2.0]
    norm = normalization_for(v)
    unit = norm.to_unit(v)
    np.testing.assert_allclose(0.5 * (unit.min(axis=0) + unit.max(axis=0)), 0.0, atol=1e-12)
    assert np.linalg.norm(unit, axis=1).max() == pytest.approx(1 / 1.03, rel=1e-12)
    np.testing.assert_allclose(norm.from_unit(unit), v, rtol=0, atol=1e-12)


def _torus_mesh() -> Mesh:
    t = tc.torus(major_radius=0.6, minor_radius=0.25, major_sections=48, minor_sections=24)
    return check_mesh(t.vertices, t.faces)


def test_sample_set_is_reproducible_for_a_seed():
    mesh, settings = _torus_mesh(), SamplingSettings(points=5000)
    a, b, c = (sample_sdf(mesh, settings, seed) for seed in (7, 7, 8))
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.sdf, b.sdf)
    assert not np.array_equal(a.points, c.points)


def test_sample_set_bands_and_counts():
    mesh = _torus_mesh()
    settings = SamplingSettings(points=30001, near_std=(0.05, 0.01), uniform_fraction=0.1)
    s = sample_sdf(mesh, settings, 0)
    assert s.points.shape == (30001, 3) and s.points.dtype == np.float32
    assert s.sdf.shape == (30001,) and s.sdf.dtype == np.float32
    uniform = round(30001 * 0.1)
    first, second = (30001 - uniform + 1) // 2, (30001 - uniform) // 2
    wide, narrow = np.abs(s.sdf[:first]), np.abs(s.sdf[first:first + second])
    # Off a smooth surface |sdf| is about the normal part of the noise: half-normal, mean
    # std * sqrt(2 / pi).
    assert wide.mean() == pytest.approx(0.05 * np.sqrt(2 / np.pi), rel=0.15)
    assert narrow.mean() == pytest.approx(0.01 * np.sqrt(2 / np.pi), rel=0.15)
    tail = s.points[first + second:]
    assert len(tail) == uniform and np.abs(tail).max() <= 1.0
    # Uniform points see the torus' volume share of the cube as negative.
    assert 0.0 < (s.sdf[first + second:] < 0).mean() < 0.2
    # Samples live in the normalised frame and map back to the mesh's own coordinates.
    unit = s.normalization.to_unit(mesh.vertices)
    assert np.linalg.norm(unit, axis=1).max() == pytest.approx(1 / 1.03)


def test_sample_signs_match_the_analytic_torus():
    mesh = _torus_mesh()
    s = sample_sdf(mesh, SamplingSettings(points=20000), 1)
    analytic = _torus_sdf(s.normalization.from_unit(s.points), 0.6, 0.25) * s.normalization.scale
    clear = np.abs(analytic) > 0.01
    np.testing.assert_array_equal(s.sdf[clear] < 0, analytic[clear] < 0)


def test_bad_sampling_settings_are_user_errors():
    mesh = _torus_mesh()
    for bad in (dict(points=0), dict(near_std=(0.05, -0.1)), dict(uniform_fraction=1.5)):
        with pytest.raises(UserError):
            sample_sdf(mesh, dataclasses.replace(SamplingSettings(), **bad), 0)


def test_save_samples_writes_npz_atomically(tmp_path):
    s = sample_sdf(_torus_mesh(), SamplingSettings(points=1000), 0)
    out = tmp_path / "samples.npz"
    save_samples(out, s)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["samples.npz"]  # no temp file left
    with np.load(out) as data:
        assert data["points"].dtype == np.float32 and data["sdf"].dtype == np.float32
        np.testing.assert_array_equal(data["points"], s.points)
        np.testing.assert_array_equal(data["sdf"], s.sdf)
        np.testing.assert_array_equal(data["center"], s.normalization.center)
        assert float(data["scale"]) == s.normalization.scale
    with pytest.raises(FileNotFoundError) as failure:
        save_samples(tmp_path / "missing" / "samples.npz", s)
    assert failure.value.filename == str(tmp_path / "missing" / "samples.npz")
