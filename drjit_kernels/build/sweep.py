"""Top-down full-sweep SAH BVH builder, vectorised level by level.

Every node of a level is split at once with numpy. Per node and axis the
references are kept sorted by box centroid, so the SAH of every split
position follows from a prefix and a suffix sweep of their boxes (the full
sweep of MacDonald & Booth 1990, as in Wald 2007 and the object splits of
Stich et al. 2009):

    C_split = C_node * A + C_tri * (A_L * N_L + A_R * N_R)

compared with the leaf cost C_tri * N * A (costs of the paper's GPU
platform: node 1, triangle 1).

The three sorted orders are made once, at the root (three argsorts). A
split keeps them: the references of each child stay in the order they had
in the parent (a stable partition, computed with cumulative sums), so no
sorting happens below the root and the Python loops run over levels, axes
and node-size classes, never over nodes or triangles. Nodes of similar size
are padded into one 2-D block per class, so that the segmented prefix and
suffix min/max become plain running minima along one array axis.

``build_levels`` is the level loop; ``build_sbvh`` plugs its spatial splits
into it, which may duplicate references and re-sort the children it makes.
"""

from __future__ import annotations

from time import perf_counter

import numpy as np

from .binned import _area_dtype, _segment_bounds, empty_build, half_area, start_build
from .bvh import BVH, MAX_DEPTH, sah_cost

_SHIFT = 32
_FALLBACK_COST = 1e300
_ROW_LOOP_MIN_NODES = 32


def sortable(x: np.ndarray) -> np.ndarray:
    """float32 -> int32 with the same order (for non-NaN values)."""
    b = np.ascontiguousarray(x, np.float32).view(np.int32)
    return b ^ ((b >> 31) & np.int32(0x7FFFFFFF))


def unsortable(s: np.ndarray) -> np.ndarray:
    """The inverse of ``sortable``."""
    s = np.ascontiguousarray(s, np.int32)
    return (s ^ ((s >> 31) & np.int32(0x7FFFFFFF))).view(np.float32)


def centroid_keys(box: np.ndarray, axis: int) -> np.ndarray:
    """Order-preserving int64 keys of the box centroids on ``axis`` (no overflow for huge boxes)."""
    c = box[axis] * np.float32(0.5) + box[3 + axis] * np.float32(0.5)
    return sortable(c).astype(np.int64) + (1 << 31)


