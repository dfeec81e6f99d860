"""Mesh files that are not what their name says, cut short, valid but unusual, or out of the
range of float arithmetic: each read, or refused with one line that gives the real reason."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh
import trimesh.creation as tc

from core.errors import UserError
from core.mesh import COORDINATE_LIMIT, load_mesh
from core.ply import read_any_ply, read_ply, write_ply

from .helpers import run_cli

BALL = tc.icosphere(subdivisions=2)


def exported(kind: str, mesh: trimesh.Trimesh = BALL) -> bytes:
    data = mesh.export(file_type=kind)
    return data.encode() if isinstance(data, str) else data


def refusal(path: Path) -> str:
    with pytest.raises(UserError) as failure:
        load_mesh(path)
    return str(failure.value)


def same_ball(path: Path) -> bool:
    mesh = load_mesh(path)
    return len(mesh.faces) == len(BALL.faces) and np.allclose(
        np.sort(mesh.triangles.reshape(-1, 3), axis=0),
        np.sort(BALL.triangles.reshape(-1, 3), axis=0), atol=1e-6)


# --- the format by the file's first bytes -----------------------------------------------


@pytest.mark.parametrize("name, kind, looks", [
    ("ball.obj", "stl", "an STL file, not an OBJ one; rename it to .stl"),
    ("ball.stl", "ply", "a PLY file, not an STL one; rename it to .ply"),
    ("ball.obj", "glb", "a GLB (binary glTF) file, not an OBJ one; rename it to .glb"),
    ("ball.stl", "off", "an OFF file, not an STL one; rename it to .off"),
    ("ball.ply", "stl_ascii", "an STL file, not a PLY one; rename it to .stl"),
    # OBJ has no signature, but its first statement shows it: before, a binary STL cut short.
    ("ball.stl", "obj", "an OBJ file, not an STL one; rename it to .obj"),
], ids=["binary stl as obj", "ply as stl", "glb as obj", "off as stl", "ascii stl as ply",
        "obj as stl"])
def test_a_file_of_another_format_is_named_for_what_it_is(tmp_path, name, kind, looks):
    path = tmp_path / name
    path.write_bytes(exported(kind))
    assert refusal(path) == f"{path}: cannot read mesh: it looks like {looks}"


@pytest.mark.parametrize("header", [b"solid cad", b"ply exported"], ids=["solid", "ply"])
def test_a_binary_stl_whose_header_says_another_format_is_read_as_binary(tmp_path, header):
    # Some CAD exporters begin a binary header with "solid", as ASCII STL begins; the header
    # is free text, and only the triangle count matching the size tells.
    data = exported("stl")
    path = tmp_path / "cad.stl"
    path.write_bytes(header.ljust(80, b" ") + data[80:])
    assert same_ball(path)


def test_an_obj_whose_first_line_is_a_brace_is_read_and_gltf_json_is_not(tmp_path):
    path = tmp_path / "brace.obj"
    path.write_text("{\n" + "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in BALL.vertices.tolist())
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in BALL.faces.tolist()))
    assert same_ball(path)
    path.write_text('{\n  "asset": {"version": "2.0"}\n}\n')
    assert refusal(path) == (f"{path}: cannot read mesh: it looks like a glTF file, not an OBJ "
                             "one; rename it to .gltf")


def ascii_stl_lines() -> list[str]:
    return exported("stl_ascii").decode().splitlines()


def damaged(lines: list[str], number: int, line: str | None) -> str:
    """The STL text of ``lines`` with line ``number`` (from 1) replaced, or dropped."""
    return "\n".join([*lines[:number - 1], *([] if line is None else [line]), *lines[number:]])


@pytest.mark.parametrize("change, reason", [
    ((4, "vertex 0,525731 0,850651 0,000000"),
     "line 4: 'vertex 0,525731 0,850651 0,000000' is not 3 numbers"),
    ((5, "vertex 1.0 2.0 abc"), "line 5: 'vertex 1.0 2.0 abc' is not 3 numbers"),
    ((5, "vertex 1_0 2.0 3.0"), "line 5: 'vertex 1_0 2.0 3.0' is not 3 numbers"),
    ((5, "vertex 1.0 2.0"), "line 5: 'vertex 1.0 2.0' is not 3 numbers"),
    ((6, None), "facet 1, from line 2, has 2 vertices, not 3"),
    ((6, "vertex 0 0 0\nvertex 1 1 1"), "facet 1, from line 2, has 4 vertices, not 3"),
], ids=["decimal comma", "word", "underscore", "two numbers", "two vertices", "four vertices"])
def test_a_damaged_ascii_stl_is_refused_naming_the_line(tmp_path, change, reason):
    # Before: "the mesh has no faces", or numpy's "cannot reshape array of size 37".
    lines = ascii_stl_lines()
    assert lines[1].lstrip().startswith("facet") and lines[3].lstrip().startswith("vertex")
    path = tmp_path / "part.stl"
    text = damaged(lines, *change)
    # Also in upper case, after a byte-order mark, and without its loops' ends: before, a
    # binary STL cut short (its "header" said 808 million triangles), or numpy's message.
    for variant in (text, text.upper(), "\ufeff" + text,
                    "\n".join(line for line in text.splitlines() if "endloop" not in line)):
        path.write_text(variant, encoding="utf-8")
        # (The quoted line in the case the file has it.)
        assert refusal(path).lower() == (f"{path}: cannot read mesh: the file seems damaged "
                                         f"({reason})").lower()


def test_an_obj_number_with_an_underscore_is_refused_and_a_name_with_one_is_read(tmp_path):
    # Python reads "1_0" as 10, Blender as 1: neither is what the file meant.
    tetrahedron = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
    path = tmp_path / "part.obj"
    path.write_text(tetrahedron.replace("v 1 0 0", "v 1_0 0 0"))
    assert refusal(path) == (f"{path}: cannot read mesh: the file seems damaged (line 2: '1_0' "
                             "is not a number)")
    path.write_text(tetrahedron.replace("f 2 3 4", "f 2 3 1_0"))
    assert refusal(path).endswith("(line 8: '1_0' is not a number)")
    path.write_text("o part1_0\nusemtl steel_2_1\n" + tetrahedron)
    assert len(load_mesh(path).faces) == 4


# --- files cut short ----------------------------------------------------------------------


def big_endian_ply() -> bytes:
    vertices, faces = np.asarray(BALL.vertices, ">f4"), np.asarray(BALL.faces)
    header = ("ply\nformat binary_big_endian 1.0\n"
              f"element vertex {len(vertices)}\nproperty float x\nproperty float y\n"
              f"property float z\nelement face {len(faces)}\n"
              "property list uchar int vertex_indices\nend_header\n").encode()
    records = np.empty(len(faces), dtype=[("n", "u1"), ("v", ">i4", (3,))])
    records["n"], records["v"] = 3, faces
    return header + vertices.tobytes() + records.tobytes()


@pytest.mark.parametrize("name, data, reason", [
    ("ball.stl", exported("stl"), "(its header says 320 triangles, 16,084 bytes; it has 8,042)"),
    ("ball.stl", exported("stl_ascii"), "(an ASCII STL that does not end in 'endsolid')"),
    ("ball.stl", b"solid W\xc3\xbcrfel" + exported("stl_ascii")[5:],
     "(an ASCII STL that does not end in 'endsolid')"),
    ("ball.ply", big_endian_ply(), "(it ends in face "),
    ("ball.ply", exported("ply"), "(it ends in face "),
    ("ball.glb", exported("glb"), "(its header says"),
], ids=["binary stl", "ascii stl", "ascii stl named in utf-8", "big-endian ply",
        "little-endian ply", "glb"])
def test_a_file_cut_short_says_so(tmp_path, name, data, reason):
    path = tmp_path / name
    path.write_bytes(data[: len(data) // 2])
    assert refusal(path).startswith(f"{path}: cannot read mesh: the file seems cut short {reason}")


@pytest.mark.parametrize("form", ["binary", "ascii"])
def test_a_ply_cut_anywhere_is_refused_as_unreadable_never_with_a_crash(form):
    data = ply_with("property list uchar int vertex_indices\nproperty list uchar float texcoord\n",
                    binary_face if form == "binary" else lambda f: f"3 {f[0]} {f[1]} {f[2]} 0\n",
                    BALL.faces.tolist(), ascii_form=form == "ascii")
    for cut in range(0, len(data.rstrip()), 7):
        with pytest.raises(UserError, match="cannot read mesh: "):
            read_any_ply(data[:cut], "cut.ply")


@pytest.mark.parametrize("cut", ["v 0.5 0.", "v 0.5 0.2 1e", "f 1 2"],
                         ids=["mid-vertex", "mid-number", "mid-face"])
def test_an_obj_cut_mid_line_says_so_with_the_line(tmp_path, cut):
    path = tmp_path / "ball.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n" + cut)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's, reading "1e" inside trimesh
        message = refusal(path)
    assert message == (f"{path}: cannot read mesh: the file seems cut short (it ends in "
                       f"the middle of line 4: {cut!r})")


@pytest.mark.parametrize("end", ["\n", "", "\n# the end"], ids=["newline", "none", "comment"])
def test_an_obj_of_points_has_no_faces_however_its_last_line_ends(tmp_path, end):
    # Many exporters write no newline after the last line: that alone is no sign of a cut.
    path = tmp_path / "points.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0" + end)
    assert "the mesh has no faces" in refusal(path)


def test_a_ply_with_more_data_than_its_header_describes_is_damaged(tmp_path):
    path = tmp_path / "ball.ply"
    path.write_bytes(exported("ply") + b"\0" * 7)
    assert refusal(path) == (f"{path}: cannot read mesh: the file seems damaged (7 bytes more "
                             "than its header describes)")


# --- valid PLY files trimesh refuses ----------------------------------------------------


def ply_with(face_properties: str, face_record: object, faces: list[list[int]],
             ascii_form: bool = False) -> bytes:
    """The ball's vertices, with ``faces`` written as ``face_record(face)`` (bytes or text)."""
    vertices = np.asarray(BALL.vertices)
    header = (f"ply\nformat {'ascii' if ascii_form else 'binary_little_endian'} 1.0\n"
              f"element vertex {len(vertices)}\nproperty float x\nproperty float y\n"
              f"property float z\nelement face {len(faces)}\n{face_properties}end_header\n")
    if ascii_form:
        body = "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in vertices.astype(np.float32).tolist())
        return (header + body + "".join(face_record(f) for f in faces)).encode()
    return (header.encode() + vertices.astype("<f4").tobytes()
            + b"".join(face_record(f) for f in faces))


