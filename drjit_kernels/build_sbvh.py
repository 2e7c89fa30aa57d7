"""Spatial split BVH (SBVH) builder of Stich, Friedrich & Dietrich 2009, vectorised level by level.

Each node takes the cheapest of a leaf, the best full-sweep object split
(``build_sweep``) and, where the object split's children overlap by at
least ``alpha`` times the root's surface area, the best spatial split: the
node box is cut into equal bins per axis, every reference is clipped into
each bin it spans, and a sweep over the bin planes counts references
entering on the left (N_L) and leaving on the right (N_R):

    C_spatial = C_node * A + C_tri * (A_L * N_L + A_R * N_R)

A reference that straddles the chosen plane goes to both children, each
with the box of the triangle clipped to its side (exact triangle-plane
clipping, intersected with the reference's box), so child boxes stay tight.
With ``unsplit`` a straddler is instead moved whole to one side when that
is cheaper ("reference unsplitting", section 4.4 of the paper), each
straddler judged against the side boxes and counts of the full split.

All nodes of a level are searched at once; the Python loops run over
levels, bin classes, axes and chunks of nodes, never over nodes or
triangles. Nodes with few references are binned with fewer than
``spatial_bins`` bins (``spatial_bin_count``), which keeps the cost of the
search proportional to the references rather than to nodes times bins.
"""

from __future__ import annotations

from time import perf_counter

import numpy as np

from .build_sah import _empty_bvh, half_area, triangle_bounds
from .bvh import BVH
from .build_sweep import _neg_areas, _running_min, build_levels, check_options, finish, sortable, unsortable

_CHUNK_CELLS = 1 << 21
_CHUNK_REFS = 1 << 20
_CHUNK_PIECES = 1 << 20
_EMPTY_KEY = int(sortable(np.array([np.inf], np.float32))[0])
_FIXUP_STEPS = 2


def spatial_bin_count(cnt: np.ndarray, max_bins: int, min_bins: int) -> np.ndarray:
    """Bins per node: the power of two at or above twice its references, within [min_bins, max_bins]."""
    p = np.left_shift(1, np.ceil(np.log2(np.maximum(2 * cnt, 1))).astype(np.int64))
    return np.clip(p, min(min_bins, max_bins), max_bins)


def _outward(lo64: np.ndarray, hi64: np.ndarray):
    """float64 bounds rounded outward to float32."""
    lo = lo64.astype(np.float32)
    hi = hi64.astype(np.float32)
    with np.errstate(invalid="ignore"):
        down = lo > lo64
        up = hi < hi64
    lo[down] = np.nextafter(lo[down], np.float32(-np.inf))
    hi[up] = np.nextafter(hi[up], np.float32(np.inf))
    return lo, hi


def _sorted_corners(tri: np.ndarray, axis: int):
    """The corners of triangles (Q, 3, 3) ordered along ``axis``: low, middle, high (float64)."""
    x = tri[:, :, axis]
    low = np.argmin(x, axis=1)
    high = 2 - np.argmax(x[:, ::-1], axis=1)
    mid = 3 - low - high
    rows = np.arange(tri.shape[0])
    return (tri[rows, low].astype(np.float64), tri[rows, mid].astype(np.float64),
            tri[rows, high].astype(np.float64))


