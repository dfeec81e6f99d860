"""Loading repairs: inside-out parts turned outwards, OBJ's relative indices resolved."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import trimesh.creation as tc

from core import geometry
from core.errors import UserError
from core.geometry import signed_distance
from core.mesh import (
    Mesh,
    _absolute_obj_indices,
    _has_unusual_index,
    facing_out,
    load_mesh,
    thin_parts,
)

from .helpers import box, write_obj

Part = tuple[np.ndarray, np.ndarray]


def combine(parts: list[Part]) -> Part:
    vertices = np.concatenate([v for v, _ in parts])
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    return vertices, np.concatenate([f + k for (_, f), k in zip(parts, offsets, strict=True)])


def flipped(part: Part) -> Part:
    return part[0], part[1][:, ::-1]


def sphere(centre: tuple[float, float, float], radius: float) -> Part:
    s = tc.icosphere(subdivisions=2, radius=radius)
    return np.asarray(s.vertices) + centre, np.asarray(s.faces)


def cube(centre: tuple[float, float, float], half: float) -> Part:
    c = np.asarray(centre)
    return box(tuple(c - half), tuple(c + half))


def soup(part: Part) -> Part:
    """The same triangles with no shared vertices, as STL files store them."""
    vertices, faces = part
    return vertices[faces].reshape(-1, 3), np.arange(faces.size).reshape(-1, 3)


# A solid with a cavity holding an island, and two separate solids; each point is in
# (True) or out of the solid they make.
SHELL, CAVITY, ISLAND = cube((0, 0, 0), 1.0), cube((0, 0, 0), 0.6), cube((0, 0, 0), 0.3)
BALL, BLOCK = sphere((3, 0, 0), 0.5), cube((0, 3, 0), 0.3)
PROBES = {(0.8, 0, 0): True, (0.45, 0, 0): False, (0, 0, 0): True, (3, 0, 0): True,
          (0, 3, 0): True, (2, 0, 0): False, (0, 2, 0): False, (3, 3, 0): False}


def inside(path: Path) -> list[bool]:
    mesh = load_mesh(path)
    return list(signed_distance(mesh.vertices, mesh.faces, np.array(list(PROBES))) < 0)


@pytest.mark.parametrize("layout", [lambda p: p, soup], ids=["shared vertices", "soup"])
@pytest.mark.parametrize("parts", [
    # The separate block alone inside out: it used to count as a cavity, and vanish.
    [SHELL, flipped(CAVITY), ISLAND, BALL, flipped(BLOCK)],
    # The hollow solid inside out as a whole (larger than the rest, so the whole mesh's
    # volume is negative): it used to turn everything else inside out instead.
    [flipped(SHELL), CAVITY, flipped(ISLAND), BALL, BLOCK],
], ids=["one part inside out", "a hollow part inside out"])
def test_each_inside_out_part_is_turned_outwards_and_cavities_stay(tmp_path, parts, layout):
    path = write_obj(tmp_path / "parts.obj", *layout(combine(parts)))
    assert inside(path) == list(PROBES.values())


def test_an_open_part_inside_out_is_turned_outwards(tmp_path):
    # Open, its volume is only a guess from its own centre; a box with one side missing
    # still has most of its faces turned one way.
    vertices, faces = BLOCK
    open_block = (vertices, faces[2:])
    path = write_obj(tmp_path / "open.obj", *combine([SHELL, BALL, flipped(open_block)]))
    mesh = load_mesh(path)
    assert signed_distance(mesh.vertices, mesh.faces, np.array([[0, 3, 0]]))[0] < 0


def count_queries(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The number of points of each winding-number query from now on."""
    queries: list[int] = []
    real = geometry.TriangleTree.winding_number

    def counted(self: geometry.TriangleTree, points: np.ndarray, **options: float) -> np.ndarray:
        queries.append(len(points))
        return real(self, points, **options)

    monkeypatch.setattr(geometry.TriangleTree, "winding_number", counted)
    return queries


