"""PLOC (Meister & Bittner 2018, "Parallel Locally-Ordered Clustering for Bounding Volume
Hierarchy Construction"), as Dr.Jit kernels on the active backend.

The primitives start as clusters in Morton order (device_prims.py). Each iteration, every
cluster finds its nearest neighbour among the ``radius`` clusters on either side, the one
whose union box has the smallest surface area. Ties go to the nearer index, then to the
pair whose lower index is even, then to the lower pair: a total order on pairs, so the
neighbour relation has no cycles longer than two, and clusters with equal boxes (copies
of one triangle) pair up as (0, 1), (2, 3), ... and halve each iteration instead of
merging one by one into a chain. Mutual neighbours merge into a new
inner node at the lower one's place, and the list is compacted (``dr.compress``). Each
iteration merges at least the globally closest pair, so the loop ends with one cluster,
the root. device_tree.py then computes the boxes, collapses subtrees into SAH leaves and
numbers the nodes.
"""

from __future__ import annotations

import drjit as dr

from ..kernels.syntax import syntax
from ..backend import plain_types
from .bvh import BVH, MAX_DEPTH
from .device_prims import inverse_extent, scaled_half_area
from .device_tree import device_build


@syntax
def nearest_neighbours(c_lo, c_hi, m, radius, scale):
    """Per cluster, the index of its nearest neighbour within ``radius`` (see module); box
    extents are multiplied by ``scale`` (1 / the scene's extent), so that areas neither
    overflow nor underflow float32 at any scene scale."""
    t = plain_types()
    i = dr.arange(t.Int32, m)
    count = dr.opaque(t.Int32, m)           # not a literal: m changes every iteration
    lo_i, hi_i = dr.gather(t.Array3f, c_lo, t.UInt32(i)), dr.gather(t.Array3f, c_hi, t.UInt32(i))
    best_area = dr.full(t.Float, float("inf"), m)
    best = dr.full(t.Int32, -1, m)
    best_rank = dr.zeros(t.Int32, m)
    k = dr.full(t.Int32, -radius, m)
    while k <= radius:
        j = i + k
        if (k != 0) & (j >= 0) & (j < count):
            ju = t.UInt32(j)
            area = scaled_half_area(dr.minimum(lo_i, dr.gather(t.Array3f, c_lo, ju)),
                              dr.maximum(hi_i, dr.gather(t.Array3f, c_hi, ju)), scale)
            rank = dr.abs(k) * 4 + (dr.minimum(i, j) & 1) * 2 + dr.select(k > 0, 1, 0)
            if (best < 0) | (area < best_area) | ((area == best_area) & (rank < best_rank)):
                best_area = area
                best_rank = rank
                best = j
        k += 1
    return best


def ploc_hierarchy(lo, hi, radius: int, progress=None):
    """(left, right) of the n - 1 inner nodes of PLOC's hierarchy over the n sorted
    primitive boxes; inner nodes are numbered from n - 2 down, so the last merge is 0."""
    t = plain_types()
    n = len(lo.x)
    left, right = dr.zeros(t.UInt32, n - 1), dr.zeros(t.UInt32, n - 1)
    node = dr.opaque(t.UInt32, n - 1) + dr.arange(t.UInt32, n)
    c_lo, c_hi = t.Array3f(lo), t.Array3f(hi)
    next_id = n - 2
    scale = inverse_extent(lo, hi)
    while len(node) > 1:
        m = len(node)
        nn = nearest_neighbours(c_lo, c_hi, m, radius, scale)
        dr.eval(nn)
        i = dr.arange(t.Int32, m)
        nnn = dr.gather(t.Int32, nn, t.UInt32(nn))
        mutual = nnn == i
        merge = mutual & (i < nn)
        rank = dr.prefix_sum(t.UInt32(merge))
        new_id = dr.opaque(t.UInt32, next_id) - rank
        partner = t.UInt32(dr.select(merge, nn, 0))
        dr.scatter(left, node, new_id, merge)
        dr.scatter(right, dr.gather(t.UInt32, node, partner, merge), new_id, merge)
        m_lo = dr.minimum(c_lo, dr.gather(t.Array3f, c_lo, partner, merge))
        m_hi = dr.maximum(c_hi, dr.gather(t.Array3f, c_hi, partner, merge))
        node = dr.select(merge, new_id, node)
        c_lo, c_hi = dr.select(merge, m_lo, c_lo), dr.select(merge, m_hi, c_hi)
        keep = dr.compress(~(mutual & (i > nn)))
        merged = m - len(keep)
        dr.eval(left, right, node, c_lo, c_hi)
        node = dr.gather(t.UInt32, node, keep)
        c_lo, c_hi = dr.gather(t.Array3f, c_lo, keep), dr.gather(t.Array3f, c_hi, keep)
        dr.eval(node, c_lo, c_hi)
        next_id -= merged
        if progress is not None:
            progress(n - len(node), n)
    return left, right


def build_ploc(vertices, faces, *, max_leaf_size: int = 8, radius: int = 16, max_depth: int = MAX_DEPTH,
               optimize: str = "none", node_cost: float = 1.0, triangle_cost: float = 1.0,
               presplit: float = 0.0, progress=None, extra_boxes=None) -> BVH:
    """Build a BVH with PLOC on the active Dr.Jit backend (see module), searching ``radius``
    clusters on either side; ``presplit`` > 0 splits large triangles first (presplit.py);
    ``optimize="treelet"`` restructures the tree (treelet.py); subtrees
    become leaves of at most ``max_leaf_size`` primitives where the SAH says so. A tree
    deeper than ``max_depth`` is an error."""
    if int(radius) < 1:
        raise ValueError(f"build_ploc needs radius >= 1, got {radius}")
    options = dict(max_leaf_size=int(max_leaf_size), radius=int(radius), max_depth=int(max_depth),
                   optimize=str(optimize), node_cost=float(node_cost), triangle_cost=float(triangle_cost),
                   presplit=float(presplit))
    return device_build("ploc", vertices, faces, options,
                        lambda codes, lo, hi, step: ploc_hierarchy(lo, hi, options["radius"], step), progress,
                        extra_boxes)
