"""The input mesh: load it from a file, check it, and keep only what a signed distance needs."""

from __future__ import annotations

import codecs
import io
import itertools
import logging
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO, NamedTuple

import numpy as np

from .errors import UserError, one_line
from .fileutil import check_input_file

if TYPE_CHECKING:
    from trimesh.resolvers import FilePathResolver

# Each format by its suffix, as a message names it.
_FORMATS = {".obj": "an OBJ", ".ply": "a PLY", ".stl": "an STL", ".off": "an OFF",
            ".glb": "a GLB (binary glTF)", ".gltf": "a glTF"}
READABLE_SUFFIXES = tuple(_FORMATS)
# What is read of a file to tell its format, and whether an ASCII STL is text.
_HEAD_BYTES = 256

# Below this thickness relative to its size (the diagonal of its bounding box) a mesh encloses
# no volume, so "inside" is undefined.
FLAT_RATIO = 1e-6
# The coordinates a fit's float64 arithmetic holds: face areas come from squared cross
# products, the fourth power of the mesh's size, which overflows past about 1e77 and
# underflows below 1e-77; the faces of a fine mesh are far smaller than the mesh, hence the
# margin. Float32 (Blender, the result meshes) ends at 3.4e38, inside it: results beyond that
# are written as double.
COORDINATE_LIMIT = 1e60
MIN_EXTENT = 1e-60
# A shell enclosing less than this times the cube of the mesh's diagonal (a cube about 1/200 of
# the diagonal wide: a cell of the final 256^3 extraction) is too small for a fit to show, so
# which way it faces is not worth a winding-number query: it follows the mesh as a whole.
_NEGLIGIBLE_VOLUME = 1e-7
# A shell with more vertices is probed for what surrounds it at this many of them, so that a
# scan's second wall costs milliseconds, not a query per vertex.
_CONTAINMENT_PROBES = 4096
# A closed shell of at most this many faces whose box, rounded off to the ball around it,
# holds no other shell's probe is measured at its own vertices from its own faces, not in a
# tree over the whole mesh, where walks among thousands of such shells cost more than the
# solid around them. All its vertices are probes: even as a triangle soup it has at most
# three per face, fewer than _CONTAINMENT_PROBES.
_OWN_FACES = 1024
# A facing-in shell beside a retried cavity (_cavities_beside_crossing) of at most this many
# faces is summed face by face at the cavity's probes; a larger one gets a tree.
_SUMMED_FACES = 64
# Cavities are retried in batches of about this many winding-number queries (about 130 bytes
# each, measured: 140 MB a batch; a single shell's may be larger).
_BATCH_QUERIES = 1 << 20
# The directions along which a shell's farthest vertices are among those probes.
_DIRECTIONS = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -1, 0], [1, 0, 1],
                        [1, 0, -1], [0, 1, 1], [0, 1, -1], [1, 1, 1], [1, 1, -1], [1, -1, 1],
                        [-1, 1, 1]], dtype=np.float64)
# Faces around an edge closer than this (radians) lie at one angle: coincident faces of parts
# face to face, whose angles differ only by rounding.
_SAME_ANGLE = 1e-9
# Triangles of two shells on the same places whose centres lie this share of the mesh's
# diagonal from the other's faces, or nearer, are one surface cut two ways: only rounding.
_SAME_PLACE = 1e-9
# Faces per batch where a pass over all of them would otherwise copy every triangle at once.
_CHUNK_FACES = 1 << 20
# OBJ statements whose vertex references may count back from the current position.
_OBJ_REFERENCES = (b"f", b"l", b"p")
# A number with an underscore in a statement of numbers or indices (its word, group 2).
_OBJ_UNDERSCORED = re.compile(rb"(?m)^(v|vt|vn|vp|f|l|p) (?:[^\n]* )?([^ \n]*\d_\d[^ \n]*)")
# Bytes no text holds (tab, line feed and carriage return aside): a binary file's.
_BINARY = re.compile(rb"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")
# What an OBJ file's first statement can be, which tells OBJ text in a file named otherwise.
_OBJ_STATEMENTS = {b"v", b"vt", b"vn", b"vp", b"f", b"l", b"p", b"o", b"g", b"s", b"mtllib",
                   b"usemtl"}
# What those references count, in the order of the parts of a "v/vt/vn" reference.
_OBJ_COUNTED = {b"v": "vertex", b"vt": "texture coordinate", b"vn": "normal"}
# The fewest values of each OBJ statement a mesh is read from.
_OBJ_VALUES = {b"v": 3, b"vt": 1, b"vn": 3, b"f": 3, b"l": 2, b"p": 1}
# The formats that hold polygons, read with their corners; STL and glTF hold triangles.
_POLYGON_FORMATS = (".obj", ".off", ".ply")
_NEWLINE = ord("\n")
# The OFF headers whose vertices begin with x, y and z (colours, normals and texture
# coordinates follow them); 4OFF and nOFF are other dimensions.
_OFF_HEADER = re.compile(rb"(ST)?C?N?OFF")
# A number as an STL writes one (C's %f and %e, nan and inf), not Python's: no '1_0'.
_STL_NUMBER = re.compile(rb"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|[+-]?(nan|inf(inity)?)",
                         re.IGNORECASE)
# A backslash that continues an OBJ statement on the next line (tabs made spaces).
_OBJ_CONTINUED = re.compile(rb"\\ *\r?\n")
# A vertex statement of no values after a line of OBJ text (tabs made spaces).
_OBJ_BARE_VERTEX = re.compile(rb"\nv(?! *[^ \r\n])")
# One corner of an OBJ face ("v", "v/vt", "v//vn", "v/vt/vn"), its indices counting back too.
_OBJ_CORNER = re.compile(rb"-?\d+(/-?\d*){0,2}")


@dataclass(frozen=True)
class Mesh:
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    # What reading it found that changes the fit and that the user should hear: a fit says
    # each as a warning.
    notes: tuple[str, ...] = ()

    @property
    def triangles(self) -> np.ndarray:
        return self.vertices[self.faces]


def load_mesh(path: str | os.PathLike, name: str | None = None) -> Mesh:
    """Read OBJ, PLY, STL, OFF or glTF/GLB (scenes are merged with their transforms).

    ``name`` is what a refusal of the mesh's content (no faces, flat, NaN) calls it: the
    object it came from, say, where the file is a copy made for the fit. What is wrong with
    the file itself is told with its path.
    """
    path = check_input_file(path)
    suffix = path.suffix.lower()
    if suffix not in READABLE_SUFFIXES:
        raise UserError(
            f"{path}: unsupported mesh format {path.suffix!r} (use {', '.join(READABLE_SUFFIXES)})"
        )
    try:
        # Opened here, not by trimesh, which cannot take a name that is not valid UTF-8.
        file = open(path, "rb")
    except OSError as exc:
        raise UserError(f"{path}: cannot read mesh ({exc.strerror or exc})") from None
    with file:
        vertices, faces = _read_mesh(path, suffix, file)
    mesh = check_mesh(vertices, faces, name or str(path))
    # All three repairs need it, and it is a sort.
    mesh, merged = without_repeats(mesh, _merge_equal_vertices(mesh.vertices))
    return facing_out(consistent_winding(mesh, merged), merged)


def without_repeats(mesh: Mesh, merged: np.ndarray) -> tuple[Mesh, np.ndarray]:
    """``mesh`` with the copies of each face on the same places, where they make up a part
    copied whole (``_copied_whole``), cut down to what their winding numbers add up to, and
    a note saying so where there were any: one face where more copies face one way than
    the other, one each way where as many face each way.

    A part duplicated in place (Shift+D, then cancelled) is every face twice, which adds
    nothing to the solid but a winding number of 2 inside; its edges, each shared by four
    faces, made the winding repair's patches single faces and took it a minute on 300k faces.
    A pair facing both ways is kept for facing_out, which leaves out a part back to back with
    a copy of itself as enclosing nothing, and says so; three copies, one reversed, are a
    solid. ``merged``: ``_merge_equal_vertices(mesh.vertices)``; returned with the mesh.
    """
    corners = merged[mesh.faces]
    ordered = np.sort(corners, axis=1)
    # Facing "forward": its corners run lowest, middle, highest, turned round.
    forward = np.zeros(len(corners), dtype=bool)
    for shift in range(3):
        forward |= (corners == np.roll(ordered, shift, axis=1)).all(1)
    if len(mesh.vertices) < 1 << 21:  # one number per face: ten times faster to sort
        ordered = (ordered[:, 0] << 42) | (ordered[:, 1] << 21) | ordered[:, 2]
    _, group = np.unique(ordered, axis=0, return_inverse=True)
    group = group.reshape(-1)
    count = int(group.max()) + 1
    if count == len(mesh.faces):
        return mesh, merged
    repeated = np.bincount(group, minlength=count)[group] > 1
    whole = _copied_whole(corners, repeated)
    if not whole.any():
        return mesh, merged
    # Only copies of whole regions are cut down: two parts that share a face (a box against
    # another, inside out) share its corners and winding too, and each needs it until
    # facing_out has turned them. The others each count alone.
    group = np.where(repeated & ~whole, count + np.arange(len(group)), group)
    count += len(group)
    ahead = np.bincount(group, weights=forward, minlength=count)
    back = np.bincount(group, weights=~forward, minlength=count)
    first = []  # the first face of each group facing forward, then backward (-1: none)
    for way in (forward, ~forward):
        found = np.full(count, -1, dtype=np.int64)
        ids = np.flatnonzero(way)[::-1]  # the last assignment wins: the first face
        found[group[ids]] = ids
        first.append(found)
    keep = np.sort(np.concatenate([first[0][ahead >= back], first[1][back >= ahead]]))
    keep = keep[keep >= 0]
    if len(keep) == len(mesh.faces):  # pairs facing each way only
        return mesh, merged
    vertices, faces = _compacted(mesh.vertices, mesh.faces[keep])
    note = (f"{len(mesh.faces) - len(keep):,} of the mesh's {len(mesh.faces):,} faces repeat "
            "others on the same places (a part duplicated in place?); each is read once, or "
            "once each way where as many copies face each way")
    return (Mesh(vertices=vertices, faces=faces, notes=(*mesh.notes, note)),
            _merge_equal_vertices(vertices))


