"""Top-down binned SAH BVH builder (Wald 2007), vectorised level by level.

The tree is built breadth-first: every node of one level is binned, swept and
split at once with numpy, so the only Python loops run over levels, axes and
bins, never over nodes or triangles. Per node and axis the triangle centroids
are binned into equal slices of the node's centroid bounds; a sweep over the
bins gives the box and count on either side of every bin plane, and the plane
with the lowest surface area heuristic

    C_split = C_node * A + C_tri * (A_L * N_L + A_R * N_R)

(areas unnormalised, so the test needs no division) is compared with the leaf
cost C_tri * N * A. Costs default to the paper's GPU platform: node 1,
triangle 1.

Triangle references live in one array ordered by node; a split is a stable
partition of the node's range, so leaves end up owning contiguous ranges of
``prim_index`` without any sorting.
"""

from __future__ import annotations

from time import perf_counter

import numpy as np

from .bvh import BVH, MAX_DEPTH, sah_cost

_F32_MAX = float(np.finfo(np.float32).max)
_REDUCEAT_MIN_SEGMENT = 16


def triangle_bounds(vertices: np.ndarray, faces: np.ndarray):
    """Boxes and box centroids of the triangles whose vertices are all finite.

    Returns ``(ids, tri)``: the kept triangle ids (uint32) and a float32 table
    (9, M) with rows ``lo xyz, hi xyz, centroid xyz``. Degenerate triangles
    simply get thin or point boxes.
    """
    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces).astype(np.intp, copy=False)
    finite = np.isfinite(v).all(axis=1)[f].all(axis=1)
    ids = np.flatnonzero(finite)
    corner = [f[ids, j] for j in range(3)]
    tri = np.empty((9, ids.shape[0]), np.float32)
    for k in range(3):
        p = v[:, k]
        a, b, c = p[corner[0]], p[corner[1]], p[corner[2]]
        np.minimum(np.minimum(a, b, out=tri[k]), c, out=tri[k])
        np.maximum(np.maximum(a, b, out=tri[3 + k]), c, out=tri[3 + k])
    np.multiply(tri[:3], np.float32(0.5), out=tri[6:])
    tri[6:] += tri[3:6] * np.float32(0.5)
    return ids.astype(np.uint32), tri


def half_area(box: np.ndarray, dtype=np.float64) -> np.ndarray:
    """Half surface area xy + z(x + y) of boxes stored as rows (6, ...): lo xyz, hi xyz."""
    e = (box[3:] - box[:3]).astype(dtype, copy=False)
    area = e[0] * e[1]
    area += e[2] * (e[0] + e[1])
    return area


def bin_classes(bins: int) -> np.ndarray:
    """Bin counts on offer: powers of two below ``bins``, then ``bins``.

    A node is binned with the smallest class not below half its triangle
    count, so small nodes are not swept over mostly empty bins. On
    crytek_sponza and lego the SAH cost stays within 0.01 % of 32 bins
    everywhere, for about half the build time.
    """
    return np.unique(np.minimum(2 ** np.arange(1, max(int(bins - 1).bit_length(), 1) + 1), bins))


def _segment_bounds(rows: np.ndarray, seg: np.ndarray, off: np.ndarray):
    """Min and max of each row over the node segments (sorted ``seg``, starts ``off``).

    ``reduceat`` is fast for long segments, the local scatter of ``ufunc.at``
    for many short ones.
    """
    n = off.shape[0]
    if rows.shape[1] >= _REDUCEAT_MIN_SEGMENT * n:
        return np.minimum.reduceat(rows, off, axis=1), np.maximum.reduceat(rows, off, axis=1)
    lo = np.full((rows.shape[0], n), np.inf, np.float32)
    hi = np.full((rows.shape[0], n), -np.inf, np.float32)
    for k in range(rows.shape[0]):
        np.minimum.at(lo[k], seg, rows[k])
        np.maximum.at(hi[k], seg, rows[k])
    return lo, hi


def _area_dtype(lo: np.ndarray, hi: np.ndarray, n: int):
    """float32 for the sweep's areas and costs (half the memory traffic) unless the
    scene's extent could overflow or underflow them, then float64."""
    extent = float(np.max(hi.astype(np.float64) - lo))
    return np.float32 if 1e-12 < extent and 3.0 * extent * extent * n < 1e36 else np.float64


