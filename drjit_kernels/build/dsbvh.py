"""A spatial split BVH built top down on the device (Stich, Friedrich & Dietrich 2009, with
binned object splits, Wald 2007; the level-parallel form of Fuetterling et al. 2016,
"Parallel Spatial Splits in Bounding Volume Hierarchies"), as Dr.Jit kernels.

All nodes of a level are split at once; the Python loop runs over levels. Per level:

- each reference's node is reduced with atomics: its box, the box of its references'
  centres and its count (floats as order-preserving integer keys, which every backend
  reduces with min/max);
- object bins: a node of N references has ``min(BINS, 2^ceil(log2 N))`` bins per axis over
  its centres' bounds; each reference adds its box and a count to the bin of its centre;
- where the best object split's children overlap by at least ``alpha`` times the root's
  surface area, spatial bins over the node's box: each reference enters the bin of its
  box's minimum, leaves the bin of its maximum, and adds to every bin it spans the box of
  its triangle's part in that bin (cut off bin by bin, as presplit.side_boxes cuts:
  the vertices and edge crossings on each side, clipped to the reference's box);
- one lane per node and axis sweeps its bins from the right and from the left for the
  cheapest plane, C_node A + C_tri (A_L N_L + A_R N_R) (sah.SahCost);
- the node takes the cheaper split; a reference of a spatial split that straddles the plane
  goes to both children with its part on each side. A spatial split that would leave a
  child empty or as large as its parent falls back to the object split, a node with no
  valid split (all centres in one bin) to halving its references in order; spatial splits stop
  where the references would pass ``max_duplication`` times the primitives.

The references are split down to one per leaf; device_tree.finish then collapses the
hierarchy into SAH leaves of at most ``max_leaf_size`` as for LBVH and PLOC, after treelet
restructuring with ``optimize="treelet"``. Repeats of a triangle in one leaf are dropped.
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from ..backend import concat as cat, plain_types
from .bvh import BVH, MAX_DEPTH
from .device_prims import inverse_extent, scaled_half_area, triangle_corners
from .presplit import component, nonempty, side_boxes

BINS = 32
"""Bins per axis of a node with at least that many references (object and spatial)."""

MAX_LEVELS = 1 << 16
"""A guard: each level's children hold fewer references than their parents."""

_TAG = 0x80000000          # a child entry that is a leaf: its reference's slot, tagged
_MODE = dr.ReduceMode.Local
"""Atomics reduced within a SIMD vector first (references sorted by node share targets). Not
Auto: on LLVM it expands small targets per thread with their size in the kernel, a new
kernel to compile for every size."""
_EMPTY_LO, _EMPTY_HI = 0xFFFFFFFF, 0


def _key(t, f):
    """Float32 as a UInt32 that orders as the floats do."""
    b = dr.reinterpret_array(t.UInt32, f)
    return dr.select((b >> 31) != 0, ~b, b | _TAG)


def _unkey(t, k, empty: float):
    b = dr.select((k >> 31) != 0, k & 0x7FFFFFFF, ~k)
    return dr.select(k == (_EMPTY_LO if empty > 0 else _EMPTY_HI), empty, dr.reinterpret_array(t.Float, b))


class _Boxes:
    """Boxes reduced over scattered members by slot (three keys of lo, three of hi each)."""

    def __init__(self, t, n: int):
        self.t = t
        self.lo = dr.full(t.UInt32, _EMPTY_LO, 3 * n)
        self.hi = dr.full(t.UInt32, _EMPTY_HI, 3 * n)

    def add(self, slot, lo, hi, active=True):
        t = self.t
        for k in range(3):
            dr.scatter_reduce(dr.ReduceOp.Min, self.lo, _key(t, lo[k]), 3 * slot + k, active, mode=_MODE)
            dr.scatter_reduce(dr.ReduceOp.Max, self.hi, _key(t, hi[k]), 3 * slot + k, active, mode=_MODE)

    def get(self, slot, active=True):
        """(lo, hi) of ``slot``; +inf / -inf where nothing was added."""
        t = self.t
        lo = t.Array3f(*[_unkey(t, dr.gather(t.UInt32, self.lo, 3 * slot + k, active), float("inf")) for k in range(3)])
        hi = t.Array3f(*[_unkey(t, dr.gather(t.UInt32, self.hi, 3 * slot + k, active), -float("inf")) for k in range(3)])
        return lo, hi

    def eval(self):
        dr.eval(self.lo, self.hi)


