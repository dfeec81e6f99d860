"""OBJ statements are read whatever whitespace parts their keyword from the line's start and
from their values, as the format allows: an indented line, or a tab after "v", was skipped,
so the faces named the wrong vertices (or ones past the end). And an OFF file cut short or
damaged is refused saying where, not in numpy's words."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from core.errors import UserError
from core.mesh import _obj_text, load_mesh

# A tetrahedron and a vertex no face uses: with the third vertex skipped, the faces took the
# spare one in its place.
TETRAHEDRON = ["v 0 0 0", "v 1 0 0", "v 0 1 0", "v 0 0 1", "v 5 5 5",
               "f 1 3 2", "f 1 2 4", "f 1 4 3", "f 2 3 4"]
# Without a spare vertex: the faces named one past the end.
TIGHT_TETRAHEDRON = [line for line in TETRAHEDRON if line != "v 5 5 5"]
# A cube of quads, read by the engine's own polygon reader, not by trimesh.
CUBE = [f"v {x} {y} {z}" for x in (0, 1) for y in (0, 1) for z in (0, 1)] + [
    "f 1 2 4 3", "f 5 7 8 6", "f 1 5 6 2", "f 3 4 8 7", "f 1 3 7 5", "f 2 6 8 4"]


def _indent_third(lines: list[str]) -> list[str]:
    return [("  " + line if k == 2 else line) for k, line in enumerate(lines)]


def _indent_faces(lines: list[str]) -> list[str]:
    return [(" \t " + line if line.startswith("f") else line) for line in lines]


def _tab_after_keyword(lines: list[str]) -> list[str]:
    """A tab after the third vertex's keyword, the other lines plain (where every line had
    one, all were skipped alike, and the engine's own reader took over)."""
    return [(line.replace(" ", "\t", 1) if k == 2 else line) for k, line in enumerate(lines)]


def _indent_first(lines: list[str]) -> list[str]:
    return ["   " + lines[0], *lines[1:]]


def _everything(lines: list[str]) -> list[str]:
    """Every line indented by a tab and spaces, a tab and spaces after its keyword and
    between its values, and lines of blanks between them."""
    return [loose for line in lines for loose in ("\t " + line.replace(" ", " \t "), " \t")]


LOOSE: dict[str, Callable[[list[str]], list[str]]] = {
    "an indented vertex": _indent_third,
    "indented faces": _indent_faces,
    "a tab after the keyword": _tab_after_keyword,
    "an indented first line": _indent_first,
    "whitespace everywhere": _everything,
}


def _write(path: Path, lines: list[str], newline: str = "\n") -> Path:
    path.write_bytes(newline.join([*lines, ""]).encode())
    return path


def _assert_same(loose: Path, plain: Path) -> None:
    read, expected = load_mesh(loose), load_mesh(plain)
    np.testing.assert_array_equal(read.vertices, expected.vertices)
    np.testing.assert_array_equal(read.faces, expected.faces)


@pytest.mark.parametrize("newline", ["\n", "\r\n"], ids=["LF", "CRLF"])
@pytest.mark.parametrize("shape", [TETRAHEDRON, TIGHT_TETRAHEDRON, CUBE],
                         ids=["tetrahedron", "tight tetrahedron", "cube of quads"])
@pytest.mark.parametrize("loosen", LOOSE.values(), ids=LOOSE.keys())
def test_whitespace_around_a_keyword_reads_as_the_plain_file(
        tmp_path: Path, loosen: Callable[[list[str]], list[str]], shape: list[str],
        newline: str) -> None:
    plain = _write(tmp_path / "plain.obj", shape, newline)
    _assert_same(_write(tmp_path / "loose.obj", loosen(shape), newline), plain)


@pytest.mark.parametrize("continued", ["f 1 2\\\n4", "f 1 2 \\  \n  4", "f 1 \\\n2\\\n4",
                                       "f 1 2\\\r\n4"],
                         ids=["no blank", "blanks after the backslash", "twice", "CRLF"])
