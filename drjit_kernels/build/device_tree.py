"""From the binary hierarchy of a device builder to the neutral BVH (bvh.py), as Dr.Jit
kernels: bottom-up boxes and the SAH collapse into leaves, top-down the node numbering.

The hierarchy has n primitive leaves (node n - 1 + k is the k-th primitive of the sorted
order) and n - 1 inner nodes (0 is the root), given by their two children. Bottom up
(Nodes.bottom_up), pass by pass, each node is finished from two children finished before
(treelet.py's sweeps run the same way). Each node's optimal SAH cost (sah.SahCost: a leaf
of at most ``max_leaf_size`` primitives, or the node plus its children's costs) decides
where subtrees become leaves. Top down, the
kept nodes are numbered with the two children of a node next to each other, and each
leaf's primitives are listed in prim_index. Both sweeps take one pass per level.
"""

from __future__ import annotations

from time import perf_counter

import drjit as dr
import numpy as np

from .bvh import BVH
from ..backend import plain_types
from .device_prims import primitive_boxes, sorted_primitives
from .sah import SahCost
from .top_down import empty_bvh

OPTIMIZERS = ("none", "treelet")
"""What may follow a device builder's hierarchy: nothing, or treelet restructuring (treelet.py)."""


def half_area64(t, lo, hi):
    """Half surface areas of boxes, in float64 (sums of unnormalised costs cannot overflow)."""
    e = t.Array3f(dr.maximum(hi - lo, 0.0))
    e64 = [t.Float64(e[k]) for k in range(3)]
    return e64[0] * e64[1] + e64[2] * (e64[0] + e64[1])


class Nodes:
    """Per node of a hierarchy over n primitives (inner 0..n-2, primitive k at n - 1 + k):
    box, primitive count and SAH cost (in ``cost_type``, areas from ``area``), and the parent
    of each node; the primitives' entries filled in, the inner ones by ``refit``."""

    def __init__(self, t, left, right, lo, hi, sah, max_leaf_size: int, area, cost_type):
        n = len(lo.x)
        total = 2 * n - 1
        self.first_prim = dr.opaque(t.UInt32, n - 1)      # node of primitive 0 (not a literal)
        prims = self.first_prim + dr.arange(t.UInt32, n)
        self.t, self.n, self.left, self.right = t, n, left, right
        self.sah, self.max_leaf_size, self.area = sah, max_leaf_size, area
        self.lo, self.hi = dr.zeros(t.Float, 3 * total), dr.zeros(t.Float, 3 * total)
        dr.scatter(self.lo, lo, prims)
        dr.scatter(self.hi, hi, prims)
        self.cnt = dr.zeros(t.UInt32, total)
        dr.scatter(self.cnt, 1, prims)
        self.cost = dr.zeros(cost_type, total)
        dr.scatter(self.cost, sah.leaf(area(t, lo, hi), 1), prims)
        self.parent = dr.zeros(t.UInt32, total)
        k = dr.arange(t.UInt32, n - 1)
        dr.scatter(self.parent, k, left)
        dr.scatter(self.parent, k, right)
        dr.eval(self.lo, self.hi, self.cnt, self.cost, self.parent)

    def bottom_up(self):
        """The inner nodes, pass by pass (UInt32 arrays), each after both its children:
        the nodes finished in the previous pass bump a counter of their parent, and the
        parents whose second child arrived form the next pass (Karras 2012's atomic counters,
        with a pass boundary instead of a memory fence)."""
        t = self.t
        arrivals = dr.zeros(t.UInt32, self.n - 1)
        frontier = self.first_prim + dr.arange(t.UInt32, self.n)
        while True:
            up = dr.gather(t.UInt32, self.parent, frontier)
            old = dr.scatter_inc(arrivals, up)
            dr.eval(old)
            p = dr.gather(t.UInt32, up, dr.compress(old == 1))
            # Evaluated each pass: near the root a pass holds one node, and a gather from a
            # one-entry array folds into its expression, so the passes' parent lookups would
            # chain into one kernel per chain length, a new one for a deeper scene.
            dr.eval(p)
            if len(p) == 0:
                if not (len(frontier) == 1 and frontier.numpy()[0] == 0):
                    raise RuntimeError("the device builder's hierarchy is not a tree "
                                       "(a node has no finished parent)")
                return
            yield p
            frontier = p

    def refit(self, p):
        """Box, count and SAH cost of nodes ``p`` from their children's, written; returns
        (children, whether each node is best as a leaf). The values are evaluated before they
        are written, so that no pending read holds the arrays (a scatter would copy them)."""
        t, sah = self.t, self.sah
        l, r = dr.gather(t.UInt32, self.left, p), dr.gather(t.UInt32, self.right, p)
        plo = dr.minimum(dr.gather(t.Array3f, self.lo, l), dr.gather(t.Array3f, self.lo, r))
        phi = dr.maximum(dr.gather(t.Array3f, self.hi, l), dr.gather(t.Array3f, self.hi, r))
        cost_type = type(self.cost)
        pcnt = dr.gather(t.UInt32, self.cnt, l) + dr.gather(t.UInt32, self.cnt, r)
        area = self.area(t, plo, phi)
        split = sah.inner(area, dr.gather(cost_type, self.cost, l) + dr.gather(cost_type, self.cost, r))
        whole = sah.leaf(area, cost_type(pcnt))
        leaf = (pcnt <= self.max_leaf_size) & (whole <= split)
        vals = plo, phi, pcnt, dr.select(leaf, whole, split)
        dr.eval(*vals, leaf, l, r)
        for target, value in zip((self.lo, self.hi, self.cnt, self.cost), vals):
            dr.scatter(target, value, p)
        dr.eval(self.lo, self.hi, self.cnt, self.cost)
        return l, r, leaf


