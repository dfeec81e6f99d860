"""Marching cubes of an SDF on the DeepSDF grid, evaluating the field only near its surface.

The grid of resolution N has N points per axis over [-1, 1]^3: point (i, j, k) sits at
-1 + (i, j, k) * 2 / (N - 1), computed from integer indices (DeepSDF's float-division bug in
this arithmetic cost it about 5% in its metrics).

``extract_surface`` gives the same mesh as ``extract_dense`` with a small fraction of the
evaluations, assuming the field is L-Lipschitz (L = ``LIPSCHITZ``). It evaluates a coarse
lattice, then halves the cells level by level, keeping only cells that may hold a zero:
every point of a cell is within half its diagonal of a corner, so corners of one sign with
|f| > L * half-diagonal rule a zero out. That test looks at every cell, not only at sign
changes, so parts thinner than a coarse cell are kept. A new point whose nearby known points
all have one sign, one of them |f| > L * its distance, is not evaluated: it has that sign and
a bound on |f|. Marching cubes reads exact values only at the two ends of an edge whose sign
changes, and at every corner of the rare ambiguous cells; those get evaluated last, and all
other corners keep their bounds. Last, the surface is followed out of the cells found into
any pruned cell it runs into, so a field steeper than L (fitted to an open sheet, say) gets
no holes where its surface was found.
"""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from .device import autocast, resolve_precision

SDF = Callable[[torch.Tensor], torch.Tensor]

BATCH_POINTS = 2**18
# A true SDF is 1-Lipschitz. Trained networks are steeper near their surface (the `paper`
# fit of the bunny: |grad f| 1.45 at the median within 0.01 of it, up to 2.4), but pruning
# goes wrong only where a zero hides between points whose values do not show it, so 1.5
# reproduces dense extraction on it where 1.0 loses faces. Each 0.5 more costs about 25%
# more evaluations.
LIPSCHITZ = 1.5
# Cells per axis of the first, densely evaluated lattice.
COARSE_CELLS = 16
# Where the cells kept at stride 8 or finer (refined once at least: the first lattice's cells
# are large) still cover more than this share of the grid (a field near zero all over: a fit
# barely trained), the grid is evaluated densely: each kept cell costs many times a grid
# point's memory, and evaluating all of them more points than the grid has (at 512^3: 13 GB
# and 204 s, against 1.8 GB and 58 s dense).
DENSE_SHARE = 0.5
# Grid values nearer zero than this fraction of a spacing are moved out to it (see _march).
OFF_ZERO = 1e-3


@dataclass(frozen=True)
class Surface:
    vertices: np.ndarray  # (V, 3) float64, normalised frame
    faces: np.ndarray  # (F, 3) int64, counter-clockwise seen from outside

    def reaches_grid_bounds(self) -> bool:
        """Whether the surface runs into the grid's outer faces, where marching cubes leaves
        it open: the field is negative (inside) at the edge of [-1, 1]³, far from any shape
        the normalisation put in the middle."""
        return bool(len(self.vertices)) and float(np.abs(self.vertices).max()) > 1.0 - 1e-9


