"""Files whose counts disagree with what they hold: a binary STL with more triangles than its
header says, an OBJ vertex of too few values or face corner that is not an index, OFF and PLY
files with fewer faces than their headers say. Each refusal says what is wrong, in one line."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from core.errors import UserError
from core.mesh import load_mesh

from .helpers import box, run_cli, write_obj
from .test_cli import one_line_error

CUBE = box((0, 0, 0), (1, 1, 1))


def binary_stl(path: Path, count: int) -> Path:
    """The unit cube's 12 triangles under a header that says ``count``."""
    triangles = CUBE[0][CUBE[1]]
    path.write_bytes(b"exported".ljust(80, b" ") + struct.pack("<I", count) + b"".join(
        struct.pack("<12fH", 0, 0, 0, *t.ravel(), 0) for t in triangles))
    return path


def refusal(path: Path) -> str:
    with pytest.raises(UserError) as caught:
        load_mesh(path)
    return str(caught.value)


@pytest.mark.parametrize("count", [10, 0], ids=["fewer", "none (a writer that never counted)"])
def test_a_binary_stl_with_more_triangles_than_its_header_says_is_refused_saying_so(
        tmp_path, count):
    # trimesh read it as ASCII and found no faces: "the mesh has no faces".
    path = binary_stl(tmp_path / "cube.stl", count)
    assert refusal(path) == (
        f"{path}: cannot read mesh: its header's triangle count disagrees with its size (it "
        f"says {count} triangles, {84 + 50 * count} bytes; the file has 684)")


def test_a_binary_stl_whose_header_count_matches_is_read(tmp_path):
    # The same writer with the right count: only the disagreement is refused.
    assert len(load_mesh(binary_stl(tmp_path / "cube.stl", 12)).faces) == 12


TETRA = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n"
TETRA_FACES = "f 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"


@pytest.mark.parametrize("text, line, reason", [
    ("v 0 0 0\nv 1 0 0\nv 1 2\nv 0 1 0\nv 0 0 1\nf 1 2 4\nf 1 2 5\nf 1 4 5\nf 2 4 5\n", 3,
     "is a vertex of 2 values, not 3: 'v 1 2'"),
    (TETRA + TETRA_FACES + "v 1 2\n", 9, "is a vertex of 2 values, not 3: 'v 1 2'"),
    # Quads: the engine's own reader leaves the file to trimesh, which fails the same way.
    ("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 1 2\nv 0 0 1\nf 1 2 3 4\nf 1 2 6\nf 2 3 6\n"
     "f 3 4 6\nf 4 1 6\n", 5, "is a vertex of 2 values, not 3: 'v 1 2'"),
    (TETRA + "v 1\n" + TETRA_FACES, 5, "is a vertex of 1 value, not 3: 'v 1'"),
    # trimesh skips it, so that the faces name one vertex past the last.
    ("v 0 0 0\nv 1 0 0\nv\nv 0 1 0\nv 0 0 1\nf 1 2 4\nf 1 2 5\nf 1 4 5\nf 2 4 5\n", 3,
     "is a vertex of 0 values, not 3: 'v'"),
    (TETRA + "v 1 2 # a comment\n" + TETRA_FACES, 5,
     "is a vertex of 2 values, not 3: 'v 1 2 # a comment'"),
    (TETRA + "v 1 2 x\n" + TETRA_FACES, 5, "has a vertex value 'x', not a number"),
    # Line numbers as in the file: a statement continued on the next line, an indented one.
    ("v 0 0 \\\n0\n\tv 1 0 0\nv 0 1 0\nv 0 0 1\n  v 3 4\n" + TETRA_FACES, 6,
     "is a vertex of 2 values, not 3: 'v 3 4'"),
], ids=["2 values", "last line", "quads", "1 value", "no values", "a comment",
        "not a number", "continued and indented lines"])
def test_an_obj_vertex_of_too_few_values_is_refused_with_its_line(tmp_path, text, line, reason):
    # trimesh read the vertices as 2-D points: "the mesh has no vertices"; or an index out of
    # bounds, or numpy's words for a value it could not convert.
    path = tmp_path / "bad.obj"
    path.write_text(text)
    assert refusal(path) == (f"{path}: cannot read mesh: the file seems damaged (line {line} "
                             f"{reason})")


QUAD_PYRAMID = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0.5 0.5 1\n"


