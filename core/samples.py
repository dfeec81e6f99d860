"""DeepSDF training samples: points near and around the surface with their signed distance."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .errors import UserError
from .fileutil import atomic_path
from .geometry import Normalization, normalization_for, signed_distance
from .mesh import Mesh
from .schedule import SamplingSettings

__all__ = ["Normalization", "SampleSet", "check_encloses_volume", "sample_sdf", "save_samples",
           "surface_points"]


# The volume a mesh encloses, as a share of the sum of its faces' terms' sizes, below which
# it encloses nothing: a surface doubled back to back cancels to rounding (7e-18 of it,
# measured); two cubes 5000 times their size apart enclose 6e-4 of it.
_NOTHING_ENCLOSED = 1e-11


@dataclass(frozen=True)
class SampleSet:
    points: np.ndarray  # (N, 3) float32, normalised frame
    sdf: np.ndarray  # (N,) float32, negative inside
    normalization: Normalization


def check_encloses_volume(samples: SampleSet, mesh: Mesh, mesh_name: str) -> None:
    """A surface with no inside (every face doubled back to back, say) has no SDF to learn:
    the network would learn "outside" everywhere and the fit end with no mesh at all. Nor
    has a sample set of ``mesh`` that missed what it encloses, too small beside the whole
    (parts far apart) for so few samples."""
    if (samples.sdf < 0).any():
        return
    corners = samples.normalization.to_unit(mesh.vertices)[mesh.faces]
    terms = np.einsum("ij,ij->i", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])) / 6.0
    volume = float(terms.sum())
    cube = float(np.ptp(corners.reshape(-1, 3), axis=0).max()) ** 3  # the one it fits in
    none_inside = f"none of its {len(samples.sdf):,} samples is inside"
    if volume > _NOTHING_ENCLOSED * float(np.abs(terms).sum()):
        raise UserError(f"{mesh_name}: {none_inside}: what the mesh encloses is small or thin "
                        f"beside its size ({volume / cube:.2g} of the cube around it: parts far "
                        "apart?); take more samples ([sampling] points), or fit its parts one "
                        "by one")
    raise UserError(f"{mesh_name}: the mesh encloses no volume: {none_inside} (are its faces "
                    "doubled, back to back?)")


def sample_sdf(mesh: Mesh, settings: SamplingSettings, seed: int) -> SampleSet:
    """DeepSDF's sample set: area-weighted surface points perturbed once per Gaussian band,
    plus a uniform share in [-1, 1]^3; exact distances, winding-number signs."""
    total = int(settings.points)
    bands = tuple(float(s) for s in settings.near_std)
    if total < 1:
        raise UserError(f"sampling needs at least 1 point (got {total})")
    if not all(s > 0.0 for s in bands) or not 0.0 <= settings.uniform_fraction <= 1.0:
        raise UserError("sampling: near_std must be positive and uniform_fraction in [0, 1]")
    norm = normalization_for(mesh.vertices)
    vertices = norm.to_unit(mesh.vertices)
    rng = np.random.default_rng(seed)

    uniform = round(total * settings.uniform_fraction) if bands else total
    # The near share splits evenly over the bands, the first bands taking the remainder.
    per_band = np.full(len(bands), (total - uniform) // max(len(bands), 1), dtype=np.int64)
    per_band[: (total - uniform) - int(per_band.sum())] += 1

    # As DeepSDF, every band perturbs the same surface points, so each near sample keeps the
    # face it came from: the distance to that face bounds the exact search.
    surface, face = surface_points(vertices, mesh.faces, int(per_band.max(initial=0)), rng)
    parts = [surface[:k] + rng.normal(0.0, std, (k, 3))
             for std, k in zip(bands, per_band, strict=True)]
    parts.append(rng.uniform(-1.0, 1.0, (uniform, 3)))
    hints = [face[:k] for k in per_band] + [np.full(uniform, -1, dtype=np.int64)]
    # The float32 points are what training sees, so the distance is measured at exactly them.
    points = np.concatenate(parts).astype(np.float32)
    sdf = signed_distance(vertices, mesh.faces, points, hint_faces=np.concatenate(hints))
    return SampleSet(points=points, sdf=sdf.astype(np.float32), normalization=norm)


def surface_points(
    vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``count`` area-weighted random points on the triangles, and the face of each."""
    tri = vertices[faces]
    ab, ac = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    cumulative = np.cumsum(np.linalg.norm(np.cross(ab, ac), axis=1))
    if not cumulative[-1] > 0.0:
        raise UserError("the mesh has no surface area to sample")
    # Inverse-CDF draw; searchsorted never lands on a zero-area face (its step is empty).
    face = np.searchsorted(cumulative, rng.uniform(0.0, cumulative[-1], count), side="right")
    face = np.minimum(face, len(faces) - 1)
    u, v = rng.uniform(size=(2, count, 1))
    # Fold the unit square onto the triangle so the density stays uniform.
    fold = (u + v) > 1.0
    u, v = np.where(fold, 1.0 - u, u), np.where(fold, 1.0 - v, v)
    return tri[face, 0] + u * ab[face] + v * ac[face], face


def save_samples(path: str | os.PathLike, samples: SampleSet) -> None:
    """Write points, sdf (normalised frame), center and scale as .npz, atomically."""
    # A failed write is an I/O error naming ``path``, reported as fit reports its own.
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(
            fh,
            points=samples.points.astype(np.float32),
            sdf=samples.sdf.astype(np.float32),
            center=np.asarray(samples.normalization.center, dtype=np.float64),
            scale=np.float64(samples.normalization.scale),
        )
