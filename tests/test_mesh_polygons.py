"""Faces of more than 3 corners, convex or concave, split into triangles that cover exactly
them, in every format that holds polygons (OBJ, OFF, PLY), and read fast."""

from __future__ import annotations

import random
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh

from core.errors import UserError
from core.geometry import halving_pattern, signed_distance, triangulate
from core.mesh import Mesh, load_mesh
from core.samples import sample_sdf
from core.schedule import SamplingSettings

Outline = list[tuple[float, float]]
Polygons = list[list[int]]

# The L of the report: the fan from its first corner, (2, 0), folds over the inner corner
# (1, 1), its triangles adding up to an area of 4 instead of 3, reaching outside the L.
L_SHAPE = [(2, 0), (2, 1), (1, 1), (1, 2), (0, 2), (0, 0)]
# A dart: (1, 0.3) is its reflex corner, so only the diagonal from it to (1, 2) is inside.
DART = [(0, 0), (1, 0.3), (2, 0), (1, 2)]
# Ten corners, tips and notches by turns: no fan from any corner covers it.
STAR = [(r * np.cos(k * np.pi / 5), r * np.sin(k * np.pi / 5))
        for k, r in enumerate([1.0, 0.4] * 5)]
STAR_AREA = 10 * 0.5 * 1.0 * 0.4 * np.sin(np.pi / 5)


def prism(outline: Outline) -> tuple[np.ndarray, Polygons]:
    """The outline at z = 0 and z = 1, its caps one polygon each, its sides quads. Both caps
    list the corners in the outline's order, as in the report, so the bottom one faces in
    until the loader turns it."""
    n = len(outline)
    vertices = np.array([(x, y, z) for z in (0.0, 1.0) for x, y in outline])
    sides = [[k, (k + 1) % n, n + (k + 1) % n, n + k] for k in range(n)]
    return vertices, [list(range(n)), list(range(n, 2 * n)), *sides]


def area(mesh: Mesh) -> float:
    tri = mesh.triangles
    return float(np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                axis=1).sum() / 2)


def obj_text(vertices: np.ndarray, polygons: Polygons) -> str:
    return "".join(f"v {x:.17g} {y:.17g} {z:.17g}\n" for x, y, z in vertices) + "".join(
        "f " + " ".join(str(k + 1) for k in polygon) + "\n" for polygon in polygons)


def off_text(vertices: np.ndarray, polygons: Polygons) -> str:
    return (f"OFF\n{len(vertices)} {len(polygons)} 0\n"
            + "".join(f"{x:.17g} {y:.17g} {z:.17g}\n" for x, y, z in vertices)
            + "".join(f"{len(p)} " + " ".join(map(str, p)) + "\n" for p in polygons))


def ply_bytes(vertices: np.ndarray, polygons: Polygons, binary: bool) -> bytes:
    header = (f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\n"
              f"element vertex {len(vertices)}\nproperty double x\nproperty double y\n"
              f"property double z\nelement face {len(polygons)}\n"
              "property list uchar int vertex_indices\nend_header\n").encode()
    if not binary:
        return header + "".join(
            [f"{x:.17g} {y:.17g} {z:.17g}\n" for x, y, z in vertices]
            + [f"{len(p)} " + " ".join(map(str, p)) + "\n" for p in polygons]).encode()
    return header + np.asarray(vertices, "<f8").tobytes() + b"".join(
        np.uint8(len(p)).tobytes() + np.asarray(p, "<i4").tobytes() for p in polygons)


WRITERS = {
    "obj": lambda v, p: obj_text(v, p).encode(),
    "off": lambda v, p: off_text(v, p).encode(),
    "ascii ply": lambda v, p: ply_bytes(v, p, binary=False),
    "binary ply": lambda v, p: ply_bytes(v, p, binary=True),
}


def written(tmp_path: Path, form: str, vertices: np.ndarray, polygons: Polygons) -> Path:
    path = tmp_path / f"mesh.{form.split()[-1]}"
    path.write_bytes(WRITERS[form](vertices, polygons))
    return path


