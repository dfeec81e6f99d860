"""Many small parts in and around a solid: each judged by the whole mesh's winding number at
its vertices as a tree over the whole mesh gives it, with the small closed parts that add
nothing at any other's vertices measured on their own instead of in that tree."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import trimesh.creation as tc

from core import geometry
from core.mesh import Mesh, facing_out

Part = tuple[np.ndarray, np.ndarray]


def part(shape: trimesh.Trimesh) -> Part:
    return np.asarray(shape.vertices), np.asarray(shape.faces)


def star() -> Part:
    """An icosphere with its vertices pulled in and pushed out: concave corners as well as
    convex ones."""
    s = tc.icosphere(subdivisions=1)
    radii = np.random.default_rng(0).uniform(0.6, 1.3, len(s.vertices))
    return np.asarray(s.vertices) * radii[:, None], np.asarray(s.faces)


# Closed shapes of a few faces to a few hundred: convex, and not (a star, a torus).
SHAPES = {"cube": part(tc.box(extents=[1.4, 1.4, 1.4])), "ball": part(tc.icosphere(1)),
          "star": star(), "torus": part(tc.torus(0.7, 0.3, major_sections=12,
                                                minor_sections=8))}


def inside_out(p: Part) -> Part:
    return p[0], p[1][:, ::-1]


def moved(p: Part, centre: tuple[float, float, float], size: float) -> Part:
    return p[0] * size + centre, p[1]


def combine(parts: list[Part]) -> Mesh:
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    return Mesh(np.concatenate([v for v, _ in parts]),
                np.concatenate([f + k for (_, f), k in zip(parts, offsets, strict=True)]))


def soup(mesh: Mesh) -> Mesh:
    """The same triangles with no shared vertices, as STL files store them."""
    return Mesh(mesh.vertices[mesh.faces].reshape(-1, 3),
                np.arange(mesh.faces.size).reshape(-1, 3))


def facing(mesh: Mesh, parts: list[Part]) -> list[bool]:
    """Whether each part (its faces, in order) encloses a positive volume, measured from
    its own centre (an open one too)."""
    sizes = np.array([len(f) for _, f in parts])
    owner = np.repeat(np.arange(len(parts)), sizes)
    tri = mesh.triangles - np.array([v.mean(axis=0) for v, _ in parts])[owner][:, None]
    signed = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    return [bool(v > 0) for v in np.bincount(owner, signed)]


def cavities() -> list[Part]:
    """A solid ball holding 64 small cavities of every shape, far apart; two small cavities
    crossing each other, each with the other's vertices in its box; and a small open one (a
    box with one side missing)."""
    parts = [part(tc.icosphere(3))]
    names = list(SHAPES)
    grid = np.linspace(-0.42, 0.42, 4)
    for k, centre in enumerate(np.array(np.meshgrid(grid, grid, grid)).reshape(3, -1).T):
        parts.append(inside_out(moved(SHAPES[names[k % 4]], tuple(centre), 0.06)))
    vertices, faces = moved(SHAPES["cube"], (0, -0.6, 0), 0.06)
    return parts + [inside_out(moved(SHAPES["cube"], (0, 0.6, 0), 0.06)),
                    inside_out(moved(SHAPES["cube"], (0.02, 0.65, 0.02), 0.06)),
                    inside_out((vertices, faces[2:]))]


def many_parts() -> tuple[list[Part], list[bool]]:
    """Those cavities, with small parts inside out around them, and what each is: True for
    a solid (facing out once turned), False for a cavity (facing in)."""
    parts = cavities()
    expected = [True] + [False] * (len(parts) - 1)
    names = list(SHAPES)
    for k, name in enumerate(names):
        # In empty space, and across the ball's surface: solids inside out.
        y = 0.3 * k - 0.45
        parts.append(inside_out(moved(SHAPES[name], (2.0, y, 0), 0.06)))
        parts.append(inside_out(moved(SHAPES[name], (0, y, np.sqrt(1 - y * y)), 0.06)))
        expected += [True, True]
    # A small solid inside out within a small cavity (its vertices in the cavity's box): the
    # cavity around it is no crossing one.
    parts += [inside_out(moved(SHAPES["cube"], (0.6, 0, 0), 0.1)),
              inside_out(moved(SHAPES["ball"], (0.6, 0, 0), 0.02))]
    expected += [False, True]
    return parts, expected


@pytest.mark.parametrize("layout", [lambda m: m, soup], ids=["shared vertices", "soup"])
@pytest.mark.parametrize("turn", [lambda p: p, inside_out], ids=["facing out", "inside out"])
def test_small_cavities_stay_and_small_inside_out_solids_turn(layout, turn):
    parts, expected = many_parts()
    parts = [turn(p) for p in parts]
    assert facing(facing_out(layout(combine(parts))), parts) == expected


def tree_sizes(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The number of faces of each tree built from now on."""
    sizes: list[int] = []
    real = geometry.TriangleTree.__init__

    def counted(self: geometry.TriangleTree, vertices: np.ndarray, faces: np.ndarray) -> None:
        sizes.append(len(faces))
        real(self, vertices, faces)

    monkeypatch.setattr(geometry.TriangleTree, "__init__", counted)
    return sizes


