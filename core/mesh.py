"""The input mesh: load it from a file, check it, and keep only what a signed distance needs."""

from __future__ import annotations

import codecs
import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import UserError, one_line
from .fileutil import check_input_file

READABLE_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")

# Below this thickness relative to its size (the diagonal of its bounding box) a mesh encloses
# no volume, so "inside" is undefined.
FLAT_RATIO = 1e-6
# A shell enclosing less than this times the cube of the mesh's diagonal (a cube about 1/200 of
# the diagonal wide: a cell of the final 256^3 extraction) is too small for a fit to show, so
# which way it faces is not worth a winding-number query: it follows the mesh as a whole.
_NEGLIGIBLE_VOLUME = 1e-7
# How far off its largest face, relative to that face's size, a shell is probed: far above
# rounding, far below the gap to any other surface.
_PROBE_OFFSET = 1e-4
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
    if path.suffix.lower() not in READABLE_SUFFIXES:
        raise UserError(
            f"{path}: unsupported mesh format {path.suffix!r} (use {', '.join(READABLE_SUFFIXES)})"
        )
    import trimesh

    try:
        source, options = _trimesh_source(path)
        loaded = trimesh.load(source, force="mesh", process=False, **options)
    except UserError:
        raise
    except Exception as exc:  # trimesh raises many types for corrupt files
        where = _vertex_past_the_end(path) if isinstance(exc, IndexError) else None
        raise UserError(where or f"{path}: cannot read mesh ({_read_error(exc)[:200]})"
                        ) from None
    vertices = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(loaded, "faces", np.empty((0, 3))), dtype=np.int64)
    mesh = check_mesh(vertices, faces, str(path))
    merged = _merge_equal_vertices(mesh.vertices)  # both repairs need it, and it is a sort
    return facing_out(consistent_winding(mesh, merged), merged)


def _trimesh_source(path: Path) -> tuple[Path | io.BytesIO, dict[str, object]]:
    """What trimesh is given to read ``path``: the file, or an OBJ with its indices checked
    and made absolute.

    trimesh counts an OBJ's negative indices back from the end of the file instead of from
    where they stand, so every part written with them would land on the last part's vertices;
    it reads index 0, which OBJ does not have, as the last vertex; and an editor's byte-order
    mark hides the first line's keyword from it.
    """
    if path.suffix.lower() != ".obj":
        return path, {}
    data = path.read_bytes()
    text = data.removeprefix(codecs.BOM_UTF8)
    if text is data and not _has_unusual_index(data):
        return path, {}  # the common file is read exactly as before
    import trimesh

    # The resolver still finds the material files beside the mesh.
    return io.BytesIO(_absolute_obj_indices(text, str(path))), {
        "file_type": "obj", "resolver": trimesh.resolvers.FilePathResolver(path)}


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
    facing in (negative enclosed volume) is a cavity only where the rest of the mesh is
    solid around it. ``merged`` is ``_merge_equal_vertices(mesh.vertices)`` if known.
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
    # judged shell facing in there is no cavity to tell from a solid, and nothing to query.
    flip = np.full(count, volume.sum() < 0)
    flip[judged] = (volume[judged] < 0).any() and _inside_out(
        mesh, face_shell, judged, volume[judged])
    if not flip.any():
        return mesh
    faces = mesh.faces.copy()
    turn = flip[face_shell]
    faces[turn] = faces[turn][:, ::-1]
    return Mesh(vertices=mesh.vertices, faces=faces)


def _inside_out(
    mesh: Mesh, face_shell: np.ndarray, shells: np.ndarray, volume: np.ndarray
) -> np.ndarray:
    """Whether each of ``shells`` (enclosing ``volume``, signed) is to be turned around.

    Just outside a shell its own winding number is 0, so the winding number there is that
    of the rest of the mesh: about 1 in solid, 0 in empty space, -1 inside a shell that is
    itself inside out. A shell facing in is a cavity in solid, an inside-out solid in empty
    space; a shell facing out inside an inside-out one is that solid's cavity, flipped with
    it. Turning the whole mesh around turns every answer around, so the order of the shells
    does not matter, and one batched query decides them all.
    """
    from .geometry import winding_number

    if len(shells) == 1:
        return volume < 0  # alone (a whole mesh inside out, the usual case): nothing around it
    tri = mesh.triangles
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(normal, axis=1)
    # The largest face of each shell: sorted by shell, then by area, its last one.
    order = np.lexsort((area, face_shell))
    largest = order[np.searchsorted(face_shell[order], shells, side="right") - 1]
    # Off the face on the shell's outer side: along the normal if it faces out, else against it.
    offset = np.sign(volume) * _PROBE_OFFSET / np.sqrt(area[largest])
    probe = tri[largest].mean(axis=1) + offset[:, None] * normal[largest]
    outside = winding_number(mesh.vertices, mesh.faces, probe)
    return outside < np.where(volume < 0, 0.5, -0.5)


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
    """One index per distinct position, so that triangle soups (STL) have shared edges.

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

    size = float(np.linalg.norm(np.ptp(points, axis=0)))
    if size == 0.0:
        raise UserError(f"{name}: all vertices are at one point")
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