def binary_face(face: list[int], texcoord: int = 0) -> bytes:
    return (np.uint8(len(face)).tobytes() + np.asarray(face, "<i4").tobytes()
            + np.uint8(texcoord).tobytes())


def test_a_ply_with_empty_texture_coordinate_lists_is_read(tmp_path):
    # Valid (Blender reads it); trimesh's texture handling fails on the empty lists.
    properties = "property list uchar int vertex_indices\nproperty list uchar float texcoord\n"
    faces = BALL.faces.tolist()
    for ascii_form, record in ((False, binary_face),
                               (True, lambda f: f"3 {f[0]} {f[1]} {f[2]} 0\n")):
        path = tmp_path / f"texcoord-{ascii_form}.ply"
        path.write_bytes(ply_with(properties, record, faces, ascii_form))
        assert same_ball(path), ascii_form


def test_a_binary_ply_of_quads_and_triangles_is_read(tmp_path):
    # Blender writes polygons as they are; trimesh reads binary lists of one length only.
    corners = np.array([(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)], "<f4")
    faces = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7],
             [1, 7, 3]]
    header = (b"ply\nformat binary_little_endian 1.0\nelement vertex 8\nproperty float x\n"
              b"property float y\nproperty float z\nelement face 7\n"
              b"property list uchar int vertex_indices\nend_header\n")
    path = tmp_path / "cube.ply"
    path.write_bytes(header + corners.tobytes() + b"".join(
        np.uint8(len(f)).tobytes() + np.asarray(f, "<i4").tobytes() for f in faces))
    mesh = load_mesh(path)
    tri = mesh.triangles
    assert len(mesh.faces) == 12
    assert np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6 == 1.0


