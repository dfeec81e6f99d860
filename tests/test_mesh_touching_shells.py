"""Parts that touch (at a corner, along an edge, face to face) are each judged on their own
when loading turns inside-out parts outwards: one inside out is turned, a cavity touching the
solid around it stays a cavity, and a copy of a part back to back with it cancels it out."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from core.errors import UserError
from core.geometry import signed_distance, winding_number
from core.mesh import load_mesh
from core.samples import check_encloses_volume, sample_sdf
from core.schedule import SamplingSettings

from .helpers import TINY, box, run_cli, write_obj

Part = tuple[np.ndarray, np.ndarray]


def flipped(part: Part) -> Part:
    return part[0], part[1][:, ::-1]


def other_diagonal(part: Part) -> Part:
    """The same box with each side cut into triangles along its other diagonal."""
    vertices, faces = part
    quads = faces.reshape(-1, 2, 3)
    a, b, c, d = quads[:, 0, 0], quads[:, 0, 1], quads[:, 0, 2], quads[:, 1, 2]
    return vertices, np.stack([np.stack([a, b, d], 1), np.stack([b, c, d], 1)], 1).reshape(-1, 3)


def combine(parts: list[Part]) -> Part:
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    return (np.concatenate([v for v, _ in parts]),
            np.concatenate([f + k for (_, f), k in zip(parts, offsets, strict=True)]))


def welded(part: Part) -> Part:
    """Equal positions made one vertex, as an editor's merge by distance leaves them."""
    vertices, index = np.unique(part[0], axis=0, return_inverse=True)
    return vertices, index.reshape(-1)[part[1]]


def soup(part: Part) -> Part:
    """The same triangles with no shared vertices, as STL files store them."""
    vertices, faces = part
    return vertices[faces].reshape(-1, 3), np.arange(faces.size).reshape(-1, 3)


def solid_at(part: Part, points: list[tuple[float, float, float]], tmp_path: Path
             ) -> list[bool]:
    mesh = load_mesh(write_obj(tmp_path / "parts.obj", *part))
    return list(signed_distance(mesh.vertices, mesh.faces, np.array(points)) < 0)


CUBE = box((0, 0, 0), (1, 1, 1))
# A second box touching the unit cube, and points inside it (one beside where it touches).
TOUCHING = {
    "at a corner": (box((1, 1, 1), (1.5, 1.5, 1.5)), [(1.25, 1.25, 1.25), (1.05, 1.05, 1.05)]),
    "along an edge": (box((1, 1, 0), (1.5, 1.5, 1)), [(1.25, 1.25, 0.5), (1.05, 1.05, 0.5)]),
    "face to face": (box((1, 0, 0), (2, 1, 1)), [(1.5, 0.5, 0.5), (1.03, 0.5, 0.5)]),
}
# In the cube (beside where the other touches), and outside both.
CUBE_POINTS = [(0.5, 0.5, 0.5), (0.97, 0.97, 0.97), (0.97, 0.5, 0.5)]
OUTSIDE = [(1.25, -0.5, 0.5), (-0.5, 0.5, 0.5), (2.5, 2.5, 2.5)]


@pytest.mark.parametrize("layout", [lambda p: p, welded, soup],
                         ids=["separate vertices", "welded", "soup"])
@pytest.mark.parametrize("inverted", ["the touching box", "the cube"])
@pytest.mark.parametrize("touch", list(TOUCHING))
def test_an_inside_out_box_touching_another_is_turned_outwards(tmp_path, touch, inverted,
                                                               layout):
    # Judged with the other as one shell, its volume netted out against the other's: it
    # stayed inside out and vanished, or turned the other inside out with it.
    other, inside = TOUCHING[touch]
    parts = [CUBE, flipped(other)] if inverted == "the touching box" else [flipped(CUBE), other]
    assert solid_at(layout(combine(parts)), CUBE_POINTS + inside + OUTSIDE, tmp_path) == [
        True] * (len(CUBE_POINTS) + len(inside)) + [False] * len(OUTSIDE)


@pytest.mark.parametrize("layout", [lambda p: p, welded], ids=["separate vertices", "welded"])
def test_boxes_face_to_face_with_their_sides_cut_along_other_diagonals(tmp_path, layout):
    # The faces where they touch overlap without being the same triangles.
    other, inside = TOUCHING["face to face"]
    parts = [CUBE, flipped(other_diagonal(other))]
    assert solid_at(layout(combine(parts)), CUBE_POINTS + inside + OUTSIDE, tmp_path) == [
        True] * (len(CUBE_POINTS) + len(inside)) + [False] * len(OUTSIDE)


@pytest.mark.parametrize("layout", [lambda p: p, welded, soup],
                         ids=["separate vertices", "welded", "soup"])