def test_thousands_of_tiny_pieces_cost_one_small_query(tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    # A scan's dust: specks of every orientation, too small for a fit to show.
    specks = [cube(tuple(rng.uniform(-4, 4, 3)), 1e-3) for _ in range(3000)]
    specks = [flipped(s) if k % 2 else s for k, s in enumerate(specks)]
    path = write_obj(tmp_path / "dusty.obj",
                     *combine([SHELL, flipped(CAVITY), BALL, flipped(BLOCK), *specks]))
    queries = count_queries(monkeypatch)
    mesh = load_mesh(path)
    # Only the two shells facing in are probed, the specks never: the block shows at its
    # first corner that it lies in empty space, the cavity needs all 8 of its corners (read
    # 1, 2, 4 and the last 1 at a time).
    assert queries == [2, 2, 4, 1]
    sdf = signed_distance(mesh.vertices, mesh.faces, np.array([[0, 3, 0], [0.45, 0, 0]]))
    assert sdf[0] < 0 < sdf[1]  # the block turned outwards, the cavity kept


def trimesh_box(extents: list[float], shift: tuple[float, float, float]) -> Part:
    b = tc.box(extents=extents)
    return np.asarray(b.vertices) + shift, np.asarray(b.faces)


# Two boxes crossing each other (as a new user's file had them): a point just outside the
# largest face of either lies inside the other.
LONG, WIDE = trimesh_box([2, 1, 1], (0, 0, 0)), trimesh_box([1, 2, 1], (0.3, 0.3, 0))


@pytest.mark.parametrize("layout", [lambda p: p, soup], ids=["shared vertices", "soup"])
@pytest.mark.parametrize("parts", [[LONG, flipped(WIDE)], [flipped(WIDE), LONG],
                                   [flipped(LONG), WIDE]],
                         ids=["second inside out", "first inside out", "the other inside out"])
def test_an_inside_out_part_crossing_another_is_united_with_it(tmp_path, parts, layout):
    path = write_obj(tmp_path / "crossing.obj", *layout(combine(parts)))
    mesh = load_mesh(path)
    tri = mesh.triangles
    signed = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    assert np.allclose(np.sort(signed.reshape(2, -1).sum(axis=1) / 6), [2.0, 2.0])
    # In the first only, in both, in the second only; outside both.
    points = np.array([[-0.8, 0, 0], [0.3, 0, 0], [0.3, 1.0, 0], [-0.8, 1.0, 0]])
    assert list(signed_distance(mesh.vertices, mesh.faces, points) < 0) == [
        True, True, True, False]


@pytest.mark.parametrize("offset, cavity", [(0.0, True), (0.52, False)],
                         ids=["inside", "sticking out"])
def test_a_big_inverted_part_is_a_cavity_only_while_it_lies_wholly_inside(
        tmp_path, offset, cavity):
    # 10 242 vertices, more than are probed: the farthest ones in each direction are. Moved
    # along a diagonal it sticks out of the ball around it, not out of that ball's box.
    s = tc.icosphere(subdivisions=5, radius=0.5)
    centre = np.full(3, offset / np.sqrt(3))
    ball = (np.asarray(s.vertices) + centre, np.asarray(s.faces)[:, ::-1])
    path = write_obj(tmp_path / "hollow.obj", *combine([sphere((0, 0, 0), 1.0), ball]))
    mesh = load_mesh(path)
    sdf = signed_distance(mesh.vertices, mesh.faces, centre[None])
    assert (sdf[0] > 0) == cavity


def panels(centre: tuple[float, float, float], half: float) -> list[Part]:
    """The 6 sides of a cube as 6 separate shells (unwelded: a hair apart at the edges)."""
    vertices, faces = cube(centre, half)
    sides = [vertices[faces[k:k + 2]].reshape(-1, 3) for k in range(0, 12, 2)]
    return [(side + (side.mean(axis=0) - side) * 1e-3, np.arange(6).reshape(2, 3))
            for side in sides]


def solid_at(parts: list[Part], points: list[tuple[float, float, float]], tmp_path: Path,
             ) -> list[bool]:
    mesh = load_mesh(write_obj(tmp_path / "parts.obj", *combine(parts)))
    return list(signed_distance(mesh.vertices, mesh.faces, np.array(points)) < 0)


@pytest.mark.parametrize("turn", [lambda p: p, flipped], ids=["facing out", "inside out"])
def test_a_cavity_in_an_outer_surface_of_separate_panels_stays_a_cavity(tmp_path, turn):
    # No panel contains the cavity, and each encloses nothing measured on its own: only all
    # of them together do.
    parts = [*map(turn, panels((0, 0, 0), 1.0)), turn(flipped(CAVITY))]
    assert solid_at(parts, [(0.8, 0, 0), (0, 0, 0), (0, 0.45, 0), (2, 0, 0)], tmp_path) == [
        True, False, False, False]


@pytest.mark.parametrize("turn", [lambda p: p, flipped], ids=["facing out", "inside out"])
def test_a_cavity_in_two_overlapping_solids_that_neither_contains_stays_a_cavity(
        tmp_path, turn):
    left, right = cube((-0.5, 0, 0), 1.0), cube((0.5, 0, 0), 1.0)
    parts = [turn(left), turn(right), turn(flipped(cube((0, 0, 0), 0.6)))]
    # The cavity where one solid only, the solid around it; where both overlap it is inside
    # one of them still (winding number 2 - 1), as it was.
    points = [(-0.55, 0, 0), (0.55, 0, 0), (0, 0.55, 0), (-0.55, 0.8, 0), (-1.3, 0, 0),
              (2, 0, 0)]
    assert solid_at(parts, points, tmp_path) == [False, False, True, True, True, False]


@pytest.mark.parametrize("turn", [lambda p: p, flipped], ids=["facing out", "inside out"])
def test_two_overlapping_cavities_in_a_solid_both_stay_cavities(tmp_path, turn):
    # Inside the other cavity each one's vertices have a winding number of 1 - 1 - 1/2: the
    # cavity crossing it is left out of its test, so it is not taken for a solid.
    parts = [turn(sphere((0, 0, 0), 3.0)), turn(flipped(sphere((-0.5, 0, 0), 1.0))),
             turn(flipped(sphere((0.5, 0, 0), 1.0)))]
    assert solid_at(parts, [(-0.9, 0, 0), (0, 0, 0), (0.9, 0, 0), (2.5, 0, 0), (4, 0, 0)],
                    tmp_path) == [False, False, False, True, False]


@pytest.mark.parametrize("turn", [lambda p: p, flipped], ids=["facing out", "inside out"])
def test_an_inside_out_part_in_a_cavity_is_a_solid(tmp_path, turn):
    # The cavity holds all of the small part, so it is no crossing one to leave out: the
    # small part lies in empty space, a solid inside out.
    parts = [turn(sphere((0, 0, 0), 3.0)), turn(flipped(sphere((0, 0, 0), 2.0))),
             turn(flipped(sphere((0, 0, 0), 1.0)))]
    assert solid_at(parts, [(0, 0, 0), (1.5, 0, 0), (2.5, 0, 0), (4, 0, 0)], tmp_path) == [
        True, False, True, False]


def test_thousands_of_separate_parts_half_inside_out_need_no_query(tmp_path, monkeypatch):
    cubes = [cube((3 * i, 3 * j, 0), 0.5) for i in range(40) for j in range(25)]
    cubes = [flipped(c) if k % 2 else c for k, c in enumerate(cubes)]
    monkeypatch.setattr(geometry.TriangleTree, "winding_number", None)  # never called
    mesh = load_mesh(write_obj(tmp_path / "cubes.obj", *combine(cubes)))
    tri = mesh.triangles
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).reshape(-1, 12)
    assert (volume.sum(axis=1) > 0).all()