def _bin(t, x, lo, scale, nb):
    """The bin of ``x`` among ``nb`` equal bins from ``lo`` (``scale`` = nb / extent, 0 for none)."""
    return t.UInt32(dr.clip((x - lo) * scale, 0.0, t.Float(nb - 1)))


def _cost(area, n, t):
    return dr.select(n > 0, area * t.Float(n), 0.0)


@dr.syntax
def _sweep(t, first, nb, cnt_left, cnt_right, boxes, limit, scale):
    """Per lane (a node's axis; its bins at first..first + nb - 1): the cheapest plane's
    A_L N_L + A_R N_R (inf if none is valid), the last bin on its left, and the boxes of
    the two sides. A bin counts ``cnt_left`` towards its left side and ``cnt_right``
    towards its right; a plane is valid with references on both sides, fewer than ``limit``
    on each."""
    width = dr.width(first)
    inf = float("inf")
    r_cost = dr.zeros(t.Float, dr.width(cnt_right))
    r_num = dr.zeros(t.UInt32, dr.width(cnt_right))
    rlo, rhi, rn = dr.full(t.Array3f, inf, width), dr.full(t.Array3f, -inf, width), dr.zeros(t.UInt32, width)
    b = t.UInt32(nb - 1)
    while b > 0:
        slot = first + b
        lo, hi = boxes.get(slot)
        rlo, rhi = dr.minimum(rlo, lo), dr.maximum(rhi, hi)
        rn += dr.gather(t.UInt32, cnt_right, slot)
        dr.scatter(r_cost, _cost(scaled_half_area(rlo, rhi, scale), rn, t), slot)
        dr.scatter(r_num, rn, slot)
        b -= 1
    dr.eval(r_cost, r_num)
    llo, lhi, ln = dr.full(t.Array3f, inf, width), dr.full(t.Array3f, -inf, width), dr.zeros(t.UInt32, width)
    best, best_b = dr.full(t.Float, inf, width), dr.zeros(t.UInt32, width)
    b = dr.zeros(t.UInt32, width)
    while b + 1 < nb:
        slot = first + b
        lo, hi = boxes.get(slot)
        llo, lhi = dr.minimum(llo, lo), dr.maximum(lhi, hi)
        ln += dr.gather(t.UInt32, cnt_left, slot)
        rn = dr.gather(t.UInt32, r_num, slot + 1)
        cost = _cost(scaled_half_area(llo, lhi, scale), ln, t) + dr.gather(t.Float, r_cost, slot + 1)
        ok = (ln > 0) & (rn > 0) & (ln < limit) & (rn < limit)
        if ok & (cost < best):
            best, best_b = cost, b
        b += 1
    llo, lhi = dr.full(t.Array3f, inf, width), dr.full(t.Array3f, -inf, width)
    rlo, rhi = dr.full(t.Array3f, inf, width), dr.full(t.Array3f, -inf, width)
    b = dr.zeros(t.UInt32, width)
    while b < nb:
        lo, hi = boxes.get(first + b)
        if b <= best_b:
            llo, lhi = dr.minimum(llo, lo), dr.maximum(lhi, hi)
        else:
            rlo, rhi = dr.minimum(rlo, lo), dr.maximum(rhi, hi)
        b += 1
    return best, best_b, llo, lhi, rlo, rhi