def _copied_whole(corners: np.ndarray, repeated: np.ndarray) -> np.ndarray:
    """Which of the faces ``repeated`` (a mask) lie in a region of repeated faces that meets
    no other face along an edge: a part copied whole, not the faces two parts share."""
    from .geometry import edges_in_order, linked_parts

    order, starts = edges_in_order(corners)
    face = order // 3
    run = np.repeat(np.arange(len(starts)), np.diff(np.append(starts, len(order))))
    # A run of an edge with both repeated and other faces marks its repeated ones.
    mixed = np.bincount(run, weights=~repeated[face], minlength=len(starts)) > 0
    touched = np.zeros(len(corners), dtype=bool)
    touched[face[mixed[run] & repeated[face]]] = True
    # Repeated faces joined along an edge are one region; one touched face marks it all.
    same_run = (run[1:] == run[:-1]) & repeated[face[1:]] & repeated[face[:-1]]
    region, regions = linked_parts(len(corners), face[:-1][same_run], face[1:][same_run])
    marked = np.bincount(region, weights=touched, minlength=regions) > 0
    return repeated & ~marked[region]


def _read_mesh(path: Path, suffix: str, file: BinaryIO) -> tuple[np.ndarray, np.ndarray]:
    """The vertices and faces in ``file``, which is ``path``; a UserError that says why not
    where the file is not what its name says, cut short, or otherwise unreadable.

    trimesh splits every polygon into a fan from its first corner, which lays triangles
    outside a concave one, so polygons are read with their corners and triangulated here:
    a PLY by the engine's own reader (trimesh only for one it refuses), an OFF by its own
    (trimesh for one it does not take for plain OFF), an OBJ with a face of more than 3
    corners by its own. trimesh reads the rest, and says why a file cannot be read.
    """
    head = file.read(_HEAD_BYTES)
    size = os.fstat(file.fileno()).st_size
    file.seek(0)
    actual = _format_of(head, size)
    if actual not in (None, suffix):
        # Read as what it is, the file would still fail in every tool that goes by its name.
        raise UserError(f"{path}: cannot read mesh: it looks like {_FORMATS[actual]} file, not "
                        f"{_FORMATS[suffix]} one; rename it to {actual}")
    if suffix not in _POLYGON_FORMATS:
        return _read_by_trimesh(path, suffix, file, head, size)
    data = file.read()
    file.seek(0)
    if suffix == ".ply":
        return _read_ply(path, file, data, head, size)
    if suffix == ".off":
        return (_triangulated(_off_polygons(data, str(path)))
                or _read_by_trimesh(path, suffix, file, head, size))
    return _read_obj(path, file, data, head, size)


