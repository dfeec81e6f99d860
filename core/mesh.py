"""The input mesh: load it from a file, check it, and keep only what a signed distance needs."""

from __future__ import annotations

import codecs
import io
import itertools
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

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
# A shell with more vertices is tested for lying inside another with this many of them, so
# that a scan's second wall costs milliseconds, not a query per vertex.
_CONTAINMENT_PROBES = 4096
# The directions along which a shell's farthest vertices are among those probes.
_DIRECTIONS = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -1, 0], [1, 0, 1],
                        [1, 0, -1], [0, 1, 1], [0, 1, -1], [1, 1, 1], [1, 1, -1], [1, -1, 1],
                        [-1, 1, 1]], dtype=np.float64)
# The cells a box touches in a grid whose cells are larger than it: its first along each
# axis, and maybe the next.
_CORNER_STEPS = np.array([(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)])
# Faces per batch where a pass over all of them would otherwise copy every triangle at once.
_CHUNK_FACES = 1 << 20
# OBJ statements whose vertex references may count back from the current position.
_OBJ_REFERENCES = (b"f", b"l", b"p")
# What those references count, in the order of the parts of a "v/vt/vn" reference.
_OBJ_COUNTED = {b"v": "vertex", b"vt": "texture coordinate", b"vn": "normal"}