def test_a_statement_continued_on_the_next_line_is_joined_by_a_blank(
        tmp_path: Path, continued: str) -> None:
    # "f 1 2\\" and "4" made the face "f 1 24", read as a face of 2 corners: no face at all.
    lines = [(continued if line == "f 1 2 4" else line) for line in TIGHT_TETRAHEDRON]
    _assert_same(_write(tmp_path / "continued.obj", lines),
                 _write(tmp_path / "plain.obj", TIGHT_TETRAHEDRON))


def test_lines_after_a_continued_statement_keep_their_numbers(tmp_path: Path) -> None:
    path = _write(tmp_path / "zero.obj", ["v 0 0 0", "v 1 \\", "0 0", "v 0 1 0", "f 0 1 2"])
    with pytest.raises(UserError, match=r"zero\.obj: line 5: index 0, but OBJ counts from 1"):
        load_mesh(path)


def test_a_negative_index_continued_on_the_next_line_counts_back_from_its_statement(
        tmp_path: Path) -> None:
    lines = ["v 0 0 0", "v 1 0 0", "v 0 1 0", "f -3 -1 \\", "  -2", "v 0 0 1",
             "f 1 2 4", "f 1 4 3", "f 2 3 4"]
    _assert_same(_write(tmp_path / "negative.obj", lines),
                 _write(tmp_path / "plain.obj", TIGHT_TETRAHEDRON))


def test_indented_negative_indices_count_back_from_where_they_stand(tmp_path: Path) -> None:
    lines = ["v 0 0 0", "v 1 0 0", "v 0 1 0", "  f -3 -1 -2", "v 0 0 1",
             "\tf\t-4 -3 -1", "f 1 4 3", "f 2 3 4"]
    plain = ["v 0 0 0", "v 1 0 0", "v 0 1 0", "f 1 3 2", "v 0 0 1",
             "f 1 2 4", "f 1 4 3", "f 2 3 4"]
    _assert_same(_write(tmp_path / "negative.obj", lines), _write(tmp_path / "plain.obj", plain))


def test_a_plain_file_is_read_as_it_is() -> None:
    # No copy of a large file where nothing needs changing.
    data = "\n".join([*CUBE, ""]).encode()
    assert _obj_text(data, "cube.obj") is data


OFF_HEAD = "OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n"


@pytest.mark.parametrize(("text", "reason"), [
    ("OFF\n4 4 0\n0 0 0\n1 0 0\n", "seems cut short (it ends after vertex 2 of 4)"),
    ("OFF\n4 4 0\n0 0 0\n1 0 0\n0 1\n", "seems cut short (vertex 3 of 4 has 2 values, not 3)"),
    ("OFF\n4 4 0\n0 0 0\n1 0\n0 1 0\n0 0 1\n",
     "seems damaged (vertex 2 of 4 has 2 values, not 3)"),
    ("OFF\n", "seems damaged (it has no vertex and face counts after 'OFF')"),
    (OFF_HEAD + "0 0 1\n3 0 2 1\n3 0 1 3.5\n3 0 3 2\n3 1 2 3\n",
     "seems damaged (face 2 of 4 has '3.5', not a whole number)"),
])
def test_an_off_file_cut_short_or_damaged_says_where(tmp_path: Path, text: str,
                                                      reason: str) -> None:
    path = tmp_path / "cut.off"
    path.write_text(text)
    with pytest.raises(UserError) as refusal:
        load_mesh(path)
    assert str(refusal.value) == f"{path}: cannot read mesh: the file {reason}"


def test_an_empty_off_file_has_no_faces(tmp_path: Path) -> None:
    path = tmp_path / "empty.off"
    path.write_text("# nothing\n")
    with pytest.raises(UserError, match=r"empty\.off: the mesh has no faces \(it is empty"):
        load_mesh(path)
