"""The input mesh: load it from a file, check it, and keep only what a signed distance needs."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .errors import UserError, one_line
from .fileutil import check_input_file

READABLE_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")

# Below this thickness relative to its size a mesh encloses no volume, so "inside" is undefined.
_FLAT_RATIO = 1e-6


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
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise UserError(f"{path}: cannot read mesh ({_read_error(exc)[:200]})") from None
    vertices = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(loaded, "faces", np.empty((0, 3))), dtype=np.int64)
    return facing_out(consistent_winding(check_mesh(vertices, faces, str(path))))


def _read_error(exc: Exception) -> str:
    """trimesh's reason for a file it cannot read, in the user's terms."""
    # A .gltf that is not JSON is retried as a glTF named "model.gltf" by trimesh, whose
    # "not found" then hides the real reason it was given.
    if isinstance(exc, FileNotFoundError) and isinstance(exc.__context__, ValueError):
        return f"not valid glTF JSON: {one_line(exc.__context__)}"
    if isinstance(exc, FileNotFoundError):
        return f"a file it refers to is missing: {exc}"
    return one_line(exc)


def consistent_winding(mesh: Mesh) -> Mesh:
    """Flip the faces whose winding disagrees with their neighbours'.

    The distance's sign comes from the winding number, which a flipped face turns wrong
    all around it. Each connected patch keeps the orientation of most of its area, so a
    mostly right mesh is repaired while a patch that is inside out as a whole (the wall of
    a cavity) keeps its own. Needs libigl, so it runs in the worker, not in Blender.
    """
    import igl

    faces = _merge_equal_vertices(mesh.vertices)[mesh.faces]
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


def facing_out(mesh: Mesh) -> Mesh:
    """Flip every face of a mesh that is inside out as a whole (negative enclosed volume).

    Exporters and flipped normals produce such meshes; the winding number is then -1
    inside, the whole volume would count as outside and the fit would find no surface. A
    cavity (an inner wall facing in) encloses less than its outer shell, so it stays.
    """
    tri = mesh.triangles - mesh.vertices.mean(axis=0)  # centred: less cancellation
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    if volume >= 0:
        return mesh
    return Mesh(vertices=mesh.vertices, faces=mesh.faces[:, ::-1].copy())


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
    used = np.unique(faces)
    if not np.isfinite(vertices[used]).all():
        bad = int((~np.isfinite(vertices[used]).all(axis=1)).sum())
        raise UserError(f"{name}: {bad} vertices have NaN or infinite coordinates")

    lo, hi = vertices[used].min(axis=0), vertices[used].max(axis=0)
    size = float(np.linalg.norm(hi - lo))
    if size == 0.0:
        raise UserError(f"{name}: all vertices are at one point")
    tri = vertices[faces]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    keep = area2 > (1e-12 * size) ** 2
    if not keep.any():
        raise UserError(f"{name}: every face has zero area")
    if (hi - lo).min() <= _FLAT_RATIO * size:
        raise UserError(
            f"{name}: the mesh is flat and encloses no volume, so it has no inside; "
            "give it thickness (e.g. a Solidify modifier)"
        )
    faces = faces[keep]
    # Compact so that loose vertices do not stretch the normalisation box.
    used, inverse = np.unique(faces, return_inverse=True)
    return Mesh(vertices=vertices[used].copy(), faces=inverse.reshape(-1, 3).astype(np.int64))