def test_thousands_of_overlapping_parts_one_inside_out_take_little_memory():
    # Same-size parts, all overlapping: testing each against every other took 2 GB.
    import tracemalloc

    rng = np.random.default_rng(0)
    vertices, faces = cube((0, 0, 0), 0.75)
    centres = rng.uniform(0, 1, (5000, 1, 3))
    every = faces + 8 * np.arange(len(centres))[:, None, None]
    every[0] = every[0][:, ::-1]
    mesh = Mesh((vertices + centres).reshape(-1, 3), every.reshape(-1, 3))
    tracemalloc.start()
    try:
        fixed = facing_out(mesh)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 100 * 2**20, f"{peak / 2**20:.0f} MiB"
    # The one facing in lies in solid all around: a cavity, kept.
    assert np.array_equal(fixed.faces, mesh.faces)


def test_points_in_other_boxes_are_found_as_by_comparing_every_pair():
    rng = np.random.default_rng(0)
    for trial in range(50):
        count = int(rng.integers(1, 80))
        centre = rng.uniform(0, 10, (count, 3))
        half = np.exp(rng.uniform(-3, 2, (count, 3)))
        lo, hi = centre - half, centre + half
        points = np.concatenate([rng.uniform(-2, 12, (200, 3)), lo, hi])  # corners: on a side
        owner = rng.integers(-1, count, len(points))
        inside = (lo[None] <= points[:, None]) & (points[:, None] <= hi[None])
        other = inside.all(axis=2) & (np.arange(count)[None] != owner[:, None])
        found = geometry.in_other_boxes(lo, hi, points, owner)
        assert np.array_equal(found, other.any(axis=1)), trial