def plane_points(outline: Outline) -> np.ndarray:
    """The outline in a tilted plane far from the origin: the split must find the plane and
    keep its precision there."""
    tilt = np.linalg.qr(np.array([[2.0, 1.0, 0.5], [-1.0, 3.0, 1.0], [0.3, -0.7, 2.0]]))[0]
    flat = np.array([(x, y, 0.0) for x, y in outline])
    return flat @ tilt.T + (1e4, -3e3, 7e3)


def inside_outline(points: np.ndarray, outline: Outline) -> np.ndarray:
    """Whether each 2D point lies inside the outline (crossings of a ray along +x)."""
    corners = np.array(outline)
    a, b = corners, np.roll(corners, -1, axis=0)
    x, y = points[:, None, 0], points[:, None, 1]
    straddle = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        cross_x = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return (straddle & (x < cross_x)).sum(axis=1) % 2 == 1


def cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The z of the cross product of 2-D vectors (numpy 2 deprecates np.cross of them)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def split_outline(outline: Outline) -> np.ndarray:
    """The triangles ``triangulate`` makes of the outline as one polygon in a tilted plane,
    after checking that they cover it exactly: each faces the polygon's way and lies in it,
    and together they have its area."""
    faces = triangulate(plane_points(outline), np.arange(len(outline)), [len(outline)])
    assert faces.shape == (len(outline) - 2, 3)
    corners = np.array(outline, dtype=np.float64)
    flat = corners[faces]  # the triangles in the outline's own plane
    turns = cross2(flat[:, 1] - flat[:, 0], flat[:, 2] - flat[:, 0])
    assert (turns > 0).all()
    assert inside_outline(flat.mean(axis=1), outline).all()
    shoelace = cross2(corners, np.roll(corners, -1, axis=0)).sum()
    assert turns.sum() == pytest.approx(shoelace, rel=1e-12)
    return faces


# --- the report's L prism ---------------------------------------------------------------


def l_prism_triangles() -> tuple[np.ndarray, np.ndarray]:
    """The L prism as triangles, split by hand: each cap a fan from (0, 0), which lies
    inside the L, the bottom one turned to face down."""
    vertices, polygons = prism(L_SHAPE)
    caps = [[5, k, k + 1] for k in range(4)]
    faces = [f[::-1] for f in caps] + [[6 + a for a in f] for f in caps]
    faces += [[a, b, c] for a, b, c, d in polygons[2:]] + [[a, c, d] for a, b, c, d in polygons[2:]]
    return vertices, np.array(faces)


def test_an_l_prism_is_the_l_and_its_samples_have_the_l_s_distances(tmp_path):
    mesh = load_mesh(written(tmp_path, "obj", *prism(L_SHAPE)))
    assert area(mesh) == pytest.approx(14.0, rel=1e-12)  # the fans made it 16
    samples = sample_sdf(mesh, SamplingSettings(points=20000), seed=0)
    vertices, faces = l_prism_triangles()
    exact = signed_distance(samples.normalization.to_unit(vertices), faces,
                            samples.points.astype(np.float64))
    np.testing.assert_allclose(samples.sdf, exact, rtol=0, atol=1e-6)


