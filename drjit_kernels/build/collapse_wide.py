"""Collapse a binary BVH into a wide (8-ary) BVH of minimal SAH cost.

The dynamic programme of Ylitie, Karras & Laine, "Efficient Incoherent Ray
Traversal on GPUs Through Compressed Wide BVHs" (HPG 2017), Sec. 3.1. Bottom-up,
each binary node n gets C(n, i), i = 1..W, the least cost of the subtree of n
represented as at most i roots (wide leaf children or wide nodes):

    C_leaf(n)         = A(n) * c_prim * tris(n)        if tris(n) <= max_leaf, else inf
    C_internal(n)     = A(n) * c_node + C_distribute(n, W)
    C(n, 1)           = min(C_leaf(n), C_internal(n))
    C(n, i)           = min(C_distribute(n, i), C(n, i - 1))               i >= 2
    C_distribute(n,j) = min over 0 < k < j of C(left, k) + C(right, j - k)

with A the surface area relative to the root's. The root is always a wide node;
the decisions are replayed top-down to build the wide tree. Binary leaves with
more than ``max_leaf`` references are first halved into small binary subtrees,
since a wide leaf child holds at most ``max_leaf`` triangles. The binary boxes are
kept as given (so SBVH clipping survives); this feeds the cwbvh8 layout.
Numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass
from time import perf_counter

import numpy as np

from ..parallel import over_rows
from .bvh import BVH
from .boxes import primitive_boxes
from .frame import extra_boxes, to_frame
from .sah import SahCost, surface_area

EMPTY, INNER, LEAF = 0, 1, 2
"""``child_kind`` values."""

MAX_NODE_REFS = 24
"""Triangle references the CWBVH node format can address from one node's leaf children."""

_PAD = np.int64(1) << 40
"""Filler of reference-id rows; sorts after every triangle id."""

ROW_CHUNK = 1 << 15
"""Nodes per chunk of the cost pass's row math (on the cores, parallel.over_rows)."""


@dataclass
class WideBVH:
    """A wide BVH, root = node 0; slots of a node are filled first, empty slots last.

    ``sah_cost`` = sum over wide nodes of A(node)/A(root) * node_cost + sum over
    leaf children of A(child box)/A(root) * leaf_count * prim_cost, with A the
    surface area (so the root node counts node_cost once). Where the root's area is
    0 every A(.)/A(root) is taken as 1.
    """
    lo: np.ndarray           # (W, 3) float32: node box (the box of its binary node)
    hi: np.ndarray           # (W, 3) float32
    child_kind: np.ndarray   # (W, 8) int8: EMPTY, INNER or LEAF
    child_node: np.ndarray   # (W, 8) int32: wide node of an INNER child, -1 otherwise
    child_lo: np.ndarray     # (W, 8, 3) float32: child boxes, zeros for empty slots
    child_hi: np.ndarray     # (W, 8, 3) float32
    leaf_first: np.ndarray   # (W, 8) int32: a LEAF child's first entry in leaf_prims, 0 otherwise
    leaf_count: np.ndarray   # (W, 8) int32: a LEAF child's triangle count (1..max_leaf), 0 otherwise
    leaf_prims: np.ndarray   # (R,) uint32: triangle ids, each leaf child's a contiguous run
    n_triangles: int         # triangles of the input (as the binary BVH's n_triangles)
    depth: int               # wide-node levels below the root (leaf children are slots, not levels)
    sah_cost: float
    source_sah_cost: float   # the binary BVH's sah_cost
    seconds: float           # conversion time

    @property
    def n_nodes(self) -> int:
        return int(self.lo.shape[0])

    def stats(self) -> dict:
        leaves = self.child_kind == LEAF
        n_leaves = int(leaves.sum())
        return {
            "n_triangles": int(self.n_triangles),
            "depth": int(self.depth),
            "sah_cost": float(self.sah_cost),
            "source_sah_cost": float(self.source_sah_cost),
            "seconds": float(self.seconds),
            "nodes": self.n_nodes,
            "leaf_children": n_leaves,
            "references": int(self.leaf_prims.shape[0]),
            "children_per_node": float((self.child_kind != EMPTY).sum() / max(self.n_nodes, 1)),
            "triangles_per_leaf": float(self.leaf_count[leaves].sum() / n_leaves) if n_leaves else 0.0,
        }