def test_small_closed_cavities_apart_from_the_rest_are_left_out_of_the_tree(monkeypatch):
    parts = cavities()
    sizes = tree_sizes(monkeypatch)
    facing_out(combine(parts))
    # In the tree: the ball, the crossing cavities and the open one; the 64 others are each
    # measured at their own vertices. Then each crossing cavity, retried, has the other's
    # winding number summed face by face at its probes: small, it gets no tree.
    crossing, crossing_too, open_box = (len(f) for _, f in parts[-3:])
    assert sizes == [len(parts[0][1]) + crossing + crossing_too + open_box]


def test_crossing_cavities_are_told_by_each_others_winding_numbers_with_or_without_a_tree(
        monkeypatch):
    # Two crossing cavities in a ball, each left out of the other's test: as cubes of 12
    # faces (summed face by face) and as icospheres of 1280 (a tree each).
    for shape, trees in ((SHAPES["cube"], 1), (part(tc.icosphere(3)), 3)):
        parts = [part(tc.icosphere(3)), inside_out(moved(shape, (0, 0.3, 0), 0.2)),
                 inside_out(moved(shape, (0.05, 0.4, 0.05), 0.2))]
        sizes = tree_sizes(monkeypatch)
        assert facing(facing_out(combine(parts)), parts) == [True, False, False]
        assert len(sizes) == trees


def test_the_winding_number_of_groups_is_exact():
    import igl

    parts = [moved(p, (3.0 * k, 0, 0), 1.0) for k, p in enumerate(SHAPES.values())]
    mesh = combine(parts)
    starts = np.cumsum([0] + [len(f) for _, f in parts])
    points = np.random.default_rng(0).uniform(-2, 11, (400, 3))
    group = np.arange(len(points)) % len(parts)
    found = geometry.winding_of_groups(mesh.vertices, mesh.faces, starts, points, group)
    exact = np.empty(len(points))
    for g, (v, f) in enumerate(parts):
        exact[group == g] = igl.winding_number(v, f, points[group == g])
    assert np.abs(exact).max() > 0.9 and np.abs(found - exact).max() < 1e-6


def test_the_winding_number_at_closed_shells_own_corners_is_exact():
    import igl

    parts = [moved(p, (3.0 * k, 0, 0), 1.0) for k, p in enumerate(SHAPES.values())]
    parts += [inside_out(moved(SHAPES["star"], (1e5, 0, 0), 1e-3))]  # small, far out
    vertices, faces = SHAPES["cube"]
    parts += [(vertices - 3, faces[2:])]  # open: no winding number to give at its corners
    mesh = combine(parts)
    found = geometry.winding_at_corners(
        mesh.vertices, mesh.faces, np.cumsum([0] + [len(f) for _, f in parts]),
        np.cumsum([0] + [len(v) for v, _ in parts]))
    exact = np.concatenate([igl.winding_number(v, f, v) for v, f in parts[:-1]])
    closed = found[:len(exact)]
    # Between 0 and 1/2 at a convex corner; at a concave one up to nearly 1.
    assert np.abs(exact).max() > 0.6 and np.abs(closed - exact).max() < 1e-6
    assert np.isnan(found[len(exact):]).all()