@pytest.mark.parametrize("form", sorted(WRITERS))
def test_concave_polygons_are_split_inside_them_in_every_format(tmp_path, form):
    for outline, cap in ((L_SHAPE, 3.0), (DART, 1.7), (STAR, STAR_AREA)):
        vertices, polygons = prism(outline)
        mesh = load_mesh(written(tmp_path, form, vertices, polygons))
        perimeter = np.linalg.norm(np.array(outline) - np.roll(outline, -1, axis=0),
                                   axis=1).sum()
        assert area(mesh) == pytest.approx(2 * cap + perimeter, rel=1e-12), (form, outline)
        tri = mesh.triangles
        volume = np.einsum("ij,ij->", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6
        assert volume == pytest.approx(cap, rel=1e-12)


def test_polygons_after_triangles_are_split_inside_them_too(tmp_path):
    # The first face is a triangle, so the file is first taken for one of triangles.
    vertices, polygons = prism(L_SHAPE)
    a, b, c, d = polygons[2]
    path = tmp_path / "mixed.obj"
    path.write_text(obj_text(vertices, [[a, b, c], [a, c, d], *polygons[3:], *polygons[:2]]))
    assert area(load_mesh(path)) == pytest.approx(14.0, rel=1e-12)


# --- one polygon --------------------------------------------------------------------------


@pytest.mark.parametrize("turn", range(4))
def test_a_dart_quad_is_split_along_the_diagonal_inside_it(turn):
    outline = DART[turn:] + DART[:turn]
    faces = split_outline(outline)
    reflex, opposite = (1 - turn) % 4, (3 - turn) % 4
    assert all({reflex, opposite} <= set(face) for face in faces.tolist())


def test_a_star_of_ten_corners_is_split_inside_it():
    for turn in range(2):  # from a tip, and from a notch
        split_outline(STAR[turn:] + STAR[:turn])


def test_stars_of_thousands_of_corners_in_any_spread_are_split_inside_them():
    # Each ear is tested against the corners near it (a grid of them): uneven spreads put
    # many in a cell, or leave most cells empty; quantised radii put corners on the lines
    # of others.
    rng = np.random.default_rng(0)
    even = 2 * np.pi * np.arange(3000) / 3000
    bunched = np.sort(np.concatenate([rng.uniform(0, 0.3, 2500), rng.uniform(0.3, 6.2, 500)]))
    for angles, radii in ((even, rng.uniform(0.05, 1.0, 3000)),
                          (bunched, rng.uniform(0.05, 1.0, 3000)),
                          (even, np.round(rng.uniform(0.2, 1.0, 3000), 1))):
        corners = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)
        faces = triangulate(plane_points(corners.tolist()), np.arange(len(corners)),
                            [len(corners)])
        flat = corners[faces]
        turns = cross2(flat[:, 1] - flat[:, 0], flat[:, 2] - flat[:, 0])
        shoelace = cross2(corners, np.roll(corners, -1, axis=0)).sum()
        # No triangle over a corner: one would reach outside the star (by a notch's area,
        # 1e-4 of it), and the rest overlap. Corners nearly in line with their neighbours
        # are cut off as they are, slivers of no area either way, 1e-9 of the star's.
        assert np.abs(turns).sum() == pytest.approx(shoelace, rel=1e-7)
        assert turns.sum() == pytest.approx(shoelace, rel=1e-12)


def test_corners_on_a_straight_side_and_convex_polygons_are_halved():
    # Midpoints on the L's sides: a fan from (2, 0) still leaves it, so it is clipped; the
    # triangles of no area along the sides are dropped later by check_mesh.
    dotted = [(2, 0), (2, 1), (1.5, 1), (1, 1), (1, 2), (0, 2), (0, 1), (0, 0), (1, 0)]
    faces = triangulate(plane_points(dotted), np.arange(9), [9])
    flat = np.array(dotted, dtype=np.float64)[faces]
    turns = cross2(flat[:, 1] - flat[:, 0], flat[:, 2] - flat[:, 0])
    assert (turns > -1e-12).all() and turns.sum() == pytest.approx(6.0)
    # A convex polygon is cut by halving: every second corner with its neighbours, then the
    # corners left (a quad: the fan from its first corner).
    convex = [(0, 0), (2, 0), (3, 1), (2, 2), (1, 2.5), (0, 2)]
    faces = triangulate(plane_points(convex), np.arange(6), [6])
    assert faces.tolist() == [[0, 1, 2], [2, 3, 4], [0, 2, 4], [0, 4, 5]]
    assert triangulate(plane_points(convex[:4]), np.arange(4), [4]).tolist() == [[0, 1, 2],
                                                                                 [0, 2, 3]]
    # An L whose halving leaves it is clipped instead, covering it all the same.
    outline = L_SHAPE[5:] + L_SHAPE[:5]
    faces = triangulate(plane_points(outline), np.arange(6), [6])
    flat = np.array(outline, dtype=np.float64)[faces]
    turns = cross2(flat[:, 1] - flat[:, 0], flat[:, 2] - flat[:, 0])
    assert (turns > 0).all() and turns.sum() == pytest.approx(6.0)


