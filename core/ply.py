"""PLY files with numpy only: binary triangle meshes written, and any PLY file read (this
tool's own, and every PLY a fit is given).

Lives apart from ``mesh`` because the Blender add-on reads the worker's stage meshes with it,
inside Blender's Python where trimesh is not installed; numba (``geometry``) is imported only
for polygons of more than 3 corners, which those meshes never have.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import UserError, one_line
from .fileutil import atomic_path

# Coordinates are stored as float32 unless that moves them by more than this fraction of the
# mesh's size (a model placed far from the origin): then as double.
_FLOAT32_TOLERANCE = 1e-6
_COORDINATE_TYPES = {"float": "<f4", "double": "<f8"}


# A face as write_ply writes it and read_ply's fast path reads it: a count of 3, then the
# three corners.
_FACE_RECORD = np.dtype([("n", "u1"), ("v", "<i4", (3,))])


def write_ply(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a binary little-endian PLY atomically (a reader never sees half a file)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    kind = "double" if _float32_is_too_coarse(vertices) else "float"
    vertices = np.ascontiguousarray(vertices, dtype=_COORDINATE_TYPES[kind])
    faces = np.ascontiguousarray(faces, dtype="<i4")
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(vertices)}\n"
        f"property {kind} x\nproperty {kind} y\nproperty {kind} z\n"
        f"element face {len(faces)}\n"
        "property list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    face_records = np.empty(len(faces), dtype=_FACE_RECORD)
    face_records["n"] = 3
    face_records["v"] = faces
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(header)
        f.write(vertices.tobytes())
        f.write(face_records.tobytes())


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """The vertices and faces of the PLY file ``path`` (one :func:`write_ply` wrote, or any
    other: see :func:`read_any_ply`); float64 vertices, int64 faces."""
    return read_any_ply(Path(path).read_bytes(), str(path))


def _float32_is_too_coarse(vertices: np.ndarray) -> bool:
    if len(vertices) == 0:
        return False
    if np.abs(vertices).max() > np.finfo(np.float32).max:
        return True  # float32 cannot hold them at all (and casting would overflow, warning)
    size = float(np.ptp(vertices, axis=0).max())
    error = float(np.abs(vertices - vertices.astype(np.float32)).max())
    return error > _FLOAT32_TOLERANCE * size


# PLY's scalar types, by their names old and new, as numpy type codes (byte order apart).
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}
_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
# What a mesh is read from: the positions of the vertices, the corners of the faces.
_POSITION = ("x", "y", "z")
_CORNERS = ("vertex_indices", "vertex_index")


@dataclass(frozen=True)
class _Property:
    name: str
    kind: str  # numpy type code of the value, or of each item of a list
    length: str | None = None  # numpy type code of a list's length; None for a single value


@dataclass(frozen=True)
class _Element:
    name: str
    count: int
    properties: tuple[_Property, ...]


def read_any_ply(data: bytes, name: str) -> tuple[np.ndarray, np.ndarray]:
    """The vertex positions and faces (polygons split into triangles, concave ones too) of
    any PLY file, ASCII or binary; every other property is skipped. Returns float64
    vertices, int64 faces.

    It reads this tool's own files (:func:`read_ply`) and every PLY a fit is given, also
    valid files that trimesh refuses: lists of different lengths in binary PLY (quads and
    n-gons, as Blender writes them), or a property it trips over (an empty texcoord list). A
    file that is not valid is refused saying where it fails: cut short, or with more data
    than its header describes.
    """
    form, elements, start = _ply_header(data, name)
    own = _own_layout(data, form, elements, start)
    if own is not None:
        return own
    for element in elements:
        # Every record takes at least a byte, or is a property-less one nothing reads: a
        # count beyond the file's size would only allocate memory for nothing.
        if not 0 <= element.count <= len(data):
            raise _unreadable(name, f"the file seems damaged (its header counts "
                                    f"{element.count:,} {element.name} records)")
    body = _Ascii(data[start:], name) if form == "ascii" else _Binary(data, start, form)
    columns: dict[str, np.ndarray] = {}
    corners, counts = np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)
    try:
        for element in elements:
            wanted = {"vertex": _POSITION, "face": _CORNERS}.get(element.name, ())
            where, lengths = _records(body, element, wanted, name)
            for prop in element.properties:
                if prop.name not in wanted:
                    continue
                if element.name == "vertex" and prop.length is None:
                    columns[prop.name] = body.take(where[prop.name],
                                                   prop.kind).astype(np.float64)
                elif element.name == "face" and prop.length is not None:
                    corners, counts = _polygons(body, where[prop.name], lengths[prop.name],
                                                prop.kind, name)
    except (ValueError, OverflowError) as exc:  # a list length of nan, inf or -3, say
        raise _unreadable(name, f"the file seems damaged ({one_line(exc)})") from None
    if body.position != body.end:
        raise _unreadable(name, f"the file seems damaged ({body.end - body.position:,} "
                                f"{body.unit} more than its header describes)")
    if not set(_POSITION) <= columns.keys():
        raise _unreadable(name, "the file has no vertex positions (x, y, z)")
    vertices = np.stack([columns[axis] for axis in _POSITION], axis=1)
    if (counts == 3).all():  # no numba needed: Blender reads its stage meshes here
        return vertices, corners.reshape(-1, 3)
    from .geometry import triangulate

    return vertices, triangulate(vertices, corners, counts)


def _own_layout(data: bytes, form: str, elements: list[_Element], start: int
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """The vertices and faces of a file laid out exactly as :func:`write_ply` writes them
    (every face a triangle), read as two arrays of records at once; None for any other file.

    The general reader finds the same, but checking every record's list length for a
    layout of lists costs several times the reading itself on the worker's big stage
    meshes.
    """
    if form != "binary_little_endian" or [e.name for e in elements] != ["vertex", "face"]:
        return None
    vertex, face = elements
    kinds = {p.kind for p in vertex.properties}
    if (tuple(p.name for p in vertex.properties) != _POSITION or len(kinds) != 1
            or any(p.length is not None for p in vertex.properties)
            or face.properties != (_Property("vertex_indices", "i4", "u1"),)):
        return None
    kind = "<" + kinds.pop()
    vertex_bytes = vertex.count * 3 * np.dtype(kind).itemsize
    if len(data) != start + vertex_bytes + face.count * _FACE_RECORD.itemsize:
        return None
    faces = np.frombuffer(data, _FACE_RECORD, face.count, start + vertex_bytes)
    if not (faces["n"] == 3).all():
        return None
    vertices = np.frombuffer(data, kind, vertex.count * 3, start).reshape(-1, 3)
    return vertices.astype(np.float64), faces["v"].astype(np.int64)


def _ply_header(data: bytes, name: str) -> tuple[str, list[_Element], int]:
    """The format, the elements and where the data begins, from a PLY file's header."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply"):
        raise _unreadable(name, "not a PLY file (it does not begin with 'ply')")
    if end < 0:
        raise _unreadable(name, "the file seems cut short (its header has no 'end_header')")
    start = data.find(b"\n", end) + 1 or len(data)
    form, elements = None, []
    for number, line in enumerate(data[:end].decode("ascii", "replace").splitlines(), 1):
        words = line.split()
        try:
            if words[:1] == ["format"]:
                form = words[1]
                if form not in _FORMATS:
                    raise ValueError(f"unknown format {form!r}")
            elif words[:1] == ["element"]:
                elements.append(_Element(words[1], int(words[2]), ()))
            elif words[:2] == ["property", "list"]:
                prop = _Property(words[4], _PLY_TYPES[words[3]], _PLY_TYPES[words[2]])
                elements[-1] = replace(elements[-1], properties=(*elements[-1].properties, prop))
            elif words[:1] == ["property"]:
                prop = _Property(words[2], _PLY_TYPES[words[1]])
                elements[-1] = replace(elements[-1], properties=(*elements[-1].properties, prop))
        except (IndexError, KeyError, ValueError) as exc:
            raise _unreadable(name, f"the PLY header is damaged at line {number} "
                                    f"({line.strip()!r}: {exc})") from None
    if form is None:
        raise _unreadable(name, "the PLY header has no format line")
    return form, elements, start