def _sweep(blk: np.ndarray, counts: np.ndarray, total: np.ndarray, limit: int, dtype):
    """Best bin plane of every (node, axis) column of one bin class.

    ``blk`` holds the bin boxes (6, nb, S), ``counts`` the bin counts (nb, S)
    and ``total`` each column's triangles (S,). Plane ``i`` puts bins ``0..i``
    on the left; it is valid when both sides hold triangles and neither more
    than ``limit``. Returns the cost A_L N_L + A_R N_R of the best plane (inf
    where none is valid), its index, its N_L, and the box of all bins (6, S).
    """
    nb, s = blk.shape[1], blk.shape[2]
    left = np.empty((6, nb - 1, s), np.float32)
    right = np.empty_like(left)
    n_left = np.empty((nb - 1, s), np.int64)
    left[:, 0] = blk[:, 0]
    right[:, -1] = blk[:, -1]
    n_left[0] = counts[0]
    for i in range(1, nb - 1):
        j = nb - 2 - i
        np.minimum(left[:3, i - 1], blk[:3, i], out=left[:3, i])
        np.maximum(left[3:, i - 1], blk[3:, i], out=left[3:, i])
        np.minimum(right[:3, j + 1], blk[:3, j + 1], out=right[:3, j])
        np.maximum(right[3:, j + 1], blk[3:, j + 1], out=right[3:, j])
        np.add(n_left[i - 1], counts[i], out=n_left[i])
    whole = np.concatenate([np.minimum(left[:3, -1], blk[:3, -1]), np.maximum(left[3:, -1], blk[3:, -1])])
    with np.errstate(invalid="ignore", over="ignore"):
        cost = half_area(left, dtype) * n_left.astype(dtype)
        cost += half_area(right, dtype) * (total - n_left).astype(dtype)
    allowed = (n_left >= np.maximum(total - limit, 1)) & (n_left <= np.minimum(total - 1, limit))
    cost[~allowed] = np.inf
    best = np.argmin(cost, axis=0)
    cols = np.arange(s)
    return cost[best, cols], best, n_left[best, cols], whole