def test_a_round_cap_is_cut_into_triangles_as_wide_as_they_are_apart():
    # A fan from one corner of a 1000-gon is 998 slivers as long as the cap is wide; halving
    # leaves half the triangles at the rim, a quarter one step in, and so on.
    angle = np.linspace(0, 2 * np.pi, 1000, endpoint=False)
    faces = triangulate(np.c_[np.cos(angle), np.sin(angle), np.zeros(1000)], np.arange(1000),
                        [1000])
    corners = np.c_[np.cos(angle), np.sin(angle)][faces]
    edges = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(1)
    assert len(faces) == 998
    assert np.median(edges) < 0.02 and (edges > 1.0).sum() < 10


def test_degenerate_polygons_keep_their_halving_and_self_crossing_ones_get_their_corners():
    points = np.array([(0, 0, 0), (1, 1, 0), (1, 0, 0), (0, 1, 0), (2, 2, 0), (3, 3, 0),
                       (2, 0, 0), (np.nan, 0, 0)], dtype=np.float64)
    # No area (a symmetric bow tie, corners on a line), a corner that is no vertex, a corner
    # at NaN; and a point, an edge, nothing.
    degenerate = [[0, 1, 2, 3], [0, 1, 4, 5], [0, 1, 2, 99], [0, 2, 7, 3], [0], [0, 1], []]
    with np.errstate(all="raise"):
        faces = triangulate(points, np.concatenate(degenerate).astype(np.int64),
                            [len(p) for p in degenerate])
    assert faces.tolist() == [[p[i] for i in triangle] for p in degenerate if len(p) >= 3
                              for triangle in halving_pattern(len(p))]
    # Bow ties with an area, and a corner twice, whose halvings fold: triangles of their own
    # corners, however cut.
    for crossing in ([0, 4, 6, 3], [0, 6, 4, 2, 3], [0, 1, 2, 0, 3]):
        faces = triangulate(points, np.array(crossing), [len(crossing)])
        assert faces.shape == (len(crossing) - 2, 3) and set(faces.ravel()) <= set(crossing)


# --- what the readers take and give -------------------------------------------------------


def test_convex_quads_give_trimesh_s_triangles_without_trimesh(tmp_path, monkeypatch):
    n, m = 12, 8  # a torus of planar trapezoids
    i, j = np.meshgrid(np.arange(n), np.arange(m), indexing="ij")
    ring = 1.0 + 0.4 * np.cos(j * 2 * np.pi / m)
    vertices = np.stack([ring * np.cos(i * 2 * np.pi / n), ring * np.sin(i * 2 * np.pi / n),
                         0.4 * np.sin(j * 2 * np.pi / m)], axis=-1).reshape(-1, 3)
    quads = np.stack([i * m + j, (i + 1) % n * m + j, (i + 1) % n * m + (j + 1) % m,
                      i * m + (j + 1) % m], axis=-1).reshape(-1, 4)
    path = written(tmp_path, "obj", vertices, quads.tolist())
    expected = trimesh.load(path, process=False)

    def refused(*args: object, **options: object) -> None:
        raise AssertionError("a file of polygons is not worth trimesh's time")

    monkeypatch.setattr(trimesh, "load", refused)
    mesh = load_mesh(path)
    rows = lambda t: np.sort(t.reshape(len(t), -1), axis=0)  # noqa: E731
    assert len(mesh.faces) == len(expected.faces) == 2 * len(quads)
    np.testing.assert_allclose(rows(mesh.triangles), rows(expected.triangles), atol=1e-12)


@pytest.mark.parametrize("variant", ["texture and normal references", "comments and CRLF",
                                     "continued lines", "vertex colours", "parts and materials",
                                     "cut in a face"])