def test_the_winding_number_is_accurate_near_the_level_asked():
    # A shell's vertex probes are decided against 0, not 1/2.
    import igl

    s = tc.icosphere(subdivisions=3)
    vertices, faces = np.asarray(s.vertices), np.asarray(s.faces)
    points = np.random.default_rng(0).normal(0, 0.5, (3000, 3)) + vertices[:1] * 1.5
    exact = igl.winding_number(vertices, faces, points)
    near = np.abs(exact) < 0.3
    fast = geometry.TriangleTree(vertices, faces).winding_number(points, level=0.0)
    assert near.sum() > 1000 and np.abs(fast - exact)[near].max() < 0.02


def two_cubes_obj(path: Path, first_face: str = "f -8 -7 -5 -6") -> Path:
    """Two unit cubes, each written as its 8 vertices and then quads counting back."""
    corners = [f"v {x} {y} {z}" for x in (0, 1) for y in (0, 1) for z in (0, 1)]
    quads = [first_face, "f -4 -2 -1 -3", "f -8 -4 -3 -7", "f -6 -5 -1 -2", "f -8 -6 -2 -4",
             "f -7 -3 -1 -5"]
    moved = [f"v {x + 3} {y} {z}" for x in (0, 1) for y in (0, 1) for z in (0, 1)]
    path.write_text("\n".join(corners + quads + moved + quads) + "\n")
    return path


def test_obj_negative_indices_count_back_from_where_they_stand(tmp_path):
    mesh = load_mesh(two_cubes_obj(tmp_path / "two.obj"))
    assert mesh.vertices.shape == (16, 3) and mesh.faces.shape == (24, 3)
    sdf = signed_distance(mesh.vertices, mesh.faces, np.array([[0.5, 0.5, 0.5], [3.5, 0.5, 0.5]]))
    assert (sdf < 0).all()  # both cubes are there


def test_obj_relative_references_of_every_form_are_made_absolute():
    text = (b"v 0 0 0\nvt 0 0\nvn 0 0 -1\nv 1 0 0\nv 0 1 0\nvt 1 0\nvn 0 0 1\n"
            b"f -3/-2/-2 -2/-1/-1 -1/-1/-1 # a comment-with-dashes\n"
            b"  f 1//-1 -2//-2 3 -1\nl -3 -1\np -1\nv -1 -1 -1\nf -4/1 -1/2 2\r\n")
    assert _absolute_obj_indices(text, "x.obj") == (
        b"v 0 0 0\nvt 0 0\nvn 0 0 -1\nv 1 0 0\nv 0 1 0\nvt 1 0\nvn 0 0 1\n"
        b"f 1/1/1 2/2/2 3/2/2\n"
        b"f 1//2 2//1 3 3\nl 1 3\np 3\nv -1 -1 -1\nf 1/1 4/2 2\n")


def test_obj_index_before_the_first_vertex_is_a_one_line_error(tmp_path):
    path = two_cubes_obj(tmp_path / "bad.obj", first_face="f -9 -7 -5 -6")
    with pytest.raises(UserError) as failure:
        load_mesh(path)
    message = str(failure.value)
    assert message == f"{path}: line 9: index -9 points before the first vertex (8 so far)"


TETRA_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


@pytest.mark.parametrize("faces, message", [
    # Written counting from 0: trimesh would take 0 for the last vertex.
    ("f 0 2 1\nf 0 1 3\nf 0 3 2\nf 1 2 3\n", "line 5: index 0, but OBJ counts from 1"),
    ("f 1 3 2\nf -0 2 4\n", "line 6: index -0, but OBJ counts from 1"),
    ("f 1 3 2\nf 1 2 00\n", "line 6: index 00, but OBJ counts from 1"),
    ("f 1 3 2\nf 1 2 40\n", "line 6: vertex 40, but the file has 4 vertices"),
], ids=["from zero", "minus zero", "zero written twice", "past the end"])
def test_obj_indices_the_file_cannot_mean_are_named_with_their_line(tmp_path, faces, message):
    path = tmp_path / "bad.obj"
    path.write_text(TETRA_OBJ.split("f ")[0] + faces)
    with pytest.raises(UserError) as failure:
        load_mesh(path)
    assert str(failure.value).startswith(f"{path}: {message}")


