"""Binary PLY read/write for triangle meshes with numpy only.

Lives apart from ``mesh`` because the Blender add-on reads the worker's stage meshes with it,
inside Blender's Python where trimesh is not installed.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import UserError
from .fileutil import atomic_path

# Coordinates are stored as float32 unless that moves them by more than this fraction of the
# mesh's size (a model placed far from the origin): then as double.
_FLOAT32_TOLERANCE = 1e-6
_COORDINATE_TYPES = {"float": "<f4", "double": "<f8"}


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
    face_records = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face_records["n"] = 3
    face_records["v"] = faces
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(header)
        f.write(vertices.tobytes())
        f.write(face_records.tobytes())


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a PLY written by :func:`write_ply`; returns float64 vertices, int64 faces."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise UserError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise UserError(f"{path}: only binary little-endian PLY files from this tool are read")
    counts = {line.split()[1]: int(line.split()[2])
              for line in header if line.startswith("element")}
    n_vertices, n_faces = counts.get("vertex", 0), counts.get("face", 0)
    kinds = {line.split()[1] for line in header if line.startswith("property")
             and line.split()[-1] in ("x", "y", "z")}
    if len(kinds) != 1 or not kinds <= _COORDINATE_TYPES.keys():
        raise UserError(f"{path}: vertex coordinates must be all float or all double")
    coordinate = np.dtype(_COORDINATE_TYPES[kinds.pop()])
    body = data[end + len(b"end_header\n"):]
    vertex_bytes = n_vertices * 3 * coordinate.itemsize
    face_dtype = np.dtype([("n", "u1"), ("v", "<i4", (3,))])
    if len(body) != vertex_bytes + n_faces * face_dtype.itemsize:
        raise UserError(f"{path}: truncated or not a triangle mesh from this tool")
    vertices = np.frombuffer(body[:vertex_bytes], dtype=coordinate).reshape(-1, 3)
    faces = np.frombuffer(body[vertex_bytes:], dtype=face_dtype)
    if n_faces and (faces["n"] != 3).any():
        raise UserError(f"{path}: faces must be triangles")
    return vertices.astype(np.float64), faces["v"].astype(np.int64)


def _float32_is_too_coarse(vertices: np.ndarray) -> bool:
    if len(vertices) == 0:
        return False
    size = float(np.ptp(vertices, axis=0).max())
    error = float(np.abs(vertices - vertices.astype(np.float32)).max())
    return error > _FLOAT32_TOLERANCE * size