def test_obj_polygons_read_alike_whatever_their_statements_hold(tmp_path, variant):
    vertices, polygons = prism(L_SHAPE)
    plain = obj_text(vertices, polygons)
    positions, faces = plain.split("f ", 1)
    text = {
        "texture and normal references": "vt 0 0\nvn 0 0 1\n" + positions + "f " + faces.replace(
            " 1 ", " 1/1/1 ").replace(" 7 ", " 7//1 ").replace(" 12\n", " 12/1\n"),
        "comments and CRLF": "# made by hand\n" + plain.replace("\n", " # a comment\r\n"),
        "continued lines": plain.replace("f 1 2 ", "f 1 \\\n2 "),
        "vertex colours": "\n".join(line + " 0.5 0.5 0.5" if line.startswith("v") else line
                                    for line in plain.split("\n")),
        "parts and materials": "mtllib missing.mtl\no L\n" + positions + "g caps\nusemtl a\ns 1\n"
        + "f " + faces.replace("\nf 1 2 8 7", "\ng sides\nusemtl b\nf 1 2 8 7"),
        "cut in a face": plain + "f 1 2",
    }[variant]
    assert text != plain
    path = tmp_path / "variant.obj"
    path.write_bytes(text.encode())
    expected = load_mesh(written(tmp_path, "obj", vertices, polygons))
    mesh = load_mesh(path)
    assert area(mesh) == pytest.approx(14.0, rel=1e-12)
    np.testing.assert_array_equal(np.sort(mesh.triangles.reshape(-1, 9), axis=0),
                                  np.sort(expected.triangles.reshape(-1, 9), axis=0))


@pytest.mark.parametrize("header", ["OFF 12 8 0\n", "# a comment\nCOFF\n12 8 0\n"])
def test_off_headers_of_every_form_are_read(tmp_path, header):
    vertices, polygons = prism(L_SHAPE)
    text = off_text(vertices, polygons).replace("OFF\n12 8 0\n", header)
    if header.startswith("#"):  # colours after each vertex and face
        head, body = text.split("12 8 0\n")
        text = head + "12 8 0\n" + "".join(line + " 255 0 0\n" for line in body.splitlines())
    path = tmp_path / "l.off"
    path.write_text(text)
    assert area(load_mesh(path)) == pytest.approx(14.0, rel=1e-12)


@pytest.mark.parametrize("form, message", [
    ("obj", "line 13: vertex 41, but the file has 12 vertices"),
    ("off", "cannot read mesh: face 1 names vertex 40, but the file has 12 (counting from 0)"),
    ("ascii ply", "face indices out of range (0..11)"),
    ("binary ply", "face indices out of range (0..11)"),
])
def test_a_polygon_with_a_corner_that_is_no_vertex_is_one_line(tmp_path, form, message):
    vertices, polygons = prism(L_SHAPE)
    polygons[0] = [*polygons[0][:-1], 40]
    path = written(tmp_path, form, vertices, polygons)
    with pytest.raises(UserError) as failure:
        load_mesh(path)
    assert str(failure.value) == f"{path}: {message}"


@pytest.mark.parametrize("form", ["ascii ply", "binary ply"])
def test_a_ply_whose_faces_have_no_corner_list_has_no_faces(tmp_path, form):
    path = written(tmp_path, form, *prism(L_SHAPE))
    path.write_bytes(path.read_bytes().replace(b"vertex_indices", b"vertex_indicas"))
    with pytest.raises(UserError, match="the mesh has no faces"):
        load_mesh(path)


def test_corrupt_polygon_files_load_or_are_refused_in_one_line(tmp_path):
    rng = random.Random(7)
    bases = {(form, k): WRITERS[form](*prism(outline))
             for form in WRITERS for k, outline in enumerate((L_SHAPE, STAR))}
    alphabet = b"0123456789 /-.e\n\r\t#vfnai\\\x00\xff"
    for n in range(300):
        base = rng.choice(sorted(bases))
        data = bytearray(bases[base])
        for _ in range(rng.randint(1, 4)):
            at = rng.randrange(len(data))
            if rng.random() < 0.5:
                data[at] = rng.choice(alphabet)
            else:
                del data[at:at + rng.randint(1, 8)]
        path = tmp_path / f"fuzz{n}.{base[0].split()[-1]}"
        path.write_bytes(bytes(data))
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            try:
                mesh = load_mesh(path)
            except UserError as exc:
                assert "\n" not in str(exc)
            else:
                assert np.isfinite(mesh.vertices).all() and len(mesh.faces)