def clip_to_slabs(tri: np.ndarray, axis: int, planes: np.ndarray, counts: np.ndarray, ref: np.ndarray):
    """Boxes of triangles cut into slabs along ``axis``: exact triangle-plane clipping.

    Triangle q (``tri`` (Q, 3, 3), reference box ``ref[:, q]``) is cut by
    ``counts[q]`` >= 1 increasing planes (``planes``, flat, triangle by
    triangle), each strictly inside the reference's extent on ``axis``.
    Returns the boxes (6, sum(counts + 1)) float32 of its counts[q] + 1
    slabs, slab by slab, intersected with the reference box.

    A plane strictly inside a triangle's extent crosses its long edge and
    one short edge; the part of the triangle in a slab is bounded by the
    cross-sections at its two planes and the corners between them, so each
    cross-section is computed once and shared by the two slabs beside it.
    Bounds are computed in float64 and rounded outward to float32.
    """
    low, mid, high = _sorted_corners(tri, axis)
    u, w = (axis + 1) % 3, (axis + 2) % 3
    owner = np.repeat(np.arange(tri.shape[0]), counts)
    c = planes.astype(np.float64)
    lo_o, mid_o, high_o = low[owner], mid[owner], high[owner]
    x0, xm, x1 = lo_o[:, axis], mid_o[:, axis], high_o[:, axis]
    first = c < xm
    a = np.where(first[:, None], lo_o, mid_o)
    b = np.where(first[:, None], mid_o, high_o)
    xa = np.where(first, x0, xm)
    xb = np.where(first, xm, x1)
    t_long = (c - x0) / (x1 - x0)
    t_short = (c - xa) / (xb - xa)
    cross = np.empty((4, owner.shape[0] + 1))
    for k, j in enumerate((u, w)):
        p_long = lo_o[:, j] + t_long * (high_o[:, j] - lo_o[:, j])
        p_short = a[:, j] + t_short * (b[:, j] - a[:, j])
        np.minimum(p_long, p_short, out=cross[2 * k, :-1])
        np.maximum(p_long, p_short, out=cross[2 * k + 1, :-1])
    cross[0::2, -1] = np.inf
    cross[1::2, -1] = -np.inf

    slabs = counts + 1
    s_owner = np.repeat(np.arange(tri.shape[0]), slabs)
    start = np.cumsum(counts) - counts
    rank = np.arange(s_owner.shape[0]) - np.repeat(np.cumsum(slabs) - slabs, slabs)
    last = rank == counts[s_owner]
    none = owner.shape[0]
    left = np.where(rank > 0, start[s_owner] + rank - 1, none)
    right = np.where(last, none, start[s_owner] + rank)
    c_ext = np.append(c, np.nan)
    c_left = np.where(rank > 0, c_ext[left], -np.inf)
    c_right = np.where(last, np.inf, c_ext[right])
    xm_s = mid[s_owner, axis]
    mid_in = (c_left < xm_s) & (xm_s < c_right)
    is_first = rank == 0
    out = np.empty((6, s_owner.shape[0]), np.float32)
    r = ref[:, s_owner]
    for k, j in enumerate((u, w)):
        lo = np.minimum(cross[2 * k, left], cross[2 * k, right])
        hi = np.maximum(cross[2 * k + 1, left], cross[2 * k + 1, right])
        for corner, inside in ((low, is_first), (high, last), (mid, mid_in)):
            v = corner[s_owner, j]
            np.minimum(lo, np.where(inside, v, np.inf), out=lo)
            np.maximum(hi, np.where(inside, v, -np.inf), out=hi)
        lo32, hi32 = _outward(lo, hi)
        np.maximum(lo32, r[j], out=out[j])
        np.minimum(hi32, r[3 + j], out=out[3 + j])
    np.maximum(c_left, r[axis], out=out[axis], casting="unsafe")
    np.minimum(c_right, r[3 + axis], out=out[3 + axis], casting="unsafe")
    return out