@dataclass(frozen=True)
class Mesh:
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64

    @property
    def triangles(self) -> np.ndarray:
        return self.vertices[self.faces]


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Read OBJ, PLY, STL, OFF or glTF/GLB (scenes are merged with their transforms)."""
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
    mesh = check_mesh(vertices, faces, str(path))
    merged = _merge_equal_vertices(mesh.vertices)  # both repairs need it, and it is a sort
    return facing_out(consistent_winding(mesh, merged), merged)


def _read_mesh(path: Path, suffix: str, file: BinaryIO) -> tuple[np.ndarray, np.ndarray]:
    """The vertices and faces in ``file``, which is ``path``; a UserError that says why not
    where the file is not what its name says, cut short, or otherwise unreadable."""
    head = file.read(_HEAD_BYTES)
    size = os.fstat(file.fileno()).st_size
    file.seek(0)
    actual = _format_of(head, size)
    if actual not in (None, suffix):
        # Read as what it is, the file would still fail in every tool that goes by its name.
        raise UserError(f"{path}: cannot read mesh: it looks like {_FORMATS[actual]} file, not "
                        f"{_FORMATS[suffix]} one; rename it to {actual}")
    import trimesh

    try:
        # A damaged file (NaN face indices) makes numpy warn inside trimesh; the checks of
        # what it read say what is wrong, in one line.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            loaded = trimesh.load(_trimesh_source(path, suffix, file), file_type=suffix[1:],
                                  resolver=_assets(path), force="mesh", process=False)
    except UserError:
        raise
    except Exception as exc:  # trimesh raises many types for corrupt files
        if suffix == ".ply":
            return _read_any_ply(path, file)
        where = _vertex_past_the_end(path) if isinstance(exc, IndexError) else None
        damage = _damage(suffix, file, head, size)
        raise UserError(where or f"{path}: cannot read mesh"
                        + (f": {damage}" if damage else f" ({_read_error(exc)[:200]})")
                        ) from None
    vertices = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(loaded, "faces", np.empty((0, 3))), dtype=np.int64)
    if not faces.size:  # readers find no faces in a file cut short, and stop there
        if suffix == ".ply":
            return _read_any_ply(path, file)
        damage = _damage(suffix, file, head, size)
        if damage:
            raise UserError(f"{path}: cannot read mesh: {damage}")
    return vertices, faces


def _format_of(head: bytes, size: int) -> str | None:
    """The suffix of the format that a file's first bytes and its size show, None where
    they show none (OBJ has no signature; a binary STL is known by its size)."""
    text = head.lstrip()
    if head.startswith(b"ply"):
        return ".ply"
    if head.startswith(b"glTF"):
        return ".glb"
    if len(head) >= 84 and size == 84 + 50 * int.from_bytes(head[80:84], "little"):
        return ".stl"  # its triangle count matches (its header may well say "solid")
    first = text.split(None, 1)[:1]
    if first and first[0].endswith(b"OFF"):  # COFF, NOFF, ...
        return ".off"
    if text.startswith(b"solid"):
        return ".stl"
    if text.startswith(b"{"):
        return ".gltf"
    return None


def _damage(suffix: str, file: BinaryIO, head: bytes, size: int) -> str | None:
    """How ``file`` is cut short, where its format shows it; None where it does not (and
    for an empty file, which is just that)."""
    if not size:
        return None
    if suffix == ".stl" and _is_ascii_stl(head):
        file.seek(max(0, size - 1024))
        if b"endsolid" not in file.read():
            return "the file seems cut short (an ASCII STL that does not end in 'endsolid')"
    elif suffix == ".stl":
        if size < 84:
            return f"the file seems cut short ({size} bytes, less than an STL header's 84)"
        count = int.from_bytes(head[80:84], "little")
        if size < 84 + 50 * count:
            return (f"the file seems cut short (its header says {count:,} triangles, "
                    f"{84 + 50 * count:,} bytes; it has {size:,})")
    elif suffix == ".glb" and head.startswith(b"glTF") and len(head) >= 12:
        length = int.from_bytes(head[8:12], "little")
        if size < length:
            return f"the file seems cut short (its header says {length:,} bytes; it has {size:,})"
    elif suffix == ".obj":
        file.seek(0)
        data = file.read()
        if not data.endswith(b"\n"):
            line = data.count(b"\n") + 1
            last = data.rpartition(b"\n")[2].decode("utf-8", "replace")
            return (f"the file seems cut short (it ends in the middle of line {line:,}: "
                    f"{last[:40]!r})")
    return None


def _is_ascii_stl(head: bytes) -> bool:
    """Whether an STL file is text: it starts with "solid", as binary headers may too, and
    its first bytes are all printable (a binary one's count and coordinates are not)."""
    return (head.lstrip().startswith(b"solid")
            and not re.search(rb"[^\t\n\r\x20-\x7e]", head))


def _read_any_ply(path: Path, file: BinaryIO) -> tuple[np.ndarray, np.ndarray]:
    """A PLY file that trimesh did not read, read by ``read_any_ply`` or explained by it."""
    from .ply import read_any_ply

    file.seek(0)
    return read_any_ply(file.read(), str(path))


def _assets(path: Path) -> FilePathResolver:
    """What finds the files ``path`` refers to (materials, glTF buffers), beside it."""
    import trimesh

    resolver = trimesh.resolvers.FilePathResolver(path)
    # trimesh names the geometry after it, and hashes that name as UTF-8, which a file name
    # need not be.
    resolver.file_name = os.fsencode(path.name).decode("utf-8", "replace")
    return resolver


def _trimesh_source(path: Path, suffix: str, file: BinaryIO) -> BinaryIO:
    """What trimesh is given to read ``file`` (``path``): the file, or an OBJ with its indices
    checked and made absolute.

    trimesh counts an OBJ's negative indices back from the end of the file instead of from
    where they stand, so every part written with them would land on the last part's vertices;
    it reads index 0, which OBJ does not have, as the last vertex; and an editor's byte-order
    mark hides the first line's keyword from it.
    """
    if suffix != ".obj":
        return file
    data = file.read()
    file.seek(0)
    text = data.removeprefix(codecs.BOM_UTF8)
    if text is data and not _has_unusual_index(data):
        return file  # the common file is read exactly as before
    return io.BytesIO(_absolute_obj_indices(text, str(path)))


def _has_unusual_index(data: bytes) -> bool:
    """Whether OBJ text may hold a negative index or an index 0: a '-', or a reference
    starting with '0', on an f, l or p line.

    Vectorised, as it reads every OBJ (a fifth of trimesh's own time, or less). A match in
    a comment there, or on an indented line, says yes too: that only costs the rewrite.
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
    blank = np.frombuffer(b" \t", dtype=np.uint8)
    keyword = np.frombuffer(b"".join(_OBJ_REFERENCES), dtype=np.uint8)
    statement = np.isin(first, keyword) & np.isin(second, blank) | np.isin(first, blank)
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
            words = line.partition(b"#")[0].split()  # a trailing comment is dropped
            refs = [_absolute_reference(ref, count, f"{name}: line {number}") for ref in words[1:]]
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
    return Mesh(vertices=mesh.vertices, faces=faces)


def facing_out(mesh: Mesh, merged: np.ndarray | None = None) -> Mesh:
    """Turn outwards each shell (connected part) that is inside out; keep cavities' walls.

    Exporters and flipped normals produce inside-out shells: their winding number is -1
    inside, so their volume would count as outside and the fit would lose them. A shell
    facing in (negative enclosed volume) is a cavity only inside a shell that contains it.
    ``merged`` is ``_merge_equal_vertices(mesh.vertices)`` if known.
    """
    if merged is None:
        merged = _merge_equal_vertices(mesh.vertices)
    shell, count = _shells(mesh.faces, merged)
    face_shell = shell[mesh.faces[:, 0]]
    # An open shell encloses no volume, but measured from its own centre the "volume" still
    # says which way most of it faces: for a scan with holes it is nearly the real volume,
    # for a bowl it is positive with the bulge facing out. The whole-mesh test has always
    # judged open meshes so, and open shells are judged like closed ones.
    weight = np.maximum(np.bincount(shell, minlength=count), 1)[:, None]
    centre = np.stack([np.bincount(shell, axis, count) for axis in mesh.vertices.T], 1) / weight
    tri = mesh.triangles - centre[face_shell][:, None]  # centred: less cancellation
    signed = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    del tri
    volume = np.bincount(face_shell, signed, count) / 6.0
    size = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    judged = np.flatnonzero(np.abs(volume) > _NEGLIGIBLE_VOLUME * size**3)
    # Shells too small to judge follow the mesh as a whole, as all shells did once; with no
    # judged shell facing in there is no cavity to tell from a solid, and nothing to test.
    flip = np.full(count, volume.sum() < 0)
    flip[judged] = (volume[judged] < 0).any() and _inside_out(
        mesh, shell, face_shell, judged, volume[judged])
    if not flip.any():
        return mesh
    faces = mesh.faces.copy()
    turn = flip[face_shell]
    faces[turn] = faces[turn][:, ::-1]
    return Mesh(vertices=mesh.vertices, faces=faces)


def _inside_out(mesh: Mesh, shell: np.ndarray, face_shell: np.ndarray, shells: np.ndarray,
                volume: np.ndarray) -> np.ndarray:
    """Whether each of ``shells`` (enclosing ``volume``, signed) is to be turned around.

    What surrounds a shell is the shells that contain it whole (each of its vertices inside
    them by their own winding number), each counting +1 facing out, -1 facing in: about 1
    in solid, 0 in empty space, -1 inside a shell that is itself inside out. A shell facing
    in is a cavity in solid, an inside-out solid elsewhere; a shell facing out inside an
    inside-out one is that solid's cavity, flipped with it. Shells that only cross leave
    each other alone, so an inside-out part crossing another is a solid too, their union
    (a single point beside a shell would land in whichever one it happened to cross).
    Turning the whole mesh around turns every answer around, so the order of the shells
    does not matter.
    """
    from .geometry import TriangleTree

    if len(shells) == 1:
        return volume < 0  # alone (a whole mesh inside out, the usual case): nothing around it
    rank = np.full(int(shell.max()) + 1, len(shells))
    rank[shells] = np.arange(len(shells))
    vertex_rank = rank[shell]
    by_shell = np.argsort(vertex_rank, kind="stable")
    starts = np.searchsorted(vertex_rank[by_shell], np.arange(len(shells) + 1))
    members = [by_shell[a:b] for a, b in itertools.pairwise(starts)]
    ordered = mesh.vertices[by_shell[: starts[-1]]]
    lo = np.minimum.reduceat(ordered, starts[:-1])
    hi = np.maximum.reduceat(ordered, starts[:-1])
    container, inner = _boxes_within(lo, hi)
    # Only what can turn needs its containers: a shell facing in, or one boxed in by one.
    facing_in = volume < 0
    matters = facing_in.copy()
    matters[inner[facing_in[container]]] = True
    container, inner = container[matters[inner]], inner[matters[inner]]
    if not len(container):
        return facing_in  # none in another's box: each judged by its own volume alone
    face_rank = rank[face_shell]
    by_face = np.argsort(face_rank, kind="stable")
    face_starts = np.searchsorted(face_rank[by_face], np.arange(len(shells) + 1))
    around = np.zeros(len(shells))
    by_outer = np.argsort(container, kind="stable")
    container, inner = container[by_outer], inner[by_outer]
    outers, begins = np.unique(container, return_index=True)
    for outer, tested in zip(outers, np.split(inner, begins[1:]), strict=True):
        tree = TriangleTree(mesh.vertices,
                            mesh.faces[by_face[face_starts[outer]:face_starts[outer + 1]]])
        probes = [_containment_probes(mesh.vertices[members[k]]) for k in tested]
        inside = np.abs(tree.winding_number(np.concatenate(probes))) > 0.5
        whole = np.logical_and.reduceat(inside, np.cumsum([0] + [len(p) for p in probes[:-1]]))
        around[tested[whole]] += np.sign(volume[outer])
    return around < np.where(facing_in, 0.5, -0.5)


def _boxes_within(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pairs (outer, inner) of boxes ``lo``..``hi`` where the inner one lies in the outer.

    A shell inside another lies in its box; on real meshes few boxes hold others, so this
    spares a winding-number query for all the rest. In about linear time, for thousands of
    shells: each box is filed under the cells it touches of a grid as coarse as itself (at
    most 2 x 2 x 2; one grid per power of two of size), and a box can only lie in those filed
    where its centre is, at its own size or larger.
    """
    origin = lo.min(axis=0)
    scale = float((hi.max(axis=0) - origin).max())
    lo, hi = (lo - origin) / scale, (hi - origin) / scale  # small cell numbers below
    level = np.floor(np.log2((hi - lo).max(axis=1))).astype(np.int64)
    cell = np.exp2(level + 1.0)[:, None]
    # Filed: every cell of its own grid that each box touches.
    first, last = np.floor(lo / cell).astype(np.int64), np.floor(hi / cell).astype(np.int64)
    spans = first[:, None] + _CORNER_STEPS[None]
    touched = (spans <= last[:, None]).all(axis=2)
    filed = np.flatnonzero(touched.ravel()) // len(_CORNER_STEPS)
    filed_keys = np.column_stack([level[filed], spans[touched]])
    # Asked: each box's centre in the grid of every size at least its own.
    sizes = np.unique(level)
    asker, size = np.nonzero(sizes[None] >= level[:, None])
    centre = (lo[asker] + hi[asker]) / 2
    asked_keys = np.column_stack(
        [sizes[size], np.floor(centre / np.exp2(sizes[size] + 1.0)[:, None]).astype(np.int64)])
    # One number per distinct cell.
    group = _merge_equal_vertices(np.concatenate([filed_keys, asked_keys]))
    filed_group, asked_group = group[: len(filed)], group[len(filed):]
    # Every asker paired with every box filed under its cell.
    order = np.argsort(filed_group, kind="stable")
    count = np.bincount(filed_group, minlength=int(group.max()) + 1)
    begin = np.cumsum(count) - count
    pairs = count[asked_group]
    inner = np.repeat(asker, pairs)
    rank = np.arange(pairs.sum()) - np.repeat(np.cumsum(pairs) - pairs, pairs)
    outer = filed[order[np.repeat(begin[asked_group], pairs) + rank]]
    within = ((lo[outer] <= lo[inner]) & (hi[inner] <= hi[outer])).all(axis=1) & (outer != inner)
    return outer[within], inner[within]


def _containment_probes(points: np.ndarray) -> np.ndarray:
    """Up to about ``_CONTAINMENT_PROBES`` of a shell's vertices that show whether it lies
    in another: all of them when it has few; else an even spread, with the farthest vertex
    in each of 13 directions (axes, face and space diagonals), where a part sticking out
    of the other shell would show first."""
    if len(points) <= _CONTAINMENT_PROBES:
        return points
    reach = points @ _DIRECTIONS.T
    extremes = np.concatenate([reach.argmin(axis=0), reach.argmax(axis=0)])
    spread = np.linspace(0, len(points) - 1, _CONTAINMENT_PROBES - len(extremes)).astype(int)
    return points[np.concatenate([extremes, spread])]


def _shells(faces: np.ndarray, merged: np.ndarray) -> tuple[np.ndarray, int]:
    """The connected part of each vertex (linked through faces, equal positions as one), and
    how many there are. Shells touching at a single vertex count as one."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    nodes = int(merged.max()) + 1
    ends = merged[faces]
    # Two edges per face link all three corners; weak connectivity needs no symmetric copy.
    links = coo_matrix(
        (np.ones(2 * len(faces), dtype=bool), (ends[:, :2].ravel(), ends[:, 1:].ravel())),
        shape=(nodes, nodes),
    )
    count, part = connected_components(links, directed=True, connection="weak")
    return part[merged], int(count)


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
        raise UserError(f"{name}: {bad} vertices have NaN or infinite coordinates")

    # Before any arithmetic on them, which would overflow with numpy's warnings.
    reach = float(np.abs(points).max())
    if reach > COORDINATE_LIMIT:
        raise UserError(f"{name}: coordinates reach {reach:.3g}, beyond the "
                        f"±{COORDINATE_LIMIT:.0e} a fit can compute with; scale the mesh down")
    extent = float(np.ptp(points, axis=0).max())
    if extent == 0.0:
        raise UserError(f"{name}: all vertices are at one point")
    if extent < MIN_EXTENT:
        raise UserError(f"{name}: the mesh is only {extent:.3g} across, below the "
                        f"{MIN_EXTENT:.0e} a fit can compute with; scale it up")
    size = float(np.linalg.norm(np.ptp(points, axis=0)))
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
    faces = faces[keep]
    # Compact so that loose vertices do not stretch the normalisation box.
    used, inverse = np.unique(faces, return_inverse=True)
    return Mesh(vertices=vertices[used].copy(), faces=inverse.reshape(-1, 3).astype(np.int64))


def is_flat(points: np.ndarray) -> bool:
    """Whether ``points`` lie within 1e-6 of their size of one plane, however it is turned:
    a surface through them encloses no volume. Not for points that are not all finite,
    which have no plane (check_mesh refuses them for that)."""
    if not np.isfinite(points).all():
        return False
    size = float(np.linalg.norm(np.ptp(points, axis=0)))
    return _thinnest_extent(points) <= FLAT_RATIO * size


def thin_parts(mesh: Mesh, width: float, share: float = 0.01) -> tuple[list[float], int]:
    """How thin, at their thinnest, the separate parts of ``mesh`` narrower than ``width``
    are, thinnest first, and how many parts there are; only parts holding at least
    ``share`` of its area count.

    A fit cannot show a part thinner than a grid cell (it comes out holed, or not at all),
    and learning that after the training is an hour too late. Specks, the loose fragments
    of a scan, are too small to matter either way. A thin part joined to a thick one, or
    curved (a bowl), is not found: this is the thinnest extent of each part as a whole.
    """
    shell, count = _shells(mesh.faces, _merge_equal_vertices(mesh.vertices))
    area = np.zeros(count)
    for start in range(0, len(mesh.faces), _CHUNK_FACES):  # bounded memory on huge scans
        tri = mesh.vertices[mesh.faces[start:start + _CHUNK_FACES]]
        sizes = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        area += np.bincount(shell[mesh.faces[start:start + _CHUNK_FACES, 0]], weights=sizes,
                            minlength=count)
    # The vertices of each part, grouped by one sort (a mask per part costs parts x vertices).
    order = np.argsort(shell, kind="stable")
    groups = np.split(order, np.cumsum(np.bincount(shell, minlength=count))[:-1])
    extents = [_thinnest_extent(mesh.vertices[groups[k]])
               for k in np.flatnonzero(area >= share * area.sum())]
    return sorted(e for e in extents if e < width), len(extents)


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