def _read_ply(path: Path, file: BinaryIO, data: bytes, head: bytes, size: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """The vertices and faces of PLY ``file`` (``path``), whose bytes are ``data``."""
    from .ply import read_any_ply

    try:
        return read_any_ply(data, str(path))
    except UserError as refusal:
        # A file it refuses that trimesh reads (one cut between two faces) is read as far
        # as it goes; where trimesh fails too, the refusal says where the file does.
        try:
            vertices, faces = _read_by_trimesh(path, ".ply", file, head, size)
        except UserError:
            raise refusal from None
        if not faces.size:
            raise refusal from None
        return vertices, faces


def _read_obj(path: Path, file: BinaryIO, data: bytes, head: bytes, size: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """The vertices and faces of OBJ ``file`` (``path``), whose bytes are ``data``."""
    text = _obj_text(data, str(path))
    # The engine's own reader takes what trimesh does not: a comment after a statement, which
    # trimesh reads as one of its values, and polygons (quads, say), for which trimesh is not
    # worth its time, as the first face shows. A file of triangles with polygons further on
    # is found by trimesh making more triangles than the file has faces.
    commented = _has_trailing_comment(text)
    own = commented or _first_face_is_polygon(text)
    read = _triangulated(_obj_polygons(text, str(path))) if own else None
    if read:
        return read
    if own:
        # What it does not read goes to trimesh (without the comments); a damaged statement
        # is refused first, so that the refusal shows its line as the file has it.
        _refuse_obj_damage(path, text)
    if commented:
        text = re.sub(rb"#[^\n]*", b"", text)
    source = None if text is data else io.BytesIO(text)
    vertices, faces = _read_by_trimesh(path, ".obj", file, head, size, source)
    if not own and (len(faces) != _face_statements(text) or not _plain_faces(text)):
        read = _triangulated(_obj_polygons(text, str(path)))
        if not read:
            # trimesh reads a stray byte in a face corner as some index, or (numpy 1) stops
            # at it and keeps the faces before it: a mesh made wrong without a word.
            _refuse_obj_damage(path, text)
    return read or (vertices, faces)


def _plain_faces(text: bytes) -> bool:
    """Whether the face statements of OBJ text without trailing comments (and its negative
    indices made absolute) hold only digits, slashes and blanks after their keyword. One
    vectorised pass, as every OBJ of triangles is asked."""
    chars, starts, ends, _, face = _obj_lines(text)
    body = np.repeat(face, ends - starts + 1)
    body[starts[face]] = False  # the keyword
    corners = chars[body]
    return bool((_blanks(corners) | (corners - ord("0") < 10) | (corners == ord("/"))).all())


def _refuse_obj_damage(path: Path, text: bytes) -> None:
    damage = _obj_damage(text)
    if damage:
        raise UserError(f"{path}: cannot read mesh: {damage}")


def _read_by_trimesh(path: Path, suffix: str, file: BinaryIO, head: bytes, size: int,
                     source: BinaryIO | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The vertices and faces trimesh reads in ``file`` (``path``), or in ``source`` that
    stands for it (an OBJ's text made plain), or a UserError saying why it cannot."""
    import trimesh

    # A damaged file (NaN face indices, a number cut in the middle) makes numpy warn inside
    # trimesh, and trimesh log the traceback of what it works around (normals it cannot
    # read, under numpy 2); the checks of what it read say what is wrong, in one line.
    trimesh_log = logging.getLogger("trimesh")  # its modules' loggers are below it
    level = trimesh_log.level
    trimesh_log.setLevel(logging.CRITICAL + 1)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            loaded = trimesh.load(source or file, file_type=suffix[1:], resolver=_assets(path),
                                  force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for corrupt files
        where = _vertex_past_the_end(path) if isinstance(exc, IndexError) else None
        damage = _damage(suffix, source or file, head, size)
        raise UserError(where or f"{path}: cannot read mesh"
                        + (f": {damage}" if damage else f" ({_read_error(exc)[:200]})")
                        ) from None
    finally:
        trimesh_log.setLevel(level)
    vertices = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(loaded, "faces", np.empty((0, 3))), dtype=np.int64)
    # Readers find no faces in a file cut short, and stop there; trimesh reads an OBJ with a
    # vertex of 2 values as 2-D points.
    if not faces.size or vertices.shape[1:] != (3,):
        damage = _damage(suffix, source or file, head, size)
        if damage:
            raise UserError(f"{path}: cannot read mesh: {damage}")
    return vertices, faces


def _format_of(head: bytes, size: int) -> str | None:
    """The suffix of the format that a file's first bytes and its size show, None where
    they show none (OBJ has no signature; a binary STL is known by its size)."""
    text = head.lstrip()
    # First: a binary STL's header is free text, which may well start with "solid" or "ply";
    # its triangle count matching the size by chance would take a file of gigabytes.
    if len(head) >= 84 and size == 84 + 50 * int.from_bytes(head[80:84], "little"):
        return ".stl"
    if head.startswith(b"ply"):
        return ".ply"
    if head.startswith(b"glTF"):
        return ".glb"
    first = text.split(None, 1)[:1]
    if first and first[0].endswith(b"OFF"):  # COFF, NOFF, ...
        return ".off"
    if text.startswith(b"solid"):
        return ".stl"
    if re.match(rb'\{\s*["}]', text):  # a JSON object: its first key, or nothing
        return ".gltf"
    if _looks_like_obj(head):
        return ".obj"
    return None


def _looks_like_obj(head: bytes) -> bool:
    """Whether a file's first bytes are OBJ text: its first statement (past blank lines and
    comments) is an OBJ one, and nothing in them is binary."""
    if _BINARY.search(head):
        return False
    for line in head.removeprefix(codecs.BOM_UTF8).splitlines():
        words = line.split(None, 1)
        if words and not words[0].startswith(b"#"):
            # A group or smoothing statement may stand alone ("g"); the others take values.
            return words[0] in _OBJ_STATEMENTS and (len(words) == 2 or words[0] in (b"g", b"s"))
    return False


def _damage(suffix: str, file: BinaryIO, head: bytes, size: int) -> str | None:
    """How ``file`` is cut short or damaged (an OBJ's text made plain, as ``_obj_text`` has
    it), where its format shows it; None where it does not (and for an empty file, which is
    just that)."""
    if not size:
        return None
    if suffix == ".stl" and _is_ascii_stl(head):
        file.seek(max(0, size - 1024))
        if b"endsolid" not in file.read().lower():
            return "the file seems cut short (an ASCII STL that does not end in 'endsolid')"
        file.seek(0)
        return _ascii_stl_damage(file.read())
    elif suffix == ".stl":
        if size < 84:
            return f"the file seems cut short ({size} bytes, less than an STL header's 84)"
        count = int.from_bytes(head[80:84], "little")
        if size < 84 + 50 * count:
            return (f"the file seems cut short (its header says {count:,} triangles, "
                    f"{84 + 50 * count:,} bytes; it has {size:,})")
        # Refused as a file cut short is: the size is the only test of a binary STL, so
        # Blender reads it as ASCII and finds nothing, as trimesh does, and which count to
        # believe is a guess (the header's drops faces, the size's trusts a wrong header).
        if size > 84 + 50 * count:
            return (f"its header's triangle count disagrees with its size (it says {count:,} "
                    f"triangles, {84 + 50 * count:,} bytes; the file has {size:,})")
    elif suffix == ".glb" and head.startswith(b"glTF") and len(head) >= 12:
        length = int.from_bytes(head[8:12], "little")
        if size < length:
            return f"the file seems cut short (its header says {length:,} bytes; it has {size:,})"
    elif suffix == ".obj":
        file.seek(0)
        data = file.read()
        last = data.rpartition(b"\n")[2]
        if _cut_obj_line(last):
            line = data.count(b"\n") + 1
            return (f"the file seems cut short (it ends in the middle of line {line:,}: "
                    f"{last.decode('utf-8', 'replace')[:40]!r})")
        return _obj_damage(data)
    elif suffix == ".off":
        file.seek(0)
        return _off_damage(file.read())
    return None


def _ascii_stl_damage(data: bytes) -> str | None:
    """Where an ASCII STL that its readers fail on is damaged: a vertex that is not three
    numbers (a decimal comma, a word), a facet of other than three vertices; None where it
    is neither."""
    facet = corners = start = 0
    for number, line in enumerate([*data.splitlines(), b"facet"], 1):
        words = line.split()
        key = words[0].lower() if words else b""
        if key == b"facet":
            # The facet before is counted where the next begins (or the file ends, the last
            # line added above), whether or not its loop has an 'endloop'.
            if facet and corners != 3:
                return (f"the file seems damaged (facet {facet:,}, from line {start:,}, has "
                        f"{corners} vertices, not 3)")
            facet, corners, start = facet + 1, 0, number
        elif key == b"vertex":
            corners += 1
            if len(words) != 4 or not all(_STL_NUMBER.fullmatch(w) for w in words[1:]):
                shown = line.decode("utf-8", "replace").strip()[:60]
                return f"the file seems damaged (line {number:,}: {shown!r} is not 3 numbers)"
    return None


def _off_damage(data: bytes) -> str | None:
    """Where an OFF file that its readers fail on is cut short or damaged, as far as it has
    a plain OFF header; None where it has not."""
    sections = _off_sections(data)
    if not sections:
        return None
    counts, body = sections
    try:
        vertex_count, face_count = int(counts[0]), int(counts[1])
    except (IndexError, ValueError):
        return "the file seems damaged (it has no vertex and face counts after 'OFF')"
    for number, words in enumerate(body[:vertex_count], 1):
        if len(words) < 3:
            cut = "cut short" if number == len(body) else "damaged"
            return (f"the file seems {cut} (vertex {number:,} of {vertex_count:,} has "
                    f"{len(words)} values, not 3)")
    if len(body) < vertex_count:
        return (f"the file seems cut short (it ends after vertex {len(body):,} of "
                f"{vertex_count:,})")
    for number, words in enumerate(body[vertex_count:][:face_count], 1):
        wrong = [word for word in words if not word.removeprefix(b"-").isdigit()][:1]
        if wrong:
            return (f"the file seems damaged (face {number:,} of {face_count:,} has "
                    f"{wrong[0].decode('utf-8', 'replace')[:20]!r}, not a whole number)")
    return None


def _obj_damage(text: bytes) -> str | None:
    """The first vertex statement of OBJ text with fewer than 3 values or a value that is not
    a number, or face statement with a corner that is not indices, as a reason with its line;
    None where there is none. A line-by-line pass, as it is only asked of a file that failed
    or that the engine's own reader leaves to trimesh."""
    for number, line in enumerate(text.split(b"\n"), 1):
        words = line.partition(b"#")[0].split()
        if words[:1] == [b"f"]:
            corner = next((w for w in words[1:] if not _OBJ_CORNER.fullmatch(w)), None)
            if corner is not None:
                return (f"the file seems damaged (line {number:,} has a face corner "
                        f"{corner.decode('utf-8', 'replace')[:20]!r}, not a vertex index)")
            continue
        if words[:1] != [b"v"]:
            continue
        shown = line.strip().decode("utf-8", "replace")[:40]
        if len(words) < 4:
            values = f"{len(words) - 1} value" + ("" if len(words) == 2 else "s")
            return (f"the file seems damaged (line {number:,} is a vertex of {values}, not 3: "
                    f"{shown!r})")
        for word in words[1:]:
            try:
                float(word)
            except ValueError:
                return (f"the file seems damaged (line {number:,} has a vertex value "
                        f"{word.decode('utf-8', 'replace')[:20]!r}, not a number)")
    return None


def _cut_obj_line(last: bytes) -> bool:
    """Whether an OBJ file's last line (what follows its last newline) is cut short: a
    statement with fewer values than it takes, or ending in one that is not a number.

    Many exporters end the last line without a newline, so that alone says nothing.
    """
    words = last.partition(b"#")[0].split()
    if not words or words[0] not in _OBJ_VALUES:
        return False  # a comment, a name or nothing: whole whatever it says
    if len(words) <= _OBJ_VALUES[words[0]]:
        return True
    if words[0] in _OBJ_REFERENCES:
        return not _OBJ_CORNER.fullmatch(words[-1])
    try:
        float(words[-1])
    except ValueError:
        return True
    return False


def _is_ascii_stl(head: bytes) -> bool:
    """Whether an STL file is text: it starts with "solid", as binary headers may too, and
    its first bytes hold no control characters, as a binary one's count and coordinates do
    (a solid's name may be UTF-8 or Latin-1: bytes past ASCII say nothing)."""
    text = head.removeprefix(codecs.BOM_UTF8).lstrip()
    return text[:5].lower() == b"solid" and not _BINARY.search(head)


def _assets(path: Path) -> FilePathResolver:
    """What finds the files ``path`` refers to (materials, glTF buffers), beside it."""
    import trimesh

    resolver = trimesh.resolvers.FilePathResolver(path)
    # trimesh names the geometry after it, and hashes that name as UTF-8, which a file name
    # need not be.
    resolver.file_name = os.fsencode(path.name).decode("utf-8", "replace")
    return resolver


def _obj_text(data: bytes, name: str) -> bytes:
    """OBJ text ``data`` (of file ``name``) with its indices checked and made absolute, a
    byte-order mark left out, tabs made spaces, continued statements joined and lines not
    indented; ``data`` itself where that changes nothing.

    trimesh counts an OBJ's negative indices back from the end of the file instead of from
    where they stand, so every part written with them would land on the last part's vertices;
    it reads index 0, which OBJ does not have, as the last vertex; and an editor's byte-order
    mark hides the first line's keyword from it, as indentation or a tab after it (which the
    format allows) hides any line's: trimesh, like the engine's own reader, finds statements
    by "v " or "f " after a newline, and would skip the line, the faces then naming the
    wrong vertices. It joins a statement continued on the next line without a space, which
    can merge two indices into one, and not where blanks follow the backslash. A vertex
    statement of no values at all is refused: trimesh skips it, and Blender too unless a
    blank or a carriage return follows the "v", when it reads the origin.
    """
    text = data.removeprefix(codecs.BOM_UTF8)
    # Each search is one pass over the bytes (70 ms for 50 MB), the rewrites only for the
    # files that need them.
    if b"\t" in text:
        text = text.replace(b"\t", b" ")
    if b"\\" in text:
        text = _joined_statements(text)
    if text[:1] == b" " or b"\n " in text:
        text = re.sub(rb"\n +", b"\n", b"\n" + text)[1:]
    if _has_bare_vertex(text):
        raise UserError(f"{name}: cannot read mesh: {_obj_damage(text)}")
    # The plain searches first: the statement's takes a second per 40 MB.
    underscored = (b"_" in text and re.search(rb"\d_\d", text)
                   and _OBJ_UNDERSCORED.search(text))
    if underscored:
        # Python's float() and int() take "1_0" for 10, where Blender reads 1.
        line = text.count(b"\n", 0, underscored.start()) + 1
        word = underscored.group(2).decode("utf-8", "replace")
        raise UserError(f"{name}: cannot read mesh: the file seems damaged (line {line:,}: "
                        f"{word!r} is not a number)")
    if not _has_unusual_index(text):
        return text  # the common file is read exactly as it is
    return _absolute_obj_indices(text, name)


def _joined_statements(text: bytes) -> bytes:
    """OBJ text (tabs made spaces) with each statement that a backslash continues on the
    next line joined to it by a space, as Blender reads it; the lines it takes follow it
    empty, so that the lines after it keep their numbers. Line by line only from the first
    such line to the last, as a file has few."""
    continued = [match.start() for match in _OBJ_CONTINUED.finditer(text)]
    if not continued:
        return text
    start = text.rfind(b"\n", 0, continued[0]) + 1
    end = text.find(b"\n", text.find(b"\n", continued[-1]) + 1)
    end = len(text) if end < 0 else end
    joined: list[bytes] = []
    pending: list[bytes] = []
    for line in text[start:end].split(b"\n"):
        body = line.rstrip(b" \r")
        if body.endswith(b"\\"):
            pending.append(body[:-1])
            continue
        joined += [b" ".join([*pending, line]), *[b""] * len(pending)]
        pending = []
    if pending:  # the file ends in a backslash
        joined.append(b" ".join(pending))
    return b"".join([text[:start], b"\n".join(joined), text[end:]])


def _has_unusual_index(data: bytes) -> bool:
    """Whether OBJ text may hold a negative index or an index 0: a '-', or a reference
    starting with '0', on an f, l or p line.

    Vectorised, as it reads every OBJ (a fifth of trimesh's own time, or less). A match in
    a comment there says yes too: that only costs the rewrite.
    """
    text = np.frombuffer(data, dtype=np.uint8)
    zero = np.flatnonzero(text == ord("0"))
    # A "0" that starts an index and is followed by its end or by another "0": "00" is
    # index 0 too, and the rare "005" only costs the rewrite.
    before = np.frombuffer(b" \t/", dtype=np.uint8)
    after = np.frombuffer(b" \t/\r\n#0", dtype=np.uint8)
    whole = (np.isin(text[np.maximum(zero - 1, 0)], before) & (zero > 0)
             & (np.isin(text[np.minimum(zero + 1, len(text) - 1)], after)
                | (zero == len(text) - 1)))
    marks = np.union1d(np.flatnonzero(text == ord("-")), zero[whole])
    if not len(marks):
        return False
    start = np.concatenate([[0], np.flatnonzero(text[:-1] == ord("\n")) + 1])
    first, second = text[start], text[np.minimum(start + 1, len(text) - 1)]
    keyword = np.frombuffer(b"".join(_OBJ_REFERENCES), dtype=np.uint8)
    statement = np.isin(first, keyword) & (second == ord(" "))
    # The runs of such lines as byte ranges, beginnings and ends alternating: a mark lies
    # in one when an odd number of these bounds come before it.
    toggles = np.flatnonzero(np.diff(statement, prepend=False, append=False))
    bounds = np.append(start, len(text))[toggles]
    return bool((np.searchsorted(bounds, marks, side="right") % 2).any())


def _absolute_obj_indices(data: bytes, name: str) -> bytes:
    """The OBJ text with each negative index replaced by the absolute one it stands for, and
    index 0 refused.

    Index -k names the k-th most recent vertex (texture coordinate, normal) at its line, so
    one pass with a running count of each resolves them all.
    """
    count = dict.fromkeys(_OBJ_COUNTED, 0)
    lines = data.split(b"\n")
    for number, line in enumerate(lines, 1):
        keyword = line.split(None, 1)[:1]
        if keyword and keyword[0] in count:
            count[keyword[0]] += 1
        elif keyword and keyword[0] in _OBJ_REFERENCES and (b"-" in line or b"0" in line):
            statement, comment, _ = line.partition(b"#")
            if comment and keyword[0] == b"f" and not statement[-1:].isspace():
                continue  # a comment touching a corner: refused showing the line as written
            refs = [_absolute_reference(ref, count, f"{name}: line {number}")
                    for ref in statement.split()[1:]]  # a trailing comment is dropped
            lines[number - 1] = b" ".join([keyword[0], *refs])
    return b"\n".join(lines)


def _absolute_reference(ref: bytes, count: dict[bytes, int], where: str) -> bytes:
    """One "v/vt/vn" reference (each part optional) with its negative indices made absolute."""
    parts = ref.split(b"/")
    for slot, (kind, what) in enumerate(list(_OBJ_COUNTED.items())[: len(parts)]):
        text = parts[slot]
        # Only a vertex: some exporters (openMVS) write a normal or texture index 0 for
        # none, and a fit reads positions alone.
        if slot == 0 and text.lstrip(b"-").isdigit() and int(text) == 0:  # 0 or -0
            raise UserError(f"{where}: index {text.decode()}, but OBJ counts from 1 (the "
                            f"first {what} is 1); was it written counting from 0?")
        # Anything else (absolute, empty, "-0", garbage) is left for trimesh to judge.
        if not (text[:1] == b"-" and text[1:].isdigit() and int(text) < 0):
            continue
        index = count[kind] + int(text) + 1
        if index < 1:
            raise UserError(f"{where}: index {int(text)} points before the first {what} "
                            f"({count[kind]} so far)")
        parts[slot] = b"%d" % index
    return b"/".join(parts)


def _has_trailing_comment(text: bytes) -> bool:
    """Whether OBJ text (its lines not indented) has a comment after a statement on its
    line. One step per comment line up to the first such comment: a file's comments are
    mostly a few lines at its head."""
    at = text.find(b"#")
    while at >= 0:
        if at > text.rfind(b"\n", 0, at) + 1:
            return True
        end = text.find(b"\n", at)
        at = text.find(b"#", end) if end >= 0 else -1
    return False


def _has_bare_vertex(text: bytes) -> bool:
    """Whether OBJ text (its lines not indented, tabs made spaces) has a vertex statement of
    no values at all: one search of the bytes, as every OBJ is asked, and of its first line."""
    first = text.find(b"\n") + 1 or len(text)
    return bool(_OBJ_BARE_VERTEX.search(text) or _OBJ_BARE_VERTEX.match(b"\n" + text[:first]))


def _first_face_is_polygon(text: bytes) -> bool:
    """Whether the first face statement of OBJ text has more than 3 corners."""
    start = 0
    while text[start:start + 2] != b"f ":  # another line, or "fo"
        start = text.find(b"\nf", start) + 1
        if not start:
            return False
    end = text.find(b"\n", start)
    return len(text[start:end if end >= 0 else len(text)].partition(b"#")[0].split()) > 4


def _face_statements(text: bytes) -> int:
    """How many face statements OBJ text has, or more (a line starting "f" that is another
    statement counts too): one scan of the bytes, as it is asked of every OBJ of triangles."""
    return text.count(b"\nf") + text.startswith(b"f")


def _triangulated(polygons: tuple[np.ndarray, np.ndarray, np.ndarray] | None
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """The vertices and triangles of what ``_obj_polygons`` or ``_off_polygons`` read."""
    if polygons is None:
        return None
    from .geometry import triangulate

    vertices, corners, lengths = polygons
    return vertices, triangulate(vertices, corners, lengths)


def _obj_polygons(text: bytes, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The vertex positions and the faces of OBJ text (of file ``name``) with absolute
    indices, the faces as polygons: their corners (counting from 0), one face after another,
    and how many each has (a face of fewer than 3, as at the end of a file cut short, carries
    no surface). None where the text has a statement this does not read as trimesh would, or
    one for trimesh to explain: a vertex of fewer than 3 values or with one that is not a
    number, a reference that is not numbers and slashes or names a vertex the file does not
    have. A comment touching a face corner ("f 1 2 3#") is a UserError: Blender leaves that
    corner out, or where it has a slash ("3/1#") reads on past the '#', as if no comment.

    Vectorised over the bytes, without a Python step per line: a file of a million quads
    is read in less time than trimesh takes.
    """
    chars, starts, ends, vertex, face = _obj_lines(text)
    if not face.any():
        return None
    values = chars.copy()
    values[starts[vertex | face]] = ord(" ")  # the keywords: what is left is values
    if b"#" in text:  # a comment runs from its '#' to the end of its line
        hashes = np.flatnonzero(chars == ord("#"))
        line, first_hash = np.unique(np.searchsorted(ends, hashes), return_index=True)
        touching = line[face[line] & ~_blanks(chars[hashes[first_hash] - 1])]
        if len(touching):
            shown = text[starts[touching[0]]:ends[touching[0]]].strip().decode("utf-8", "replace")
            raise UserError(f"{name}: cannot read mesh: the file seems damaged (line "
                            f"{touching[0] + 1:,} has a comment touching a face corner, which "
                            "Blender leaves out, or after a slash reads past the '#': "
                            f"{shown[:40]!r}); put a space before the '#'")
        toggles = np.zeros(len(chars) + 1, dtype=np.int8)
        toggles[hashes[first_hash]] = 1
        toggles[ends[line]] = -1
        values[np.cumsum(toggles[:-1], dtype=np.int8).view(bool)] = ord(" ")
    size = ends - starts + 1
    points = _obj_positions(values[np.repeat(vertex, size)])
    if points is None:
        return None
    references = values[np.repeat(face, size)]
    blank = _blanks(references)
    digit = references - ord("0") < 10  # below '0' the difference wraps round
    if not (blank | digit | (references == ord("/"))).all():
        return None
    begins = np.flatnonzero(~blank[1:] & blank[:-1]) + 1  # the section starts with a blank
    if not len(begins) or not digit[begins].all():
        return None
    # Each reference's vertex index, up to its first slash or blank: as many digits as the
    # vertex count has at most (a longer one names no vertex of the file).
    index = np.zeros(len(begins), dtype=np.int64)
    running = np.ones(len(begins), dtype=bool)
    for place in range(len(str(len(points))) + 1):
        figure = references[np.minimum(begins + place, len(references) - 1)] - ord("0")
        running &= figure < 10
        index = np.where(running, index * 10 + figure, index)
    if running.any() or index.min() < 1 or index.max() > len(points):
        return None
    lengths = np.diff(np.searchsorted(begins, np.flatnonzero(references == _NEWLINE)),
                      prepend=0)
    return points, index - 1, lengths


def _obj_lines(text: bytes) -> tuple[np.ndarray, ...]:
    """OBJ text (its lines not indented) as bytes ending in a newline, where each line starts
    and ends (at its newline), and which lines are vertex and which face statements."""
    chars = np.frombuffer(text + b"\n", dtype=np.uint8)
    ends = np.flatnonzero(chars == _NEWLINE)
    starts = np.concatenate([[0], ends[:-1] + 1])
    first, spaced = chars[starts], _blanks(chars[np.minimum(starts + 1, ends)])
    return chars, starts, ends, (first == ord("v")) & spaced, (first == ord("f")) & spaced


def _obj_positions(values: np.ndarray) -> np.ndarray | None:
    """The positions in the bytes of OBJ vertex statements (keywords blanked, each line
    ending in its newline): each statement's first 3 values; None where one has fewer, or
    a value is not a number."""
    words = values.tobytes().split()
    blank = _blanks(values)
    begins = np.flatnonzero(~blank & np.concatenate([[True], blank[:-1]]))
    counts = np.diff(np.searchsorted(begins, np.flatnonzero(values == _NEWLINE)), prepend=0)
    if (counts < 3).any() or counts.sum() != len(words):
        return None
    try:
        numbers = np.array(words, dtype=np.float64)
    except ValueError:
        return None
    if (counts == 3).all():
        return numbers.reshape(-1, 3)
    return numbers[(np.cumsum(counts) - counts)[:, None] + np.arange(3)]


def _blanks(chars: np.ndarray) -> np.ndarray:
    """Which of the bytes ``chars`` are whitespace, as ``bytes.split()`` has it: space, and
    tab to carriage return."""
    return (chars == ord(" ")) | (chars - ord("\t") < 5)  # below tab the difference wraps


def _off_polygons(data: bytes, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The vertex positions and the faces of OFF file ``name``, as ``_obj_polygons`` gives
    them; None where the file is not plain OFF (its header, counts and lines as the format
    has them, though a file cut between two faces has the faces before the cut), for trimesh
    to read or explain. A face naming a vertex the file does not have is a UserError; a file
    of nothing (or comments) has no faces."""
    sections = _off_sections(data)
    if sections is None:
        return None
    if not sections:
        return np.empty((0, 3)), np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)
    counts, body = sections
    try:
        vertex_count, face_count = int(counts[0]), int(counts[1])
        faces = [(words, int(words[0])) for words in body[vertex_count:][:face_count]]
        if (min(vertex_count, face_count) < 0 or len(body) < vertex_count
                or any(len(words) < 3 for words in body[:vertex_count])
                or any(not 0 <= n < len(words) for words, n in faces)):
            return None
        points = np.array([words[:3] for words in body[:vertex_count]], dtype=np.float64)
        corners = np.array([index for words, n in faces for index in words[1:n + 1]],
                           dtype=np.int64)
    except (IndexError, ValueError, OverflowError):
        return None
    wrong = np.flatnonzero((corners < 0) | (corners >= vertex_count))
    if len(wrong):  # trimesh's own words for it are numpy's
        face = int(np.searchsorted(np.cumsum([n for _, n in faces]), wrong[0], side="right"))
        raise UserError(f"{name}: cannot read mesh: face {face + 1:,} names vertex "
                        f"{corners[wrong[0]]}, but the file has {vertex_count:,} (counting "
                        "from 0)")
    return points.reshape(-1, 3), corners, np.array([n for _, n in faces], dtype=np.int64)


def _off_sections(data: bytes) -> tuple[list[bytes], list[list[bytes]]] | tuple[()] | None:
    """An OFF file's counts and the lines after them, as words (comments left out); an
    empty tuple for a file without words, None for one that does not begin with plain OFF's
    header."""
    lines = [words for line in data.split(b"\n") if (words := line.partition(b"#")[0].split())]
    if not lines:
        return ()
    if not _OFF_HEADER.fullmatch(lines[0][0]):
        return None
    # The counts follow the header on its line or on the next.
    counts = lines[0][1:] or (lines[1] if len(lines) > 1 else [])
    return counts, lines[1:] if len(lines[0]) > 1 else lines[2:]


def _vertex_past_the_end(path: Path) -> str | None:
    """The first OBJ reference to a vertex the file does not have, in the file's terms
    (its line, its 1-based index); None when there is none or the file is not an OBJ.

    trimesh reports it as numpy's 0-based IndexError, without a line. Only read after a
    failure, so it can afford a line-by-line pass.
    """
    if path.suffix.lower() != ".obj":
        return None
    lines = path.read_bytes().removeprefix(codecs.BOM_UTF8).split(b"\n")
    total = sum(1 for line in lines if line.split(None, 1)[:1] == [b"v"])
    for number, line in enumerate(lines, 1):
        words = line.partition(b"#")[0].split()
        if words[:1] and words[0] in _OBJ_REFERENCES:
            for ref in words[1:]:
                index = ref.split(b"/")[0]
                if index.isdigit() and int(index) > total:
                    return (f"{path}: line {number}: vertex {int(index)}, but the file has "
                            f"{total} vertices")
    return None


def _read_error(exc: Exception) -> str:
    """trimesh's reason for a file it cannot read, in the user's terms."""
    # A .gltf that is not JSON is retried as a glTF named "model.gltf" by trimesh, whose
    # "not found" then hides the real reason it was given.
    if isinstance(exc, FileNotFoundError) and isinstance(exc.__context__, ValueError):
        return f"not valid glTF JSON: {one_line(exc.__context__)}"
    if isinstance(exc, FileNotFoundError):
        return f"a file it refers to is missing: {exc}"
    return one_line(exc)


def consistent_winding(mesh: Mesh, merged: np.ndarray | None = None) -> Mesh:
    """Flip the faces whose winding disagrees with their neighbours'.

    The distance's sign comes from the winding number, which a flipped face turns wrong
    all around it. Each connected patch keeps the orientation of most of its area, so a
    mostly right mesh is repaired while a patch that is inside out as a whole (the wall of
    a cavity) keeps its own. Needs libigl, so it runs in the worker, not in Blender.
    ``merged`` is ``_merge_equal_vertices(mesh.vertices)`` when the caller has it already.
    """
    import igl

    if merged is None:
        merged = _merge_equal_vertices(mesh.vertices)
    faces = merged[mesh.faces]
    # Consistent neighbours run a shared edge in opposite directions, so when no directed
    # edge occurs twice there is nothing to repair (the common case, and a cheap test).
    directed = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2) @ [len(mesh.vertices), 1])
    if not (directed[1:] == directed[:-1]).any():
        return mesh
    oriented, patch = igl.bfs_orient(faces)
    # bfs_orient only reverses faces; a face kept as it was is one of its own rotations.
    kept = np.zeros(len(faces), dtype=bool)
    for shift in range(3):
        kept |= (np.roll(faces, shift, axis=1) == oriented).all(axis=1)
    tri = mesh.triangles
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    patch = np.asarray(patch).reshape(-1)
    kept_area = np.bincount(patch, weights=area * kept)
    flipped_area = np.bincount(patch, weights=area * ~kept)
    flip = ~kept ^ (flipped_area > kept_area)[patch]
    faces = mesh.faces.copy()
    faces[flip] = faces[flip][:, ::-1]
    return Mesh(vertices=mesh.vertices, faces=faces, notes=mesh.notes)


def facing_out(mesh: Mesh, merged: np.ndarray | None = None) -> Mesh:
    """Turn outwards each shell (separate surface, ``_shells``: parts that touch are each one)
    that is inside out; keep cavities' walls.

    Exporters and flipped normals produce inside-out shells: their winding number is -1
    inside, so their volume would count as outside and the fit would lose them. A shell
    facing in (negative enclosed volume) is a cavity only where the rest of the mesh is solid
    all around it; one back to back with a copy of itself (``_back_to_back``) cancels with
    it. ``merged`` is ``_merge_equal_vertices(mesh.vertices)`` if known.
    """
    if merged is None:
        merged = _merge_equal_vertices(mesh.vertices)
    face_shell, count = _shells(mesh, merged)
    parts, own, shell, shared = _separated(mesh, merged, face_shell, count)
    tri = parts.triangles
    corner = tri[:, 0]
    normal = np.cross(tri[:, 1] - corner, tri[:, 2] - corner)  # twice the area, outwards
    # An open shell encloses no volume, but measured from its own centre the "volume" still
    # says which way most of it faces: for a scan with holes it is nearly the real volume,
    # for a bowl it is positive with the bulge facing out. The whole-mesh test has always
    # judged open meshes so, and open shells are judged like closed ones.
    weight = np.maximum(np.bincount(shell, minlength=count), 1)[:, None]
    centre = np.stack([np.bincount(shell, axis, count) for axis in parts.vertices.T], 1) / weight
    # Each from its own centre: less cancellation.
    signed = np.einsum("ij,ij->i", corner - centre[face_shell], normal)
    volume = np.bincount(face_shell, signed, count) / 6.0
    # The mesh as a whole is measured from one point: open panels that close a surface
    # together enclose what it does, where each from its own centre encloses nothing.
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    turned = float(np.einsum("ij,ij->", corner - (lo + hi) / 2, normal)) < 0
    del tri, corner, normal, signed
    size = float(np.linalg.norm(hi - lo))
    judged = np.flatnonzero(np.abs(volume) > _NEGLIGIBLE_VOLUME * size**3)
    # A shell touched at every vertex may be a copy of another, back to back with it: the
    # two follow the mesh as a whole, so that they go on cancelling out.
    covered = judged[np.bincount(shell[~shared], minlength=count)[judged] == 0]
    notes = mesh.notes
    doubled = np.zeros(len(mesh.faces), dtype=bool)
    if covered.size > 1:
        cancelled = _back_to_back(mesh, merged, face_shell, covered, volume[covered] > 0, size)
        judged = np.setdiff1d(judged, cancelled)
        doubled = np.isin(face_shell, cancelled)
        notes += _cancelled_note(doubled, len(cancelled))
    # Shells too small to judge follow the mesh as a whole, as all shells did once; with no
    # judged shell facing against it there is no cavity to tell from a solid, nothing to test.
    flip = np.full(count, turned)
    against = (volume[judged] < 0) != turned
    if against.any():
        flip[judged] = _inside_out(parts, own, shell, shared, count, judged, against, turned)
    faces = mesh.faces.copy()
    turn = flip[face_shell]
    faces[turn] = faces[turn][:, ::-1]
    if not doubled.any() or doubled.all():  # all doubled: sampling refuses it, in its words
        return Mesh(vertices=mesh.vertices, faces=faces, notes=notes)
    # Left out, as the note says: neither their place in the box the mesh is normalised to,
    # nor their distance in the samples, nor their faces in the metrics.
    vertices, faces = _compacted(mesh.vertices, faces[~doubled])
    return Mesh(vertices=vertices, faces=faces, notes=notes)


def _cancelled_note(cancelled: np.ndarray, parts: int) -> tuple[str, ...]:
    """What to tell of the faces ``cancelled`` (a mask), the ``parts`` shells that lie back to
    back in pairs; nothing where there are none, or where they are the whole mesh, which
    sampling refuses as enclosing nothing."""
    count = int(cancelled.sum())
    if not count or cancelled.all():
        return ()
    return (f"{count:,} of the mesh's {len(cancelled):,} faces ({parts} parts) are doubled: "
            "each part lies back to back with a copy of itself facing the other way, and the "
            "two enclose nothing, so they are left out of the fit; delete one copy to fit it",)


def _back_to_back(mesh: Mesh, merged: np.ndarray, face_shell: np.ndarray, shells: np.ndarray,
                  outward: np.ndarray, size: float) -> np.ndarray:
    """Those of ``shells`` (each touched by others at every vertex; ``outward``: which of them
    enclose a positive volume) that lie back to back with another of them facing the other
    way: on the same places (``merged``), the same surface, face for face or cut into other
    triangles. ``size``: the mesh's diagonal.

    A surface doubled so has a winding number of 0 everywhere, the sheet of no thickness it
    is, which sampling refuses as enclosing nothing. Judged on its own, the inside-out copy
    lay on the other, at vertices that tell nothing of where it is, and was turned with the
    mesh, making the sheet a solid.
    """
    rank = np.full(int(face_shell.max()) + 1, -1)
    rank[shells] = np.arange(len(shells))
    faces = np.flatnonzero(rank[face_shell] >= 0)
    order, starts = _grouped(rank[face_shell[faces]], len(shells))
    own = [mesh.faces[faces[order[starts[k]:starts[k + 1]]]] for k in range(len(shells))]
    alike: dict[bytes, list[int]] = {}
    for k, corners in enumerate(own):
        alike.setdefault(np.unique(merged[corners]).tobytes(), []).append(k)
    cancel = np.zeros(len(shells), dtype=bool)
    for group in alike.values():
        for a, b in itertools.combinations(group, 2):
            if outward[a] != outward[b] and _same_surface(mesh.vertices, merged, own[a],
                                                          own[b], size):
                cancel[a] = cancel[b] = True
    return shells[cancel]


def _same_surface(vertices: np.ndarray, merged: np.ndarray, first: np.ndarray,
                  second: np.ndarray, size: float) -> bool:
    """Whether the triangles ``first`` and ``second``, on the same places (``merged``), are
    one surface: the same triangles, or each one's centres on the other's faces (within a
    ``_SAME_PLACE`` share of ``size``)."""
    from .geometry import TriangleTree

    keys = []
    for corners in (first, second):
        ends = np.sort(merged[corners], axis=1)
        keys.append(ends[np.lexsort(ends.T[::-1])])
    if keys[0].shape == keys[1].shape and (keys[0] == keys[1]).all():
        return True  # the common case, without a tree over each (seconds on a big scan)
    near = (_SAME_PLACE * size) ** 2
    return all(float(TriangleTree(vertices, on).closest(vertices[corners].mean(axis=1))[0].max())
               <= near for corners, on in ((first, second), (second, first)))


def _inside_out(mesh: Mesh, merged: np.ndarray, shell: np.ndarray, shared: np.ndarray,
                count: int, judged: np.ndarray, against: np.ndarray, turned: bool) -> np.ndarray:
    """Whether each of the ``judged`` shells is to be turned around; ``against``: which of
    them face against the mesh as a whole, which is inside out if ``turned``; ``merged``:
    one index per distinct position, each in one shell (``_separated``); ``shared``: the
    vertices where another shell touches.

    Described for a mesh facing out (turning the whole mesh around turns every answer
    around): a shell facing in is a cavity where the mesh is solid all around it, a solid
    inside out elsewhere; a shell facing out is the cavity of an inside-out solid where that
    solid is all around it, and turns with it. Both are read off the whole mesh's winding
    number at the shell's own vertices (for a big shell, some of them): there the other
    shells add a whole number, +1 for each facing out that it lies in and -1 for each facing
    in (separate panels that close a surface together count as one), and the shell's own
    faces add less than 1, of its own sign. So the sum is positive at every vertex of a shell
    facing in exactly when the rest is solid all around it, and negative at every vertex of
    a shell facing out exactly when an inside-out solid is all around it. A shell that
    crosses another has vertices on both sides: one facing in is then a solid, united with
    the other (a single point beside it would land in whichever one it happened to cross),
    and one facing out stays as it is. Where another shell touches it, a vertex lies on that
    one's surface, which adds a fraction there too: such vertices tell nothing (at a corner
    that a cavity fills, the solid's fraction and the cavity's cancel).
    """
    from .geometry import in_other_boxes

    order, starts = _grouped(shell, count)
    ordered = mesh.vertices[order]
    lo = np.minimum.reduceat(ordered, starts[:-1])
    hi = np.maximum.reduceat(ordered, starts[:-1])
    probes = [starts[k] + _containment_probes(ordered[starts[k]:starts[k + 1]]) for k in judged]
    sizes = np.array([len(p) for p in probes])
    begins = np.cumsum(sizes) - sizes
    probe_vertex = order[np.concatenate(probes)]
    points = mesh.vertices[probe_vertex]
    owner = np.repeat(np.arange(len(judged)), sizes)
    inward = against[owner]
    telling = ~shared[probe_vertex]
    # A winding number only where every probe lies in the box of another shell that could
    # make a solid around it: for a shell facing in, any other, or the box of all unjudged
    # ones together (an unwelded surface's panels are each flat); for a shell facing out,
    # one facing in. Most shells that only cross others need none.
    held = np.empty(len(points), dtype=bool)
    held[inward] = in_other_boxes(lo, hi, points[inward], judged[owner[inward]])
    unjudged = np.ones(count, dtype=bool)
    unjudged[judged] = False
    if unjudged.any():
        held[inward] |= ((lo[unjudged].min(axis=0) <= points[inward])
                         & (points[inward] <= hi[unjudged].max(axis=0))).all(axis=1)
    held[~inward] = in_other_boxes(lo[judged[against]], hi[judged[against]],
                                   points[~inward], np.full(int((~inward).sum()), -1))
    # Whether each shell's probes all agree so far: facing in, all in solid (positive);
    # facing out, all in an inside-out one (negative). Read in rounds, each twice as many
    # probes of each shell still agreeing as the round before: a shell that crosses another
    # mostly shows it within its first few (a big one's farthest vertices come first), so
    # only shells that do lie in a solid cost all their probes, even among thousands.
    # A shell touched at every vertex tells nothing of where it lies: it follows the mesh.
    gated = np.logical_and.reduceat(held, begins) & np.logical_or.reduceat(telling, begins)
    if not gated.any():
        return against != turned
    agrees = gated.copy()
    face_order, face_starts = _grouped(shell[mesh.faces[:, 0]], count)
    # How far each shell reaches from its box's centre.
    far = np.maximum.reduceat(((ordered - np.repeat((lo + hi) / 2, np.diff(starts), axis=0))
                               ** 2).sum(axis=1), starts[:-1])
    whole = _WholeWinding(mesh, merged, shell, face_order, face_starts, lo, hi, np.sqrt(far),
                          probe_vertex, gated[owner])
    read = np.zeros(len(judged), dtype=np.int64)
    sign = -1.0 if turned else 1.0
    step = 1
    while (live := np.flatnonzero(agrees & (read < sizes))).size:
        take = np.minimum(step, sizes[live] - read[live])
        ends = np.cumsum(take)
        index = np.arange(ends[-1]) + np.repeat(begins[live] + read[live] - ends + take, take)
        winding = whole(index) * sign
        agreeing = np.where(inward[index], winding > 0, winding < 0) | ~telling[index]
        agrees &= np.bincount(owner[index], ~agreeing, len(judged)) == 0
        read[live] += take
        step *= 2
    retried = np.flatnonzero(gated & against & ~agrees)
    if retried.size:
        probed = [np.flatnonzero(telling[begins[k]:begins[k] + sizes[k]]) + begins[k]
                  for k in retried]
        agrees[retried] = _cavities_beside_crossing(
            mesh.vertices, mesh.faces[face_order], face_starts, whole, judged, against,
            lo[judged], hi[judged], retried, probed, sign)
    return (agrees != against) != turned


def _cavities_beside_crossing(vertices: np.ndarray, shell_faces: np.ndarray,
                              face_starts: np.ndarray, whole: _WholeWinding, judged: np.ndarray,
                              against: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                              retried: np.ndarray, probed: list[np.ndarray], sign: float
                              ) -> np.ndarray:
    """Whether each facing-in shell ``judged[retried[i]]`` (``shell_faces``, grouped by shell
    by ``face_starts``; the judged shells' boxes ``lo``..``hi``), whose probes (``whole``'s
    points ``probed[i]``) are not all in solid, is still a cavity once the other facing-in
    shells that cross it are left out (``sign`` -1 where the mesh is inside out, and "in"
    means against the mesh).

    Two overlapping cavities each take 1 from the winding number inside the other, so
    there the sum is below 0 though the solid is all around both. A facing-in shell that
    only partly holds this one's probes crosses it and is left out; one that holds all of
    them is a cavity this shell lies in, and stays (a solid inside out within a cavity is
    then told as one). Facing-out shells always count: a facing-in shell crossing one of
    them is still a solid united with it.
    """
    # Each retried shell is paired with every other facing-in shell whose box meets its own.
    others = [np.flatnonzero(((lo <= hi[k]) & (lo[k] <= hi)).all(axis=1) & against
                             & (np.arange(len(lo)) != k)) for k in retried]
    queries = np.array([len(o) * len(p) for o, p in zip(others, probed, strict=True)])
    result = np.zeros(len(retried), dtype=bool)
    batch = np.cumsum(queries) // _BATCH_QUERIES
    for b in np.unique(batch):
        take = np.flatnonzero(batch == b)
        result[take] = _cavities_in_batch(
            vertices, shell_faces, face_starts, whole, judged,
            [others[i] for i in take], [probed[i] for i in take], sign)
    return result


def _cavities_in_batch(vertices: np.ndarray, shell_faces: np.ndarray, face_starts: np.ndarray,
                       whole: _WholeWinding, judged: np.ndarray, others: list[np.ndarray],
                       probed: list[np.ndarray], sign: float) -> np.ndarray:
    """``_cavities_beside_crossing`` for the shells whose probes are ``probed[i]``, and
    ``others[i]`` the judged facing-in shells beside each: all the pairs' winding numbers
    at once (one kernel call, not a tree and a call for each pair: 2000 overlapping cubes
    made 120 000)."""
    from .geometry import TriangleTree, winding_of_groups

    counts = np.array([len(p) for p in probed])
    slot_start = np.cumsum(counts) - counts
    slots = np.concatenate(probed)  # the probes of all shells, one slot each
    slot_owner = np.repeat(np.arange(len(probed)), counts)
    pair_owner = np.repeat(np.arange(len(others)), [len(o) for o in others])
    pair_shell = judged[np.concatenate(others)]
    pair_size = counts[pair_owner]
    pair = np.repeat(np.arange(len(pair_owner)), pair_size)
    slot = (np.arange(len(pair)) - np.repeat(np.cumsum(pair_size) - pair_size, pair_size)
            + slot_start[pair_owner][pair])
    shell = pair_shell[pair]
    points = whole.points[slots[slot]]
    winding = np.empty(len(pair))
    summed = np.diff(face_starts)[shell] <= _SUMMED_FACES
    if summed.any():
        winding[summed] = winding_of_groups(vertices, shell_faces, face_starts, points[summed],
                                            shell[summed])
    # Larger shells through a tree each, built once for all the probes beside them.
    treed = np.flatnonzero(~summed)
    large, label = np.unique(shell[treed], return_inverse=True)
    order, starts = _grouped(label, len(large))
    for k, big in enumerate(large):
        at = treed[order[starts[k]:starts[k + 1]]]
        own = shell_faces[face_starts[big]:face_starts[big + 1]]
        winding[at] = TriangleTree(vertices, own).winding_number(points[at])
    held = np.bincount(pair, np.abs(winding) > 0.5, len(pair_owner))
    crossing = (held > 0) & (held < pair_size)
    taken = crossing[pair]
    level = np.bincount(slot[taken], winding[taken], len(slots))
    crossed = np.bincount(pair_owner[crossing], minlength=len(probed)) > 0
    if not crossed.any():
        return crossed
    asked = np.flatnonzero(crossed[slot_owner])
    solid = (whole(slots[asked], level=level[asked]) - level[asked]) * sign > 0
    return crossed & (np.bincount(slot_owner[asked], ~solid, len(probed)) == 0)


class _WholeWinding:
    """The whole mesh's winding number at probes, as a tree over all of it gives it, with the
    small closed shells that add nothing there left out of the tree.

    A closed shell (each edge run as often one way as the other, equal positions as one)
    adds a whole number off its surface, and 0 outside its box or a ball around it: a ray
    away from them never crosses it. So a closed shell whose box, rounded off to that ball,
    holds no probe of another shell adds its own winding number at its own probes and
    nothing at any other. One of up to _OWN_FACES faces is measured there from its own faces
    (geometry.winding_at_corners) and left out of the tree: 5000 small cavities in the
    bunny had the probes on them walk a tree of seven times the bunny's faces, most of the
    time among the cavities. Open, large and crowded shells stay in the tree.
    """

    def __init__(self, mesh: Mesh, merged: np.ndarray, shell: np.ndarray,
                 face_order: np.ndarray, face_starts: np.ndarray, lo: np.ndarray,
                 hi: np.ndarray, reach: np.ndarray, probe_vertex: np.ndarray,
                 read: np.ndarray) -> None:
        """``merged``: one index per distinct position; ``shell``: each vertex's shell, whose
        faces ``face_order``, ``face_starts`` group (``_grouped``), whose vertices lie in the
        box ``lo``..``hi``, within ``reach`` of its centre; the probes are the vertices
        ``probe_vertex``, of which only those ``read`` are ever asked for."""
        from .geometry import TriangleTree, rounded_boxes_holding_others, winding_at_corners

        self.points = mesh.vertices[probe_vertex]
        points, probe_shell = self.points, shell[probe_vertex]
        face_shell = shell[mesh.faces[:, 0]]
        # The small shells probed whose box, rounded off to their ball (a hair wider than
        # measured: a probe just outside by rounding would lie on the shell, where it does
        # add to the winding number), holds no probe of another.
        apart = np.flatnonzero((np.bincount(probe_shell[read], minlength=len(lo)) > 0)
                               & (np.diff(face_starts) <= _OWN_FACES))
        rank = np.full(len(lo), -1)
        rank[apart] = np.arange(len(apart))
        apart = apart[~rounded_boxes_holding_others(
            lo[apart], hi[apart], reach[apart] * (1 + 1e-9), points[read],
            rank[probe_shell[read]])]
        tried = np.zeros(len(lo), dtype=bool)
        tried[apart] = True
        # Their probes are all their vertices: measured at each distinct place once (an STL
        # file has six vertices at each), grouped by shell.
        own = np.flatnonzero(read & tried[probe_shell])
        places, first, where = np.unique(merged[probe_vertex[own]], return_index=True,
                                         return_inverse=True)
        by_shell = np.argsort(probe_shell[own[first]], kind="stable")
        corner = probe_vertex[own[first[by_shell]]]
        runs = np.bincount(shell[corner], minlength=len(lo))[apart]
        slot = np.empty(int(merged.max()) + 1, dtype=np.int64)
        slot[places[by_shell]] = np.arange(len(corner))
        at_corner = np.empty(len(corner))
        at_corner[by_shell] = winding_at_corners(
            mesh.vertices[corner],
            slot[merged[mesh.faces[face_order[tried[face_shell[face_order]]]]]],
            np.concatenate([[0], np.cumsum(np.diff(face_starts)[apart])]),
            np.concatenate([[0], np.cumsum(runs)]))
        # Those that are closed are left out of the tree (NaN marks the others' corners).
        closed = ~np.isnan(at_corner)
        tried[shell[corner[~closed[by_shell]]]] = False
        in_tree = ~tried[face_shell]
        self._tree = TriangleTree(mesh.vertices, mesh.faces[in_tree]) if in_tree.any() else None
        self._own = np.zeros(len(points))
        self._own[own] = np.where(closed, at_corner, 0.0)[where]

    def __call__(self, probed: np.ndarray, level: float | np.ndarray = 0.0) -> np.ndarray:
        """The winding number at ``points[probed]``, made to tell which side of ``level``
        they are on."""
        own = self._own[probed]
        if self._tree is None:
            return own
        return self._tree.winding_number(self.points[probed], level=level - own) + own


def _containment_probes(points: np.ndarray) -> np.ndarray:
    """Which of a shell's vertices ``points`` (their indices) are the up to about
    ``_CONTAINMENT_PROBES`` that show whether it lies in a solid: all of them when it has
    few; else an even spread, with the farthest vertex in each of 13 directions (axes, face
    and space diagonals), where a part sticking out of the solid would show first."""
    if len(points) <= _CONTAINMENT_PROBES:
        return np.arange(len(points))
    reach = points @ _DIRECTIONS.T
    extremes = np.concatenate([reach.argmin(axis=0), reach.argmax(axis=0)])
    spread = np.linspace(0, len(points) - 1, _CONTAINMENT_PROBES - len(extremes)).astype(int)
    return np.concatenate([extremes, spread])


def _shells(mesh: Mesh, merged: np.ndarray) -> tuple[np.ndarray, int]:
    """The shell of each face, and how many there are: the separate surfaces a user sees,
    each judged on its own (equal positions as one).

    Faces are linked across each edge that two of them share. Parts touching at a corner
    share no edge, so they stay apart; at an edge that more faces share (parts touching
    along it, or face to face) each face is linked to the one beside it around the edge
    that closes its own part (``_around_crowded_edges``). Linked through their vertices
    instead, an inside-out part touching another was judged with it, its volume netted out
    against the other's, and it was never turned outwards.
    """
    from .geometry import edges_in_order, linked_parts

    order, begins = edges_in_order(merged[mesh.faces])
    sizes = np.diff(begins, append=len(order))
    face = order // 3
    pair = begins[sizes == 2]
    first, second = face[pair], face[pair + 1]
    # An odd number of faces at an edge closes no set of parts there: none is linked.
    crowded = (sizes > 2) & (sizes % 2 == 0)
    if crowded.any():
        around = _around_crowded_edges(mesh, merged, order, begins[crowded], sizes[crowded],
                                       linked_parts(len(mesh.faces), first, second)[0])
        first, second = np.concatenate([first, around[0]]), np.concatenate([second, around[1]])
    return linked_parts(len(mesh.faces), first, second)


def _around_crowded_edges(mesh: Mesh, merged: np.ndarray, order: np.ndarray,
                          begins: np.ndarray, sizes: np.ndarray, label: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of faces to link at the edges that an even number of faces above 2 share: edge
    g's entries are ``order[begins[g]:begins[g] + sizes[g]]`` (3 × face + which of its edges);
    ``label``: each face's shell as linked across the other edges.

    Parts touching at an edge have two faces each there, side by side around it and running
    it in opposite directions, as the faces of any closed surface do. So around the edge
    each face is paired either with the one after it or with the one before, whichever pairs
    faces running it in opposite directions; where both do (all parts there facing the same
    way), pairs facing away from the wedge between them keep solids apart. Coincident faces
    (parts face to face) lie at one angle: a face closing the wedge before it comes before
    one opening the wedge after, and of faces facing alike the lower label comes nearest the
    side they face, at every edge alike, so that a face stays with one part at all its edges.
    """
    group = np.repeat(np.arange(len(begins)), sizes)
    starts = np.cumsum(sizes) - sizes
    entry = order[np.repeat(begins - starts, sizes) + np.arange(len(group))]
    face, k = entry // 3, entry % 3
    corners = mesh.faces[face]
    a, b = corners[np.arange(len(face)), k], corners[np.arange(len(face)), (k + 1) % 3]
    c = corners[np.arange(len(face)), (k + 2) % 3]
    # +1 where the face runs the edge from its lower place to its higher one: its normal
    # then points the way the angle around the edge grows.
    run = np.where(merged[a] < merged[b], 1, -1)
    low = np.where((run > 0)[:, None], mesh.vertices[a], mesh.vertices[b])
    axis = np.where((run > 0)[:, None], mesh.vertices[b], mesh.vertices[a]) - low
    axis /= np.linalg.norm(axis, axis=1)[:, None]
    towards = mesh.vertices[c] - low
    towards -= np.einsum("ij,ij->i", towards, axis)[:, None] * axis
    reference = towards[starts][group]
    reference /= np.linalg.norm(reference, axis=1)[:, None]
    angle = np.arctan2(np.einsum("ij,ij->i", towards, np.cross(axis, reference)),
                       np.einsum("ij,ij->i", towards, reference))
    # From -_SAME_ANGLE on: faces at the reference's angle stay together however it rounds.
    angle = np.where(angle < -_SAME_ANGLE, angle + 2 * np.pi, angle)
    swept = np.lexsort((angle, group))
    apart = np.diff(angle[swept], prepend=-np.inf) > _SAME_ANGLE
    together = np.cumsum(apart | np.diff(group[swept], prepend=-1).astype(bool))
    # Faces at one angle: those facing the way the angle grows (closing the wedge before
    # them) first; of those facing alike, the lower label nearest the side they face.
    swept = swept[np.lexsort((-run[swept] * label[face[swept]], -run[swept], together))]
    run, face = run[swept], face[swept]
    after = np.arange(1, len(face) + 1)  # the next face around the edge, the last's the first
    after[np.cumsum(sizes) - 1] = starts
    opposite = run != run[after]
    # Paired from each edge's first face (1st-2nd, 3rd-4th, ...) or from its second.
    even = (np.arange(len(face)) - starts[group]) % 2 == 0
    from_first = np.logical_and.reduceat(opposite | ~even, starts)
    from_second = np.logical_and.reduceat(opposite | even, starts)
    first = from_first & (~from_second | (run[starts] < 0))  # both: the pairs holding solids
    second = from_second & ~first
    pick = np.where(first[group], even, second[group] & ~even)
    return face[pick], face[after[pick]]


def _separated(mesh: Mesh, merged: np.ndarray, face_shell: np.ndarray, count: int
               ) -> tuple[Mesh, np.ndarray, np.ndarray, np.ndarray]:
    """``mesh`` with each vertex and each place (``merged``) in one shell (face f's is
    ``face_shell[f]``, of ``count``): where shells touch, each gets a vertex of its own. With
    its ``merged``, each vertex's shell, and which vertices lie where another shell's do
    (a winding number there, on that shell's surface, tells nothing of what is around)."""
    untouched = np.zeros(len(mesh.vertices), dtype=bool)
    if count == 1:  # most meshes: no passes over their faces to find nothing
        return mesh, merged, np.zeros(len(mesh.vertices), dtype=np.int64), untouched
    places = int(merged.max()) + 1
    place_shell = np.full(places, -1)
    place_shell[merged[mesh.faces]] = face_shell[:, None]
    shell = place_shell[merged]
    if (shell >= 0).all() and (shell[mesh.faces] == face_shell[:, None]).all():
        return mesh, merged, shell, untouched  # no place in two shells, none in no face
    pairs, faces = np.unique(face_shell[:, None] * len(mesh.vertices) + mesh.faces,
                             return_inverse=True)
    vertex, shell = pairs % len(mesh.vertices), pairs // len(mesh.vertices)
    spots, own_merged = np.unique(shell * places + merged[vertex], return_inverse=True)
    touched = (np.bincount(spots % places, minlength=places) > 1)[merged[vertex]]
    return (Mesh(vertices=mesh.vertices[vertex], faces=faces.reshape(-1, 3)), own_merged,
            shell, touched)


def _grouped(labels: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The indices of ``labels`` (each in 0..count-1) sorted by label, and where each label's
    run begins and ends: label k's are ``order[starts[k]:starts[k + 1]]``. One sort, where a
    mask per label would cost labels x items."""
    order = np.argsort(labels, kind="stable")
    return order, np.concatenate([[0], np.cumsum(np.bincount(labels, minlength=count))])


def _merge_equal_vertices(vertices: np.ndarray) -> np.ndarray:
    """One index per distinct position (any rows, integer ones too), so that triangle soups
    (STL) have shared edges.

    A lexicographic sort: several times faster than ``np.unique(axis=0)`` on big meshes.
    """
    order = np.lexsort(vertices.T[::-1])
    ordered = vertices[order]
    starts = np.concatenate([[0], (ordered[1:] != ordered[:-1]).any(axis=1)])
    merged = np.empty(len(vertices), dtype=np.int64)
    merged[order] = np.cumsum(starts)
    return merged


def check_mesh(vertices: np.ndarray, faces: np.ndarray, name: str = "mesh") -> Mesh:
    """Validate a triangle mesh and drop what carries no surface.

    Degenerate faces and unreferenced vertices are dropped (they are common in real scenes
    and harmless); everything that leaves no surface with an inside is a UserError.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    # Checked before the vertices: readers drop the points of a mesh without faces.
    if faces.size == 0:
        raise UserError(
            f"{name}: the mesh has no faces (it is empty, or only points or loose edges); "
            "a signed distance needs a surface"
        )
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise UserError(f"{name}: the mesh has no vertices")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise UserError(f"{name}: faces must be triangles (got shape {faces.shape})")
    faces = faces.astype(np.int64)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise UserError(f"{name}: face indices out of range (0..{len(vertices) - 1})")
    points = vertices[np.unique(faces)]  # loose vertices take no part in any test
    if not np.isfinite(points).all():
        bad = int((~np.isfinite(points).all(axis=1)).sum())
        has = "1 vertex has" if bad == 1 else f"{bad:,} vertices have"
        raise UserError(f"{name}: {has} NaN or infinite coordinates")

    # Before any arithmetic on them, which would overflow with numpy's warnings.
    reach = float(np.abs(points).max())
    if reach > COORDINATE_LIMIT:
        # Each bound halved, so that the difference cannot overflow.
        half = float((points.max(axis=0) / 2 - points.min(axis=0) / 2).max())
        advice = (f"the mesh is only {2 * half:.3g} across: move it toward the origin"
                  if half <= COORDINATE_LIMIT else "scale the mesh down")
        raise UserError(f"{name}: coordinates reach {reach:.3g}, beyond the "
                        f"±{COORDINATE_LIMIT:.0e} a fit can compute with; {advice}")
    span = np.ptp(points, axis=0)
    extent = float(span.max())
    if extent == 0.0:
        raise UserError(f"{name}: all vertices are at one point")
    if extent < MIN_EXTENT:
        raise UserError(f"{name}: the mesh is only {extent:.3g} across, below the "
                        f"{MIN_EXTENT:.0e} a fit can compute with; scale it up")
    size = float(np.linalg.norm(span))
    tri = vertices[faces]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    keep = area2 > (1e-12 * size) ** 2
    if not keep.any():
        raise UserError(f"{name}: every face has zero area")
    if is_flat(points):
        raise UserError(
            f"{name}: the mesh is flat and encloses no volume, so it has no inside; "
            "give it thickness (e.g. a Solidify modifier)"
        )
    vertices, faces = _compacted(vertices, faces[keep])
    return Mesh(vertices=vertices, faces=faces)


def _compacted(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertices ``faces`` use, and the faces renumbered: loose vertices would stretch the
    normalisation box."""
    used, inverse = np.unique(faces, return_inverse=True)
    return vertices[used].copy(), inverse.reshape(-1, 3).astype(np.int64)


def is_flat(points: np.ndarray) -> bool:
    """Whether ``points`` lie within 1e-6 of their size of one plane, however it is turned:
    a surface through them encloses no volume. Not for points that are not all finite,
    which have no plane (check_mesh refuses them for that)."""
    if not np.isfinite(points).all():
        return False
    size = float(np.linalg.norm(np.ptp(points, axis=0)))
    return _thinnest_extent(points) <= FLAT_RATIO * size


class ThinParts(NamedTuple):
    """What :func:`thin_parts` finds: the thinnest extents of the parts narrower than asked,
    thinnest first; how many parts count (hold at least their share of the area); and the
    box around those parts (around the whole mesh where none counts)."""

    thin: list[float]
    parts: int
    lo: np.ndarray
    hi: np.ndarray


def thin_parts(mesh: Mesh, width: float, share: float = 0.01) -> ThinParts:
    """How thin, at their thinnest, the separate parts of ``mesh`` narrower than ``width``
    are; only parts holding at least ``share`` of its area count.

    A fit cannot show a part thinner than a grid cell (it comes out holed, or not at all),
    and learning that after the training is an hour too late. Specks, the loose fragments
    of a scan, are too small to matter either way. A thin part joined to a thick one, or
    curved (a bowl), is not found: this is the thinnest extent of each part as a whole.
    """
    merged = _merge_equal_vertices(mesh.vertices)
    face_shell, count = _shells(mesh, merged)
    area = np.zeros(count)
    for start in range(0, len(mesh.faces), _CHUNK_FACES):  # bounded memory on huge scans
        tri = mesh.vertices[mesh.faces[start:start + _CHUNK_FACES]]
        sizes = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        area += np.bincount(face_shell[start:start + _CHUNK_FACES], weights=sizes,
                            minlength=count)
    parts, _, shell, _ = _separated(mesh, merged, face_shell, count)
    order, starts = _grouped(shell, count)
    counted = np.flatnonzero(area >= share * area.sum())
    if not len(counted):  # many fragments, each under the share: none counts
        return ThinParts([], 0, mesh.vertices.min(axis=0), mesh.vertices.max(axis=0))
    points = [parts.vertices[order[starts[k]:starts[k + 1]]] for k in counted]
    extents = [_thinnest_extent(p) for p in points]
    return ThinParts(sorted(e for e in extents if e < width), len(extents),
                     np.min([p.min(axis=0) for p in points], axis=0),
                     np.max([p.max(axis=0) for p in points], axis=0))


def _thinnest_extent(points: np.ndarray) -> float:
    """The extent of ``points`` along their least principal direction.

    A planar mesh has no extent across its plane whichever way the plane is tilted, where the
    bounding box sees only a plane that is square to an axis. The direction cannot make a
    solid look flat: a solid is at least as wide along any direction as at its thinnest.
    """
    centred = points - points.mean(axis=0)
    _, vectors = np.linalg.eigh(centred.T @ centred)
    across = centred @ vectors[:, 0]  # eigh sorts ascending: the direction of least spread
    return float(across.max() - across.min())