def test_a_normal_or_texture_index_0_is_read_as_none(tmp_path):
    # openMVS writes v/vt/0 for a mesh without normals; only the positions matter.
    plain, zeros = tmp_path / "plain.obj", tmp_path / "zeros.obj"
    plain.write_text(TETRA_OBJ)
    zeros.write_text(TETRA_OBJ.replace("f 1 3 2", "f 1/1/0 3/1/0 2/1/0")
                     .replace("f 1 2 4", "f 1//0 2//0 4//0")
                     .replace("v 0 0 1\n", "v 0 0 1\nvt 0 0\n"))
    a, b = load_mesh(plain), load_mesh(zeros)
    assert np.allclose(a.triangles, b.triangles)


def test_an_obj_with_a_byte_order_mark_reads_as_without(tmp_path):
    plain = tmp_path / "plain.obj"
    plain.write_text(TETRA_OBJ)
    marked = tmp_path / "marked.obj"
    marked.write_bytes(b"\xef\xbb\xbf" + TETRA_OBJ.encode())
    a, b = load_mesh(plain), load_mesh(marked)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def test_only_objs_with_negative_or_zero_indices_are_rewritten(tmp_path, monkeypatch):
    assert not _has_unusual_index(b"v -1 -2 -3\nvn 0 -1 0\nvt -0.5 1\nf 1 2 3\n# -1\n")
    assert not _has_unusual_index(b"")
    assert not _has_unusual_index(b"v 0 0 0\nv 10 0.0 0\nf 10 20 30\nf 1/10/100 2 3\n")
    for text in (b"f -1 -2 -3", b"v 0 0 0\nf 1 2/-1 3\n", b"l 1 -1\n", b"v 0 0 0\r\np -1\r\n",
                 b"f 0 1 2", b"f 1 2 0", b"f 1/0 2 3\n", b"f 1 0\r\n"):
        assert _has_unusual_index(text), text
    # Indentation is gone before it looks (_obj_text): test_mesh_obj_whitespace reads
    # indented negative indices.
    import trimesh

    given = []
    real = trimesh.load

    def recorded(source: object, **options: object) -> object:
        given.append(source)
        return real(source, **options)

    monkeypatch.setattr(trimesh, "load", recorded)
    plain = write_obj(tmp_path / "plain.obj", *BLOCK)
    load_mesh(plain)
    relative = tmp_path / "relative.obj"
    relative.write_text(TETRA_OBJ.replace("f 1 3 2", "f -4 -2 -3"))
    load_mesh(relative)
    # The plain file is given to trimesh as it is, the other rewritten.
    assert not isinstance(given[0], io.BytesIO) and isinstance(given[1], io.BytesIO)


# --- flat meshes ------------------------------------------------------------------------

FLAT = "the mesh is flat and encloses no volume"
# 30° about x, then 20° about y: no face, edge or plane of these meshes is square to an axis.
_cx, _sx, _cy, _sy = np.cos(np.pi / 6), np.sin(np.pi / 6), np.cos(np.pi / 9), np.sin(np.pi / 9)
TILT = np.array([[_cy, 0, _sy], [0, 1, 0], [-_sy, 0, _cy]]) @ np.array(
    [[1, 0, 0], [0, _cx, -_sx], [0, _sx, _cx]])


def disk() -> Part:
    angles = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    rim = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    faces = [(0, 1 + k, 1 + (k + 1) % 32) for k in range(32)]
    return np.vstack([[0, 0, 0], rim]), np.array(faces)


def plate(thickness: float) -> Part:
    return box((-0.5, -0.5, -thickness / 2), (0.5, 0.5, thickness / 2))


def thin_torus() -> Part:
    torus = tc.torus(major_radius=1.0, minor_radius=0.005)
    return np.asarray(torus.vertices), np.asarray(torus.faces)


def tilted(part: Part) -> Part:
    return part[0] @ TILT.T + (3.0, -2.0, 1.0), part[1]


@pytest.mark.parametrize("orient", [lambda p: p, tilted], ids=["square to the axes", "tilted"])
@pytest.mark.parametrize("part", [disk(), plate(1e-7)], ids=["disk", "plate 1e-7 thick"])
def test_a_flat_mesh_is_refused_as_flat_however_it_is_turned(tmp_path, part, orient):
    path = write_obj(tmp_path / "flat.obj", *orient(part))
    with pytest.raises(UserError, match=FLAT):
        load_mesh(path)


@pytest.mark.parametrize("orient", [lambda p: p, tilted], ids=["square to the axes", "tilted"])
@pytest.mark.parametrize("part", [plate(0.01), plate(1e-5), thin_torus()],
                         ids=["plate 1% thick", "plate 1e-5 thick", "thin torus"])
