"""Exact distance to a triangle set and generalized-winding-number sign.

One bounding-volume hierarchy (median splits, a few triangles per leaf) serves two queries:
closest-point search (exact: boxes only prune, every candidate triangle is measured exactly) and
the fast winding number of Barill et al. 2018 (far nodes as a dipole with its second-order
correction, near nodes triangle by triangle with the exact solid angle). The winding number is
what makes the sign right on open, multi-part and self-intersecting meshes, where ray parity and
normal votes fail.

The same hierarchy over boxes tells which boxes hold a point (the shells of a mesh, by their
bounding boxes), and over points which boxes hold one.

Polygons read from mesh files are split into triangles here too: a fan where it covers the
polygon, ear clipping in the polygon's plane where it does not (a concave polygon).

The kernels are numba-compiled with cache=True: the first call in a fresh environment pays the
compile, later processes load the machine code from the cache.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np

from .errors import UserError

# DeepSDF puts the farthest vertex at 1/1.03 so that the surface keeps a margin inside [-1, 1]^3.
UNIT_RADIUS = 1.0 / 1.03

LEAF_SIZE = 4
# A node is replaced by its expansion when the query is farther than beta times the node's
# radius. Only the side of a level matters (1/2 for the sign), so a loose first pass (measured
# |w - exact| <= 0.11 on the bunny) is redone with a tight beta (<= 0.02) wherever it lands
# within MARGIN of the level; that is under 1% of DeepSDF samples and halves the cost of
# Barill et al.'s beta = 2.
BETA_FAST = 1.5
BETA_SURE = 3.0
MARGIN = 0.3
# A triangle longer than this many times the mesh's typical size (the square root of its mean
# triangle area) is cut into pieces for the winding number, which is the same for the pieces.
# Many long triangles side by side (a cylinder's sides, a round cap cut as a fan) make every
# node of the tree as large as they are long, so no node is far from a query and each one
# sums every triangle. Slivers are cut in strips across their length (see _cut_plan): 200 000
# samples of a 60k-face cylinder took 62.5 s with halving of the longest edges, 14.2 s so.
LONG_TRIANGLE = 4.0
# At most this many pieces per triangle of the mesh, over all (the pieces are made longer to
# stay within it): cutting costs memory and a bigger tree, and gains less the finer it goes.
MAX_PIECES = 32
# A kernel holds the interpreter for as long as it runs, so that Ctrl+C and SIGTERM wait for
# it (minutes, on a mesh of long triangles): queries go in chunks of about this many seconds.
CHUNK_SECONDS = 0.25
# Queries are processed in blocks so that each thread allocates its traversal stack once and the
# two cores share the work evenly whatever order the points come in.
BLOCK = 256
STACK = 128
# A polygon's triangle faces against it where its signed area along the polygon's normal is
# below minus this fraction of the polygon's size: below it is rounding, a corner on a line.
_FOLD = 1e-9


@dataclass(frozen=True)
class Normalization:
    """Maps the input mesh's frame to the unit frame the network sees, and back."""

    center: np.ndarray
    scale: float

    def to_unit(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, dtype=np.float64) - self.center) * self.scale

    def from_unit(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(q, dtype=np.float64) / self.scale + self.center


def normalization_for(vertices: np.ndarray) -> Normalization:
    """DeepSDF normalisation: bounding-box centre to the origin, farthest vertex at 1/1.03."""
    v = np.asarray(vertices, dtype=np.float64)
    center = 0.5 * (v.min(axis=0) + v.max(axis=0))
    radius = float(np.sqrt(((v - center) ** 2).sum(axis=1).max()))
    if not radius > 0.0 or not math.isfinite(radius):
        raise UserError("the mesh has no extent (all vertices coincide)")
    return Normalization(center=center, scale=UNIT_RADIUS / radius)


class TriangleTree:
    """A BVH over one triangle set, built once and queried many times."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *, cut_long: bool = True
                 ) -> None:
        """``cut_long``: whether winding numbers are taken over the triangles cut where they
        are long (LONG_TRIANGLE), in a tree of their own, built at the first query."""
        v = np.ascontiguousarray(vertices, dtype=np.float64)
        f = np.ascontiguousarray(faces, dtype=np.int64)
        self.faces = len(f)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        # Pairwise: ten times faster than numpy's reduction along the middle axis of (F, 3, 3).
        lo = np.minimum(np.minimum(a, b), c)
        hi = np.maximum(np.maximum(a, b), c)
        del a, b, c
        self._order, self._box, self._first, self._count, self._span = _build(
            0.5 * (lo + hi), lo, hi, LEAF_SIZE
        )
        del lo, hi
        # Face index -> row of the leaf-ordered triangle table, for the per-sample hints.
        self._row = np.empty_like(self._order)
        self._row[self._order] = np.arange(len(self._order))
        self._tri = _triangle_table(v, f, self._order)
        self._expansion: np.ndarray | None = None
        self._winder: TriangleTree | None = None if cut_long else self

    def closest(
        self, points: np.ndarray, hint_faces: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Exact squared distance and the index of a nearest face, for each point.

        hint_faces[i] >= 0 names a face near point i (the face a surface sample came from);
        its distance seeds the search bound, which prunes most of the tree.
        """
        p = _as_points(points)
        if hint_faces is None:
            hint = np.full(len(p), -1, dtype=np.int64)
        else:
            hint = np.ascontiguousarray(hint_faces, dtype=np.int64)
            if hint.shape != (len(p),) or (len(p) and hint.max() >= self.faces):
                raise ValueError("hint_faces needs one face index (or -1) per point")
            hint = np.where(hint >= 0, self._row[np.maximum(hint, 0)], -1)

        def query(chunk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            with numba.parallel_chunksize(1):
                return _closest(p[chunk], np.arange(len(chunk)), hint[chunk], self._tri,
                                self._order, self._box, self._first, self._count, BLOCK, STACK)

        return _in_chunks(p, query)

    def winding_number(self, points: np.ndarray, level: float | np.ndarray = 0.5
                       ) -> np.ndarray:
        """Generalized winding number: about 1 inside a closed surface, 0 outside.

        Within about 0.02 of the exact value near ``level``, looser (about 0.1) where it is far
        from it: it is made to decide which side of ``level`` a point is on (of 1/2: inside
        or outside). ``level`` may be one per point.
        """
        if self._winder is None:
            self._winder = self._cut_where_long()
        return self._winder._winding_number(_as_points(points), level)

    def _winding_number(self, p: np.ndarray, level: float | np.ndarray) -> np.ndarray:
        if self._expansion is None:
            self._expansion = _expansions(
                self._tri, self._box, self._first, self._count, self._span
            )
        w = self._winding(p, BETA_FAST)
        unsure = np.flatnonzero(np.abs(w - level) < MARGIN)
        if len(unsure):
            w[unsure] = self._winding(p[unsure], BETA_SURE)
        return w

    def _cut_where_long(self) -> TriangleTree:
        """This tree, or one over its triangles cut into pieces no longer than LONG_TRIANGLE
        typical sizes (longer where that would make more than MAX_PIECES per triangle)."""
        a = self._tri[:, :3]
        corners = np.stack([a, a + self._tri[:, 3:6], a + self._tri[:, 6:9]], axis=1)
        area = np.linalg.norm(np.cross(corners[:, 1] - a, corners[:, 2] - a), axis=1) / 2
        typical = math.sqrt(float(area.mean()))
        limit = LONG_TRIANGLE * typical
        counts = _piece_counts(corners, limit)
        if not typical or (counts == 1).all():
            return self
        most = MAX_PIECES * self.faces
        if not counts.sum() <= most:
            limit = _limit_within(corners, limit, most)
            counts = _piece_counts(corners, limit)
        if not counts.sum() <= most:  # edges too long for float arithmetic (1e154 and more)
            return self
        starts = np.concatenate([[0], np.cumsum(counts.astype(np.int64))])
        pieces = _cut_into_pieces(corners, limit, starts)
        return TriangleTree(pieces.reshape(-1, 3),
                            np.arange(3 * len(pieces), dtype=np.int64).reshape(-1, 3),
                            cut_long=False)

    def _winding(self, p: np.ndarray, beta: float) -> np.ndarray:
        def query(chunk: np.ndarray) -> tuple[np.ndarray]:
            with numba.parallel_chunksize(1):
                return (_winding(p[chunk], np.arange(len(chunk)), self._tri, self._first,
                                 self._count, self._expansion, beta, BLOCK, STACK),)

        return _in_chunks(p, query)[0]


def _in_chunks(points: np.ndarray, query: Callable[[np.ndarray], tuple[np.ndarray, ...]]
               ) -> tuple[np.ndarray, ...]:
    """``query`` of chunks of ``points`` (the indices of each, in spatial order), of about
    CHUNK_SECONDS each, put together in the points' order."""
    order = _spatial_order(points)
    size, start, results = 4096, 0, None
    while start < len(order) or results is None:
        chunk = order[start:start + size]
        began = time.perf_counter()
        found = query(chunk)
        took = time.perf_counter() - began
        if results is None:
            results = tuple(np.empty(len(points), dtype=r.dtype) for r in found)
        for whole, part in zip(results, found, strict=True):
            whole[chunk] = part
        start += len(chunk)
        size = int(np.clip(size * CHUNK_SECONDS / max(took, 1e-4), 1024, 1 << 20))
    return results


def _limit_within(corners: np.ndarray, limit: float, most: int) -> float:
    """The least piece length from ``limit`` up (to 1%) that cuts ``corners`` into no more
    than ``most`` pieces; at the longest edge nothing is cut."""
    low = limit
    with np.errstate(over="ignore"):  # an edge of 1e154 or more: its square is inf
        high = float(np.sqrt(((corners - np.roll(corners, 1, axis=1)) ** 2).sum(2)).max())
    while math.isfinite(high) and high > 1.01 * low:
        middle = math.sqrt(low * high)
        if _piece_counts(corners, middle).sum() > most:
            low = middle
        else:
            high = middle
    return high


def _as_points(points: np.ndarray) -> np.ndarray:
    p = np.ascontiguousarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), not {p.shape}")
    return p


def _spatial_order(points: np.ndarray) -> np.ndarray:
    # Queries in Morton order walk nearly the same tree paths one after another, so the nodes
    # stay in cache; on random input this is worth more than a second core.
    if len(points) == 0:
        return np.empty(0, dtype=np.int64)
    return np.argsort(_morton_codes(points), kind="stable")


def signed_distance(
    vertices: np.ndarray,
    faces: np.ndarray,
    points: np.ndarray,
    *,
    hint_faces: np.ndarray | None = None,
) -> np.ndarray:
    """Exact distance to the triangles, negative where the winding number exceeds 1/2.

    hint_faces (optional, one per point, -1 for none): a face near each point, such as the
    face a surface sample was drawn on; it only speeds the search up.
    """
    p = _as_points(points)
    # Sorted once here, the tree's own Morton sorts below meet ordered input and cost nothing.
    order = _spatial_order(p)
    p = p[order]
    hint = None if hint_faces is None else np.asarray(hint_faces)[order]
    tree = TriangleTree(vertices, faces)
    d = np.sqrt(tree.closest(p, hint)[0])
    out = np.empty_like(d)
    out[order] = np.where(tree.winding_number(p) > 0.5, -d, d)
    return out


def winding_number(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Generalized winding number of the triangle set at each point (see TriangleTree)."""
    return TriangleTree(vertices, faces).winding_number(points)


def in_other_boxes(lo: np.ndarray, hi: np.ndarray, points: np.ndarray,
                   owner: np.ndarray) -> np.ndarray:
    """Whether each point lies in (or on) some box ``lo[k]``..``hi[k]`` other than its own,
    ``owner[i]`` (-1 for none).

    Through a hierarchy of the boxes, as for triangles, and a point stops at the first box
    that holds it: thousands of boxes, overlapping or not, cost milliseconds, not a test of
    every point against every box. The largest box is tried first, for all points at once:
    it holds most points of most meshes (the small shells inside a solid), which then need
    no walk.
    """
    p = _as_points(points)
    lo = np.ascontiguousarray(lo, dtype=np.float64)
    hi = np.ascontiguousarray(hi, dtype=np.float64)
    owner = np.ascontiguousarray(owner, np.int64)
    if not len(lo) or not len(p):
        return np.zeros(len(p), dtype=bool)
    largest = int(np.argmax((hi - lo).sum(axis=1)))
    found = (lo[largest] <= p).all(axis=1) & (p <= hi[largest]).all(axis=1) & (owner != largest)
    rest = np.flatnonzero(~found)
    order, box, first, count, _ = _build(0.5 * (lo + hi), lo, hi, LEAF_SIZE)
    with numba.parallel_chunksize(1):
        found[rest] = _in_other_boxes(p[rest], _spatial_order(p[rest]), owner[rest], lo, hi,
                                      order, box, first, count, BLOCK, STACK)
    return found


def rounded_boxes_holding_others(lo: np.ndarray, hi: np.ndarray, radius: np.ndarray,
                                 points: np.ndarray, owner: np.ndarray) -> np.ndarray:
    """Whether each box ``lo[k]``..``hi[k]``, rounded off to the ball of ``radius[k]``
    around its centre, holds (in or on it) some point not its own: ``points[i]`` with
    ``owner[i]`` other than k (-1 for none).

    As ``in_other_boxes`` the other way round: through a hierarchy of the points, and a
    box stops at the first it finds.
    """
    p = _as_points(points)
    lo, hi = _as_points(lo), _as_points(hi)
    radius = np.ascontiguousarray(radius, dtype=np.float64)
    if not len(p) or not len(lo):
        return np.zeros(len(lo), dtype=bool)
    centre = (lo + hi) / 2
    order, box, first, count, _ = _build(p, p, p, LEAF_SIZE)
    with numba.parallel_chunksize(1):
        return _rounded_boxes_holding_others(
            lo, hi, centre, radius * radius, _spatial_order(centre), p,
            np.ascontiguousarray(owner, np.int64), order, box, first, count, BLOCK, STACK)


def winding_at_corners(corners: np.ndarray, faces: np.ndarray, face_starts: np.ndarray,
                       corner_starts: np.ndarray) -> np.ndarray:
    """The exact winding number of each group of faces at each of its own corners where the
    group is closed (each edge run as often one way as the other, so that its winding number
    is a whole number off it), NaN at those of a group that is not: group g has the corners
    ``corners[corner_starts[g]:corner_starts[g + 1]]``, each place once, and the faces
    ``faces[face_starts[g]:face_starts[g + 1]]``, triples of indices of those corners.

    With no tree, for small groups (up to a thousand faces or so). At a corner that all
    others lie clearly beyond a plane through (a vertex of a convex shell) it is read off the
    faces around it: just outside that plane the group's winding number is 0 (nothing of it
    lies there), so what its other faces add at the corner is what those around it take
    away as one leaves it. Elsewhere it is summed over all the group's faces, triangle by
    triangle.
    """
    p = _as_points(corners)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    a = p[f[:, 0]]
    # The columns of the triangle table that _solid_angle reads, as _triangle_table makes them.
    tri = np.ascontiguousarray(np.concatenate([a, p[f[:, 1]] - a, p[f[:, 2]] - a], axis=1))
    return _winding_at_corners(p, f, np.asarray(face_starts, dtype=np.int64),
                               np.asarray(corner_starts, dtype=np.int64), tri)


def winding_of_groups(vertices: np.ndarray, faces: np.ndarray, face_starts: np.ndarray,
                      points: np.ndarray, group: np.ndarray) -> np.ndarray:
    """The exact winding number at each of ``points`` of the faces of its group ``group[i]``:
    group g has the faces ``faces[face_starts[g]:face_starts[g + 1]]``.

    With no tree, triangle by triangle, for many queries of small groups: a tree over each
    group costs more to build and call than its few faces do to sum.
    """
    p = _as_points(points)
    v = _as_points(vertices)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    a = v[f[:, 0]]
    # The columns of the triangle table that _solid_angle reads, as _triangle_table makes them.
    tri = np.ascontiguousarray(np.concatenate([a, v[f[:, 1]] - a, v[f[:, 2]] - a], axis=1))
    starts = np.ascontiguousarray(face_starts, dtype=np.int64)
    group = np.ascontiguousarray(group, dtype=np.int64)

    def query(chunk: np.ndarray) -> tuple[np.ndarray]:
        return (_winding_of_groups(p[chunk], group[chunk], starts, tri),)

    return _in_chunks(p, query)[0]


def edges_in_order(ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The edges of the triangles ``ends`` (indices of places, from 0), edge k of face f (from
    its corner k to the next) as entry 3f + k, in an order in which the entries of each edge,
    either way round, follow one another; and where each edge's run of them begins.

    A counting sort by each end in turn, linear in the faces: an argsort of edge keys took as
    long as telling a mesh's shells apart had before.
    """
    ends = np.ascontiguousarray(ends, dtype=np.int64)
    return _edges_in_order(ends, int(ends.max()) + 1)


def linked_parts(count: int, first: np.ndarray, second: np.ndarray) -> tuple[np.ndarray, int]:
    """The part of each of ``count`` items that the links ``first[i]``-``second[i]`` join,
    numbered in the order of each part's first item, and how many parts there are.

    Union-find, linear in practice: faster than scipy's graph components, which build a
    sparse matrix and its transpose first.
    """
    return _linked_parts(count, np.ascontiguousarray(first, dtype=np.int64),
                         np.ascontiguousarray(second, dtype=np.int64))


def triangulate(vertices: np.ndarray, corners: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Triangles covering polygons, in the polygons' order: polygon k has ``lengths[k]``
    corners (indices of ``vertices``), which follow one another in ``corners``.

    A polygon is first cut by halving (``halving_pattern``), which covers it exactly when
    every triangle faces the polygon's way, along its Newell normal: so for every convex
    polygon and many concave ones. The others (a dart quad, an L, a star) are cut ear by
    ear in their plane, where halving would lay triangles outside them. A polygon with no
    normal (degenerate) or with corners that are not vertices keeps its halving, for
    check_mesh to drop or refuse; one of fewer than 3 corners (a point, an edge) gives none.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    corners = np.asarray(corners, dtype=np.int64)
    lengths = np.asarray(lengths, dtype=np.int64)
    made = np.maximum(lengths - 2, 0)
    begins = np.cumsum(lengths) - lengths
    places = np.cumsum(made) - made
    faces = np.empty((int(made.sum()), 3), dtype=np.int64)
    # One pass per corner count, over a rectangular array of its polygons.
    for n in np.unique(lengths[lengths >= 3]).tolist():
        which = np.flatnonzero(lengths == n)
        polygons = corners[begins[which, None] + np.arange(n)]
        pattern = halving_pattern(n)
        triangles = polygons[:, pattern]
        if n > 3:
            folded = np.flatnonzero(_folded(v, polygons, pattern))
            if len(folded):  # a kernel compiled only for meshes that have such polygons
                triangles[folded] = _clip_ears(v, polygons[folded])
        faces[places[which, None] + np.arange(n - 2)] = triangles
    return faces


def halving_pattern(n: int) -> np.ndarray:
    """The n - 2 triangles (corner numbers) that cut an n-gon by halving: every second
    corner is cut off with its neighbours, and so on round the corners left.

    A fan from one corner would cut a round cap of thousands of corners into as many
    slivers, each as long as the cap is wide, where the winding number's tree cannot tell
    near from far (a 3000-cornered coin's winding numbers took 33 times as long: 3.67 s
    against 0.11 s for 100k points); halving makes triangles as wide as they are apart, a
    few large ones in the middle.
    """
    left, out = list(range(n)), []
    while len(left) > 3:
        cuts = (len(left) - 1) // 2
        out += [(left[2 * k], left[2 * k + 1], left[2 * k + 2]) for k in range(cuts)]
        left = left[0:2 * cuts + 1:2] + left[2 * cuts + 1:]
    out.append(tuple(left))
    return np.array(out, dtype=np.int64).reshape(-1, 3)


# --- kernels -------------------------------------------------------------------------------


@numba.njit(cache=True)
def _select(order, key, axis, lo, hi, k):
    # Hoare selection: afterwards order[lo:k] <= order[k] <= order[k+1:hi] along axis, in O(n)
    # on average, which keeps the build O(n log n) for 2M-face meshes.
    left, right = lo, hi - 1
    while right > left:
        pivot = key[order[(left + right) // 2], axis]
        i, j = left, right
        while i <= j:
            while key[order[i], axis] < pivot:
                i += 1
            while key[order[j], axis] > pivot:
                j -= 1
            if i <= j:
                order[i], order[j] = order[j], order[i]
                i += 1
                j -= 1
        if k <= j:
            right = j
        elif k >= i:
            left = i
        else:
            break


@numba.njit(cache=True)
def _build(centroid, tri_lo, tri_hi, leaf_size):
    n = centroid.shape[0]
    # Median splits never leave a child with fewer than (leaf_size + 1) // 2 triangles, which
    # bounds the node count without a growable array.
    max_nodes = 2 * (n // ((leaf_size + 1) // 2) + 1)
    order = np.arange(n)
    first = np.empty(max_nodes, np.int64)
    count = np.empty(max_nodes, np.int64)
    box = np.empty((max_nodes, 6))
    lo_of = np.empty(max_nodes, np.int64)
    hi_of = np.empty(max_nodes, np.int64)
    lo_of[0], hi_of[0] = 0, n
    used = 1
    # Parents are numbered before their children, so a forward sweep builds the tree top-down.
    node = 0
    while node < used:
        lo, hi = lo_of[node], hi_of[node]
        if hi - lo <= leaf_size:
            first[node], count[node] = lo, hi - lo
        else:
            axis = 0
            best = -1.0
            for ax in range(3):
                cmin, cmax = np.inf, -np.inf
                for t in range(lo, hi):
                    x = centroid[order[t], ax]
                    cmin = min(cmin, x)
                    cmax = max(cmax, x)
                if cmax - cmin > best:
                    best, axis = cmax - cmin, ax
            mid = (lo + hi) // 2
            _select(order, centroid, axis, lo, hi, mid)
            first[node], count[node] = used, 0
            lo_of[used], hi_of[used] = lo, mid
            lo_of[used + 1], hi_of[used + 1] = mid, hi
            used += 2
        node += 1
    # Children are numbered after their parents, so a backward sweep fills boxes bottom-up.
    for node in range(used - 1, -1, -1):
        if count[node] > 0:
            for ax in range(3):
                box[node, ax] = np.inf
                box[node, 3 + ax] = -np.inf
            for t in range(first[node], first[node] + count[node]):
                s = order[t]
                for ax in range(3):
                    box[node, ax] = min(box[node, ax], tri_lo[s, ax])
                    box[node, 3 + ax] = max(box[node, 3 + ax], tri_hi[s, ax])
        else:
            c = first[node]
            for ax in range(3):
                box[node, ax] = min(box[c, ax], box[c + 1, ax])
                box[node, 3 + ax] = max(box[c, 3 + ax], box[c + 1, 3 + ax])
    span = np.empty((used, 2), np.int64)
    span[:, 0] = lo_of[:used]
    span[:, 1] = hi_of[:used]
    return order, box[:used].copy(), first[:used].copy(), count[:used].copy(), span


# Columns of the per-triangle table (leaf order): corner a, edges ab and ac, unit normal, and
# reciprocals that turn the distance test into straight-line code (no unpredictable branches).
_A, _AB, _AC, _N, _IAB, _IAC, _IBC, _IGRAM, _TRI_WIDTH = 0, 3, 6, 9, 12, 13, 14, 15, 16


@numba.njit(cache=True)
def _triangle_table(vertices, faces, order):
    tri = np.empty((order.shape[0], _TRI_WIDTH))
    # Scalars throughout: small numpy temporaries per row cost more than the arithmetic.
    for row in range(order.shape[0]):
        f = order[row]
        ia, ib, ic = faces[f, 0], faces[f, 1], faces[f, 2]
        aa = cc = bb = 0.0
        for ax in range(3):
            a = vertices[ia, ax]
            ab, ac = vertices[ib, ax] - a, vertices[ic, ax] - a
            tri[row, _A + ax], tri[row, _AB + ax], tri[row, _AC + ax] = a, ab, ac
            aa += ab * ab
            cc += ac * ac
            bb += (vertices[ic, ax] - vertices[ib, ax]) ** 2
        ab, ac = tri[row, _AB:_AB + 3], tri[row, _AC:_AC + 3]
        nx = ab[1] * ac[2] - ab[2] * ac[1]
        ny = ab[2] * ac[0] - ab[0] * ac[2]
        nz = ab[0] * ac[1] - ab[1] * ac[0]
        nn = nx * nx + ny * ny + nz * nz
        # The Gram determinant aa * cc - (ab . ac)^2 is |ab x ac|^2: taken from the cross
        # product, since the difference cancels to 0 or below on slivers (a many-cornered
        # cap's rim, nearly straight), which divided by zero.
        gram = nn
        # A (nearly) zero-area triangle has no face region: its normal is zero and NaN in the
        # Gram reciprocal makes the inside test false, so it is measured by its edges alone.
        flat = not nn > 1e-24 * aa * cc
        unit = 0.0 if flat else 1.0 / math.sqrt(nn)
        tri[row, _N], tri[row, _N + 1], tri[row, _N + 2] = nx * unit, ny * unit, nz * unit
        tri[row, _IGRAM] = np.nan if flat else 1.0 / gram
        tri[row, _IAB] = 1.0 / aa if aa > 0.0 else 0.0
        tri[row, _IAC] = 1.0 / cc if cc > 0.0 else 0.0
        tri[row, _IBC] = 1.0 / bb if bb > 0.0 else 0.0
    return tri


@numba.njit(cache=True, inline="always")
def _segment_d2(wx, wy, wz, ux, uy, uz, inv_uu):
    # Squared distance from w (relative to the segment start) to the segment 0..u.
    t = min(max((wx * ux + wy * uy + wz * uz) * inv_uu, 0.0), 1.0)
    dx, dy, dz = wx - t * ux, wy - t * uy, wz - t * uz
    return dx * dx + dy * dy + dz * dz


@numba.njit(cache=True, inline="always")
def _triangle_d2(tri, k, px, py, pz):
    # Exact squared distance to a triangle: the plane distance when p projects inside it,
    # otherwise the nearest of its three edges (which is then exact).
    wx, wy, wz = px - tri[k, 0], py - tri[k, 1], pz - tri[k, 2]
    bx, by, bz = tri[k, 3], tri[k, 4], tri[k, 5]
    cx, cy, cz = tri[k, 6], tri[k, 7], tri[k, 8]
    d1 = bx * wx + by * wy + bz * wz
    d2 = cx * wx + cy * wy + cz * wz
    aa = bx * bx + by * by + bz * bz
    cc = cx * cx + cy * cy + cz * cz
    ac = bx * cx + by * cy + bz * cz
    u = (cc * d1 - ac * d2) * tri[k, _IGRAM]
    v = (aa * d2 - ac * d1) * tri[k, _IGRAM]
    h = tri[k, 9] * wx + tri[k, 10] * wy + tri[k, 11] * wz
    e = min(_segment_d2(wx, wy, wz, bx, by, bz, tri[k, _IAB]),
            _segment_d2(wx, wy, wz, cx, cy, cz, tri[k, _IAC]),
            _segment_d2(wx - bx, wy - by, wz - bz, cx - bx, cy - by, cz - bz, tri[k, _IBC]))
    inside = (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0)
    return h * h if inside else e


@numba.njit(cache=True, inline="always")
def _box_d2(box, node, px, py, pz):
    dx = max(box[node, 0] - px, 0.0, px - box[node, 3])
    dy = max(box[node, 1] - py, 0.0, py - box[node, 4])
    dz = max(box[node, 2] - pz, 0.0, pz - box[node, 5])
    return dx * dx + dy * dy + dz * dz


@numba.njit(cache=True)
def _morton_codes(points):
    n = points.shape[0]
    lo = np.empty(3)
    span = np.empty(3)
    for ax in range(3):
        lo[ax] = points[:, ax].min()
        span[ax] = max(points[:, ax].max() - lo[ax], 1e-300)
    codes = np.empty(n, np.uint64)
    for i in range(n):
        code = np.uint64(0)
        for ax in range(3):
            q = np.uint64(min(max((points[i, ax] - lo[ax]) / span[ax], 0.0), 1.0) * 2097151.0)
            for bit in range(21):
                code |= ((q >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + ax)
        codes[i] = code
    return codes


@numba.njit(cache=True, parallel=True)
def _closest(points, query_order, hint, tri, order, box, first, count, block, stack_size):
    n = points.shape[0]
    d2_out = np.empty(n)
    face_out = np.empty(n, np.int64)
    for b in numba.prange((n + block - 1) // block):
        stack = np.empty(stack_size, np.int64)
        previous = -1
        for j in range(b * block, min(n, (b + 1) * block)):
            i = query_order[j]
            px, py, pz = points[i, 0], points[i, 1], points[i, 2]
            # Two cheap upper bounds before the search: the face the sample came from, and the
            # previous (spatially adjacent) query's nearest face. Rows are leaf-table rows.
            best, best_row = np.inf, -1
            for row in (hint[i], previous):
                if row >= 0:
                    d = _triangle_d2(tri, row, px, py, pz)
                    if d < best:
                        best, best_row = d, row
            stack[0] = 0
            top = 1
            while top > 0:
                top -= 1
                node = stack[top]
                if _box_d2(box, node, px, py, pz) >= best:
                    continue
                if count[node] > 0:
                    for t in range(first[node], first[node] + count[node]):
                        d = _triangle_d2(tri, t, px, py, pz)
                        if d < best:
                            best, best_row = d, t
                else:
                    c = first[node]
                    dl = _box_d2(box, c, px, py, pz)
                    dr = _box_d2(box, c + 1, px, py, pz)
                    # Nearer child on top of the stack: the bound shrinks sooner.
                    near, far, dn, df = (c, c + 1, dl, dr) if dl < dr else (c + 1, c, dr, dl)
                    if df < best:
                        stack[top] = far
                        top += 1
                    if dn < best:
                        stack[top] = near
                        top += 1
            d2_out[i] = best
            face_out[i] = order[best_row]
            previous = best_row
    return d2_out, face_out


# Layout of one row of the per-node expansion table (one row per node keeps a node's data in
# two cache lines): centre, squared radius, summed area-weighted normal, symmetric part of the
# second moment (only it survives the contraction with d d^T and the trace).
_CX, _R2, _NX, _S00, _S11, _S22, _S01, _S02, _S12, _WIDTH = 0, 3, 4, 7, 8, 9, 10, 11, 12, 16


@numba.njit(cache=True)
def _expansions(leaf_tri, box, first, count, span):
    # Per node: area-weighted centroid c, the radius of the ball around c holding all of the
    # node's vertices, N = sum_t N_t (area-weighted normals) and M_ij = sum_t N_t,i (c_t - c)_j.
    m = box.shape[0]
    area = np.zeros(m)
    center = np.zeros((m, 3))
    normal = np.zeros((m, 3))
    moment = np.zeros((m, 3, 3))
    for node in range(m - 1, -1, -1):
        if count[node] > 0:
            acc = np.zeros(3)
            for t in range(first[node], first[node] + count[node]):
                nt = _half_cross(leaf_tri, t)
                a = math.sqrt(nt[0] ** 2 + nt[1] ** 2 + nt[2] ** 2)
                area[node] += a
                for ax in range(3):
                    normal[node, ax] += nt[ax]
                    acc[ax] += a * _centroid(leaf_tri, t, ax)
            for ax in range(3):
                center[node, ax] = (acc[ax] / area[node] if area[node] > 0.0
                                    else 0.5 * (box[node, ax] + box[node, 3 + ax]))
            for t in range(first[node], first[node] + count[node]):
                nt = _half_cross(leaf_tri, t)
                for j in range(3):
                    off = _centroid(leaf_tri, t, j) - center[node, j]
                    for i in range(3):
                        moment[node, i, j] += nt[i] * off
        else:
            c = first[node]
            area[node] = area[c] + area[c + 1]
            for ax in range(3):
                normal[node, ax] = normal[c, ax] + normal[c + 1, ax]
                center[node, ax] = (
                    (area[c] * center[c, ax] + area[c + 1] * center[c + 1, ax]) / area[node]
                    if area[node] > 0.0 else 0.5 * (box[node, ax] + box[node, 3 + ax]))
            # Shift each child's moment to the parent's centre.
            for k in (c, c + 1):
                for i in range(3):
                    for j in range(3):
                        moment[node, i, j] += moment[k, i, j] + normal[k, i] * (
                            center[k, j] - center[node, j])
    table = np.zeros((m, _WIDTH))
    for node in range(m):
        r2 = 0.0
        for t in range(span[node, 0], span[node, 1]):
            for corner in range(3):
                s = 0.0
                for ax in range(3):
                    x = leaf_tri[t, ax]
                    if corner > 0:
                        x += leaf_tri[t, 3 * corner + ax]
                    s += (x - center[node, ax]) ** 2
                r2 = max(r2, s)
        for ax in range(3):
            table[node, _CX + ax] = center[node, ax]
            table[node, _NX + ax] = normal[node, ax]
        table[node, _R2] = r2
        table[node, _S00] = moment[node, 0, 0]
        table[node, _S11] = moment[node, 1, 1]
        table[node, _S22] = moment[node, 2, 2]
        table[node, _S01] = 0.5 * (moment[node, 0, 1] + moment[node, 1, 0])
        table[node, _S02] = 0.5 * (moment[node, 0, 2] + moment[node, 2, 0])
        table[node, _S12] = 0.5 * (moment[node, 1, 2] + moment[node, 2, 1])
    return table


@numba.njit(cache=True, inline="always")
def _half_cross(tri, t):
    bx, by, bz = tri[t, 3], tri[t, 4], tri[t, 5]
    cx, cy, cz = tri[t, 6], tri[t, 7], tri[t, 8]
    return (0.5 * (by * cz - bz * cy), 0.5 * (bz * cx - bx * cz), 0.5 * (bx * cy - by * cx))


@numba.njit(cache=True, inline="always")
def _centroid(tri, t, ax):
    return tri[t, ax] + (tri[t, 3 + ax] + tri[t, 6 + ax]) / 3.0


@numba.njit(cache=True, inline="always")
def _atan2(y, x):
    # libm's atan2 is most of the cost of an exact solid angle; this odd minimax polynomial on
    # [0, 1] plus octant folding is within 6e-9 rad, far below what the 1/2 threshold can see.
    ax, ay = abs(x), abs(y)
    hi = max(ax, ay)
    if hi == 0.0:
        return 0.0
    a = min(ax, ay) / hi
    s = a * a
    r = a * (0.9999998863917312 + s * (-0.33332597052816043 + s * (0.19985906992285726 + s * (
        -0.14161230149688753 + s * (0.10498948191453555 + s * (-0.07234859864642727 + s * (
            0.03978123791931755 + s * (-0.014401360377364017 + s * 0.0024567240538656))))))))
    if ay > ax:
        r = 0.5 * math.pi - r
    if x < 0.0:
        r = math.pi - r
    return -r if y < 0.0 else r


@numba.njit(cache=True, inline="always")
def _solid_angle(tri, t, px, py, pz):
    # Van Oosterom and Strackee 1983: exact solid angle of a triangle seen from p.
    ax, ay, az = tri[t, 0] - px, tri[t, 1] - py, tri[t, 2] - pz
    bx, by, bz = ax + tri[t, 3], ay + tri[t, 4], az + tri[t, 5]
    cx, cy, cz = ax + tri[t, 6], ay + tri[t, 7], az + tri[t, 8]
    la = math.sqrt(ax * ax + ay * ay + az * az)
    lb = math.sqrt(bx * bx + by * by + bz * bz)
    lc = math.sqrt(cx * cx + cy * cy + cz * cz)
    det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
    if det == 0.0:
        # Degenerate, or p in the triangle's plane: no solid angle (atan2 would say +-2 pi).
        return 0.0
    den = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc
           + (ax * cx + ay * cy + az * cz) * lb + (bx * cx + by * cy + bz * cz) * la)
    return 2.0 * _atan2(det, den)


@numba.njit(cache=True, parallel=True)
def _winding(points, query_order, leaf_tri, first, count, table, beta, block, stack_size):
    n = points.shape[0]
    out = np.empty(n)
    beta2 = beta * beta
    for b in numba.prange((n + block - 1) // block):
        stack = np.empty(stack_size, np.int64)
        for j in range(b * block, min(n, (b + 1) * block)):
            i = query_order[j]
            px, py, pz = points[i, 0], points[i, 1], points[i, 2]
            w = 0.0
            stack[0] = 0
            top = 1
            while top > 0:
                top -= 1
                node = stack[top]
                e = table[node]
                dx = e[_CX] - px
                dy = e[_CX + 1] - py
                dz = e[_CX + 2] - pz
                r2 = dx * dx + dy * dy + dz * dz
                if r2 > beta2 * e[_R2]:
                    # Far node: Taylor expansion of (x - p)/|x - p|^3 about the node centre,
                    # integrated against the normals, to second order.
                    inv2 = 1.0 / r2
                    inv3 = inv2 * math.sqrt(inv2)
                    dmd = (e[_S00] * dx * dx + e[_S11] * dy * dy + e[_S22] * dz * dz
                           + 2.0 * (e[_S01] * dx * dy + e[_S02] * dx * dz + e[_S12] * dy * dz))
                    w += inv3 * (dx * e[_NX] + dy * e[_NX + 1] + dz * e[_NX + 2]
                                 + e[_S00] + e[_S11] + e[_S22] - 3.0 * dmd * inv2)
                elif count[node] > 0:
                    for t in range(first[node], first[node] + count[node]):
                        w += _solid_angle(leaf_tri, t, px, py, pz)
                else:
                    stack[top] = first[node]
                    stack[top + 1] = first[node] + 1
                    top += 2
            out[i] = w / (4.0 * math.pi)
    return out


# Strips at most this many limits long across a right triangle at most half a limit high
# have diagonals of at most one limit.
_STRIP = math.sqrt(3.0) / 2.0


@numba.njit(cache=True)
def _cut_plan(corners, t, limit):
    # How triangle t is cut, the same when counting and when cutting: into j x j triangles
    # similar to it (corner `apex` facing its longest edge), each kept whole (n1 == 0) or
    # halved at the foot of the apex's altitude, B + s (C - B), into two right triangles cut
    # in n1 and n2 strips across their long legs. Strips cut a sliver in pieces in proportion
    # to its length; halving it again and again makes them in proportion to its length squared.
    # Returns (apex, j, n1, n2, s, pieces); j = 0 for a long triangle of no area (no solid
    # angle, so no pieces). Counts are floats (np.ceil, not math.ceil, which gives integers):
    # a huge triangle against a small limit would overflow integers.
    longest, apex = -1.0, 0
    for k in range(3):
        e = 0.0
        for ax in range(3):
            e += (corners[t, (k + 2) % 3, ax] - corners[t, (k + 1) % 3, ax]) ** 2
        if e > longest:
            longest, apex = e, k
    length = math.sqrt(longest)
    if length <= limit:
        return apex, 1.0, 0.0, 0.0, 0.0, 1.0
    a, b, c = corners[t, apex], corners[t, (apex + 1) % 3], corners[t, (apex + 2) % 3]
    ux, uy, uz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    vx, vy, vz = c[0] - a[0], c[1] - a[1], c[2] - a[2]
    area2 = math.sqrt((uy * vz - uz * vy) ** 2 + (uz * vx - ux * vz) ** 2
                      + (ux * vy - uy * vx) ** 2)
    if area2 == 0.0:
        return apex, 0.0, 0.0, 0.0, 0.0, 0.0
    s = min(1.0, max(0.0, ((a[0] - b[0]) * (c[0] - b[0]) + (a[1] - b[1]) * (c[1] - b[1])
                           + (a[2] - b[2]) * (c[2] - b[2])) / longest))
    whole = np.ceil(length / limit)
    thin = max(1.0, np.ceil(area2 / length / (0.5 * limit)))
    n1 = max(1.0, np.ceil(s * length / thin / (_STRIP * limit)))
    n2 = max(1.0, np.ceil((1.0 - s) * length / thin / (_STRIP * limit)))
    if whole * whole <= thin * thin * (2.0 * n1 + 2.0 * n2 - 2.0):
        return apex, whole, 0.0, 0.0, s, whole * whole
    return apex, thin, n1, n2, s, thin * thin * (2.0 * n1 + 2.0 * n2 - 2.0)


@numba.njit(cache=True, parallel=True)
def _piece_counts(corners, limit):
    counts = np.empty(corners.shape[0])
    for t in numba.prange(corners.shape[0]):
        counts[t] = _cut_plan(corners, t, limit)[5]
    return counts


@numba.njit(cache=True, inline="always")
def _strips(out, o, tip, q, r, n):
    # Right triangle (tip, q, r), its short leg q-r, in n strips parallel to that leg; each
    # piece winds as the triangle does.
    for i in range(n):
        f0, f1 = i / n, (i + 1) / n
        k = o + max(0, 2 * i - 1)
        for ax in range(3):
            dq, dr = q[ax] - tip[ax], r[ax] - tip[ax]
            x0, x1 = tip[ax] + f0 * dq, tip[ax] + f1 * dq
            y0, y1 = tip[ax] + f0 * dr, tip[ax] + f1 * dr
            out[k, 0, ax], out[k, 1, ax], out[k, 2, ax] = x0, x1, y1
            if i > 0:
                out[k + 1, 0, ax], out[k + 1, 1, ax], out[k + 1, 2, ax] = x0, y1, y0
    return o + 2 * n - 1


@numba.njit(cache=True, parallel=True)
def _cut_into_pieces(corners, limit, starts):
    out = np.empty((starts[-1], 3, 3))
    for t in numba.prange(corners.shape[0]):
        apex, jf, n1f, n2f, s, _ = _cut_plan(corners, t, limit)
        j, n1, n2 = int(jf), int(n1f), int(n2f)
        a, b, c = corners[t, apex], corners[t, (apex + 1) % 3], corners[t, (apex + 2) % 3]
        # Rows: one small triangle's apex and the two ends of its long edge, then the foot.
        small = np.empty((4, 3))
        o = starts[t]
        for u in range(j):
            for v in range(j - u):
                for flip in range(2 if u + v <= j - 2 else 1):
                    # Upright (u, v), (u+1, v), (u, v+1); turned: (u+1, v+1), (u, v+1),
                    # (u+1, v), the upright one turned half round, so its apex is first too.
                    sign = -1.0 if flip else 1.0
                    for ax in range(3):
                        step_b, step_c = (b[ax] - a[ax]) / j, (c[ax] - a[ax]) / j
                        small[0, ax] = a[ax] + (u + flip) * step_b + (v + flip) * step_c
                        small[1, ax] = small[0, ax] + sign * step_b
                        small[2, ax] = small[0, ax] + sign * step_c
                    if n1 == 0:
                        out[o] = small[:3]
                        o += 1
                        continue
                    for ax in range(3):
                        small[3, ax] = small[1, ax] + s * (small[2, ax] - small[1, ax])
                    o = _strips(out, o, small[1], small[3], small[0], n1)
                    o = _strips(out, o, small[2], small[0], small[3], n2)
    return out


@numba.njit(cache=True, parallel=True)
def _in_other_boxes(points, query_order, owner, lo, hi, order, box, first, count, block,
                    stack_size):
    n = points.shape[0]
    out = np.zeros(n, np.bool_)
    for b in numba.prange((n + block - 1) // block):
        stack = np.empty(stack_size, np.int64)
        for j in range(b * block, min(n, (b + 1) * block)):
            i = query_order[j]
            px, py, pz = points[i, 0], points[i, 1], points[i, 2]
            stack[0] = 0
            top = 1
            while top > 0 and not out[i]:
                top -= 1
                node = stack[top]
                if _box_d2(box, node, px, py, pz) > 0.0:
                    continue
                if count[node] > 0:
                    for t in range(first[node], first[node] + count[node]):
                        k = order[t]
                        if (k != owner[i] and lo[k, 0] <= px and px <= hi[k, 0]
                                and lo[k, 1] <= py and py <= hi[k, 1]
                                and lo[k, 2] <= pz and pz <= hi[k, 2]):
                            out[i] = True
                            break
                else:
                    stack[top] = first[node]
                    stack[top + 1] = first[node] + 1
                    top += 2
    return out


@numba.njit(cache=True, parallel=True)
def _rounded_boxes_holding_others(lo, hi, centre, radius2, query_order, points, owner, order,
                                  box, first, count, block, stack_size):
    n = centre.shape[0]
    out = np.zeros(n, np.bool_)
    for b in numba.prange((n + block - 1) // block):
        stack = np.empty(stack_size, np.int64)
        for j in range(b * block, min(n, (b + 1) * block)):
            i = query_order[j]
            cx, cy, cz = centre[i, 0], centre[i, 1], centre[i, 2]
            stack[0] = 0
            top = 1
            while top > 0 and not out[i]:
                top -= 1
                node = stack[top]
                if _box_d2(box, node, cx, cy, cz) > radius2[i]:
                    continue
                if count[node] > 0:
                    for t in range(first[node], first[node] + count[node]):
                        k = order[t]
                        px, py, pz = points[k, 0], points[k, 1], points[k, 2]
                        dx, dy, dz = px - cx, py - cy, pz - cz
                        if (owner[k] != i and dx * dx + dy * dy + dz * dz <= radius2[i]
                                and lo[i, 0] <= px and px <= hi[i, 0]
                                and lo[i, 1] <= py and py <= hi[i, 1]
                                and lo[i, 2] <= pz and pz <= hi[i, 2]):
                            out[i] = True
                            break
                else:
                    stack[top] = first[node]
                    stack[top + 1] = first[node] + 1
                    top += 2
    return out


@numba.njit(cache=True, parallel=True)
def _winding_at_corners(corners, faces, face_starts, corner_starts, tri):
    out = np.empty(corners.shape[0])
    for g in numba.prange(len(corner_starts) - 1):
        c0, c1 = corner_starts[g], corner_starts[g + 1]
        f0, f1 = face_starts[g], face_starts[g + 1]
        # The faces around each corner, and their corners after and before it: those of
        # corner c0 + k from first[k] to first[k + 1].
        first = np.zeros(c1 - c0 + 1, np.int64)
        for t in range(f0, f1):
            for j in range(3):
                first[faces[t, j] - c0 + 1] += 1
        for k in range(c1 - c0):
            first[k + 1] += first[k]
        filled = first[:-1].copy()
        around = np.empty(3 * (f1 - f0), np.int64)
        after = np.empty(3 * (f1 - f0), np.int64)
        before = np.empty(3 * (f1 - f0), np.int64)
        for t in range(f0, f1):
            for j in range(3):
                r = filled[faces[t, j] - c0]
                around[r], after[r], before[r] = t, faces[t, (j + 1) % 3], faces[t, (j + 2) % 3]
                filled[faces[t, j] - c0] += 1
        # Closed: from each corner to each next one as many edges as back. An edge with too
        # few back shows at the corner it leaves.
        closed = True
        for k in range(c1 - c0):
            for r in range(first[k], first[k + 1]):
                balance = 0
                for q in range(first[k], first[k + 1]):
                    balance += int(after[q] == after[r]) - int(before[q] == after[r])
                closed = closed and balance == 0
        for i in range(c0, c1):
            if not closed:
                out[i] = np.nan
                continue
            px, py, pz = corners[i, 0], corners[i, 1], corners[i, 2]
            # The way out of the group at p: the normal of the faces around it, by area.
            dx, dy, dz = 0.0, 0.0, 0.0
            for r in range(first[i - c0], first[i - c0 + 1]):
                t = around[r]
                dx += tri[t, 4] * tri[t, 8] - tri[t, 5] * tri[t, 7]
                dy += tri[t, 5] * tri[t, 6] - tri[t, 3] * tri[t, 8]
                dz += tri[t, 3] * tri[t, 7] - tri[t, 4] * tri[t, 6]
            # Every other corner clearly on one side of the plane square to that through p
            # (beyond the rounding of its place, and farther than a corner within rounding
            # of p): then the other side is outside the group's hull.
            low, high, size = np.inf, -np.inf, 0.0
            for k in range(c0, c1):
                if k != i:
                    ex, ey, ez = corners[k, 0] - px, corners[k, 1] - py, corners[k, 2] - pz
                    h = ex * dx + ey * dy + ez * dz
                    low, high = min(low, h), max(high, h)
                    size = max(size, abs(ex) + abs(ey) + abs(ez))
            length = math.sqrt(dx * dx + dy * dy + dz * dz)
            below, above = high < -1e-9 * size * length, low > 1e-9 * size * length
            w = 0.0
            if length > 0.0 and (below or above):
                # From p + e u, u the unit normal on the empty side, as e goes to 0: each face
                # around p is a wedge seen from its tip, the others as from p.
                sign = 1.0 if below else -1.0
                ux, uy, uz = sign * dx / length, sign * dy / length, sign * dz / length
                for r in range(first[i - c0], first[i - c0 + 1]):
                    w -= _wedge_angle(corners, after[r], before[r], px, py, pz, ux, uy, uz)
            else:
                for t in range(f0, f1):
                    w += _solid_angle(tri, t, px, py, pz)
            out[i] = w / (4.0 * math.pi)
    return out


@numba.njit(cache=True, parallel=True)
def _winding_of_groups(points, group, face_starts, tri):
    out = np.empty(points.shape[0])
    for i in numba.prange(points.shape[0]):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        w = 0.0
        for t in range(face_starts[group[i]], face_starts[group[i] + 1]):
            w += _solid_angle(tri, t, px, py, pz)
        out[i] = w / (4.0 * math.pi)
    return out


@numba.njit(cache=True, inline="always")
def _wedge_angle(corners, b, c, px, py, pz, ux, uy, uz):
    # The solid angle of the triangle p, corners b, c (in its order), seen from p + e u as e
    # goes to 0: Van Oosterom and Strackee's formula with -u for p (its length cancels).
    bx, by, bz = corners[b, 0] - px, corners[b, 1] - py, corners[b, 2] - pz
    cx, cy, cz = corners[c, 0] - px, corners[c, 1] - py, corners[c, 2] - pz
    lb = math.sqrt(bx * bx + by * by + bz * bz)
    lc = math.sqrt(cx * cx + cy * cy + cz * cz)
    det = -(ux * (by * cz - bz * cy) + uy * (bz * cx - bx * cz) + uz * (bx * cy - by * cx))
    den = (lb * lc - (ux * bx + uy * by + uz * bz) * lc - (ux * cx + uy * cy + uz * cz) * lb
           + (bx * cx + by * cy + bz * cz))
    return 2.0 * _atan2(det, den)


@numba.njit(cache=True, inline="always")
def _cross_of(vertices, o, p, r):
    # Twice the vector area of the triangle o, p, r, from corner o: exact far from the origin.
    ax = vertices[p, 0] - vertices[o, 0]
    ay = vertices[p, 1] - vertices[o, 1]
    az = vertices[p, 2] - vertices[o, 2]
    bx = vertices[r, 0] - vertices[o, 0]
    by = vertices[r, 1] - vertices[o, 1]
    bz = vertices[r, 2] - vertices[o, 2]
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


@numba.njit(cache=True, inline="always")
def _newell(vertices, corners):
    # The polygon's normal, twice its vector area: the sum of its fan's crosses.
    nx, ny, nz = 0.0, 0.0, 0.0
    for k in range(1, corners.shape[0] - 1):
        cx, cy, cz = _cross_of(vertices, corners[0], corners[k], corners[k + 1])
        nx, ny, nz = nx + cx, ny + cy, nz + cz
    return nx, ny, nz


@numba.njit(cache=True)
def _folded(vertices, polygons, pattern):
    # Whether a triangle of each polygon's ``pattern`` faces against the polygon's normal
    # (Newell's), beyond rounding. NaN compares false, as do corners that are no vertex:
    # such a polygon keeps its pattern.
    count, n = polygons.shape
    folded = np.zeros(count, np.bool_)
    for q in range(count):
        corners = polygons[q]
        valid = True
        for k in range(n):
            valid = valid and 0 <= corners[k] < vertices.shape[0]
        if not valid:
            continue
        nx, ny, nz = _newell(vertices, corners)
        size = 0.0
        for t in range(pattern.shape[0]):
            cx, cy, cz = _cross_of(vertices, corners[pattern[t, 0]], corners[pattern[t, 1]],
                                   corners[pattern[t, 2]])
            size += math.sqrt(cx * cx + cy * cy + cz * cz)
        bound = -_FOLD * size * math.sqrt(nx * nx + ny * ny + nz * nz)
        for t in range(pattern.shape[0]):
            cx, cy, cz = _cross_of(vertices, corners[pattern[t, 0]], corners[pattern[t, 1]],
                                   corners[pattern[t, 2]])
            folded[q] = folded[q] or cx * nx + cy * ny + cz * nz < bound
    return folded


@numba.njit(cache=True, inline="always")
def _turn(x, y, a, b, c):
    # Twice the signed area of the triangle of points a, b, c: positive counter-clockwise.
    return (x[b] - x[a]) * (y[c] - y[a]) - (y[b] - y[a]) * (x[c] - x[a])


@numba.experimental.jitclass([("cut", numba.boolean[:]), ("members", numba.int64[:]),
                               ("starts", numba.int64[:]), ("cell", numba.int64[:]),
                               ("side", numba.int64), ("x0", numba.float64),
                               ("y0", numba.float64), ("width", numba.float64),
                               ("height", numba.float64)])
class _CornerGrid:
    """A polygon's corners (in its plane, ``x``, ``y``) in a grid of about one cell per
    corner, and which of them are cut off: an ear is tested against the corners near it
    only, not every corner left (a 100 000-corner star took 20 s; 3.1 s with the grid).
    Made once for all the polygons of ``n`` corners, and filled for each in turn."""

    def __init__(self, n):
        self.side = max(1, int(math.sqrt(n)))
        self.cut = np.zeros(n, np.bool_)
        self.cell = np.empty(n, np.int64)
        self.starts = np.zeros(self.side * self.side + 1, np.int64)
        self.members = np.empty(n, np.int64)
        self.x0, self.y0, self.width, self.height = 0.0, 0.0, 1.0, 1.0

    def fill(self, x, y):
        n = len(self.cut)
        self.x0, self.y0 = x[:n].min(), y[:n].min()
        self.width = max(x[:n].max() - self.x0, 1e-300) / self.side
        self.height = max(y[:n].max() - self.y0, 1e-300) / self.side
        self.cut[:] = False
        self.starts[:] = 0
        for k in range(n):
            self.cell[k] = self.row(y[k]) * self.side + self.column(x[k])
            self.starts[self.cell[k] + 1] += 1
        for j in range(self.side * self.side):
            self.starts[j + 1] += self.starts[j]
        for k in range(n):  # each cell's corners in order, its start moved along meanwhile
            self.members[self.starts[self.cell[k]]] = k
            self.starts[self.cell[k]] += 1
        for j in range(self.side * self.side, 0, -1):  # and back
            self.starts[j] = self.starts[j - 1]
        self.starts[0] = 0

    def column(self, value):
        return _clamped((value - self.x0) / self.width, self.side)

    def row(self, value):
        return _clamped((value - self.y0) / self.height, self.side)


@numba.njit(cache=True, inline="always")
def _clamped(place, side):
    # In floating point first: int() of NaN or of a huge number is undefined.
    if not place > 0.0:
        return 0
    return side - 1 if place >= side - 1 else int(place)


@numba.njit(cache=True)
def _no_corner_in(grid, x, y, a, at, c, grow, tolerance, size):
    """Whether no corner left but ``a``, ``at`` and ``c`` (other than at their places) lies
    in the ear ``a``, ``at``, ``c`` or on its edges, within ``tolerance`` (twice an area).

    A corner passes within the tolerance where each barycentric coordinate is at least
    ``-grow`` (the tolerance over twice the ear's area): in the ear grown to the corners
    A + grow (2A - B - C) and their like, whose box (grown a little more, and with a margin,
    for rounding) holds every corner the test could find.
    """
    low_x, high_x, low_y, high_y = np.inf, -np.inf, np.inf, -np.inf
    # Grown a little more: the turns tested round off by about 1e-16 of the size squared,
    # 1e-7 of the tolerance.
    grow *= 1.0 + 1e-5
    for p, q, r in ((a, at, c), (at, c, a), (c, a, at)):
        gx = x[p] + grow * (2.0 * x[p] - x[q] - x[r])
        gy = y[p] + grow * (2.0 * y[p] - y[q] - y[r])
        low_x, high_x = min(low_x, gx), max(high_x, gx)
        low_y, high_y = min(low_y, gy), max(high_y, gy)
    margin = 1e-12 * size
    for row in range(grid.row(low_y - margin), grid.row(high_y + margin) + 1):
        for column in range(grid.column(low_x - margin), grid.column(high_x + margin) + 1):
            cell = row * grid.side + column
            for m in range(grid.starts[cell], grid.starts[cell + 1]):
                k = grid.members[m]
                if grid.cut[k] or k == a or k == at or k == c:
                    continue
                if ((x[k] == x[a] and y[k] == y[a]) or (x[k] == x[c] and y[k] == y[c])
                        or (x[k] == x[at] and y[k] == y[at])):
                    continue
                # A corner inside the ear, or on its edge, is cut by its new side.
                if (_turn(x, y, a, at, k) >= -tolerance and _turn(x, y, at, c, k) >= -tolerance
                        and _turn(x, y, c, a, k) >= -tolerance):
                    return False
    return True


@numba.njit(cache=True)
def _clip_ears(vertices, polygons):
    # Each polygon's triangles, cut ear by ear in its plane: through its first corner, square
    # to Newell's normal, with axes u, w such that it runs counter-clockwise.
    count, n = polygons.shape
    out = np.empty((count, n - 2, 3), np.int64)
    x, y = np.empty(n), np.empty(n)
    grid = _CornerGrid(n)
    before, after = np.empty(n, np.int64), np.empty(n, np.int64)
    for q in range(count):
        corners = polygons[q]
        nx, ny, nz = _newell(vertices, corners)
        length = math.sqrt(nx * nx + ny * ny + nz * nz)
        nx, ny, nz = nx / length, ny / length, nz / length
        # u: square to the normal and to the axis the normal is least along.
        if abs(nx) <= abs(ny) and abs(nx) <= abs(nz):
            ux, uy, uz = 0.0, nz, -ny
        elif abs(ny) <= abs(nz):
            ux, uy, uz = -nz, 0.0, nx
        else:
            ux, uy, uz = ny, -nx, 0.0
        length = math.sqrt(ux * ux + uy * uy + uz * uz)
        ux, uy, uz = ux / length, uy / length, uz / length
        wx, wy, wz = ny * uz - nz * uy, nz * ux - nx * uz, nx * uy - ny * ux
        reach = 0.0
        for k in range(n):
            dx = vertices[corners[k], 0] - vertices[corners[0], 0]
            dy = vertices[corners[k], 1] - vertices[corners[0], 1]
            dz = vertices[corners[k], 2] - vertices[corners[0], 2]
            x[k], y[k] = dx * ux + dy * uy + dz * uz, dx * wx + dy * wy + dz * wz
            reach = max(reach, x[k] * x[k] + y[k] * y[k])
            before[k], after[k] = (k - 1) % n, (k + 1) % n
        tolerance = _FOLD * reach
        grid.fill(x, y)
        made, left, at, tried = 0, n, 0, 0
        while left > 3 and tried < left:
            a, c = before[at], after[at]
            turn = _turn(x, y, a, at, c)
            # A corner on the line of its neighbours is cut off as it is: a triangle of no
            # area, which leaves the outline as it was.
            ear = abs(turn) <= tolerance
            if turn > tolerance:
                ear = _no_corner_in(grid, x, y, a, at, c, tolerance / turn, tolerance,
                                    math.sqrt(reach))
            if ear:
                out[q, made, 0], out[q, made, 1] = corners[a], corners[at]
                out[q, made, 2] = corners[c]
                made += 1
                after[a], before[c] = c, a
                grid.cut[at] = True
                left -= 1
                at, tried = a, 0
            else:
                at = c
                tried += 1
        # What is left: the last triangle, or, where no corner is an ear (a polygon that
        # crosses itself), a fan.
        while made < n - 2:
            out[q, made, 0], out[q, made, 1] = corners[at], corners[after[at]]
            out[q, made, 2] = corners[after[after[at]]]
            after[at] = after[after[at]]
            made += 1
    return out


@numba.njit(cache=True)
def _edges_in_order(ends, places):
    count = ends.shape[0] * 3
    low = np.empty(count, np.int64)
    high = np.empty(count, np.int64)
    for f in range(ends.shape[0]):
        for k in range(3):
            a, b = ends[f, k], ends[f, (k + 1) % 3]
            low[3 * f + k], high[3 * f + k] = min(a, b), max(a, b)
    # By the lower end (counting), then each place's few edges by the higher one.
    place = np.zeros(places + 1, np.int64)
    for e in range(count):
        place[low[e] + 1] += 1
    for p in range(places):
        place[p + 1] += place[p]
    fill = place[:-1].copy()
    order = np.empty(count, np.int64)
    for e in range(count):
        order[fill[low[e]]] = e
        fill[low[e]] += 1
    starts = np.empty(count, np.int64)
    runs = 0
    for p in range(places):
        s, t = place[p], place[p + 1]
        if t - s > 16:
            order[s:t] = order[s:t][np.argsort(high[order[s:t]], kind="mergesort")]
        else:
            for i in range(s + 1, t):  # insertion: a place has 6 edges or so
                e = order[i]
                j = i
                while j > s and high[order[j - 1]] > high[e]:
                    order[j] = order[j - 1]
                    j -= 1
                order[j] = e
        for i in range(s, t):
            if i == s or high[order[i]] != high[order[i - 1]]:
                starts[runs] = i
                runs += 1
    return order, starts[:runs]


@numba.njit(cache=True)
def _root(parent, x):
    while parent[x] != x:
        parent[x] = parent[parent[x]]  # path halving
        x = parent[x]
    return x


@numba.njit(cache=True)
def _linked_parts(count, first, second):
    parent = np.arange(count)
    for i in range(len(first)):
        a, b = _root(parent, first[i]), _root(parent, second[i])
        # The lower index is the root: a part's root is its first item.
        if a < b:
            parent[b] = a
        elif b < a:
            parent[a] = b
    label = np.empty(count, np.int64)
    parts = 0
    for x in range(count):
        r = _root(parent, x)
        if r == x:
            label[x] = parts
            parts += 1
        else:
            label[x] = label[r]
    return label, parts