@pytest.mark.parametrize("copy", [flipped, lambda p: flipped(other_diagonal(p))],
                         ids=["face for face", "cut along other diagonals"])
@pytest.mark.parametrize("first", ["the box", "the copy"])
def test_a_box_doubled_by_a_copy_of_itself_inside_out_encloses_nothing(tmp_path, first, copy,
                                                                       layout):
    # Back to back, their winding numbers cancel: a sheet of no thickness, which sampling
    # refuses. Every vertex of the copy lies on the box, where a winding number tells nothing
    # of what is around, so the copy was turned with the mesh, making the sheet a solid.
    parts = [CUBE, copy(CUBE)] if first == "the box" else [copy(CUBE), CUBE]
    mesh = load_mesh(write_obj(tmp_path / "doubled.obj", *layout(combine(parts))))
    inside = np.array([(0.5, 0.5, 0.5), (0.97, 0.5, 0.5), (0.03, 0.97, 0.5)])
    assert np.abs(winding_number(mesh.vertices, mesh.faces, inside)).max() < 1e-6
    samples = sample_sdf(mesh, SamplingSettings(points=2000), seed=0)
    with pytest.raises(UserError, match=r"encloses no volume: none of its 2,000 samples is "
                                        r"inside \(are its faces doubled, back to back\?\)"):
        check_encloses_volume(samples, mesh, "doubled.obj")


@pytest.mark.parametrize("apart", [1000, 100_000])
def test_parts_too_small_for_the_samples_are_told_apart_from_a_mesh_enclosing_nothing(
        tmp_path, apart):
    # Two boxes far apart: each a sliver of the frame, and 2000 samples all miss them.
    mesh = load_mesh(write_obj(tmp_path / "apart.obj", *combine([CUBE, (CUBE[0] + apart,
                                                                         CUBE[1])])))
    samples = sample_sdf(mesh, SamplingSettings(points=2000), seed=0)
    with pytest.raises(UserError, match=r"apart.obj: none of its 2,000 samples is inside: what "
                                        r"the mesh encloses is small or thin beside its size "
                                        r"\(.* of the cube around it: parts far apart\?\); "
                                        r"take more samples"):
        check_encloses_volume(samples, mesh, "apart.obj")
    if apart == 1000:  # 500 000 samples find them
        check_encloses_volume(sample_sdf(mesh, SamplingSettings(), seed=0), mesh, "apart.obj")


@pytest.mark.parametrize("layout", [lambda p: p, welded], ids=["separate vertices", "welded"])
def test_a_box_doubled_back_to_back_beside_a_solid_one_leaves_the_solid_alone(tmp_path, layout):
    # The doubled box cancels out; the other, solid, is neither lost nor turned inside out.
    far = box((2, 0, 0), (3, 1, 1))
    assert solid_at(layout(combine([CUBE, flipped(CUBE), far])),
                    [(2.5, 0.5, 0.5), (2.97, 0.5, 0.5), (0.5, 0.5, 0.5), (1.5, 0.5, 0.5)],
                    tmp_path) == [True, True, False, False]


def test_a_doubled_part_left_out_is_said_by_the_mesh_and_by_a_fit(tmp_path):
    far = box((2, 0, 0), (3, 1, 1))
    path = write_obj(tmp_path / "doubled.obj", *combine([CUBE, flipped(CUBE), far]))
    note = ("24 of the mesh's 36 faces (2 parts) are doubled: each part lies back to back with "
            "a copy of itself facing the other way, and the two enclose nothing, so they are "
            "left out of the fit; delete one copy to fit it")
    mesh = load_mesh(path)
    assert mesh.notes == (note,)
    # Left out as it says: the faces, and with them the vertices that would widen the box
    # the mesh is normalised to, so the samples are the solid box's alone.
    assert len(mesh.faces) == 12 and mesh.vertices.min(0).tolist() == [2, 0, 0]
    result = run_cli("sample", path, "--points", "2000", "--out", tmp_path / "s.npz")
    assert result.returncode == 0 and result.stderr.splitlines()[0] == f"warning: {note}"
    samples = np.load(tmp_path / "s.npz")
    assert samples["center"].tolist() == [2.5, 0.5, 0.5]
    points = samples["points"] / samples["scale"] + samples["center"]
    outside = np.abs(points - [2.5, 0.5, 0.5]) - 0.5
    exact = np.linalg.norm(outside.clip(min=0), axis=1) + outside.max(1).clip(max=0)
    np.testing.assert_allclose(samples["sdf"] / samples["scale"], exact, atol=1e-5)
    events = [json.loads(line) for line in run_cli(
        "fit", path, "--preset", TINY, "--scale-steps", "0.25", "--resolution", "32",
        "--stage-resolution", "16", "--out", tmp_path / "fit", "--events").stdout.splitlines()]
    assert {"event": "warning", "message": note} in events
    assert events[-1]["event"] == "finished"