def finish(left, right, ids, lo, hi, *, n_triangles: int, max_leaf_size: int, node_cost: float,
           triangle_cost: float, progress=None) -> BVH:
    """The BVH over the sorted primitives ``ids`` with boxes ``lo``, ``hi`` (Array3f, n each)
    and the binary hierarchy ``left``, ``right`` (UInt32, n - 1 each; see module)."""
    t = plain_types()
    n = len(ids)
    nodes = Nodes(t, left, right, lo, hi, SahCost(node_cost, triangle_cost), max_leaf_size, half_area64, t.Float64)
    inner = dr.arange(t.UInt32, 2 * n - 1) < nodes.first_prim
    size = dr.select(inner, 0, t.UInt32(1))
    as_leaf = ~inner
    dr.eval(size, as_leaf)
    for p in nodes.bottom_up():
        l, r, leaf = nodes.refit(p)
        psize = dr.select(leaf, 1, 1 + dr.gather(t.UInt32, size, l) + dr.gather(t.UInt32, size, r))
        dr.eval(psize)
        dr.scatter(as_leaf, leaf, p)
        dr.scatter(size, psize, p)
        dr.eval(as_leaf, size)
    n_out = int(size.numpy()[0])
    out = _emit(t, n, n_out, left, right, ids, nodes.lo, nodes.hi, nodes.cnt, size, as_leaf, progress)
    out.n_triangles = n_triangles
    return out