def _bins(x, planes, base, estimate, nb, upper: bool):
    """Bin of each value: the number of planes p_1..p_{nb-1} below it (``upper``: strictly).

    ``planes`` is flat with nb + 1 entries per (node, axis) from ``base``:
    -inf, p_1 .. p_{nb-1}, +inf. Starts from ``estimate`` and steps to the
    bin whose planes bracket the value (a binary search for the few still
    off after two steps), so classification agrees exactly with the plane
    comparisons used when the split is made.
    """
    b = np.clip(estimate, 0, nb - 1)

    def off_by(b, at):
        below, above = planes[base[at] + b], planes[base[at] + b + 1]
        xs = x[at]
        if upper:
            return ~(below < xs), ~(xs <= above)
        return ~(below <= xs), ~(xs < above)

    everywhere = slice(None)
    for _ in range(_FIXUP_STEPS):
        down, up = off_by(b, everywhere)
        if not (down.any() or up.any()):
            return b
        b = b - down + up
    down, up = off_by(b, everywhere)
    wrong = np.flatnonzero(down | up)
    if wrong.shape[0]:
        lo = np.zeros(wrong.shape[0], np.int64)
        hi = np.full(wrong.shape[0], nb - 1, np.int64)
        xs, bs = x[wrong], base[wrong]
        while (lo < hi).any():
            mid = (lo + hi + 1) // 2
            p = planes[bs + mid]
            below = p < xs if upper else p <= xs
            lo = np.where(below, mid, lo)
            hi = np.where(below, hi, mid - 1)
        b[wrong] = lo
    return b