def _cut(t, p, is_tri, axis, pos, lo, hi):
    """Both sides' boxes of a reference (triangle ``p`` within [lo, hi], or a box where not
    ``is_tri``) at the plane ``pos`` along ``axis``."""
    l_lo, l_hi, r_lo, r_hi = side_boxes(t, p, axis, pos, lo, hi)
    bl_hi, br_lo = t.Array3f(hi), t.Array3f(lo)
    for k in range(3):
        bl_hi[k] = dr.select(axis == k, dr.minimum(hi[k], pos), hi[k])
        br_lo[k] = dr.select(axis == k, dr.maximum(lo[k], pos), lo[k])
    return (dr.select(is_tri, l_lo, lo), dr.select(is_tri, l_hi, bl_hi),
            dr.select(is_tri, r_lo, br_lo), dr.select(is_tri, r_hi, hi))


@dr.syntax
def _chop(t, p, is_tri, axis, lo, hi, b0, b1, n_lo, step, first, boxes):
    """Adds to spatial bins first + b0..b1 along ``axis`` the boxes of the reference's part
    in each (bin b spans n_lo + b step .. n_lo + (b + 1) step)."""
    plo, phi = t.Array3f(lo), t.Array3f(hi)
    alive = dr.full(t.Bool, True, dr.width(b0))
    b = t.UInt32(b0)
    while alive & (b < b1):
        pos = dr.fma(t.Float(b + 1), step, n_lo)
        l_lo, l_hi, r_lo, r_hi = _cut(t, p, is_tri, axis, pos, plo, phi)
        boxes.add(first + b, l_lo, l_hi, nonempty(l_lo, l_hi))
        alive = nonempty(r_lo, r_hi)
        plo, phi = r_lo, r_hi
        b += 1
    boxes.add(first + b, plo, phi, alive)


class _Level:
    """The references of one level, sorted by node (``node``: index among the level's nodes)."""

    def __init__(self, ids, lo, hi, node, m):
        self.ids, self.lo, self.hi, self.node, self.m = ids, lo, hi, node, m