def _emit(t, n, n_out, left, right, ids, nlo, nhi, cnt, size, as_leaf, progress):
    """Top down: the kept nodes in the order root, then for every inner node its two
    children side by side followed by the left child's descendants, then the right's."""
    o_lo, o_hi = dr.zeros(t.Float, 3 * n_out), dr.zeros(t.Float, 3 * n_out)
    o_left = dr.full(t.Int32, -1, n_out)
    o_first, o_count = dr.zeros(t.UInt32, n_out), dr.zeros(t.UInt32, n_out)
    prim_index = dr.zeros(t.UInt32, n)
    # Frontier entries: node, its slot (or the slot of the leaf it lies under), the slot of
    # its children's pair, its first primitive, its depth, and whether it is kept.
    fn = t.UInt32(0)
    slot, pair, first, depth, kept = t.UInt32(0), t.UInt32(1), t.UInt32(0), t.UInt32(0), t.Bool(True)
    max_depth, placed = 0, 0
    first_prim = dr.opaque(t.UInt32, n - 1)        # not a literal: one kernel per level for every scene
    while len(fn):
        is_prim = fn >= first_prim
        leaf_here = kept & dr.gather(t.Bool, as_leaf, fn)
        dr.scatter(o_lo, dr.gather(t.Array3f, nlo, fn), slot, kept)
        dr.scatter(o_hi, dr.gather(t.Array3f, nhi, fn), slot, kept)
        dr.scatter(o_first, first, slot, leaf_here)
        dr.scatter(o_count, dr.gather(t.UInt32, cnt, fn), slot, leaf_here)
        dr.scatter(prim_index, dr.gather(t.UInt32, ids, fn - first_prim, is_prim), first, is_prim)
        go = ~is_prim
        split = go & kept & ~leaf_here
        dr.scatter(o_left, t.Int32(pair), slot, split)
        dr.eval(o_lo, o_hi, o_first, o_count, prim_index, o_left)
        keep_depth = dr.select(kept, depth, 0)
        max_depth = max(max_depth, int(dr.max(keep_depth).numpy()[0]) if len(keep_depth) else 0)
        placed += int(dr.count(is_prim).numpy()[0]) if len(is_prim) else 0
        if progress is not None:
            progress(placed, n)
        sel = dr.compress(go)
        if len(sel) == 0:
            break
        fn_s = dr.gather(t.UInt32, fn, sel)
        l, r = dr.gather(t.UInt32, left, fn_s), dr.gather(t.UInt32, right, fn_s)
        split_s = dr.gather(t.Bool, split, sel)
        slot_s, pair_s = dr.gather(t.UInt32, slot, sel), dr.gather(t.UInt32, pair, sel)
        first_s, depth_s = dr.gather(t.UInt32, first, sel), dr.gather(t.UInt32, depth, sel)
        size_l = dr.gather(t.UInt32, size, l)
        cnt_l = dr.gather(t.UInt32, cnt, l)
        m = len(sel)
        two = dr.arange(t.UInt32, 2 * m)
        half, right_side = two >> 1, (two & 1) == 1
        fn = dr.select(right_side, dr.gather(t.UInt32, r, half), dr.gather(t.UInt32, l, half))
        sp = dr.gather(t.Bool, split_s, half)
        own = dr.gather(t.UInt32, pair_s, half) + dr.select(right_side, 1, 0)
        slot = dr.select(sp, own, dr.gather(t.UInt32, slot_s, half))
        pair = dr.select(right_side, dr.gather(t.UInt32, pair_s, half) + 1 + dr.gather(t.UInt32, size_l, half),
                         dr.gather(t.UInt32, pair_s, half) + 2)
        first = dr.gather(t.UInt32, first_s, half) + dr.select(right_side, dr.gather(t.UInt32, cnt_l, half), 0)
        depth = dr.gather(t.UInt32, depth_s, half) + 1
        kept = sp
        dr.eval(fn, slot, pair, first, depth, kept)

    o_left = o_left.numpy().astype(np.int32)
    lo = o_lo.numpy().reshape(-1, 3)
    hi = o_hi.numpy().reshape(-1, 3)
    bvh = BVH(lo=lo.astype(np.float32), hi=hi.astype(np.float32), left=o_left,
              right=np.where(o_left >= 0, o_left + 1, -1).astype(np.int32),
              first=o_first.numpy().astype(np.int32), count=o_count.numpy().astype(np.int32),
              prim_index=prim_index.numpy().astype(np.uint32), n_triangles=0)
    bvh.depth = max_depth
    return bvh


def drop_repeats(bvh: BVH) -> BVH:
    """``bvh`` with each leaf listing a primitive once (pieces of one split triangle can meet
    in a leaf: one test finds its hit)."""
    leaves = np.flatnonzero(bvh.left < 0)
    if not len(bvh.prim_index):
        return bvh
    leaves = leaves[np.argsort(bvh.first[leaves], kind="stable")]
    owner = np.repeat(np.arange(len(leaves)), bvh.count[leaves])
    prims = bvh.prim_index[bvh.leaf_slots(leaves)]
    order = np.lexsort((prims, owner))
    owner, prims = owner[order], prims[order]
    keep = np.ones(len(prims), bool)
    keep[1:] = (owner[1:] != owner[:-1]) | (prims[1:] != prims[:-1])
    count = np.bincount(owner[keep], minlength=len(leaves)).astype(np.int32)
    bvh.prim_index = prims[keep].astype(np.uint32)
    bvh.count[leaves] = count
    bvh.first[leaves] = (np.cumsum(count) - count).astype(np.int32)
    return bvh