class _Binary:
    """The data of a binary PLY file, in bytes from the file's start."""

    unit = "bytes"

    def __init__(self, data: bytes, start: int, form: str) -> None:
        self.data, self.order = data, _FORMATS[form]
        self.bytes = np.frombuffer(data, dtype=np.uint8)
        self.position, self.end = start, len(data)

    def size(self, kind: str) -> int:
        return np.dtype(kind).itemsize

    def length_at(self, at: int, kind: str) -> int:
        return int.from_bytes(self.data[at:at + self.size(kind)],
                              "little" if self.order == "<" else "big", signed=kind[0] == "i")

    def take(self, at: np.ndarray, kind: str) -> np.ndarray:
        """The value of type ``kind`` at each of the positions ``at``."""
        dtype = np.dtype(self.order + kind)
        step = int(at[1] - at[0]) if len(at) > 1 else dtype.itemsize
        if step > 0 and (np.diff(at) == step).all():
            # Evenly spaced, as in records of one layout (this tool's files, and most others):
            # read in place. Gathering each value's bytes took most of a big mesh's reading.
            return np.ndarray(len(at), dtype, self.data, int(at[0]) if len(at) else 0, (step,))
        picked = self.bytes[at[:, None] + np.arange(dtype.itemsize)]
        return picked.view(dtype).reshape(-1)