def spatial_hierarchy(vertices, faces, ids, lo, hi, *, alpha: float, node_cost: float, triangle_cost: float,
                      max_leaf_size: int, max_spatial_depth: int, max_duplication: float, progress=None):
    """(left, right, ids, lo, hi): the binary hierarchy (device_tree's form: inner nodes
    0..n-2, reference k as node n - 1 + k) over the n references it made of the primitives
    ``ids`` with boxes ``lo``, ``hi`` (see module); spatial splits stop at the level that would
    take the references past ``max_duplication`` times the primitives."""
    t = plain_types()
    corners = triangle_corners(vertices, faces)

    scale = inverse_extent(lo, hi)
    root_lo = t.Array3f(dr.min(lo.x), dr.min(lo.y), dr.min(lo.z))
    root_hi = t.Array3f(dr.max(hi.x), dr.max(hi.y), dr.max(hi.z))
    # Values that differ from scene to scene or level to level enter the kernels as opaque
    # scalars (a Python number would be a literal, and each new one a new kernel to compile).
    tri_count = dr.opaque(t.UInt32, int(np.shape(faces)[0]))
    min_overlap = dr.opaque(t.Float, float(alpha) * float(scaled_half_area(root_lo, root_hi, scale).numpy()[0]))
    n0 = len(ids)
    level = _Level(ids, t.Array3f(lo), t.Array3f(hi), dr.zeros(t.UInt32, n0), 1)
    parent = is_right = None                    # of the nodes below the root, set per level
    out_ids, out_lo, out_hi = [], [], []
    links = []                                  # (parent inner id, is right, child value) per level
    next_inner, next_ref, depth, shown = 0, 0, 0, 0.0
    budget, spatial_on = int(max_duplication * n0), True
    while level.m:
        if depth == MAX_LEVELS:
            raise RuntimeError("the device SBVH did not converge (a level's children as large as their parents)")
        m, r = level.m, dr.width(level.ids)
        node = level.node
        cnt = dr.zeros(t.UInt32, m)
        dr.scatter_reduce(dr.ReduceOp.Add, cnt, 1, node, mode=_MODE)
        nbox, cbox = _Boxes(t, m), _Boxes(t, m)
        nbox.add(node, level.lo, level.hi)
        centre = level.lo * 0.5 + level.hi * 0.5
        cbox.add(node, centre, centre)
        dr.eval(cnt)
        nbox.eval(), cbox.eval()

        leaf = cnt == 1
        split = ~leaf
        inner_id = dr.opaque(t.UInt32, next_inner) + dr.prefix_sum(t.UInt32(split))
        leaf_slot = dr.opaque(t.UInt32, next_ref) + dr.prefix_sum(t.UInt32(leaf))
        value = dr.select(leaf, leaf_slot | _TAG, inner_id)
        dr.eval(inner_id, leaf_slot, value)
        if depth:
            links.append((parent, is_right, value))
        n_split = int(dr.count(split).numpy()[0])
        n_leaf = m - n_split
        ref_leaf = dr.gather(t.Bool, leaf, node)
        done = dr.compress(ref_leaf)
        if len(done):
            out_ids.append(dr.gather(t.UInt32, level.ids, done))
            out_lo.append(dr.gather(t.Array3f, level.lo, done))
            out_hi.append(dr.gather(t.Array3f, level.hi, done))
        next_inner, next_ref = next_inner + n_split, next_ref + n_leaf
        if progress is not None:            # references in leaves, of those made so far (never backwards)
            shown = max(shown, next_ref / max(next_ref + r - len(done), 1))
            progress(round(shown * n0), n0)
        if n_split == 0:
            break

        # Object bins over the centres' bounds.
        nb = dr.minimum(t.UInt32(1) << (32 - dr.lzcnt(dr.maximum(cnt, 2) - 1)), BINS)
        base = dr.prefix_sum(3 * nb)
        n_bins = int(dr.sum(3 * nb).numpy()[0])
        lane = dr.arange(t.UInt32, 3 * m)
        lane_node, lane_axis = lane // 3, lane % 3
        lane_nb = dr.gather(t.UInt32, nb, lane_node)
        lane_first = dr.gather(t.UInt32, base, lane_node) + lane_axis * lane_nb
        c_lo, c_hi = cbox.get(lane_node)
        n_lo, n_hi = nbox.get(lane_node)
        c_lo_a, c_ext = component(c_lo, lane_axis), component(c_hi - c_lo, lane_axis)
        n_lo_a, n_ext = component(n_lo, lane_axis), component(n_hi - n_lo, lane_axis)
        c_scale = dr.select(c_ext > 0, t.Float(lane_nb) / c_ext, 0.0)
        n_step = n_ext / t.Float(lane_nb)
        n_scale = dr.select(n_ext > 0, t.Float(lane_nb) / n_ext, 0.0)
        dr.eval(lane_nb, lane_first, c_lo_a, c_scale, n_lo_a, n_step, n_scale)

        r_nb = dr.gather(t.UInt32, nb, node)
        obins, ocnt = _Boxes(t, n_bins), dr.zeros(t.UInt32, n_bins)
        for k in range(3):
            s = 3 * node + k
            b = _bin(t, centre[k], dr.gather(t.Float, c_lo_a, s), dr.gather(t.Float, c_scale, s), r_nb)
            slot = dr.gather(t.UInt32, lane_first, s) + b
            dr.scatter_reduce(dr.ReduceOp.Add, ocnt, 1, slot, mode=_MODE)
            obins.add(slot, level.lo, level.hi)
        dr.eval(ocnt)
        obins.eval()
        lane_cnt = dr.gather(t.UInt32, cnt, lane_node)
        o_cost, o_b, o_llo, o_lhi, o_rlo, o_rhi = _sweep(t, lane_first, lane_nb, ocnt, ocnt, obins,
                                                         dr.full(t.UInt32, 0xFFFFFFFF, 3 * m), scale)
        dr.eval(o_cost, o_b, o_llo, o_lhi, o_rlo, o_rhi)
        i_lo, i_hi = dr.maximum(o_llo, o_rlo), dr.minimum(o_lhi, o_rhi)      # the two sides' overlap
        overlap = dr.select(dr.isfinite(o_cost) & nonempty(i_lo, i_hi), scaled_half_area(i_lo, i_hi, scale), 0.0)
        node_lane = 3 * dr.arange(t.UInt32, m)          # each node's first lane (axis 0)

        def best_axis(cost):
            c = [dr.gather(t.Float, cost, node_lane + k) for k in range(3)]
            axis = dr.select((c[0] <= c[1]) & (c[0] <= c[2]), 0, dr.select(c[1] <= c[2], 1, 2))
            return t.UInt32(axis), dr.minimum(dr.minimum(c[0], c[1]), c[2])

        o_axis, o_best = best_axis(o_cost)
        o_split = dr.gather(t.UInt32, o_b, node_lane + o_axis)
        o_overlap = dr.gather(t.Float, overlap, node_lane + o_axis)
        dr.eval(o_axis, o_best, o_split, o_overlap)

        # Spatial bins over the node's box, where the object split's children overlap.
        area = scaled_half_area(*nbox.get(dr.arange(t.UInt32, m)), scale)
        leafish = t.Float(cnt) * float(triangle_cost) * area
        candidate = split & (o_overlap >= min_overlap) & (o_overlap > 0) & (depth < max_spatial_depth) & spatial_on
        s_axis, s_best, s_split = dr.zeros(t.UInt32, m), dr.full(t.Float, float("inf"), m), dr.zeros(t.UInt32, m)
        if dr.any(candidate):
            sel = dr.compress(dr.gather(t.Bool, candidate, node))
            s_ids, s_lo, s_hi, s_node = (dr.gather(type(x), x, sel) for x in (level.ids, level.lo, level.hi, node))
            p = corners(s_ids)
            is_tri = s_ids < tri_count
            sbins, sent, sext = _Boxes(t, n_bins), dr.zeros(t.UInt32, n_bins), dr.zeros(t.UInt32, n_bins)
            for k in range(3):
                s = 3 * s_node + k
                a_lo = dr.gather(t.Float, n_lo_a, s)
                a_scale = dr.gather(t.Float, n_scale, s)
                s_nb = dr.gather(t.UInt32, nb, s_node)
                first = dr.gather(t.UInt32, lane_first, s)
                b0 = _bin(t, s_lo[k], a_lo, a_scale, s_nb)
                b1 = dr.maximum(_bin(t, s_hi[k], a_lo, a_scale, s_nb), b0)
                dr.scatter_reduce(dr.ReduceOp.Add, sent, 1, first + b0, mode=_MODE)
                dr.scatter_reduce(dr.ReduceOp.Add, sext, 1, first + b1, mode=_MODE)
                _chop(t, p, is_tri, t.UInt32(k), s_lo, s_hi, b0, b1, a_lo, dr.gather(t.Float, n_step, s), first, sbins)
                dr.eval(sent, sext)
                sbins.eval()
            sp_cost, sp_b, *_ = _sweep(t, lane_first, lane_nb, sent, sext, sbins, lane_cnt, scale)
            lane_cand = dr.gather(t.Bool, candidate, lane_node)
            sp_cost = dr.select(lane_cand, sp_cost, float("inf"))
            dr.eval(sp_cost, sp_b)
            s_axis, s_best = best_axis(sp_cost)
            s_split = dr.gather(t.UInt32, sp_b, node_lane + s_axis)
        # The SAH's choice: spatial where cheaper than the object split and than a leaf.
        spatial = split & (s_best < o_best) & ((cnt > max_leaf_size) | (node_cost * area + triangle_cost * s_best < leafish))
        fallback = t.UInt32(dr.select(dr.isfinite(o_best), 0, 2))      # the object split, else halving
        kind = dr.select(spatial, 1, fallback)
        axis = t.UInt32(dr.select(spatial, s_axis, o_axis))
        plane = dr.select(spatial, s_split, o_split)
        dr.eval(kind, axis, plane)

        # Partition; a spatial split whose children came out empty or whole falls back.
        rank = dr.arange(t.UInt32, r)
        first_ref = dr.full(t.UInt32, 0xFFFFFFFF, m)
        dr.scatter_reduce(dr.ReduceOp.Min, first_ref, rank, node, mode=_MODE)
        rank -= dr.gather(t.UInt32, first_ref, node)
        for attempt in range(2):
            r_kind = dr.gather(t.UInt32, kind, node, ~ref_leaf)
            r_axis = dr.gather(t.UInt32, axis, node)
            r_plane = dr.gather(t.UInt32, plane, node)
            s = 3 * node + r_axis
            c_b = _bin(t, component(centre, r_axis), dr.gather(t.Float, c_lo_a, s), dr.gather(t.Float, c_scale, s), r_nb)
            go_left = dr.select(r_kind == 0, c_b <= r_plane, rank < dr.gather(t.UInt32, cnt, node) // 2) & ~ref_leaf
            go_right = ~go_left & ~ref_leaf
            lb_lo, lb_hi, rb_lo, rb_hi = (t.Array3f(x) for x in (level.lo, level.hi, level.lo, level.hi))
            dr.eval(go_left, go_right)
            cut = dr.compress((r_kind == 1) & ~ref_leaf)
            if len(cut):
                # Spatial splits: each reference by its box, a straddler cut along its triangle.
                c_ids, c_lo, c_hi, c_axis, c_plane, c_s = (dr.gather(type(x), x, cut) for x in
                                                           (level.ids, level.lo, level.hi, r_axis, r_plane, s))
                pos = dr.fma(t.Float(c_plane + 1), dr.gather(t.Float, n_step, c_s), dr.gather(t.Float, n_lo_a, c_s))
                a_lo, a_hi = component(c_lo, c_axis), component(c_hi, c_axis)
                l_lo, l_hi, rr_lo, rr_hi = _cut(t, corners(c_ids), c_ids < tri_count, c_axis, pos, c_lo, c_hi)
                l_ok, r_ok = nonempty(l_lo, l_hi), nonempty(rr_lo, rr_hi)
                whole_left, whole_right = a_hi <= pos, a_lo >= pos
                sp_left = whole_left | (~whole_right & (l_ok | ~r_ok))
                sp_right = ~whole_left & (whole_right | r_ok)
                both = sp_left & sp_right
                dr.scatter(go_left, sp_left, cut)
                dr.scatter(go_right, sp_right, cut)
                dr.scatter(lb_lo, dr.select(both, l_lo, c_lo), cut)
                dr.scatter(lb_hi, dr.select(both, l_hi, c_hi), cut)
                dr.scatter(rb_lo, dr.select(both, rr_lo, c_lo), cut)
                dr.scatter(rb_hi, dr.select(both, rr_hi, c_hi), cut)
            n_l, n_r = dr.zeros(t.UInt32, m), dr.zeros(t.UInt32, m)
            dr.scatter_reduce(dr.ReduceOp.Add, n_l, 1, node, go_left, mode=_MODE)
            dr.scatter_reduce(dr.ReduceOp.Add, n_r, 1, node, go_right, mode=_MODE)
            dr.eval(go_left, go_right, lb_lo, lb_hi, rb_lo, rb_hi, n_l, n_r)
            bad = (kind == 1) & ((n_l == 0) | (n_r == 0) | (n_l >= cnt) | (n_r >= cnt))
            if next_ref + int(dr.sum(n_l + n_r).numpy()[0]) > budget:
                bad, spatial_on = kind == 1, False      # over the reference budget: no more spatial splits
            if not dr.any(bad):
                break
            kind = dr.select(bad, fallback, kind)
            axis = dr.select(bad, o_axis, axis)
            plane = dr.select(bad, o_split, plane)
            dr.eval(kind, axis, plane)

        # The next level: split node j's children are 2 rank(j) and 2 rank(j) + 1.
        child = 2 * dr.prefix_sum(t.UInt32(split))
        entries = t.UInt32(go_left) + t.UInt32(go_right)
        off = dr.prefix_sum(entries)
        total = int(dr.sum(entries).numpy()[0])
        r_child = dr.gather(t.UInt32, child, node)
        new_ids, new_node = dr.zeros(t.UInt32, total), dr.zeros(t.UInt32, total)
        new_lo, new_hi = dr.zeros(t.Array3f, total), dr.zeros(t.Array3f, total)
        for side, go, b_lo, b_hi in ((0, go_left, lb_lo, lb_hi), (1, go_right, rb_lo, rb_hi)):
            at = off + (t.UInt32(go_left) if side else 0)
            dr.scatter(new_ids, level.ids, at, go)
            dr.scatter(new_node, r_child + side, at, go)
            dr.scatter(new_lo, b_lo, at, go)
            dr.scatter(new_hi, b_hi, at, go)
        dr.eval(new_ids, new_node, new_lo, new_hi)
        order = dr.argsort(new_node)               # stable: each child's references in their order
        level = _Level(*(dr.gather(type(x), x, order) for x in (new_ids, new_lo, new_hi, new_node)), 2 * n_split)
        dr.eval(level.ids, level.lo, level.hi, level.node)
        two = dr.arange(t.UInt32, 2 * n_split)
        split_nodes = dr.compress(split)
        parent = dr.gather(t.UInt32, inner_id, dr.gather(t.UInt32, split_nodes, two >> 1))
        is_right = (two & 1) == 1
        dr.eval(parent, is_right)
        depth += 1

    n = next_ref
    left, right = dr.zeros(t.UInt32, n - 1), dr.zeros(t.UInt32, n - 1)
    for par, rgt, val in links:
        child = dr.select((val & _TAG) != 0, dr.opaque(t.UInt32, n - 1) + (val & ~t.UInt32(_TAG)), val)
        dr.scatter(left, child, par, ~rgt)
        dr.scatter(right, child, par, rgt)
    ids = cat(out_ids)
    lo = t.Array3f(*[cat([x[k] for x in out_lo]) for k in range(3)])
    hi = t.Array3f(*[cat([x[k] for x in out_hi]) for k in range(3)])
    dr.eval(left, right, ids, lo, hi)
    return left, right, ids, lo, hi


def build_dsbvh(vertices, faces, *, max_leaf_size: int = 8, max_depth: int = MAX_DEPTH, node_cost: float = 1.0,
                triangle_cost: float = 1.0, alpha: float = 1e-5, max_spatial_depth: int = 48,
                max_duplication: float = 2.0, optimize: str = "none", progress=None, extra_boxes=None) -> BVH:
    """Build a spatial split BVH on the active Dr.Jit backend (see module): spatial splits
    in nodes less than ``max_spatial_depth`` levels deep whose best object split's children
    overlap by at least ``alpha`` times the root's surface area, until the references would
    exceed ``max_duplication`` times the primitives (a bound on memory); ``optimize="treelet"``
    restructures the hierarchy; SAH leaves of at most ``max_leaf_size`` references. A
    triangle can be listed in several leaves. A tree deeper than ``max_depth`` is an error."""
    from .device_tree import device_build
    options = dict(max_leaf_size=int(max_leaf_size), max_depth=int(max_depth), node_cost=float(node_cost),
                   triangle_cost=float(triangle_cost), alpha=float(alpha), max_spatial_depth=int(max_spatial_depth),
                   max_duplication=float(max_duplication),
                   optimize=str(optimize))
    if not options["alpha"] >= 0 or options["max_spatial_depth"] < 0 or not options["max_duplication"] >= 1:
        raise ValueError(f"build_dsbvh needs alpha >= 0, max_spatial_depth >= 0 and max_duplication >= 1, "
                         f"got {options}")

    def hierarchy(ids, lo, hi, step):
        return spatial_hierarchy(vertices, faces, ids, lo, hi, alpha=options["alpha"], node_cost=options["node_cost"],
                                 triangle_cost=options["triangle_cost"], max_leaf_size=options["max_leaf_size"],
                                 max_spatial_depth=options["max_spatial_depth"],
                                 max_duplication=options["max_duplication"], progress=step)
    return device_build("dsbvh", vertices, faces, options, hierarchy, progress, extra_boxes, references=True)
