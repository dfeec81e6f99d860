"""OBJ statements read as Blender 5.0.1's own importer reads them, checked against it: a
comment after a statement (`v 1 2 3 # c`) was refused in trimesh's words ("could not convert
string to float: '#'"), and extra vertex values (w, colours) and CRLF endings are read alike.
What Blender reads in more than one way is refused with its line: a vertex statement of no
values, which trimesh skipped, so that the faces after it silently named the wrong vertices,
and a comment touching a face corner (`f 1 2 3#c`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.errors import UserError
from core.mesh import load_mesh

bpy = pytest.importorskip("bpy")

# A tetrahedron, and a spare vertex that the faces take if one before it goes unread.
POSITIONS = ["v 0 0 0", "v 1 0 0", "v 0 1 0", "v 0 0 1", "v 5 5 5"]
FACES = ["f 1 3 2", "f 1 2 4", "f 1 4 3", "f 2 3 4"]
# The same faces counted back from the last vertex.
RELATIVE = ["f -5 -3 -4", "f -5 -4 -2", "f -5 -2 -3", "f -4 -3 -2"]
# A square pyramid, its base a quad: read by the engine's own polygon reader.
PYRAMID = ["v 0 0 0", "v 1 0 0", "v 1 1 0", "v 0 1 0", "v 0.5 0.5 1",
           "f 1 4 3 2", "f 1 2 5", "f 2 3 5", "f 3 4 5", "f 4 1 5"]


def _after(lines: list[str], start: str, tail: str) -> list[str]:
    return [line + tail if line.startswith(start) else line for line in lines]


def _with_references(faces: list[str]) -> list[str]:
    return [" ".join([face.split()[0]] + [f"{ref}/1/1" for ref in face.split()[1:]])
            for face in faces]


# Files that Blender reads, each as lines.
READ = {
    "a comment after each vertex": _after(POSITIONS, "v", " # a comment") + FACES,
    "a comment touching a vertex's last value": _after(POSITIONS, "v", "#1") + FACES,
    "a comment after one vertex": [POSITIONS[0], POSITIONS[1] + " # c", *POSITIONS[2:],
                                   *FACES],
    "comments after texture coordinates and normals":
        POSITIONS + ["vt 0 0 # c", "vt 1 1#c", "vn 0 0 1 # c"] + _with_references(FACES),
    "a comment after each face": POSITIONS + _after(FACES, "f", " # 3 corners"),
    "a bare '#' after each face": POSITIONS + _after(FACES, "f", " #"),
    "a comment after faces counting back": POSITIONS + _after(RELATIVE, "f", " # -1 -2"),
    "a comment after a face's texture and normal references":
        POSITIONS + ["vt 0 0", "vn 0 0 1"] + _after(_with_references(FACES), "f", " # c"),
    "a comment after a polygon": _after(PYRAMID, "f", " # c"),
    "comments and a zero-padded index, for trimesh":  # the engine's reader takes no '0001'
        _after(POSITIONS, "v", " # c") + ["f 0001 3 2"] + FACES[1:],
    "a weight after each vertex": _after(POSITIONS, "v", " 1") + FACES,
    "colours after each vertex": _after(POSITIONS, "v", " 0.5 0.25 1") + FACES,
    "colours after one vertex": [POSITIONS[0], POSITIONS[1] + " 0.5 0.25 1", *POSITIONS[2:],
                                 *FACES],
    "colours and alpha after each vertex": _after(POSITIONS, "v", " 0.5 0.25 1 1") + FACES,
    "colours and a comment after each vertex": _after(POSITIONS, "v", " 0.5 0.25 1 # c")
    + FACES,
}


def _write(path: Path, lines: list[str], newline: str) -> Path:
    path.write_bytes(newline.join([*lines, ""]).encode())
    return path


def _blender_polygons(path: Path) -> list[np.ndarray]:
    """The corner positions of each face Blender's importer makes of ``path``, in the file's
    axes; the objects it made are removed again."""
    before = set(bpy.data.objects)
    bpy.ops.wm.obj_import(filepath=str(path), forward_axis="Y", up_axis="Z")
    made = [thing for thing in bpy.data.objects if thing not in before]
    try:
        polygons = []
        for thing in made:
            points = np.array([vertex.co[:] for vertex in thing.data.vertices])
            polygons += [points[list(face.vertices)] for face in thing.data.polygons]
        return polygons
    finally:
        for thing in made:
            mesh = thing.data
            bpy.data.objects.remove(thing)
            bpy.data.meshes.remove(mesh)


def _surface(triangles: list[np.ndarray] | np.ndarray) -> list[tuple[tuple[float, ...], ...]]:
    """Triangles by their corners, whichever way each is wound and in whatever order."""
    return sorted(tuple(sorted(map(tuple, np.asarray(t, dtype=np.float64).tolist())))
                  for t in triangles)


@pytest.mark.parametrize("newline", ["\n", "\r\n"], ids=["LF", "CRLF"])
@pytest.mark.parametrize("lines", READ.values(), ids=READ.keys())
def test_a_file_blender_reads_gives_blender_s_surface(tmp_path: Path, lines: list[str],
                                                       newline: str) -> None:
    path = _write(tmp_path / "shape.obj", lines, newline)
    fans = [polygon[[0, k, k + 1]] for polygon in _blender_polygons(path)
            for k in range(1, len(polygon) - 1)]  # every polygon here is convex
    assert len(fans) in (4, 6)  # Blender read every face
    assert _surface(load_mesh(path).triangles) == _surface(fans)


# Where a vertex statement of no values stands: its line, and the file.
BARE = {
    "among the vertices": (3, [*POSITIONS[:2], "v", *POSITIONS[2:], *FACES]),
    "first": (1, ["v", *POSITIONS, *FACES]),
    "indented, after a tab": (3, [*POSITIONS[:2], " \tv\t", *POSITIONS[2:], *FACES]),
    "with only a comment": (3, [*POSITIONS[:2], "v # nothing", *POSITIONS[2:], *FACES]),
    "last, without a newline": (10, [*POSITIONS, *FACES, "v"]),
}


@pytest.mark.parametrize("newline", ["\n", "\r\n"], ids=["LF", "CRLF"])
@pytest.mark.parametrize("line, lines", BARE.values(), ids=BARE.keys())
def test_a_vertex_of_no_values_is_refused_with_its_line(tmp_path: Path, line: int,
                                                        lines: list[str], newline: str) -> None:
    path = tmp_path / "bare.obj"
    path.write_bytes(newline.join(lines).encode() + (b"" if lines[-1] == "v" else b"\n"))
    shown = lines[line - 1].strip()
    with pytest.raises(UserError) as failure:
        load_mesh(path)
    assert str(failure.value) == (f"{path}: cannot read mesh: the file seems damaged (line "
                                  f"{line} is a vertex of 0 values, not 3: {shown!r})")


def test_blender_reads_a_vertex_of_no_values_two_ways(tmp_path: Path) -> None:
    """Why it is refused: Blender skips it (as trimesh did) where a newline ends it, and reads
    it as the origin where a carriage return does, so the faces name other vertices."""
    lines = [*POSITIONS[:2], "v", *POSITIONS[2:], *FACES]
    skipped = _blender_polygons(_write(tmp_path / "lf.obj", lines, "\n"))
    origin = _blender_polygons(_write(tmp_path / "crlf.obj", lines, "\r\n"))
    without = _blender_polygons(_write(tmp_path / "plain.obj", POSITIONS + FACES, "\n"))
    assert _surface(skipped) == _surface(without)
    assert _surface(origin) != _surface(without)
    assert any((np.abs(face).sum(axis=1) == 0).sum() == 2 for face in origin)


# A comment touching a face corner, and what Blender makes of the face.
TOUCHING = {
    "after an index": ("f 1 3 2#c", []),
    "after an index counting back": ("f -5 -3 -4#c", []),
    "after a polygon's index": ("f 1 2 5 3#c", [3]),
    "after a reference with a slash": ("f 1/1 3/1 2/1#c", [3]),
}


@pytest.mark.parametrize("line, blender", TOUCHING.values(), ids=TOUCHING.keys())
def test_a_comment_touching_a_face_corner_is_refused_with_its_line(
        tmp_path: Path, line: str, blender: list[int]) -> None:
    lines = [*POSITIONS, "vt 0 0", line, *FACES[1:]]
    path = _write(tmp_path / "touching.obj", lines, "\n")
    # Blender drops a plain corner (a face left with 2 is none) but reads on past the '#'
    # after a slash.
    assert [len(face) for face in _blender_polygons(
        _write(tmp_path / "alone.obj", [*POSITIONS, "vt 0 0", line], "\n"))] == blender
    with pytest.raises(UserError) as failure:
        load_mesh(path)
    assert str(failure.value) == (
        f"{path}: cannot read mesh: the file seems damaged (line 7 has a comment touching a "
        f"face corner, which Blender leaves out, or after a slash reads past the '#': "
        f"{line!r}); put a space before the '#'")


def test_a_damaged_vertex_with_a_comment_is_refused_as_the_file_has_it(tmp_path: Path) -> None:
    """The comment goes before trimesh reads what the engine's reader does not; the damage
    is told first, in the file's words."""
    lines = [*POSITIONS[:2], "v 0 1 x # a comment", *POSITIONS[3:], *FACES]
    path = _write(tmp_path / "damaged.obj", lines, "\n")
    with pytest.raises(UserError) as failure:
        load_mesh(path)
    assert str(failure.value) == (f"{path}: cannot read mesh: the file seems damaged (line 3 "
                                  "has a vertex value 'x', not a number)")