def collapse_to_wide(bvh: BVH, width: int = 8, max_leaf: int = 3, node_cost: float = 1.0,
                     prim_cost: float = 1.0, progress=None, vertices=None, faces=None) -> WideBVH:
    """The SAH-optimal ``width``-wide BVH whose nodes are a subset of ``bvh``'s (after leaf splitting).

    Wide nodes are numbered top-down (a parent before its children). A leaf child
    holds the distinct triangles of its binary subtree, so an SBVH triangle clipped
    into sibling leaves is tested once. ``vertices``/``faces`` (default ``bvh.vertices``/``bvh.faces``,
    the input's coordinates, shifted here into the BVH's frame) are needed only
    when some leaf holds more than ``max_leaf`` references. ``progress(done, total)``
    is called once per binary level of each pass.
    """
    t0 = perf_counter()
    if not 2 <= width <= 8 or max_leaf < 1 or width * max_leaf > MAX_NODE_REFS:
        raise ValueError(f"collapse_to_wide needs 2 <= width <= 8, max_leaf >= 1 and width * max_leaf <= "
                         f"{MAX_NODE_REFS}, got width={width}, max_leaf={max_leaf}")
    if bvh.n_nodes == 0 or bvh.prim_index.shape[0] == 0:
        wide = _empty(bvh.lo[:1], bvh.hi[:1]) if bvh.n_nodes else _empty(np.zeros((1, 3)), np.zeros((1, 3)))
        wide.sah_cost = float(node_cost)
    else:
        tree = _split_large_leaves(bvh, max_leaf,
                                   to_frame(bvh.vertices if vertices is None else vertices, bvh.origin),
                                   bvh.faces if faces is None else faces,
                                   extra_boxes(bvh.analytic, bvh.instances, bvh.origin))
        tree, levels = _breadth_first(tree)
        total = 2 * tree["left"].shape[0]
        dp = _costs(tree, levels, width, max_leaf, SahCost(node_cost, prim_cost), progress, total)
        wide = _reconstruct(tree, levels, dp, width, progress, total)
        wide.sah_cost = float(node_cost + (dp["root_dist"][width] if tree["left"][0] >= 0 else dp["root_cost"][1]))
    wide.n_triangles = int(bvh.n_triangles)
    wide.source_sah_cost = float(bvh.sah_cost)
    assert (wide.leaf_count.sum(axis=1) <= MAX_NODE_REFS).all()
    assert ((wide.leaf_count >= 1) == (wide.child_kind == LEAF)).all() and (wide.leaf_count <= max_leaf).all()
    wide.seconds = perf_counter() - t0
    return wide


def _split_large_leaves(bvh: BVH, max_leaf: int, vertices, faces, extra=None) -> dict:
    """The binary tree as arrays, with each leaf of more than ``max_leaf`` references halved into a subtree.

    A big leaf's references are sorted by the centroid of their triangle box
    (clamped into the leaf box) along the leaf box's longest axis, then halved
    recursively; a new node's box is the union of its clamped triangle boxes,
    so it lies within the leaf's box. Leaves index ``refs`` by first/count.
    """
    lo, hi = bvh.lo.astype(np.float32), bvh.hi.astype(np.float32)
    left, right = bvh.left.astype(np.int64), bvh.right.astype(np.int64)
    first, count = bvh.first.astype(np.int64), bvh.count.astype(np.int64)
    refs = bvh.prim_index.astype(np.int64)
    big = np.flatnonzero((left < 0) & (count > max_leaf))
    if big.size == 0:
        return dict(lo=lo, hi=hi, left=left, right=right, first=first, count=count, refs=refs)
    if vertices is None or faces is None:
        raise ValueError(f"{big.size} leaves hold more than max_leaf={max_leaf} triangles; splitting them needs "
                         f"the triangles: build with drjit_kernels.build, or pass vertices= and faces=")

    sizes = count[big]
    owner = np.repeat(np.arange(big.size), sizes)
    offsets = np.cumsum(sizes) - sizes
    sub = refs[first[big][owner] + np.arange(owner.size) - offsets[owner]]
    boxes = primitive_boxes(vertices, faces, extra, sub)
    llo, lhi = lo[big][owner], hi[big][owner]
    tlo = np.clip(boxes[:, :3], llo, lhi)
    thi = np.clip(boxes[:, 3:], llo, lhi)
    axis = np.argmax(hi[big] - lo[big], axis=1)[owner]
    key = (tlo + thi)[np.arange(owner.size), axis]
    order = np.lexsort((key, owner))
    sub, tlo, thi = sub[order], tlo[order], thi[order]
    tlo = np.concatenate([tlo, tlo[:1]])
    thi = np.concatenate([thi, thi[:1]])

    base = refs.shape[0]
    new_lo, new_hi, new_left, new_right, new_first, new_count = [lo], [hi], [left], [right], [first], [count]
    n_nodes = lo.shape[0]
    seg_node, seg_start, seg_end = big, offsets, offsets + sizes
    while seg_node.size:
        n = seg_end - seg_start
        leaf = n <= max_leaf
        for arrays, values in ((new_first, base + seg_start[leaf]), (new_count, n[leaf])):
            _set(arrays, seg_node[leaf], values)
        seg_node, seg_start, seg_end = seg_node[~leaf], seg_start[~leaf], seg_end[~leaf]
        mid = seg_start + (seg_end - seg_start) // 2
        m = seg_node.size
        children = n_nodes + np.arange(2 * m)
        _set(new_left, seg_node, children[0::2])
        _set(new_right, seg_node, children[1::2])
        _set(new_count, seg_node, np.zeros(m, np.int64))
        _set(new_first, seg_node, np.zeros(m, np.int64))
        starts = np.stack([seg_start, mid], axis=1).ravel()
        ends = np.stack([mid, seg_end], axis=1).ravel()
        bounds = np.stack([starts, ends], axis=1).ravel()
        new_lo.append(np.minimum.reduceat(tlo, bounds)[0::2])
        new_hi.append(np.maximum.reduceat(thi, bounds)[0::2])
        new_left.append(np.full(2 * m, -1, np.int64))
        new_right.append(np.full(2 * m, -1, np.int64))
        new_first.append(np.zeros(2 * m, np.int64))
        new_count.append(np.zeros(2 * m, np.int64))
        n_nodes += 2 * m
        seg_node, seg_start, seg_end = children, starts, ends
    return dict(lo=np.concatenate(new_lo), hi=np.concatenate(new_hi), left=np.concatenate(new_left),
                right=np.concatenate(new_right), first=np.concatenate(new_first),
                count=np.concatenate(new_count), refs=np.concatenate([refs, sub]))


