"""LBVH (Karras 2012, "Maximizing Parallelism in the Construction of BVHs, Octrees, and
k-d Trees"), as Dr.Jit kernels on the active backend.

The primitives are sorted along a Morton curve (device_prims.py); inner node i of the
radix tree over the n sorted codes covers a range that starts or ends at i, found from
the common-prefix lengths delta(i, j) of the codes (ties between equal codes broken by
index): the direction from the neighbours, the far end by an exponential then a binary
search, the split where the prefix beyond the range's own begins, by a binary search.
Every inner node is found independently of the others, in one kernel. device_tree.py then
computes the boxes, collapses subtrees into SAH leaves and numbers the nodes.
"""

from __future__ import annotations

import drjit as dr

from ..kernels.syntax import syntax
from .bvh import BVH, MAX_DEPTH
from ..backend import plain_types
from .device_tree import device_build


def _delta(t, codes, n, ki, i, j):
    """The common-prefix length of codes i and j (64 + that of i ^ j if the codes are
    equal), -1 where j lies outside 0..n-1."""
    valid = (j >= 0) & (j < n)
    jj = t.UInt32(dr.select(valid, j, 0))
    x = ki ^ dr.gather(t.UInt64, codes, jj, valid)
    same = 64 + t.Int32(dr.lzcnt(t.UInt32(i) ^ jj))
    return dr.select(valid, dr.select(x == 0, same, t.Int32(dr.lzcnt(x))), -1)


@syntax
def radix_tree(codes, n):
    """(left, right): the two children of each of the n - 1 inner nodes of the radix tree
    over ``codes`` (UInt64, sorted), as node ids (inner k, primitive k as n - 1 + k)."""
    t = plain_types()
    i = dr.arange(t.Int32, n - 1)
    size = n
    n = dr.opaque(t.Int32, size)            # not a literal: one kernel for every scene
    ki = dr.gather(t.UInt64, codes, t.UInt32(i))
    d = dr.select(_delta(t, codes, n, ki, i, i + 1) > _delta(t, codes, n, ki, i, i - 1), 1, -1)
    d = t.Int32(d)
    delta_min = _delta(t, codes, n, ki, i, i - d)
    lmax = dr.full(t.Int32, 2, size - 1)
    while _delta(t, codes, n, ki, i, i + lmax * d) > delta_min:
        lmax *= 2
    length = dr.zeros(t.Int32, size - 1)
    step = lmax >> 1
    while step >= 1:
        if _delta(t, codes, n, ki, i, i + (length + step) * d) > delta_min:
            length += step
        step >>= 1
    j = i + length * d
    delta_node = _delta(t, codes, n, ki, i, j)
    s = dr.zeros(t.Int32, size - 1)
    div = dr.full(t.Int32, 2, size - 1)
    step = (length + 1) >> 1
    searching = dr.full(t.Bool, True, size - 1)
    while searching:
        if _delta(t, codes, n, ki, i, i + (s + step) * d) > delta_node:
            s += step
        searching = step > 1
        div *= 2
        step = (length + div - 1) // div
    gamma = i + s * d + dr.minimum(d, 0)
    left = dr.select(dr.minimum(i, j) == gamma, gamma + (n - 1), gamma)
    right = dr.select(dr.maximum(i, j) == gamma + 1, gamma + n, gamma + 1)
    return t.UInt32(left), t.UInt32(right)


def build_lbvh(vertices, faces, *, max_leaf_size: int = 8, max_depth: int = MAX_DEPTH, optimize: str = "none",
               node_cost: float = 1.0, triangle_cost: float = 1.0, presplit: float = 0.0, progress=None,
               extra_boxes=None) -> BVH:
    """Build a BVH with LBVH on the active Dr.Jit backend (see module); ``presplit`` > 0
    splits large triangles first (presplit.py); ``optimize="treelet"`` restructures the
    tree (treelet.py); subtrees become leaves of at most ``max_leaf_size`` primitives
    where the SAH says so. A tree deeper than ``max_depth`` is an error that names the
    builders that bound the depth."""
    options = dict(max_leaf_size=int(max_leaf_size), max_depth=int(max_depth), optimize=str(optimize),
                   node_cost=float(node_cost), triangle_cost=float(triangle_cost), presplit=float(presplit))
    return device_build("lbvh", vertices, faces, options,
                        lambda codes, lo, hi, step: radix_tree(codes, len(codes)), progress, extra_boxes)