class _Ascii:
    """The data of an ASCII PLY file, in values (words) from its start."""

    unit = "values"

    def __init__(self, text: bytes, name: str) -> None:
        try:
            self.values = np.array(text.split(), dtype=np.float64)
        except ValueError as exc:
            raise _unreadable(name, f"the file seems cut short or damaged ({one_line(exc)})"
                              ) from None
        self.position, self.end = 0, len(self.values)

    def size(self, kind: str) -> int:
        return 1

    def length_at(self, at: int, kind: str) -> int:
        return int(self.values[at])

    def take(self, at: np.ndarray, kind: str) -> np.ndarray:
        return self.values[at]


def _records(body: _Binary | _Ascii, element: _Element, wanted: tuple[str, ...], name: str
             ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Where each of ``element``'s ``wanted`` properties is in each of its records (a list:
    its first item), and each list's length; moves ``body.position`` past the element."""
    start, count = body.position, element.count
    # The first record's layout, if every record has it: nearly every file, found at once.
    offset, length, at = {}, {}, start
    for prop in element.properties if count else ():  # with no record, nothing to read
        if prop.length is not None and at + body.size(prop.length) <= body.end:
            length[prop.name] = _list_length(body, at, prop.length, element, 0, name)
            at += body.size(prop.length)
        offset[prop.name] = at - start
        at += length.get(prop.name, 1) * body.size(prop.kind)
    stride = at - start
    lists = [prop for prop in element.properties if prop.length is not None]
    if count and len(length) == len(lists) and start + count * stride <= body.end:
        first = start + np.arange(count, dtype=np.int64) * stride
        if all((body.take(first + offset[p.name] - body.size(p.length), p.length)
                == length[p.name]).all() for p in lists):
            body.position = start + count * stride
            return ({key: first + offset[key] for key in wanted if key in offset},
                    {key: np.full(count, length[key]) for key in wanted if key in length})
    # Lists of different lengths: each record's layout depends on the one before.
    where: dict[str, list[int]] = {key: [] for key in wanted}
    lengths: dict[str, list[int]] = {key: [] for key in wanted}
    at = start
    layout = [(p.name, body.size(p.kind), p.length) for p in element.properties]
    for record in range(count):
        for key, size, kind in layout:
            items = 1
            if kind is not None:
                if at + body.size(kind) > body.end:
                    at = body.end + 1  # the list's length is cut off too
                    break
                items = _list_length(body, at, kind, element, record, name)
                at += body.size(kind)
                if key in lengths:
                    lengths[key].append(items)
            if key in where:
                where[key].append(at)
            at += items * size
        if at > body.end:
            raise _unreadable(name, f"the file seems cut short (it ends in {element.name} "
                                    f"{record + 1:,} of {count:,})")
    body.position = at
    return ({key: np.array(value, dtype=np.int64) for key, value in where.items()},
            {key: np.array(value, dtype=np.int64) for key, value in lengths.items()})


def _list_length(body: _Binary | _Ascii, at: int, kind: str, element: _Element, record: int,
                 name: str) -> int:
    items = body.length_at(at, kind)
    if items < 0:  # a signed length type holding garbage: a layout that runs backwards
        raise _unreadable(name, f"the file seems damaged ({element.name} {record + 1:,} has "
                                f"a list of length {items})")
    return items


def _polygons(body: _Binary | _Ascii, first: np.ndarray, lengths: np.ndarray, kind: str,
              name: str) -> tuple[np.ndarray, np.ndarray]:
    """The corners of the polygons whose lists start at ``first``, one polygon after another,
    and how many each has; grouped by that count, each group read column by column (in place
    where its records are evenly spaced). Lists of fewer than 3 corners (points, edges)
    carry no surface and are left out."""
    groups = [(0, np.empty((0, 0), dtype=np.int64))]
    for corners in np.unique(lengths[lengths >= 3]).tolist():
        at = first[lengths == corners]
        polygon = np.stack([body.take(at + k * body.size(kind), kind)
                            for k in range(corners)], axis=1)
        # An ASCII file's values are read as floats: nan, 1.5 or 1e30 is no vertex index
        # (and casting it would warn).
        if polygon.dtype.kind == "f":
            whole = np.abs(polygon) < 2.0**53
            whole[whole] = polygon[whole] == np.round(polygon[whole])
            if not whole.all():
                raise _unreadable(name, f"the file seems damaged (a face has the index "
                                        f"{polygon[~whole][0]:g})")
        groups.append((corners, polygon.astype(np.int64)))
    return (np.concatenate([polygon.reshape(-1) for _, polygon in groups]),
            np.concatenate([np.full(len(polygon), n) for n, polygon in groups]))


def _unreadable(name: str, reason: str) -> UserError:
    return UserError(f"{name}: cannot read mesh: {reason}")