def _binned_splits(tri, cnt, cmin, cmax, classes: np.ndarray, limit: int, dtype):
    """Binned SAH for every node of a level at once.

    ``tri`` holds the references ordered by node, ``cnt`` per node. Returns
    per node the best plane's cost A_L N_L + A_R N_R (inf if none), its axis,
    N_L and last cell on the left, and the node's box (6, n); and per
    reference its cell on every axis (3, R). References right of the plane
    are those whose cell on the chosen axis lies beyond that last cell.
    """
    n = cnt.shape[0]
    cls = np.minimum(np.searchsorted(classes, (cnt + 1) // 2), classes.shape[0] - 1)
    nb = classes[cls]

    ext = cmax.astype(np.float64) - cmin
    with np.errstate(divide="ignore"):
        scale = np.minimum(np.where(ext > 0, nb / ext, 0.0), _F32_MAX).astype(np.float32)
    with np.errstate(invalid="ignore", over="ignore"):
        t = (tri[6:] - np.repeat(cmin, cnt, axis=1)) * np.repeat(scale, cnt, axis=1)
    np.fmin(t, np.repeat((nb - 1).astype(np.float32), cnt), out=t)

    # Class c owns a block of cells laid out (bin, node, axis), so its sweep
    # runs along whole rows of 3 * members[c] columns.
    members = np.bincount(cls, minlength=classes.shape[0])
    first_member = np.cumsum(members) - members
    block_size = classes * 3 * members
    block_base = np.cumsum(block_size) - block_size
    order = np.argsort(cls, kind="stable")
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n) - first_member[cls[order]]
    stride = 3 * members[cls]
    base = block_base[cls] + 3 * rank + np.arange(3)[:, None]
    cell = t.astype(np.int64)
    cell *= np.repeat(stride, cnt)
    cell += np.repeat(base, cnt, axis=1)

    n_cells = int(block_size.sum())
    counts = np.bincount(cell.ravel(), minlength=n_cells)
    bounds = np.empty((6, n_cells), np.float32)
    bounds[:3] = np.inf
    bounds[3:] = -np.inf
    for axis in range(3):
        for k in range(3):
            np.minimum.at(bounds[k], cell[axis], tri[k])
            np.maximum.at(bounds[3 + k], cell[axis], tri[3 + k])

    cost = np.empty((n, 3), dtype)
    plane = np.empty((n, 3), np.int64)
    n_left = np.empty((n, 3), np.int64)
    box = np.empty((6, n), np.float32)
    for c in np.flatnonzero(members):
        nbins, m = int(classes[c]), int(members[c])
        cells = slice(int(block_base[c]), int(block_base[c] + block_size[c]))
        nodes = order[first_member[c]:first_member[c] + m]
        c_cost, c_plane, c_left, whole = _sweep(bounds[:, cells].reshape(6, nbins, 3 * m),
                                                counts[cells].reshape(nbins, 3 * m),
                                                np.repeat(cnt[nodes], 3), limit, dtype)
        cost[nodes] = c_cost.reshape(m, 3)
        plane[nodes] = c_plane.reshape(m, 3)
        n_left[nodes] = c_left.reshape(m, 3)
        box[:, nodes] = whole[:, ::3]
    axis = np.argmin(cost, axis=1)
    rows = np.arange(n)
    threshold = base[axis, rows] + plane[rows, axis] * stride
    return cost[rows, axis].astype(np.float64), axis, threshold, n_left[rows, axis], box, cell


def _median_sides(centroid, seg, cnt, cmin, cmax, median):
    """Object-median split of the nodes flagged ``median`` along their widest centroid axis.

    The fallback where binning finds no plane (coincident centroids) or none
    within the depth budget: it halves by index, so it always makes progress.
    Returns the references of those nodes and whether each goes right.
    """
    refs = np.flatnonzero(np.repeat(median, cnt))
    rseg = seg[refs]
    widest = np.argmax(cmax - cmin, axis=0)
    order = np.lexsort((centroid[widest[rseg], refs], rseg))
    sizes = cnt[median]
    rank = np.arange(refs.shape[0]) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    goes_right = np.empty(refs.shape[0], bool)
    goes_right[order] = rank >= np.repeat(sizes // 2, sizes)
    return refs, goes_right


def _partition(side, n_left, n_right):
    """Gather order of the references of split nodes after a stable partition.

    ``side`` is 0 (left), 1 (right) or 2 (in a leaf) per reference;
    ``n_left``/``n_right`` list the split nodes in order. Each one's
    references become its left child's, then its right child's, keeping their
    previous order.
    """
    left_refs = np.flatnonzero(side == 0)
    right_refs = np.flatnonzero(side == 1)
    perm = np.empty(left_refs.shape[0] + right_refs.shape[0], np.int64)
    perm[np.arange(left_refs.shape[0]) + np.repeat(np.cumsum(n_right) - n_right, n_left)] = left_refs
    perm[np.arange(right_refs.shape[0]) + np.repeat(np.cumsum(n_left), n_right)] = right_refs
    return perm


def _empty_bvh(n_triangles: int) -> BVH:
    """A lone empty leaf with a zero box: the tree over no triangles."""
    z = np.zeros((1, 3), np.float32)
    return BVH(lo=z, hi=z.copy(), left=np.full(1, -1, np.int32), right=np.full(1, -1, np.int32),
               first=np.zeros(1, np.int32), count=np.zeros(1, np.int32),
               prim_index=np.zeros(0, np.uint32), n_triangles=n_triangles)


def start_build(vertices, faces, leaf_max: int, max_depth: int):
    """What every builder does first: (n_triangles, ids, tri) of the triangles with finite
    vertices (triangle_bounds), after checking that they can fit a tree of ``max_depth``
    levels with leaves of at most ``leaf_max``."""
    n_triangles = int(np.shape(faces)[0])
    ids, tri = triangle_bounds(vertices, faces)
    n_refs = ids.shape[0]
    if max_depth < 62 and n_refs > leaf_max * 2 ** max_depth:
        raise ValueError(
            f"{n_refs} triangles cannot fit a BVH of depth <= {max_depth} with <= {leaf_max} triangles "
            f"per leaf (at most {leaf_max * 2 ** max_depth}); raise max_depth or max_leaf_size")
    return n_triangles, ids, tri


def empty_build(n_triangles: int, progress=None):
    """(bvh, depth) of a build with no triangle to place: the empty root."""
    if progress is not None:
        progress(0, 0)
    return _empty_bvh(n_triangles), 0


def build_sah(vertices, faces, *, max_leaf_size: int = 8, bins: int = 32, max_depth: int = MAX_DEPTH,
              node_cost: float = 1.0, triangle_cost: float = 1.0, progress=None) -> BVH:
    """Build a BVH over triangles ``faces`` (M, 3) of ``vertices`` (V, 3) with binned SAH.

    A node becomes a leaf when it holds one triangle, or at most
    ``max_leaf_size`` and the SAH prefers a leaf; larger nodes are always
    split. Planes whose larger side could not be finished within
    ``max_depth`` levels are not considered; where no allowed plane exists an
    object-median split is used. Triangles with non-finite vertices are left
    out (``BVH.excluded``). ``progress(done, total)`` is called once per level
    with the number of triangles placed in leaves so far.
    """
    t0 = perf_counter()
    options = dict(max_leaf_size=int(max_leaf_size), bins=int(bins), max_depth=int(max_depth),
                   node_cost=float(node_cost), triangle_cost=float(triangle_cost))
    leaf_max, max_depth = options["max_leaf_size"], options["max_depth"]
    if leaf_max < 1 or options["bins"] < 2 or max_depth < 0:
        raise ValueError(f"build_sah needs max_leaf_size >= 1, bins >= 2 and max_depth >= 0, got {options}")

    n_triangles, ids, tri = start_build(vertices, faces, leaf_max, max_depth)
    if ids.shape[0] == 0:
        bvh, depth = empty_build(n_triangles, progress)
    else:
        bvh, depth = _build(ids, tri, n_triangles, options, progress)

    bvh.builder = "sah"
    bvh.options = options
    bvh.excluded = n_triangles - ids.shape[0]
    bvh.depth = depth
    bvh.sah_cost = sah_cost(bvh, options["node_cost"], options["triangle_cost"])
    bvh.build_seconds = perf_counter() - t0
    return bvh


def _build(ids, tri, n_triangles: int, options: dict, progress):
    """Level-synchronous top-down build; returns the BVH and its depth."""
    leaf_max, max_depth, bins = options["max_leaf_size"], options["max_depth"], options["bins"]
    c_node, c_tri = options["node_cost"], options["triangle_cost"]
    n_refs = ids.shape[0]
    capacity = 2 * n_refs - 1
    lo = np.zeros((capacity, 3), np.float32)
    hi = np.zeros((capacity, 3), np.float32)
    left = np.full(capacity, -1, np.int32)
    right = np.full(capacity, -1, np.int32)
    first = np.zeros(capacity, np.int32)
    count = np.zeros(capacity, np.int32)
    prim = np.empty(n_refs, np.uint32)
    dtype = _area_dtype(tri[:3].min(axis=1), tri[3:6].max(axis=1), n_refs)
    classes = bin_classes(bins)

    node = np.zeros(1, np.int64)
    start = np.zeros(1, np.int64)
    cnt = np.array([n_refs], np.int64)
    n_nodes, placed, depth = 1, 0, 0
    for level in range(max_depth + 1):
        depth = level
        n, r = cnt.shape[0], ids.shape[0]
        off = np.cumsum(cnt) - cnt
        seg = np.repeat(np.arange(n), cnt)
        remaining = max_depth - level
        if remaining > 0:
            cmin, cmax = _segment_bounds(tri[6:], seg, off)
            limit = min(leaf_max * 2 ** min(remaining - 1, 62), 2 ** 62)
            best, axis, threshold, n_left, box, cell = _binned_splits(tri, cnt, cmin, cmax, classes, limit, dtype)
            area = half_area(box)
            with np.errstate(invalid="ignore"):
                leaf = (cnt <= 1) | ((cnt <= leaf_max) & (c_tri * cnt * area <= c_node * area + c_tri * best))
        else:
            box = np.concatenate([_segment_bounds(tri[:3], seg, off)[0], _segment_bounds(tri[3:6], seg, off)[1]])
            leaf = np.ones(n, bool)
        lo[node] = box[:3].T
        hi[node] = box[3:].T

        leaf_refs = np.flatnonzero(np.repeat(leaf, cnt))
        leaf_cnt = cnt[leaf]
        first[node[leaf]] = start[leaf]
        count[node[leaf]] = leaf_cnt
        prim[np.arange(leaf_refs.shape[0]) + np.repeat(start[leaf] - (np.cumsum(leaf_cnt) - leaf_cnt), leaf_cnt)] \
            = ids[leaf_refs]
        placed += leaf_refs.shape[0]
        if progress is not None:
            progress(placed, n_refs)

        inner = np.flatnonzero(~leaf)
        if inner.shape[0] == 0:
            break
        side = np.repeat(np.where(leaf, 2, 0).astype(np.int8), cnt)
        sah = ~leaf & np.isfinite(best)
        side |= np.repeat(sah, cnt) & (cell[np.repeat(axis, cnt), np.arange(r)] > np.repeat(threshold, cnt))
        median = ~leaf & ~np.isfinite(best)
        if median.any():
            refs, goes_right = _median_sides(tri[6:], seg, cnt, cmin, cmax, median)
            side[refs] = goes_right
            n_left[median] = cnt[median] // 2
        n_left, n_right = n_left[inner], cnt[inner] - n_left[inner]

        k = inner.shape[0]
        kids = n_nodes + 2 * np.arange(k)
        left[node[inner]] = kids
        right[node[inner]] = kids + 1
        node = n_nodes + np.arange(2 * k)
        n_nodes += 2 * k

        perm = _partition(side, n_left, n_right)
        tri = np.take(tri, perm, axis=1)
        ids = ids[perm]
        start = np.stack([start[inner], start[inner] + n_left], axis=1).ravel()
        cnt = np.stack([n_left, n_right], axis=1).ravel()

    n = n_nodes
    bvh = BVH(lo=lo[:n], hi=hi[:n], left=left[:n], right=right[:n], first=first[:n], count=count[:n],
              prim_index=prim, n_triangles=n_triangles)
    return bvh, depth