def test_a_thin_solid_is_not_taken_for_flat(tmp_path, part, orient):
    path = write_obj(tmp_path / "thin.obj", *orient(part))
    assert len(load_mesh(path).faces) == len(part[1])


# --- parts too thin for the grid ---------------------------------------------------------


def parts(*boxes: tuple) -> Mesh:
    vertices, faces, offset = [], [], 0
    for lo, hi in boxes:
        v, f = box(lo, hi)
        vertices.append(v)
        faces.append(f + offset)
        offset += len(v)
    return Mesh(np.concatenate(vertices), np.concatenate(faces))


def test_thin_parts_are_found_by_their_thinnest_extent_and_specks_are_not():
    cube = ((0, 0, 0), (1, 1, 1))
    plate = ((3, 0, 0), (4, 1, 0.01))  # 0.01 thick
    speck = ((9, 9, 9), (9.001, 9.001, 9.001))  # well under 1% of the area
    assert thin_parts(parts(cube), 0.05)[:2] == ([], 1)
    found = thin_parts(parts(cube, plate, speck), 0.05)
    assert len(found.thin) == 1 and found.thin[0] == pytest.approx(0.01) and found.parts == 2
    # The box around the parts that count: the speck is not in it.
    np.testing.assert_allclose([found.lo, found.hi], [(0, 0, 0), (4, 1, 1)])
    assert thin_parts(parts(cube, plate), 0.005)[:2] == ([], 2)  # wider than the plate is thin


def test_a_fit_warns_of_thin_parts_before_it_samples():
    from core.pipeline import _thin_part_warning

    plate = parts(((-1, -1, -0.01), (1, 1, 0.01)))
    message = _thin_part_warning(plate, 64).warning
    assert message.startswith("a part of the mesh is only 0.02 thick at the thinnest")
    assert "of the 64³ grid" in message
    assert _thin_part_warning(plate, 1024) is None  # 0.02 is 7 cells of that grid
    assert "parts far apart" not in message  # it is one part
    far_apart = parts(((0, 0, 0), (1, 1, 1)), ((1000, 0, 0), (1001, 1, 1)))
    message = _thin_part_warning(far_apart, 256).warning
    assert message.startswith("2 parts of the mesh are only 1 thick")
    # 1 thick, a cell of 4 at 256³ and still of 1 at 1024³, the finest grid there is.
    assert message.endswith("no resolution up to 1024³ gives it a cell: make it thicker, or fit "
                            "the parts one by one")
    closer = parts(((0, 0, 0), (1, 1, 1)), ((100, 0, 0), (101, 1, 1)))
    assert _thin_part_warning(closer, 64).warning.endswith(
        "a larger resolution helps, and parts far apart fit better one by one")
    # A part with no thickness at all (a single quad beside a solid): no grid shows it.
    quad = Mesh(np.array([[3.0, 0, 0], [4, 0, 0], [4, 1, 0], [3, 1, 0]]),
                np.array([[0, 1, 2], [0, 2, 3]]))
    cube = parts(((0, 0, 0), (1, 1, 1)))
    leaf = Mesh(np.concatenate([cube.vertices, quad.vertices]),
                np.concatenate([cube.faces, quad.faces + len(cube.vertices)]))
    assert _thin_part_warning(leaf, 256).warning.endswith(
        "no resolution shows a part without thickness: give it some")
    # A plate 0.02 thick, a speck 50 away (a CAD file's stray triangle): the speck spreads the
    # grid over 50, and no resolution helps.
    stray = parts(((0, 0, 0), (1, 1, 0.02)), ((50, 0, 0), (50.001, 0.001, 0.001)))
    diagnosis = _thin_part_warning(stray, 256)
    message = diagnosis.warning
    # A fit without a surface then says so, not to try a finer grid.
    assert diagnosis.remedy == "delete the small parts far off, or fit the rest alone"
    assert _thin_part_warning(plate, 64).remedy is None  # there a finer grid does help
    # A plate too thin for a cell of the finest grid (1024³): no resolution helps.
    foil = parts(((-1, -1, -0.0005), (1, 1, 0.0005)))
    told = _thin_part_warning(foil, 32)
    assert told.warning.endswith("no resolution up to 1024³ gives it a cell: make it thicker")
    assert told.remedy == "make the thin part thicker"
    assert message.startswith("a part of the mesh is only 0.02 thick")
    assert message.endswith("small parts far off (one near (50, 0, 0)) make the mesh 35.4 times as "
                            "wide as the rest, and every cell as much larger: delete them, or fit "
                            "the rest alone")