def _set(chunks: list, index: np.ndarray, values: np.ndarray) -> None:
    """``concatenate(chunks)[index] = values`` on a list of consecutive array chunks."""
    start = 0
    for chunk in chunks:
        inside = (index >= start) & (index < start + chunk.shape[0])
        chunk[index[inside] - start] = values[inside]
        start += chunk.shape[0]


def _levels(left: np.ndarray, right: np.ndarray) -> list:
    """Node ids of each depth, root first, found breadth-first (no recursion, no id order assumed)."""
    levels, frontier, seen = [], np.zeros(1, np.int64), 0
    while frontier.size:
        levels.append(frontier)
        seen += frontier.size
        if seen > left.shape[0]:
            raise ValueError("the binary BVH is not a tree: some node is reached twice")
        inner = frontier[left[frontier] >= 0]
        frontier = np.concatenate([left[inner], right[inner]])
    return levels


def _breadth_first(tree: dict):
    """The tree's structure renumbered in breadth-first order, and its levels as consecutive
    id ranges: the passes below then read and write each level's rows, and its children's, in
    memory order. Within a level the order is _levels' (the wide tree comes out the same), so
    level L's m inner nodes have the next level's first m nodes as left children and the next
    m as right ones, in order. ``order`` maps new ids to the input's, whose other arrays
    (boxes, leaf ranges) are read through it; ``area`` is in the new order."""
    levels = _levels(tree["left"], tree["right"])
    order = np.concatenate(levels)
    starts = np.cumsum([0] + [level.size for level in levels])
    inner = np.flatnonzero((tree["left"] >= 0)[order])
    lvl = np.searchsorted(starts, inner, side="right") - 1
    m = np.bincount(lvl, minlength=len(levels))
    k = np.arange(inner.size) - (np.cumsum(m) - m)[lvl]
    left, right = np.full(order.size, -1, np.int64), np.full(order.size, -1, np.int64)
    left[inner] = starts[lvl + 1] + k
    right[inner] = left[inner] + m[lvl]
    out = dict(tree, left=left, right=right, order=order, area=surface_area(tree["lo"], tree["hi"])[order])
    return out, [np.arange(a, b) for a, b in zip(starts[:-1], starts[1:])]


def _dedup_rows(rows: np.ndarray, max_leaf: int):
    """Rows of ids padded with _PAD -> (distinct ids first, padded to max_leaf columns; their number)."""
    rows = np.sort(rows, axis=1)
    dup = (rows[:, 1:] == rows[:, :-1]) & (rows[:, 1:] != _PAD)
    if dup.any():                       # only SBVH trees repeat a triangle under one node
        rows[:, 1:][dup] = _PAD
        rows = np.sort(rows, axis=1)
    n = (rows != _PAD).sum(axis=1)
    out = np.full((rows.shape[0], max_leaf), _PAD, np.int64)
    k = min(max_leaf, rows.shape[1])
    out[:, :k] = rows[:, :k]
    return out, n