def test_read_any_ply_reads_what_write_ply_writes_and_skips_other_properties(tmp_path):
    path = tmp_path / "ours.ply"
    write_ply(path, BALL.vertices, BALL.faces)
    vertices, faces = read_any_ply(path.read_bytes(), str(path))
    expected = read_ply(path)
    assert np.array_equal(vertices, expected[0]) and np.array_equal(faces, expected[1])
    coloured = trimesh.Trimesh(BALL.vertices, BALL.faces, process=False,
                               vertex_colors=np.tile([255, 0, 0, 255], (len(BALL.vertices), 1)))
    vertices, faces = read_any_ply(exported("ply", coloured), "coloured.ply")
    assert np.allclose(vertices, BALL.vertices, atol=1e-6) and np.array_equal(faces, BALL.faces)


@pytest.mark.parametrize("far, stored", [(0.0, np.float32), (1e7, np.float64)],
                         ids=["float", "double"])
def test_what_write_ply_writes_is_read_without_walking_its_records(tmp_path, monkeypatch, far,
                                                                     stored):
    # The worker's stage meshes are millions of triangles: their layout is known from the
    # header and the file's size, so no list length is checked record by record (4x slower).
    path = tmp_path / "ours.ply"
    write_ply(path, BALL.vertices + far, BALL.faces)
    monkeypatch.setattr("core.ply._records", None)  # never called
    vertices, faces = read_ply(path)
    assert vertices.dtype == np.float64 and faces.dtype == np.int64
    assert np.array_equal(vertices, (BALL.vertices + far).astype(stored))
    assert np.array_equal(faces, BALL.faces)
    assert vertices.flags.writeable and faces.flags.writeable