class SpatialSplits:
    """The spatial split search and execution that ``build_levels`` calls per level."""

    def __init__(self, vertices, faces, root_box, options):
        self.tri = np.asarray(vertices, np.float32)[np.asarray(faces, np.int64)]
        self.min_overlap = options["alpha"] * float(half_area(root_box.astype(np.float64)))
        self.max_bins = options["spatial_bins"]
        self.min_bins = options["min_spatial_bins"]
        self.max_level = options["max_spatial_depth"]
        self.unsplit = options["unsplit"]
        self.stats = dict(candidates=0, spatial=0, straddlers=0, unsplit=0)

    # -- search -------------------------------------------------------------------------------

    def find(self, level, ids, box, seg, off, cnt, node_box, lbox, rbox, limit, active):
        """Per node the best spatial split's cost A_L N_L + A_R N_R (inf where none) and the plan."""
        n = cnt.shape[0]
        self._ids = ids
        cost = np.full(n, np.inf)
        plan = dict(axis=np.zeros(n, np.int64), pos=np.zeros(n, np.float32), limit=limit)
        if level >= self.max_level:
            return cost, plan
        overlap = np.concatenate([np.maximum(lbox[:3], rbox[:3]), np.minimum(lbox[3:], rbox[3:])])
        e = np.maximum(overlap[3:].astype(np.float64) - overlap[:3], 0.0)
        overlap_area = e[0] * e[1] + e[2] * (e[0] + e[1])
        cand = active & (overlap_area >= self.min_overlap) & (overlap_area > 0)
        self.stats["candidates"] += int(cand.sum())
        nb_all = spatial_bin_count(cnt, self.max_bins, self.min_bins)
        for nb in np.unique(nb_all[cand]):
            nodes = np.flatnonzero(cand & (nb_all == nb))
            csum = np.cumsum(cnt[nodes])
            start = 0
            while start < nodes.shape[0]:
                stop = min(nodes.shape[0], start + max(1, _CHUNK_CELLS // int(nb)))
                base_refs = csum[start - 1] if start else 0
                stop = max(start + 1, min(stop, int(np.searchsorted(csum, base_refs + _CHUNK_REFS, "right"))))
                self._find_chunk(nodes[start:stop], int(nb), box, off, cnt, node_box, limit, cost, plan)
                start = stop
        return cost, plan

    def _find_chunk(self, nodes, nb, box, off, cnt, node_box, limit, cost, plan):
        """Bin and sweep the nodes ``nodes`` (one bin count ``nb``) on all three axes."""
        m = nodes.shape[0]
        c_nodes = cnt[nodes]
        local = np.repeat(np.arange(m), c_nodes)
        refs = np.repeat(off[nodes] - (np.cumsum(c_nodes) - c_nodes), c_nodes) + np.arange(local.shape[0])
        origin = node_box[:3, nodes].astype(np.float64)
        extent = node_box[3:, nodes].astype(np.float64) - origin
        j = np.arange(nb + 1)
        planes = (origin[:, :, None] + extent[:, :, None] * (j / nb)).astype(np.float32)
        planes[:, :, 0], planes[:, :, nb] = -np.inf, np.inf
        best_cost = np.full((3, m), np.inf)
        best_plane = np.zeros((3, m), np.int64)
        cols = np.arange(m)
        n_max = np.minimum(c_nodes - 1, limit)
        for a in range(3):
            flat = planes[a].ravel()
            base = local * (nb + 1)
            rlo, rhi = box[a, refs], box[3 + a, refs]
            with np.errstate(invalid="ignore", divide="ignore"):
                scale = np.where(extent[a] > 0, nb / extent[a], 0.0)
            est_lo = np.floor((rlo - origin[a, local]) * scale[local]).astype(np.int64)
            est_hi = np.floor((rhi - origin[a, local]) * scale[local]).astype(np.int64)
            flat_axis = ~(extent[a] > 0)[local]
            est_lo[flat_axis] = est_hi[flat_axis] = 0
            b1 = _bins(rhi, flat, base, est_hi, nb, upper=True)
            b0 = np.minimum(_bins(rlo, flat, base, est_lo, nb, upper=False), b1)
            b0[flat_axis] = b1[flat_axis] = 0
            bins = np.full((6, nb * m), _EMPTY_KEY, np.int32)
            self._fill_bins(bins, a, nb, m, local, refs, b0, b1, box, planes[a])
            entries = np.bincount(b0 * m + local, minlength=nb * m).reshape(nb, m)
            exits = np.bincount(b1 * m + local, minlength=nb * m).reshape(nb, m)
            prefix, suffix = _running_min(bins.reshape(6, nb, m), m >= 32)
            n_left = np.cumsum(entries, axis=0)[:-1]
            n_right = np.cumsum(exits[::-1], axis=0)[::-1][1:]
            with np.errstate(invalid="ignore", over="ignore"):
                c = _neg_areas(prefix[:, :-1], np.float64) * n_left + _neg_areas(suffix[:, 1:], np.float64) * n_right
            bad = (n_left < 1) | (n_right < 1) | (n_left > n_max) | (n_right > n_max) | ~(extent[a] > 0)
            c[bad] = np.inf
            i = np.argmin(c, axis=0)
            best_cost[a], best_plane[a] = c[i, cols], i + 1
        axis = np.argmin(best_cost, axis=0)
        cost[nodes] = best_cost[axis, cols]
        plan["axis"][nodes] = axis
        plan["pos"][nodes] = planes[axis, cols, best_plane[axis, cols]]

    def _fill_bins(self, bins, a, nb, m, local, refs, b0, b1, box, planes):
        """Grow each bin's box (``sortable`` lo, -hi, cells bin * m + node) by the clipped references."""
        single = b0 == b1
        cells = b0[single] * m + local[single]
        for k in range(6):
            vals = sortable(box[k, refs[single]] if k < 3 else -box[k, refs[single]])
            np.minimum.at(bins[k], cells, vals)
        multi = np.flatnonzero(~single)
        step = max(1, _CHUNK_PIECES // 8)
        for first in range(0, multi.shape[0], step):
            q = multi[first:first + step]
            counts = b1[q] - b0[q]
            owner = np.repeat(np.arange(q.shape[0]), counts)
            plane = b0[q][owner] + 1 + np.arange(owner.shape[0]) - np.repeat(np.cumsum(counts) - counts, counts)
            r = refs[q]
            piece = clip_to_slabs(self.tri[self._ids[r]], a, planes[local[q][owner], plane], counts, box[:, r])
            slabs = counts + 1
            s_owner = np.repeat(np.arange(q.shape[0]), slabs)
            k_bin = b0[q][s_owner] + np.arange(s_owner.shape[0]) - np.repeat(np.cumsum(slabs) - slabs, slabs)
            keep = (piece[:3] <= piece[3:]).all(axis=0)
            cells = (k_bin * m + local[q][s_owner])[keep]
            for k in range(6):
                np.minimum.at(bins[k], cells, sortable(piece[k, keep] if k < 3 else -piece[k, keep]))

    # -- execution ----------------------------------------------------------------------------

    def perform(self, plan, nodes, ids, box, seg, off, cnt):
        """Sides of the references of spatially split ``nodes``: 0, 1, or 3 (both), and the pieces.

        Returns ``side`` (R,) int8 (2 off those nodes' references), the
        straddlers' clipped boxes (2, 6, S) in reference order, and the nodes
        whose split would leave a side empty or too full (to be split by
        objects instead; their references keep side 2).
        """
        r = ids.shape[0]
        refs = np.flatnonzero(nodes[seg])
        a = plan["axis"][seg[refs]]
        p = plan["pos"][seg[refs]]
        rlo, rhi = box[a, refs], box[3 + a, refs]
        left = rhi <= p
        right = ~left & (rlo >= p)
        straddle = ~left & ~right
        side = np.full(r, 2, np.int8)
        side[refs] = np.where(left, 0, np.where(right, 1, 3))
        st = refs[straddle]
        lp, rp = self._pieces(ids[st], a[straddle], p[straddle], box[:, st])
        l_ok = (lp[:3] <= lp[3:]).all(axis=0)
        r_ok = (rp[:3] <= rp[3:]).all(axis=0)
        side[st[~r_ok]] = 0
        side[st[~l_ok & r_ok]] = 1
        both = l_ok & r_ok
        st, lp, rp = st[both], lp[:, both], rp[:, both]
        if self.unsplit and st.shape[0]:
            st, lp, rp = self._unsplit(side, st, lp, rp, refs, box, seg, nodes.shape[0])
        n_left = np.bincount(seg[refs], weights=(side[refs] != 1), minlength=nodes.shape[0])
        n_right = np.bincount(seg[refs], weights=(side[refs] != 0), minlength=nodes.shape[0])
        failed = nodes & ((n_left < 1) | (n_right < 1) | (n_left > plan["limit"]) | (n_right > plan["limit"]))
        if failed.any():
            side[refs[failed[seg[refs]]]] = 2
            keep = ~failed[seg[st]]
            st, lp, rp = st[keep], lp[:, keep], rp[:, keep]
        self.stats["spatial"] += int(nodes.sum() - failed.sum())
        self.stats["straddlers"] += int(st.shape[0])
        return side, np.stack([lp, rp]), failed

    def _pieces(self, tri_ids, axis, pos, ref_box):
        """Left and right clipped boxes of straddling references (per axis, in chunks)."""
        lp = np.empty((6, tri_ids.shape[0]), np.float32)
        rp = np.empty_like(lp)
        for a in range(3):
            idx = np.flatnonzero(axis == a)
            for s in range(0, idx.shape[0], _CHUNK_PIECES):
                q = idx[s:s + _CHUNK_PIECES]
                pieces = clip_to_slabs(self.tri[tri_ids[q]], a, pos[q], np.ones(q.shape[0], np.int64),
                                       ref_box[:, q])
                lp[:, q], rp[:, q] = pieces[:, 0::2], pieces[:, 1::2]
        return lp, rp

    def _unsplit(self, side, st, lp, rp, refs, box, seg, n):
        """Reference unsplitting: move a straddler whole to one side where that lowers the split's SAH."""
        lo_l = np.full((3, n), np.inf, np.float32)
        hi_l = np.full((3, n), -np.inf, np.float32)
        lo_r, hi_r = lo_l.copy(), hi_l.copy()
        only_l = refs[side[refs] == 0]
        only_r = refs[side[refs] == 1]
        for lo, hi, who, pieces in ((lo_l, hi_l, only_l, lp), (lo_r, hi_r, only_r, rp)):
            for k in range(3):
                np.minimum.at(lo[k], seg[who], box[k, who])
                np.maximum.at(hi[k], seg[who], box[3 + k, who])
                np.minimum.at(lo[k], seg[st], pieces[k])
                np.maximum.at(hi[k], seg[st], pieces[3 + k])
        n_l = np.bincount(seg[refs], weights=(side[refs] != 1), minlength=n)
        n_r = np.bincount(seg[refs], weights=(side[refs] != 0), minlength=n)
        s = seg[st]
        b = box[:, st]
        area = lambda lo, hi: half_area(np.concatenate([lo, hi]).astype(np.float64))
        a_l, a_r = area(lo_l[:, s], hi_l[:, s]), area(lo_r[:, s], hi_r[:, s])
        split = a_l * n_l[s] + a_r * n_r[s]
        to_left = area(np.minimum(lo_l[:, s], b[:3]), np.maximum(hi_l[:, s], b[3:])) * n_l[s] + a_r * (n_r[s] - 1)
        to_right = a_l * (n_l[s] - 1) + area(np.minimum(lo_r[:, s], b[:3]), np.maximum(hi_r[:, s], b[3:])) * n_r[s]
        go_left = (to_left < split) & (to_left <= to_right)
        go_right = ~go_left & (to_right < split)
        side[st[go_left]] = 0
        side[st[go_right]] = 1
        keep = ~(go_left | go_right)
        self.stats["unsplit"] += int((~keep).sum())
        return st[keep], lp[:, keep], rp[:, keep]


def build_sbvh(vertices, faces, *, max_leaf_size: int = 8, max_depth: int = 64, node_cost: float = 1.0,
               triangle_cost: float = 1.0, alpha: float = 1e-5, spatial_bins: int = 128,
               min_spatial_bins: int = 128, max_spatial_depth: int = 48, unsplit: bool = False,
               progress=None) -> BVH:
    """Build an SBVH over triangles ``faces`` (M, 3) of ``vertices`` (V, 3).

    Object splits and leaves as in ``build_sweep``; spatial splits are tried
    at nodes above ``max_spatial_depth`` (48 as in the original builder)
    whose best object split's children overlap by at least ``alpha`` times
    the root's surface area, with up to ``spatial_bins`` bins per axis (at
    least ``min_spatial_bins``, for nodes with few references fewer). A
    spatial split whose larger side could not be finished within
    ``max_depth`` levels is not considered. References may be duplicated, so
    ``prim_index`` can list a triangle in several leaves; every triangle with
    finite vertices is listed at least once. ``progress(done, total)`` is
    called per level with the references placed in leaves and the current
    total.
    """
    t0 = perf_counter()
    options = dict(max_leaf_size=int(max_leaf_size), max_depth=int(max_depth), node_cost=float(node_cost),
                   triangle_cost=float(triangle_cost), alpha=float(alpha), spatial_bins=int(spatial_bins),
                   min_spatial_bins=int(min_spatial_bins), max_spatial_depth=int(max_spatial_depth),
                   unsplit=bool(unsplit))
    check_options("build_sbvh", options)
    if options["spatial_bins"] < 2 or options["min_spatial_bins"] < 2:
        raise ValueError(f"build_sbvh needs spatial_bins >= 2 and min_spatial_bins >= 2, got {options}")
    n_triangles = int(np.shape(faces)[0])
    ids, tri = triangle_bounds(vertices, faces)
    n_refs = ids.shape[0]
    leaf_max, max_depth = options["max_leaf_size"], options["max_depth"]
    if max_depth < 62 and n_refs > leaf_max * 2 ** max_depth:
        raise ValueError(
            f"{n_refs} triangles cannot fit a BVH of depth <= {max_depth} with <= {leaf_max} triangles "
            f"per leaf (at most {leaf_max * 2 ** max_depth}); raise max_depth or max_leaf_size")
    if n_refs == 0:
        bvh, depth = _empty_bvh(n_triangles), 0
        if progress is not None:
            progress(0, 0)
    else:
        box = np.ascontiguousarray(tri[:6])
        root = np.concatenate([box[:3].min(axis=1), box[3:].max(axis=1)])
        spatial = SpatialSplits(vertices, faces, root, options)
        bvh, depth = build_levels(ids, box, n_triangles, options, progress, spatial)
    return finish(bvh, "sbvh", options, depth, n_triangles, n_refs, t0)