def single_leaf(ids, lo, hi, n_triangles: int) -> BVH:
    """The tree over one primitive: a lone leaf."""
    b = np.concatenate([lo.numpy().reshape(-1, 3), hi.numpy().reshape(-1, 3)], axis=1)
    return BVH(lo=b[:, :3].astype(np.float32), hi=b[:, 3:].astype(np.float32), left=np.full(1, -1, np.int32),
               right=np.full(1, -1, np.int32), first=np.zeros(1, np.int32), count=np.ones(1, np.int32),
               prim_index=ids.numpy().astype(np.uint32), n_triangles=n_triangles)


def check_depth(builder: str, depth: int, max_depth: int) -> None:
    """A ValueError when a bottom-up tree came out deeper than ``max_depth``: these builders
    cannot bound the depth; the top-down ones can."""
    if depth > max_depth:
        raise ValueError(f"the {builder} BVH is {depth} levels deep, more than max_depth={max_depth} "
                         f"(the traversal stack's bound); use builder 'sah', 'sweep' or 'sbvh', which "
                         f"keep to max_depth, or raise max_depth and the stack size")


def _phase(progress, n: int, start: float, share: float):
    """A progress callback for one phase of a build: its (done, total) as the share of the
    whole build's n primitives from ``start`` to ``start + share``."""
    if progress is None:
        return None
    return lambda done, total: progress(min(n, int(n * (start + share * done / max(total, 1)))), n)


def device_build(name, vertices, faces, options, hierarchy, progress, extra_boxes, references: bool = False) -> BVH:
    """A device builder: sort the primitives, ``hierarchy(codes, lo, hi, progress)`` ->
    (left, right), then the boxes, the SAH leaves and the numbering (device_tree.finish);
    ``progress(done, n)`` runs through the phases. With ``references`` the hierarchy makes
    its own references of the unsorted primitives: ``hierarchy(ids, lo, hi, progress)`` ->
    (left, right, ids, lo, hi)."""
    t0 = perf_counter()
    if options["max_leaf_size"] < 1 or options["max_depth"] < 0:
        raise ValueError(f"build_{name} needs max_leaf_size >= 1 and max_depth >= 0, got {options}")
    if options.get("optimize", "none") not in OPTIMIZERS:
        raise ValueError(f"build_{name}: optimize={options['optimize']!r} is not one of {', '.join(OPTIMIZERS)}")
    n_triangles = int(faces.shape[0])
    n_extra = 0 if extra_boxes is None else int(extra_boxes.shape[1])
    if not options.get("presplit", 0.0) >= 0:
        raise ValueError(f"build_{name} needs presplit >= 0 (a fraction of extra references), got {options['presplit']}")
    if references:
        ids, lo, hi = primitive_boxes(vertices, faces, extra_boxes)
        kept = len(ids)
    else:
        ids, lo, hi, codes, kept = sorted_primitives(vertices, faces, extra_boxes, options.get("presplit", 0.0))
    n = len(ids)
    cost = dict(max_leaf_size=options["max_leaf_size"], node_cost=options["node_cost"],
                triangle_cost=options["triangle_cost"])
    if n == 0:
        bvh = empty_bvh(n_triangles)
    elif n == 1:
        bvh = single_leaf(ids, lo, hi, n_triangles)
    else:
        treelet = options.get("optimize", "none") == "treelet"
        phases = (0.5, 0.3, 0.2) if treelet else (0.6, 0.0, 0.4)      # rough shares of the build time
        if references:
            left, right, ids, lo, hi = hierarchy(ids, lo, hi, _phase(progress, n, 0.0, phases[0]))
        else:
            left, right = hierarchy(codes, lo, hi, _phase(progress, n, 0.0, phases[0]))
        dr.eval(left, right)
        if treelet:
            from .treelet import optimize
            left, right = optimize(left, right, lo, hi, progress=_phase(progress, n, phases[0], phases[1]), **cost)
            dr.eval(left, right)
        bvh = finish(left, right, ids, lo, hi, n_triangles=n_triangles,
                     progress=_phase(progress, n, phases[0] + phases[1], phases[2]), **cost)
        if len(ids) > kept:
            bvh = drop_repeats(bvh)
    if progress is not None and n <= 1:
        progress(n, n)
    check_depth(name, bvh.depth, options["max_depth"])
    bvh.builder, bvh.options = name, options
    bvh.sah_cost = SahCost(options["node_cost"], options["triangle_cost"]).tree(bvh)
    bvh.excluded = n_triangles + n_extra - kept
    bvh.build_seconds = perf_counter() - t0
    return bvh