def test_a_mesh_doubled_as_a_whole_gets_no_note_only_the_refusal(tmp_path):
    assert load_mesh(write_obj(tmp_path / "d.obj", *combine([CUBE, flipped(CUBE)]))).notes == ()


def test_a_box_tripled_with_one_copy_inside_out_is_a_solid(tmp_path):
    # Two of the three cancel, one is left: a solid, as its winding number says.
    assert solid_at(combine([CUBE, flipped(CUBE), CUBE]), [(0.5, 0.5, 0.5), (1.5, 0.5, 0.5)],
                    tmp_path) == [True, False]


def test_a_part_duplicated_in_place_is_read_once(tmp_path):
    # Shift+D cancelled: every face twice, the copy with its own vertices or the same ones.
    far = box((2, 0, 0), (3, 1, 1))
    for own_vertices in (True, False):
        vertices, faces = combine([CUBE, CUBE, far])
        if not own_vertices:  # the copy's faces on the first cube's vertices
            faces = np.concatenate([faces[:12], faces[:12], faces[24:]])
        mesh = load_mesh(write_obj(tmp_path / "twice.obj", vertices, faces))
        assert len(mesh.faces) == 24
        assert mesh.notes == ("12 of the mesh's 36 faces repeat others on the same places (a "
                              "part duplicated in place?); each is read once, or once each "
                              "way where as many copies face each way",)
        inside = signed_distance(mesh.vertices, mesh.faces, np.array([(0.5, 0.5, 0.5)]))
        assert inside[0] == pytest.approx(-0.5)


def test_two_parts_sharing_a_face_one_inside_out_keep_it_each(tmp_path):
    # A box against another that is inside out: the faces between them have the same corners
    # and winding, yet each box needs its own until the second is turned outwards.
    right = box((1, 0, 0), (2, 1, 1))
    mesh = load_mesh(write_obj(tmp_path / "touch.obj", *combine([CUBE, flipped(right)])))
    assert len(mesh.faces) == 24 and mesh.notes == ()
    inside = winding_number(mesh.vertices, mesh.faces, np.array([(0.999, .5, .5),
                                                                 (1.001, .5, .5)]))
    np.testing.assert_allclose(inside, [1, 1], atol=1e-6)


@pytest.mark.parametrize("copies", [4, 6, 10])
def test_a_part_stacked_facing_each_way_in_turn_encloses_nothing(tmp_path, copies):
    # As many copies face each way: their winding numbers cancel, as a pair's do.
    far = box((2, 0, 0), (3, 1, 1))
    stack = [flipped(CUBE) if k % 2 else CUBE for k in range(copies)]
    mesh = load_mesh(write_obj(tmp_path / "stack.obj", *combine([*stack, far])))
    assert len(mesh.faces) == 12 and mesh.vertices.min(0).tolist() == [2, 0, 0]
    assert mesh.notes[0].startswith(f"{12 * (copies - 2)} of the mesh's {12 * copies + 12} "
                                    "faces repeat others")
    assert mesh.notes[1].startswith("24 of the mesh's 36 faces (2 parts) are doubled")


def block(size: int) -> Part:
    """The surface of a cube ``size`` wide cut into unit squares, welded: the sides of its
    unit cells that no other cell shares."""
    cells = [box(c, tuple(np.add(c, 1))) for c in itertools.product(range(size), repeat=3)]
    triangles = np.concatenate([v[f] for v, f in cells])
    _, first, count = np.unique(triangles.sum(axis=1).round(6), axis=0, return_index=True,
                                return_counts=True)
    outer = triangles[np.sort(first[count == 1])]
    return welded((outer.reshape(-1, 3), np.arange(outer.size // 3).reshape(-1, 3)))


@pytest.mark.parametrize("layout", [lambda p: p, soup], ids=["welded", "soup"])
@pytest.mark.parametrize("turn", [lambda p: p, flipped], ids=["facing out", "inside out"])
@pytest.mark.parametrize("corner", [(2, 0, 0), (2, 2, 0), (0, 0, 0)])
def test_a_cavity_filling_a_corner_of_the_solid_around_it_stays_a_cavity(tmp_path, corner,
                                                                       turn, layout):
    # At the corner they share, the solid's winding number and the cavity's cancel: read
    # there, the cavity did not lie in solid and was turned into a solid itself.
    cavity = flipped(box(corner, tuple(np.add(corner, 1))))
    part = layout(turn(combine([block(3), cavity])))
    assert solid_at(part, [tuple(np.add(corner, 0.5)), (1.5, 1.5, 1.5), (4, 4, 4)],
                    tmp_path) == [False, True, False]