def _costs(tree: dict, levels: list, width: int, max_leaf: int, sah: SahCost, progress,
           total: int) -> dict:
    """The bottom-up pass: C(n, i) and the decisions behind it, one binary level at a time.

    ``tris[n]`` counts the distinct triangles under n (SBVH may reference one in
    both subtrees) where that is <= max_leaf, with ``small_refs[n]`` their ids;
    larger subtrees get max_leaf + 1 and cannot become leaf children.
    """
    left, right, first, count, refs = tree["left"], tree["right"], tree["first"], tree["count"], tree["refs"]
    order = tree["order"]
    n_nodes = left.shape[0]
    area = tree["area"]
    area = area / area[0] if area[0] > 0 else np.ones(n_nodes)
    # C(n, i) per level only: a level reads just the next one's rows (its children).
    cost_below = np.zeros((0, width + 1))
    root_dist = np.zeros(width + 1)
    split = np.zeros((n_nodes, width + 1), np.int8)
    roots = np.ones((n_nodes, width + 1), np.int8)
    as_leaf = np.ones(n_nodes, bool)
    small_refs = np.full((n_nodes, max_leaf), _PAD, np.int64)
    tris = np.full(n_nodes, max_leaf + 1, np.int64)
    done = 0
    for level in reversed(levels):
        start, below = level[0], level[-1] + 1      # the next level: left children, then right ones
        cost = np.zeros((level.size, width + 1))
        leaves = level[left[level] < 0]
        if leaves.size:
            cols, orig = np.arange(max_leaf), order[leaves]
            rows = np.where(cols < count[orig, None],
                            refs[np.minimum(first[orig, None] + cols, refs.shape[0] - 1)], _PAD)
            small_refs[leaves], tris[leaves] = _dedup_rows(rows, max_leaf)
            cost[leaves - start, 1:] = sah.leaf(area[leaves], tris[leaves])[:, None]
        nodes = level[left[level] >= 0]
        if nodes.size:
            l, r = slice(below, below + nodes.size), slice(below + nodes.size, below + 2 * nodes.size)
            both = (tris[l] <= max_leaf) & (tris[r] <= max_leaf)
            if both.any():
                rows, n = _dedup_rows(np.concatenate([small_refs[l][both], small_refs[r][both]], axis=1), max_leaf)
                fits = n <= max_leaf
                small_refs[nodes[both][fits]], tris[nodes[both][fits]] = rows[fits], n[fits]
            # The level's rows are made whole, row chunks on the cores, and scattered once each.
            m = nodes.size
            cl, cr = cost_below[:m], cost_below[m:2 * m]
            a, tn = area[nodes], tris[nodes]
            d = np.zeros((m, width + 1))
            sp = np.zeros((m, width + 1), np.int8)
            c_row = np.zeros((m, width + 1))
            r_row = np.ones((m, width + 1), np.int8)
            leaf_row = np.zeros(m, bool)

            def rows(part):
                for j in range(2, width + 1):
                    candidates = cl[part, 1:j] + cr[part, j - 1:0:-1]
                    k = np.argmin(candidates, axis=1)
                    sp[part, j] = k + 1
                    d[part, j] = np.take_along_axis(candidates, k[:, None], axis=1)[:, 0]
                c_leaf = np.where(tn[part] <= max_leaf, sah.leaf(a[part], tn[part]), np.inf)
                c_internal = sah.inner(a[part], d[part, width])
                leaf_row[part] = c_leaf <= c_internal
                c = np.minimum(c_leaf, c_internal)
                c_row[part, 1] = c
                used = np.ones(c.size, np.int8)
                for i in range(2, width + 1):
                    more = d[part, i] < c
                    c = np.where(more, d[part, i], c)
                    used = np.where(more, np.int8(i), used)
                    c_row[part, i], r_row[part, i] = c, used

            over_rows(m, ROW_CHUNK, rows)
            split[nodes], as_leaf[nodes] = sp, leaf_row
            if start == 0:
                root_dist = d[0]
            cost[nodes - start], roots[nodes] = c_row, r_row
        cost_below = cost
        done += level.size
        if progress is not None:
            progress(done, total)
    return dict(root_cost=cost_below[0], root_dist=root_dist, split=split, roots=roots, as_leaf=as_leaf,
                small_refs=small_refs, tris=tris)