def size_classes(cnt: np.ndarray) -> np.ndarray:
    """Padded length per node: the smallest 2^k or 3 * 2^(k-1) not below its count."""
    p = np.left_shift(1, np.ceil(np.log2(np.maximum(cnt, 1))).astype(np.int64))
    three = 3 * (p // 4)
    return np.where((three >= cnt) & (p >= 4), three, p)


def _neg_areas(b: np.ndarray, dtype) -> np.ndarray:
    """Half surface areas of boxes stored as ``sortable`` rows (6, ...): lo xyz, -hi xyz."""
    b = unsortable(b)
    if b.dtype != dtype:
        b = b.astype(dtype)
    ex = b[0] + b[3]
    ey = b[1] + b[4]
    ez = b[2] + b[5]
    area = ex * ey
    ex += ey
    ex *= ez
    area += ex
    return area


def _running_min(g: np.ndarray, rows: bool):
    """Prefix and suffix running minimum of ``g`` (6, L, m) along its L references.

    ``rows``: step over the L rows with one vector minimum each (fast for
    many short nodes); else run ``ufunc.accumulate`` along each long node.
    """
    if rows:
        prefix = np.empty_like(g)
        suffix = np.empty_like(g)
        prefix[:, 0], suffix[:, -1] = g[:, 0], g[:, -1]
        for i in range(1, g.shape[1]):
            np.minimum(prefix[:, i - 1], g[:, i], out=prefix[:, i])
            np.minimum(suffix[:, -i], g[:, -i - 1], out=suffix[:, -i - 1])
        return prefix, suffix
    prefix = np.minimum.accumulate(g, axis=1)
    suffix = np.minimum.accumulate(g[:, ::-1], axis=1)[:, ::-1]
    return prefix, suffix


def object_splits(box, order, off, cnt, limit: int, dtype):
    """Best full-sweep object split of every node of a level.

    ``box`` (6, R) are the reference boxes grouped by node (``off``, ``cnt``),
    ``order`` (3, R) the positions sorted by centroid within each node on
    each axis. A split puts the first N_L references of one order on the
    left; it is allowed when both sides are non-empty and neither holds more
    than ``limit``. Returns per node the cost A_L N_L + A_R N_R (areas in
    ``dtype``), the axis, N_L, and the boxes of both sides (6, n) each; where
    no position is allowed the cost is a huge finite number and the split
    the median one.

    Nodes of similar size are swept together as one padded block (6, L, m).
    Boxes are kept as ``sortable`` integers of (lo, -hi), so that one running
    integer minimum does all six bounds (twice as fast as a float one).
    """
    r, n = box.shape[1], cnt.shape[0]
    comp = np.empty((6, r + 1), np.int32)
    comp[:3, :r] = sortable(box[:3])
    comp[3:, :r] = sortable(-box[3:])
    comp[:, r] = sortable(np.array([np.inf], np.float32))[0]
    orders = np.concatenate([order, np.full((3, 1), r, order.dtype)], axis=1)
    cost = np.full((3, n), np.inf)
    pos = np.zeros((3, n), np.int64)
    left_box = np.zeros((3, 6, n), np.int32)
    right_box = np.zeros((3, 6, n), np.int32)
    size = size_classes(cnt)
    for length in np.unique(size[cnt > 1]):
        nodes = np.flatnonzero((size == length) & (cnt > 1))
        m = nodes.shape[0]
        i = np.arange(length)[:, None]
        c_nodes = cnt[nodes]
        slots = np.where(i < c_nodes, off[nodes] + i, r)
        n_left = (i + 1).astype(dtype)
        n_right = np.maximum(c_nodes - i - 1, 0).astype(dtype)
        invalid = (i + 1 < np.maximum(c_nodes - limit, 1)) | (i + 1 > np.minimum(c_nodes - 1, limit))
        cols = np.arange(m)
        for a in range(3):
            prefix, suffix = _running_min(np.take(comp, orders[a][slots], axis=1), m >= _ROW_LOOP_MIN_NODES)
            with np.errstate(invalid="ignore", over="ignore"):
                c = _neg_areas(prefix, dtype)
                c *= n_left
                c[:-1] += _neg_areas(suffix[:, 1:], dtype) * n_right[:-1]
            c[invalid] = np.inf
            best = np.argmin(c, axis=0)
            cost[a, nodes] = c[best, cols]
            pos[a, nodes] = best + 1
            left_box[a][:, nodes] = prefix[:, best, cols]
            right_box[a][:, nodes] = suffix[:, np.minimum(best + 1, length - 1), cols]
    fallback = ~np.isfinite(cost.min(axis=0))
    if fallback.any():
        cost[0, fallback] = _FALLBACK_COST
        pos[0, fallback] = np.clip(cnt // 2, np.maximum(cnt - limit, 1), np.minimum(cnt - 1, limit))[fallback]
    axis = np.argmin(cost, axis=0)
    nodes = np.arange(n)
    lb, rb = unsortable(left_box[axis, :, nodes].T), unsortable(right_box[axis, :, nodes].T)
    lb[3:] *= -1
    rb[3:] *= -1
    return cost[axis, nodes], axis, pos[axis, nodes], lb, rb


def _partition_slots(side: np.ndarray, seq_start: np.ndarray, base: np.ndarray, n_left: np.ndarray) -> np.ndarray:
    """New slots of a sequence split stably, group by group, into a left and a right part.

    ``side`` is 0/1 per element; groups are contiguous runs, ``seq_start``
    the index where each element's run starts, ``base`` the run's first new
    slot and ``n_left`` its left count (all per element). Left elements keep
    their order from ``base`` on, right ones from ``base + n_left`` on.
    """
    s = side.astype(np.int64)
    before = np.cumsum(s)
    before -= s
    right = before - before[seq_start]
    left = np.arange(s.shape[0]) - seq_start - right
    return base + left + s * (n_left + right - left)


def _object_sides(order, seg, off, split, axis, n_left, r: int) -> np.ndarray:
    """0 (left) / 1 (right) per reference of the object-split nodes ``split``; 2 elsewhere."""
    side = np.full(r, 2, np.int8)
    rank = np.arange(r) - off[seg]
    for a in range(3):
        mine = (split & (axis == a))[seg]
        q = order[a][mine]
        side[q] = rank[mine] >= n_left[seg[mine]]
    return side


def build_levels(ids, box, n_triangles: int, options: dict, progress=None, spatial=None):
    """Level-synchronous top-down build over references ``ids`` with boxes ``box`` (6, R).

    ``spatial``, when given, offers spatial splits (see build_sbvh): its
    ``find`` returns a cost per node comparable with the object splits', its
    ``perform`` the sides of the references of the nodes that take one (3:
    both, with a clipped box for each side). Nodes are numbered level by
    level; inner node boxes are refitted to their children at the end, which
    only matters when spatial splits clipped references. Returns the BVH and
    its depth.
    """
    leaf_max, max_depth = options["max_leaf_size"], options["max_depth"]
    c_node, c_tri = options["node_cost"], options["triangle_cost"]
    area_dtype = _area_dtype(box[:3].min(axis=1), box[3:].max(axis=1), ids.shape[0])
    order = np.stack([np.argsort(centroid_keys(box, a), kind="stable") for a in range(3)])
    cnt = np.array([ids.shape[0]], np.int64)
    levels, prims = [], []
    n_nodes, n_prims, placed, depth = 1, 0, 0, 0
    for level in range(max_depth + 1):
        depth = level
        r, n = ids.shape[0], cnt.shape[0]
        off = np.cumsum(cnt) - cnt
        seg = np.repeat(np.arange(n), cnt)
        lo, hi = _segment_bounds(box[:3], seg, off)[0], _segment_bounds(box[3:], seg, off)[1]
        node_box = np.concatenate([lo, hi])
        remaining = max_depth - level
        use_spatial = np.zeros(n, bool)
        if remaining > 0:
            limit = min(leaf_max * 2 ** min(remaining - 1, 62), 2 ** 62)
            best, axis, n_left, lbox, rbox = object_splits(box, order, off, cnt, limit, area_dtype)
            if spatial is not None:
                s_cost, plan = spatial.find(level, ids, box, seg, off, cnt, node_box, lbox, rbox, best, limit,
                                            active=cnt > 1)
                use_spatial = s_cost < best
                best = np.minimum(best, s_cost)
            area = half_area(node_box)
            leaf = (cnt <= 1) | ((cnt <= leaf_max) & (c_tri * cnt * area <= c_node * area + c_tri * best))
        else:
            leaf = np.ones(n, bool)
        use_spatial &= ~leaf

        first = np.zeros(n, np.int64)
        leaf_cnt = cnt[leaf]
        first[leaf] = n_prims + np.cumsum(leaf_cnt) - leaf_cnt
        leaf_refs = np.repeat(leaf, cnt)
        prims.append(ids[leaf_refs])
        n_prims += prims[-1].shape[0]
        placed += prims[-1].shape[0]

        inner = ~leaf
        k = int(np.count_nonzero(inner))
        kid = np.full(n, -1, np.int64)
        kid[inner] = 2 * np.arange(k)
        levels.append(dict(lo=lo.T, hi=hi.T, kid=kid, first=first, count=np.where(leaf, cnt, 0)))
        n_nodes += n
        if progress is not None:
            progress(placed, placed + r - int(leaf_refs.sum()))
        if k == 0:
            break

        pieces = None
        if use_spatial.any():
            s_side, pieces, failed = spatial.perform(plan, use_spatial, ids, box, seg, off, cnt)
            use_spatial &= ~failed
        side = _object_sides(order, seg, off, inner & ~use_spatial, axis, n_left, r)
        if use_spatial.any():
            spatial_refs = use_spatial[seg]
            side[spatial_refs] = s_side[spatial_refs]
        ids, box, order, cnt = _next_level(ids, box, order, seg, side, pieces, inner, use_spatial, k)

    return _assemble(levels, prims, n_triangles, refit=spatial is not None), depth


def _next_level(ids, box, order, seg, side, pieces, inner, use_spatial, k):
    """The references of the children, grouped by child, and their sorted orders.

    ``side`` per reference: 0 left, 1 right, 2 gone (leaf), 3 both (with
    ``pieces``, the two clipped boxes per straddler in reference order).
    Children of object splits keep the parent's orders (a stable partition);
    those of spatial splits, whose boxes changed, are sorted anew.
    """
    r, n = ids.shape[0], inner.shape[0]
    keep = side != 2
    straddle = np.flatnonzero(side == 3)
    if straddle.shape[0]:
        mult = keep.astype(np.int64)
        mult[straddle] = 2
        src = np.repeat(np.arange(r), mult)
        first_entry = np.cumsum(mult) - mult
        e_side = side[src]
        e_side[first_entry[straddle]] = 0
        e_side[first_entry[straddle] + 1] = 1
    else:
        src = np.flatnonzero(keep)
        first_entry = np.cumsum(keep) - 1
        e_side = side[src]
    e_parent = seg[src]
    entries = np.bincount(e_parent, minlength=n)[inner]
    n_left = entries - np.bincount(e_parent[e_side == 1], minlength=n)[inner]
    start = np.cumsum(entries) - entries
    e_start = np.repeat(start, entries)
    e_left = np.repeat(n_left, entries)
    pos = _partition_slots(e_side, e_start, e_start, e_left)
    new_cnt = np.stack([n_left, entries - n_left], axis=1).ravel()

    gather = np.empty(src.shape[0], np.int64)
    gather[pos] = src
    new_ids = ids[gather]
    new_box = box[:, gather]
    if straddle.shape[0]:
        new_box[:, pos[first_entry[straddle]]] = pieces[0]
        new_box[:, pos[first_entry[straddle] + 1]] = pieces[1]

    new_order = np.empty((3, src.shape[0]), np.int64)
    spatial_nodes = use_spatial[inner]
    if not spatial_nodes.any():
        for a in range(3):
            q = order[a][keep[order[a]]]
            new_order[a][_partition_slots(side[q], e_start, e_start, e_left)] = pos[first_entry[q]]
        return new_ids, new_box, new_order, new_cnt

    kept = ~spatial_nodes
    kept_entries = entries[kept]
    k_start = np.repeat(np.cumsum(kept_entries) - kept_entries, kept_entries)
    k_base = np.repeat(start[kept], kept_entries)
    k_left = np.repeat(n_left[kept], kept_entries)
    kept_refs = (inner & ~use_spatial)[seg]
    for a in range(3):
        q = order[a][kept_refs[order[a]]]
        new_order[a][_partition_slots(side[q], k_start, k_base, k_left)] = pos[first_entry[q]]
    spatial_child = np.repeat(spatial_nodes, 2)
    new_seg = np.repeat(np.arange(2 * k), new_cnt)
    slots = np.flatnonzero(spatial_child[new_seg])
    for a in range(3):
        key = (new_seg[slots] << _SHIFT) + centroid_keys(new_box[:, slots], a)
        new_order[a][slots] = slots[np.argsort(key, kind="stable")]
    return new_ids, new_box, new_order, new_cnt


def _assemble(levels, prims, n_triangles: int, refit: bool) -> BVH:
    """Concatenate the per-level node arrays; with ``refit`` shrink inner boxes to their children."""
    lo = np.concatenate([lv["lo"] for lv in levels]).astype(np.float32)
    hi = np.concatenate([lv["hi"] for lv in levels]).astype(np.float32)
    kid = np.concatenate([lv["kid"] for lv in levels])
    sizes = [lv["kid"].shape[0] for lv in levels]
    base = np.cumsum(sizes) - sizes
    left = np.where(kid >= 0, np.repeat(base + sizes, sizes) + kid, -1)
    if refit:
        for b, s in zip(base[::-1], sizes[::-1]):
            nodes = np.arange(b, b + s)
            nodes = nodes[left[nodes] >= 0]
            lo[nodes] = np.minimum(lo[left[nodes]], lo[left[nodes] + 1])
            hi[nodes] = np.maximum(hi[left[nodes]], hi[left[nodes] + 1])
    return BVH(lo=lo, hi=hi, left=left.astype(np.int32), right=np.where(left >= 0, left + 1, -1).astype(np.int32),
               first=np.concatenate([lv["first"] for lv in levels]).astype(np.int32),
               count=np.concatenate([lv["count"] for lv in levels]).astype(np.int32),
               prim_index=np.concatenate(prims).astype(np.uint32), n_triangles=n_triangles)


def build_top_down(name: str, vertices, faces, options: dict, progress=None, make_spatial=None) -> BVH:
    """The common part of ``build_sweep`` and ``build_sbvh``: checks, the empty case, bookkeeping.

    ``make_spatial(root_box)``, when given, makes the spatial split search
    for ``build_levels``.
    """
    t0 = perf_counter()
    leaf_max, max_depth = options["max_leaf_size"], options["max_depth"]
    if leaf_max < 1 or max_depth < 0:
        raise ValueError(f"build_{name} needs max_leaf_size >= 1 and max_depth >= 0, got {options}")
    n_triangles, ids, tri = start_build(vertices, faces, leaf_max, max_depth)
    if ids.shape[0] == 0:
        bvh, depth = empty_build(n_triangles, progress)
    else:
        box = np.ascontiguousarray(tri[:6])
        spatial = None
        if make_spatial is not None:
            spatial = make_spatial(np.concatenate([box[:3].min(axis=1), box[3:].max(axis=1)]))
        bvh, depth = build_levels(ids, box, n_triangles, options, progress, spatial)
    bvh.builder = name
    bvh.options = options
    bvh.excluded = n_triangles - ids.shape[0]
    bvh.depth = depth
    bvh.sah_cost = sah_cost(bvh, options["node_cost"], options["triangle_cost"])
    bvh.build_seconds = perf_counter() - t0
    return bvh


def build_sweep(vertices, faces, *, max_leaf_size: int = 8, max_depth: int = MAX_DEPTH,
                node_cost: float = 1.0, triangle_cost: float = 1.0, progress=None) -> BVH:
    """Build a BVH over triangles ``faces`` (M, 3) of ``vertices`` (V, 3) with full-sweep SAH.

    Leaf and depth rules as in ``build_sah``: a node becomes a leaf when it
    holds one triangle, or at most ``max_leaf_size`` and the SAH prefers a
    leaf; splits whose larger side could not be finished within
    ``max_depth`` levels are not considered. Triangles with non-finite
    vertices are left out. ``progress(done, total)`` is called once per
    level with the references placed in leaves so far.
    """
    options = dict(max_leaf_size=int(max_leaf_size), max_depth=int(max_depth),
                   node_cost=float(node_cost), triangle_cost=float(triangle_cost))
    return build_top_down("sweep", vertices, faces, options, progress)