@pytest.mark.parametrize("text, line, corner", [
    # Triangles go to trimesh, which (under numpy 1) kept the faces before the bad corner and
    # dropped the rest without a word, and (numpy 2) failed in numpy's words.
    (TETRA + "f 1 2 3\nf 1 2 4\nf 1 3 4K\nf 2 3 4\n", 7, "4K"),
    (TETRA + "f 1 2 3\nf 1/1 x/2 4/3\nf 1 3 4\nf 2 3 4\n", 6, "x/2"),
    # Polygons and a trailing comment: the engine's own reader, which leaves them to trimesh.
    (QUAD_PYRAMID + "f 1 2 3 4\nf 1 2 5\nf 2 3 5\nf 3 4 5\nf 4 1 5.0\n", 10, "5.0"),
    (TETRA + "f 1 2 3 # a comment\nf 1 2 4\nf 1 3 4\nf 2 3 ?\n", 8, "?"),
], ids=["letter after an index", "not an index", "polygons", "a comment"])
def test_an_obj_face_corner_that_is_not_an_index_is_refused_with_its_line(
        tmp_path, text, line, corner):
    path = tmp_path / "bad.obj"
    path.write_text(text)
    assert refusal(path) == (f"{path}: cannot read mesh: the file seems damaged (line {line} "
                             f"has a face corner {corner!r}, not a vertex index)")


def test_obj_face_corners_with_texture_and_normal_indices_still_read(tmp_path):
    path = tmp_path / "good.obj"
    path.write_text(TETRA + "vt 0 0\nvn 0 0 1\nf 1/1/1 2//1 3/1\nf 1 2 4\nf 1/1 3/1 4/1\n"
                    "f 2//1 3//1 4//1\n")
    assert len(load_mesh(path).faces) == 4


@pytest.mark.parametrize("name, make, message", [
    ("cube.stl", lambda p: binary_stl(p, 10), "its header's triangle count disagrees with its "
     "size (it says 10 triangles, 584 bytes; the file has 684)"),
    ("bad.obj", lambda p: p.write_text(TETRA + "v 1 2\n" + TETRA_FACES),
     "the file seems damaged (line 5 is a vertex of 2 values, not 3: 'v 1 2')"),
    ("corner.obj", lambda p: p.write_text(TETRA + "f 1 2 3\nf 1 2 4\nf 1 3 4K\nf 2 3 4\n"),
     "the file seems damaged (line 7 has a face corner '4K', not a vertex index)"),
], ids=["stl", "obj", "obj face"])
def test_the_command_line_refuses_them_in_one_line(tmp_path, name, make, message):
    make(tmp_path / name)
    line = one_line_error(run_cli("sample", tmp_path / name, "--points", "100",
                                  "--out", tmp_path / "s.npz"))
    assert line == f"error: {tmp_path / name}: cannot read mesh: {message}"
    assert not (tmp_path / "s.npz").exists()


# The tetrahedron under headers that say 6 faces: the file ends after face 4 of 6.
OFF_CUT = "OFF\n4 6 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 3\n3 0 2 3\n3 1 2 3\n"
PLY_HEADER = ("ply\nformat {} 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
              "property float z\nelement face 6\nproperty list uchar int vertex_indices\n"
              "end_header\n")
POINTS = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)]
FACES = [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)]


def test_off_and_ascii_ply_cut_between_faces_read_the_faces_they_have_as_obj_does(tmp_path):
    # Text that stops after a whole face reads as far as it goes, in all three formats alike.
    (tmp_path / "cut.off").write_text(OFF_CUT)
    (tmp_path / "cut.ply").write_text(PLY_HEADER.format("ascii") + "".join(
        f"{x} {y} {z}\n" for x, y, z in POINTS) + "".join(f"3 {a} {b} {c}\n" for a, b, c in FACES))
    (tmp_path / "cut.obj").write_text(TETRA + TETRA_FACES)
    read = [load_mesh(tmp_path / name) for name in ("cut.off", "cut.ply", "cut.obj")]
    for mesh in read:
        assert np.array_equal(mesh.vertices, np.array(POINTS, dtype=float))
        assert sorted(map(sorted, mesh.faces.tolist())) == sorted(map(sorted, FACES))


def test_a_binary_ply_cut_between_faces_is_refused_saying_where_it_ends(tmp_path):
    # Binary records cannot be told from what follows them: its reader says where it ends.
    path = tmp_path / "cut.ply"
    path.write_bytes(PLY_HEADER.format("binary_little_endian").encode()
                     + b"".join(struct.pack("<3f", *p) for p in POINTS)
                     + b"".join(struct.pack("<B3i", 3, *f) for f in FACES))
    assert refusal(path) == (f"{path}: cannot read mesh: the file seems cut short (it ends in "
                             "face 5 of 6)")


def test_a_stray_byte_in_a_face_corner_of_many_is_refused_not_read_as_another_index(tmp_path):
    # Seen in the fuzz test: trimesh read "\xf29" (it was 49) as vertex 9, every face kept.
    from .test_faults import torus

    path = write_obj(tmp_path / "torus.obj", *torus(12, 8))
    text = path.read_bytes()
    assert text.count(b"\nf 41 49 50\n") == 1
    path.write_bytes(text.replace(b"\nf 41 49 50\n", b"\nf 41 \xf29 50\n"))
    assert refusal(path) == (f"{path}: cannot read mesh: the file seems damaged (line 137 has "
                             "a face corner '\ufffd9', not a vertex index)")