def extract_dense(sdf: SDF, resolution: int, *, device: torch.device | str,
                  batch_points: int = BATCH_POINTS, precision: str | None = None
                  ) -> Surface | None:
    """Evaluate every grid point: the reference that ``extract_surface`` must reproduce."""
    grid = _Grid(resolution, torch.device(device))
    n = resolution
    values = torch.empty(n**3, dtype=torch.float32, device=grid.device)
    with _evaluation_context(grid.device, precision):
        for start in range(0, n**3, batch_points):
            flat = torch.arange(start, min(start + batch_points, n**3), device=grid.device)
            index = torch.stack([flat // (n * n), flat // n % n, flat % n], dim=1)
            values[start:start + len(flat)] = _call(sdf, grid.points(index))
    return _march(values.view(n, n, n), grid.spacing)


def extract_surface(sdf: SDF, resolution: int, *, device: torch.device | str,
                    batch_points: int = BATCH_POINTS, precision: str | None = None
                    ) -> Surface | None:
    """Mesh the zero level set of ``sdf`` (negative inside) at ``resolution``^3, or None.

    ``sdf`` maps float32 points (M, 3) on ``device`` to (M,) values. ``precision`` ("fp32",
    "bf16", "auto") wraps each call in that autocast; None leaves it to ``sdf``. Returns None
    when the field has no zero crossing on the grid.
    """
    if resolution < 2:
        raise ValueError(f"resolution must be at least 2 (got {resolution})")
    grid = _Grid(resolution, torch.device(device))
    # Strides are powers of two, so the lattice is padded past the last grid index; padded
    # indices repeat the last plane's coordinates and cells wholly past it are dropped.
    stride = 1 << max(0, round(np.log2((resolution - 1) / COARSE_CELLS)))
    cells = -(-(resolution - 1) // stride)
    grid_size = cells * stride + 1
    with _evaluation_context(grid.device, precision):
        axis = torch.arange(cells + 1, device=grid.device)
        lattice = _evaluate(sdf, grid.points(torch.cartesian_prod(axis, axis, axis) * stride),
                            batch_points).view((cells + 1,) * 3)
        cell_axis = torch.arange(cells, device=grid.device)
        level = _Cells(base=torch.cartesian_prod(cell_axis, cell_axis, cell_axis),
                       values=torch.stack([lattice[c].reshape(-1) for c in _CORNERS], 1)
                       .view(-1, 2, 2, 2),
                       exact=torch.ones(cells**3, 2, 2, 2, dtype=torch.bool, device=grid.device),
                       stride=stride)
        level = level.select(_keep(level.values, level.base, stride, grid))
        while level.stride > 1:
            level = level.subdivide(sdf, grid, grid_size, batch_points)
            if level.mostly_kept(resolution):
                break
    if level.stride > 1:
        return extract_dense(sdf, resolution, device=device, batch_points=batch_points,
                             precision=precision)
    with _evaluation_context(grid.device, precision):
        if len(level.base) == 0:
            return None
        level.make_exact(sdf, grid, grid_size, batch_points, _read_by_marching(level.values))
        level = _closed(level, sdf, grid, grid_size, batch_points)
    return _march_cells(level, grid)


@dataclass(frozen=True)
class _Grid:
    resolution: int
    device: torch.device

    @property
    def spacing(self) -> float:
        return 2.0 / (self.resolution - 1)

    def points(self, index: torch.Tensor) -> torch.Tensor:
        """Coordinates of integer grid indices (K, 3); indices past the end are clamped."""
        index = index.clamp(max=self.resolution - 1)
        return (index.to(torch.float64) * self.spacing - 1.0).to(torch.float32)


# Per corner of a cell, the slice of a point lattice that holds that corner of every cell.
_CORNERS = [tuple(slice(o, o - 1 if o == 0 else None) for o in offset)
            for offset in itertools.product((0, 1), repeat=3)]
_OFFSETS = torch.tensor(list(itertools.product((0, 1), repeat=3)))


def _connected(corners: list[int]) -> bool:
    """Whether cube corners, numbered 4i + 2j + k, are one piece along the cube's edges."""
    seen, todo = set(), corners[:1]
    while todo:
        corner = todo.pop()
        seen.add(corner)
        todo += [c for c in corners if c not in seen and bin(c ^ corner).count("1") == 1]
    return len(seen) == len(corners)


# Per sign pattern of a cell (bit 4i + 2j + k set where corner (i, j, k) is positive):
# whether its positive or its negative corners fall apart, marching cubes' ambiguous cases.
_AMBIGUOUS = torch.tensor([
    not (_connected([c for c in range(8) if case >> c & 1])
         and _connected([c for c in range(8) if not case >> c & 1]))
    for case in range(256)])


@dataclass
class _Cells:
    """Cells of one lattice level that may hold surface, with their corner values.

    ``base`` (K, 3) is each cell's lowest corner in units of ``stride`` grid steps; ``values``
    (K, 2, 2, 2) are exact where ``exact`` is set, else a lower bound on |f| with f's sign.
    """

    base: torch.Tensor
    values: torch.Tensor
    exact: torch.Tensor
    stride: int

    def mostly_kept(self, resolution: int) -> bool:
        """Whether these cells, at stride 8 or finer, cover over DENSE_SHARE of the grid."""
        share = len(self.base) * self.stride**3 / (resolution - 1) ** 3
        return self.stride <= 8 and share > DENSE_SHARE

    def select(self, keep: torch.Tensor) -> _Cells:
        return _Cells(self.base[keep], self.values[keep], self.exact[keep], self.stride)

    def subdivide(self, sdf: SDF, grid: _Grid, grid_size: int, batch_points: int) -> _Cells:
        """Split each cell in 8 and keep the children that may hold surface.

        A new point whose provers all have one sign, and one of them |f| > L * its distance,
        gets that sign and the bound instead of an evaluation. Its provers are the points one
        child spacing away along its odd axes (the cell's corners, edge midpoints or face
        centres, so each class of new points is settled before the next) and the cell's
        corners nearest to it, sqrt(2) or sqrt(3) spacings away, which bound it better than a
        chain of bounds through the class before.
        """
        count, device = len(self.base), self.values.device
        patch = torch.empty(count, 3, 3, 3, dtype=self.values.dtype, device=device)
        patch_exact = torch.zeros(count, 3, 3, 3, dtype=torch.bool, device=device)
        corners = (slice(None),) + (slice(0, None, 2),) * 3
        patch[corners], patch_exact[corners] = self.values, self.exact
        stride = self.stride // 2
        margin = LIPSCHITZ * stride * grid.spacing
        for odd_count in (1, 2, 3):
            for odd in itertools.combinations(range(3), odd_count):
                local = [1 if a in odd else slice(0, None, 2) for a in range(3)]
                provers = [(_moved(local, {a: side}), 1.0) for a in odd for side in (0, 2)]
                if odd_count > 1:
                    provers += [(_moved(local, dict(zip(odd, sides, strict=True))),
                                 np.sqrt(odd_count))
                                for sides in itertools.product((0, 2), repeat=odd_count)]
                known = torch.stack([patch[(slice(None), *at)] for at, _ in provers])
                distance = torch.tensor([d for _, d in provers], dtype=known.dtype,
                                        device=device).view(-1, *[1] * (known.dim() - 1))
                positive = known > 0
                one_sign = positive.all(0) | ~positive.any(0)
                bound = (known.abs() - margin * distance).amax(0)
                todo = ~(one_sign & (bound > 0))
                target = (slice(None), *local)
                patch[target] = torch.where(positive[0], bound, -bound)
                patch_exact[target] = todo
                if todo.any():
                    position = torch.nonzero(todo)
                    local_index = torch.ones(len(position), 3, dtype=torch.long, device=device)
                    local_index[:, [a for a in range(3) if a not in odd]] = position[:, 1:] * 2
                    index = (self.base[position[:, 0]] * 2 + local_index) * stride
                    view = patch[target]
                    view[todo] = _evaluate_unique(sdf, grid, index, grid_size, batch_points)
        bases, values, exact = [], [], []
        for offset in _OFFSETS.tolist():
            child = (slice(None), *(slice(o, o + 2) for o in offset))
            base = self.base * 2 + torch.tensor(offset, device=device)
            keep = _keep(patch[child], base, stride, grid)
            bases.append(base[keep])
            values.append(patch[child][keep])
            exact.append(patch_exact[child][keep])
        children = _Cells(torch.cat(bases), torch.cat(values), torch.cat(exact), stride)
        if stride <= 2:
            # The final grid's bounds settle most new points of these cells anyway; exact
            # corners here would cost more evaluations than their second test saves.
            return children
        # Bounds lose a spacing per step, so children kept only because of a bound corner
        # get exact corners and a second test, which the finer levels repay.
        children.make_exact(sdf, grid, grid_size, batch_points)
        return children.select(_keep(children.values, children.base, stride, grid))

    def make_exact(self, sdf: SDF, grid: _Grid, grid_size: int, batch_points: int,
                   needed: torch.Tensor | None = None) -> None:
        """Evaluate the corners that still hold bounds (of those ``needed``, if given).

        Cells share corners, each with its own copy: a point needed in one cell is evaluated
        in all, so every copy marching cubes may read holds the same value.
        """
        todo = ~self.exact
        if needed is not None:
            corner = (self.base[:, None] + _OFFSETS.to(self.base.device)) * self.stride
            flat = _flat(corner.view(-1, 2, 2, 2, 3), grid_size)
            todo &= torch.isin(flat, flat[needed & todo])
        if todo.any():
            position = torch.nonzero(todo)
            index = (self.base[position[:, 0]] + position[:, 1:]) * self.stride
            self.values[todo] = _evaluate_unique(sdf, grid, index, grid_size, batch_points)
            self.exact[todo] = True


def _closed(cells: _Cells, sdf: SDF, grid: _Grid, grid_size: int, batch_points: int
            ) -> _Cells:
    """The final ``cells`` and every cell the surface runs into from them.

    Marching cubes' surface leaves a cell only through a face whose corners differ in sign,
    and enters the cell beyond it there. Where that cell was pruned, the field is steeper
    than the Lipschitz margin allows (a network fitted to an open sheet, say) and the mesh
    would have a hole: the cell is added, its corners evaluated, until no surface runs out
    of the cells but at the grid's bounds. A surface connected to one that was found is so
    meshed as a dense grid meshes it, whatever the field's slope. For fields within the
    margin nothing is added.
    """
    while True:
        missing = _entered(cells, grid)
        if len(missing):
            cells = _joined(cells, missing, sdf, grid, grid_size, batch_points)
        # An evaluated corner whose bound had the wrong sign (the field is that steep) makes
        # new edges that change sign, whose other ends marching cubes reads too; once exact,
        # they may open faces onto further cells.
        needed = _read_by_marching(cells.values)
        if not len(missing) and not (needed & ~cells.exact).any():
            return cells
        cells.make_exact(sdf, grid, grid_size, batch_points, needed)


def _joined(cells: _Cells, new: torch.Tensor, sdf: SDF, grid: _Grid, grid_size: int,
            batch_points: int) -> _Cells:
    """``cells`` and the final cells of bases ``new``, whose corners are evaluated."""
    corner = new[:, None] + _OFFSETS.to(new.device)
    unique, inverse = torch.unique(_flat(corner.reshape(-1, 3), grid_size), return_inverse=True)
    found = _evaluate(sdf, grid.points(_unflat(unique, grid_size)), batch_points)
    # The cells there already hold their own copies of the shared corners: the same exact
    # values, so that marching cubes reads one value per point.
    flat = _flat((cells.base[:, None] + _OFFSETS.to(cells.base.device)).view(-1, 2, 2, 2, 3),
                 grid_size)
    at = torch.searchsorted(unique, flat).clamp(max=len(unique) - 1)
    shared = unique[at] == flat
    cells.values[shared] = found[at[shared]]
    cells.exact |= shared
    return _Cells(torch.cat([cells.base, new]),
                  torch.cat([cells.values, found[inverse].view(-1, 2, 2, 2)]),
                  torch.cat([cells.exact, torch.ones(len(new), 2, 2, 2, dtype=torch.bool,
                                                     device=new.device)]), 1)


def _entered(cells: _Cells, grid: _Grid) -> torch.Tensor:
    """The cells (bases (M, 3)) not among ``cells`` that a face of one of them with corners
    of both signs opens onto, inside the grid."""
    positive = cells.values.reshape(-1, 8) > 0
    entered = []
    for axis in range(3):
        for side in (0, 1):
            # The face's corners: those whose bit for this axis (4, 2, 1) equals ``side``.
            face = positive[:, [c for c in range(8) if (c >> (2 - axis) & 1) == side]]
            mixed = face.any(1) & ~face.all(1)
            beyond = cells.base[mixed]
            beyond[:, axis] += 1 if side else -1
            inside = ((beyond >= 0) & (beyond < grid.resolution - 1)).all(1)
            entered.append(_flat(beyond[inside], grid.resolution))
    candidates = torch.unique(torch.cat(entered))
    candidates = candidates[~torch.isin(candidates, _flat(cells.base, grid.resolution))]
    return _unflat(candidates, grid.resolution)


def _keep(values: torch.Tensor, base: torch.Tensor, stride: int, grid: _Grid) -> torch.Tensor:
    """Which cells (corner values (K, 2, 2, 2)) may contain a zero of the field.

    Every point of a cell is within half its diagonal of a corner, so corners of one sign with
    |f| above L times that distance rule a zero out. Final-grid cells only need a sign change:
    that is all marching cubes looks at. Cells wholly in the padding past the grid go too.
    """
    half_diagonal = 0.5 * np.sqrt(3.0) * stride * grid.spacing
    threshold = LIPSCHITZ * half_diagonal if stride > 1 else 0.0
    may_cross = (values.amin((1, 2, 3)) <= threshold) & (values.amax((1, 2, 3)) > -threshold)
    return may_cross & (base * stride < grid.resolution - 1).all(1)


def _read_by_marching(values: torch.Tensor) -> torch.Tensor:
    """Which corners of final cells (K, 2, 2, 2) marching cubes reads beyond their sign.

    It places vertices on edges whose ends differ in sign, from those two values only. Cells
    whose corners of one sign are not edge-connected are ambiguous: Lewiner's tests and
    centre vertex read all eight corners there.
    """
    positive = values > 0
    needed = torch.zeros_like(positive)
    for axis in (1, 2, 3):
        flips = positive.narrow(axis, 0, 1) != positive.narrow(axis, 1, 1)
        needed |= flips
    weights = torch.tensor([1 << b for b in range(8)], device=values.device)
    case = (positive.reshape(-1, 8).long() * weights).sum(1)
    needed |= _AMBIGUOUS.to(values.device)[case].view(-1, 1, 1, 1)
    return needed


def _moved(local: list, positions: dict[int, int]) -> list:
    """A patch index with the given axes moved to the given positions."""
    return [positions.get(a, entry) for a, entry in enumerate(local)]


def _flat(index: torch.Tensor, grid_size: int) -> torch.Tensor:
    """One integer per grid index (..., 3)."""
    return (index[..., 0] * grid_size + index[..., 1]) * grid_size + index[..., 2]


def _unflat(flat: torch.Tensor, grid_size: int) -> torch.Tensor:
    """The grid indices (K, 3) of integers made by _flat."""
    return torch.stack([flat // (grid_size * grid_size), flat // grid_size % grid_size,
                        flat % grid_size], 1)


def _evaluate_unique(sdf: SDF, grid: _Grid, index: torch.Tensor, grid_size: int,
                     batch_points: int) -> torch.Tensor:
    """Values at grid indices (K, 3) that may repeat (cells share points): each once."""
    unique, inverse = torch.unique(_flat(index, grid_size), return_inverse=True)
    return _evaluate(sdf, grid.points(_unflat(unique, grid_size)), batch_points)[inverse]


def _march_cells(cells: _Cells, grid: _Grid) -> Surface | None:
    """Marching cubes over only the given stride-1 cells, inside their bounding box."""
    lo = cells.base.amin(0)
    shape = (cells.base.amax(0) - lo + 2).tolist()
    volume = torch.ones(shape, dtype=torch.float32, device=cells.base.device)
    corner = (cells.base - lo)[:, None] + _OFFSETS.to(cells.base.device)
    volume[tuple(corner.reshape(-1, 3).T)] = cells.values.reshape(-1)
    # scikit-image visits the cube at i only where mask[i + 1] is set.
    mask = torch.zeros(shape, dtype=torch.bool, device=cells.base.device)
    mask[tuple((cells.base - lo + 1).T)] = True
    surface = _march(volume, grid.spacing, mask)
    if surface is None:
        return None
    return Surface(surface.vertices + lo.cpu().numpy() * grid.spacing, surface.faces)


def _evaluation_context(device: torch.device, precision: str | None):
    if precision is None:
        return contextlib.nullcontext()
    return autocast(device, resolve_precision(precision, device))


def _evaluate(sdf: SDF, points: torch.Tensor, batch_points: int) -> torch.Tensor:
    out = torch.empty(len(points), dtype=torch.float32, device=points.device)
    for start in range(0, len(points), batch_points):
        chunk = points[start:start + batch_points]
        out[start:start + len(chunk)] = _call(sdf, chunk)
    return out


def _call(sdf: SDF, points: torch.Tensor) -> torch.Tensor:
    with torch.inference_mode():
        values = sdf(points)
    if values.shape != (len(points),):
        raise ValueError(f"the SDF returned shape {tuple(values.shape)} for {len(points)} points")
    return values.float()


def _march(values: torch.Tensor, spacing: float, mask: torch.Tensor | None = None
           ) -> Surface | None:
    from skimage.measure import marching_cubes

    volume = values.cpu().numpy()
    if not (volume.min() <= 0.0 < volume.max()):
        return None
    # A vertex splits its edge in the ratio of the values at its ends, so a grid value of
    # zero, or one 10⁵ times smaller than its neighbours' (a few per mesh of a trained
    # network), puts the vertices of all the point's crossing edges on the point or within a
    # rounding error of it: faces of no area, which any weld of equal positions (a float32
    # file, trimesh, Blender) pinches into edges of four faces and loose slivers.
    # scikit-image's own removal of such faces merges only exactly equal float32 positions,
    # which depend on where the marched box starts, so sparse and dense meshes differed too.
    # Values keep their sign (zero is inside, as marching cubes counts it) but are at least
    # OFF_ZERO of a spacing: a vertex on an edge where the field is L-Lipschitz is then
    # OFF_ZERO / (OFF_ZERO + L) of the edge from either end, where the field's interpolation
    # is within OFF_ZERO of a spacing of zero.
    # In place, a slab at a time: at 1024³ whole-volume temporaries took 15 GB.
    floor = np.float32(OFF_ZERO * spacing)
    for slab in np.array_split(volume, max(1, volume.shape[0] // 16)):
        near = (slab < floor) & (slab > -floor)
        slab[near] = np.where(slab[near] > 0, floor, -floor)
    # With this field (negative inside), "descent" is the choice that winds faces
    # counter-clockwise seen from outside, normals out (test_faces_wind_outwards); "ascent"
    # turns every face inside out. With vertices apart there are no degenerate faces to remove.
    vertices, faces, _, _ = marching_cubes(volume, level=0.0, gradient_direction="descent",
                                           allow_degenerate=True,
                                           mask=None if mask is None else mask.cpu().numpy())
    if len(faces) == 0:
        return None
    return Surface(vertices=vertices.astype(np.float64) * spacing - 1.0,
                   faces=faces.astype(np.int64))