def _reconstruct(tree: dict, levels: list, dp: dict, width: int, progress, total: int) -> WideBVH:
    """The top-down pass: replay the decisions, one binary level at a time.

    A binary node asked for i roots uses ``roots[n, i]`` of them: one root becomes
    a leaf child or (``as_leaf`` false) a wide node whose children are its binary
    children asked for ``split[n, W]`` and ``W - split[n, W]`` roots; more roots
    pass ``split[n, i]`` and the rest on to the binary children.
    """
    left, right = tree["left"], tree["right"]
    split, roots, as_leaf = dp["split"], dp["roots"], dp["as_leaf"]
    n_nodes = left.shape[0]
    asked = np.zeros(n_nodes, np.int64)
    parent = np.zeros(n_nodes, np.int64)
    wide_bin, wide_depth, n_wide = [np.zeros(1, np.int64)], np.zeros(n_nodes + 1, np.int64), 1
    slot_parent, slot_kind, slot_bin, slot_child = [], [], [], []

    def ask(nodes, k, i, wide):
        asked[left[nodes]], asked[right[nodes]] = k, i - k
        parent[left[nodes]] = parent[right[nodes]] = wide

    if left[0] < 0:
        asked[0], start = 1, 0
    else:
        ask(levels[0], split[0, width].astype(np.int64), width, 0)
        start = 1
    done = total // 2 + sum(level.size for level in levels[:start])
    for level in levels[start:]:
        nodes = level[asked[level] > 0]
        used = roots[nodes, asked[nodes]].astype(np.int64)
        one = used == 1
        leaf, inner, many = nodes[one & as_leaf[nodes]], nodes[one & ~as_leaf[nodes]], nodes[~one]
        new = n_wide + np.arange(inner.size)
        slot_parent += [parent[leaf], parent[inner]]
        slot_kind += [np.full(leaf.size, LEAF, np.int8), np.full(inner.size, INNER, np.int8)]
        slot_bin += [leaf, inner]
        slot_child += [np.full(leaf.size, -1, np.int64), new]
        wide_bin.append(inner)
        wide_depth[new] = wide_depth[parent[inner]] + 1
        n_wide += inner.size
        ask(inner, split[inner, width].astype(np.int64), width, new)
        ask(many, split[many, used[~one]].astype(np.int64), used[~one], parent[many])
        done += level.size
        if progress is not None:
            progress(done, total)

    wide_depth = wide_depth[:n_wide]
    wide_bin = np.concatenate(wide_bin)
    sp, sk, sb, sc = (np.concatenate(x) for x in (slot_parent, slot_kind, slot_bin, slot_child))
    order = np.argsort(sp, kind="stable")
    sp, sk, sb, sc = sp[order], sk[order], sb[order], sc[order]
    per_node = np.bincount(sp, minlength=n_wide)
    assert per_node.max() <= width
    rank = np.arange(sp.size) - (np.cumsum(per_node) - per_node)[sp]

    lo, hi, order = tree["lo"], tree["hi"], tree["order"]
    wide = _empty(lo[order[wide_bin]], hi[order[wide_bin]])
    wide.child_kind[sp, rank], wide.child_node[sp, rank] = sk, sc
    flat, src = sp * 8 + rank, order[sb]
    wide.child_lo.reshape(-1, 3)[flat], wide.child_hi.reshape(-1, 3)[flat] = lo[src], hi[src]
    is_leaf = sk == LEAF
    n = dp["tris"][sb[is_leaf]]
    wide.leaf_count[sp[is_leaf], rank[is_leaf]] = n
    wide.leaf_first[sp[is_leaf], rank[is_leaf]] = np.cumsum(n) - n
    rows = dp["small_refs"][sb[is_leaf]]
    wide.leaf_prims = rows[np.arange(rows.shape[1]) < n[:, None]].astype(np.uint32)
    wide.depth = int(wide_depth.max())
    return wide


def _empty(lo: np.ndarray, hi: np.ndarray) -> WideBVH:
    """Wide nodes with these boxes and all slots empty."""
    n = lo.shape[0]
    return WideBVH(lo=np.asarray(lo, np.float32).reshape(n, 3), hi=np.asarray(hi, np.float32).reshape(n, 3),
                   child_kind=np.zeros((n, 8), np.int8), child_node=np.full((n, 8), -1, np.int32),
                   child_lo=np.zeros((n, 8, 3), np.float32), child_hi=np.zeros((n, 8, 3), np.float32),
                   leaf_first=np.zeros((n, 8), np.int32), leaf_count=np.zeros((n, 8), np.int32),
                   leaf_prims=np.zeros(0, np.uint32), n_triangles=0, depth=0, sah_cost=0.0,
                   source_sah_cost=0.0, seconds=0.0)