# --- what is not a regular file, names that are not UTF-8 ---------------------------------


def test_a_named_pipe_is_refused_as_not_a_regular_file(tmp_path):
    pipe = tmp_path / "mesh.obj"
    os.mkfifo(pipe)
    assert refusal(pipe) == f"{pipe}: is a named pipe (FIFO), not a regular file"


@pytest.mark.parametrize("kind", ["stl", "obj", "ply"])
def test_a_file_name_that_is_not_utf8_is_read(tmp_path, kind):
    path = Path(os.fsdecode(bytes(tmp_path) + f"/bad\xff name.{kind}".encode("latin-1")))
    try:
        path.write_bytes(exported(kind))
    except OSError:
        pytest.skip("this file system takes only UTF-8 names")
    assert same_ball(path)


# --- coordinates beyond float arithmetic ---------------------------------------------------


def scaled_ball(path: Path, scale: float, shift: float = 0.0) -> Path:
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in (BALL.vertices * scale + shift).tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in BALL.faces.tolist()]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("scale, shift, message", [
    (1e110, 0, "coordinates reach 1e+110, beyond the ±1e+60 a fit can compute with; scale the "
               "mesh down"),
    (1e160, 0, "coordinates reach 1e+160, beyond"),
    (1e-110, 0, "the mesh is only 2e-110 across, below the 1e-60 a fit can compute with; scale "
                "it up"),
    (1e50, 1e61, "coordinates reach 1e+61, beyond the ±1e+60 a fit can compute with; the mesh "
                 "is only 2e+50 across: move it toward the origin"),
    (3e60, 1e61, "coordinates reach 1.3e+61, beyond the ±1e+60 a fit can compute with; scale "
                 "the mesh down"),
], ids=["1e110", "1e160", "1e-110", "small but far", "large and far"])
def test_coordinates_beyond_what_floats_handle_are_refused_without_warnings(
        tmp_path, scale, shift, message):
    path = scaled_ball(tmp_path / "far.obj", scale, shift)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert refusal(path).startswith(f"{path}: {message}")


def test_coordinates_beyond_float32_load_and_are_written_as_double(tmp_path):
    path = scaled_ball(tmp_path / "far.obj", 1e40)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mesh = load_mesh(path)
        write_ply(tmp_path / "far.ply", mesh.vertices, mesh.faces)
    assert np.array_equal(read_ply(tmp_path / "far.ply")[0], mesh.vertices)
    assert 1e40 < COORDINATE_LIMIT


def test_an_overflowing_mesh_is_a_user_error_on_the_command_line(tmp_path):
    path = scaled_ball(tmp_path / "far.obj", 1e110)
    result = run_cli("sample", path, "--points", "200", "--out", tmp_path / "s.npz")
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().splitlines() == [
        f"error: {path}: coordinates reach 1e+110, beyond the ±1e+60 a fit can compute with; "
        "scale the mesh down"]


TETRA_PLY_HEADER = ("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\n"
                    "property float y\nproperty float z\n{extra}element face {faces}\n"
                    "property list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n1 0 0\n0 1 0\n0 0 1\n")


@pytest.mark.parametrize("extra, faces, first, message", [
    ("", 4, "nan 0 1 2", "the file seems damaged (cannot convert float NaN to integer)"),
    ("", 4, "inf 0 1 2", "the file seems damaged (cannot convert float infinity"),
    ("", -3, "3 0 1 2", "the file seems damaged (its header counts -3 face records)"),
    # Records without properties take no bytes: only the count says how many there are.
    ("element junk 1000000000000\n", 4, "3 0 1 2",
     "the file seems damaged (its header counts 1,000,000,000,000 junk records)"),
    ("", 4, "3 0 1 nan", "face indices out of range"),
], ids=["nan length", "inf length", "negative count", "huge empty element", "nan index"])
def test_a_damaged_ply_is_one_line_without_warnings(tmp_path, extra, faces, first, message):
    path = tmp_path / "damaged.ply"
    path.write_text(TETRA_PLY_HEADER.format(extra=extra, faces=faces)
                    + f"{first}\n3 0 3 1\n3 0 2 3\n3 1 3 2\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's cast warnings used to print above the line
        assert message in refusal(path)
