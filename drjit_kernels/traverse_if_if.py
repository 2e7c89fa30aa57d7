"""The if-if traversal kernel (Aila & Laine 2009, Sec. 3).

One loop; each iteration takes one traversal step if the lane is at an inner node, and
one ray-triangle test if it is inside a leaf, so lanes in different phases still do
useful work in the same iteration.
"""

from __future__ import annotations

import drjit as dr

from .backend import backend
from .ray_box import intersect_children, inverse_direction
from .syntax import syntax
from .traverse_while_while import ENTRYPOINT_SENTINEL
from .triangle_test import ray_setup, test_slot


@syntax
def trace_if_if(nodes, tris, verts, o, d, tmin, tmax, active, any_hit: bool, int_minmax: bool,
                stack_size: int, triangle_test: str, stats: bool):
    """(hitT, hitAddr, counters), as trace_while_while."""
    t = backend()
    Int32, UInt32, Float, Array4f = t.Int32, t.UInt32, t.Float, t.Array4f
    n = dr.width(tmax)

    idir = inverse_direction(d)
    ood = o * idir
    setup = ray_setup(triangle_test, d)
    hitT = Float(tmax)
    hitAddr = dr.full(Int32, -1, n)
    nodeAddr = dr.select(active, dr.zeros(Int32, n), ENTRYPOINT_SENTINEL)
    curLeaf = dr.zeros(Int32, n)
    triAddr = dr.zeros(Int32, n)
    stackPtr = dr.zeros(UInt32, n)
    stack = dr.alloc_local(Int32, stack_size)
    stack[stackPtr] = dr.full(Int32, ENTRYPOINT_SENTINEL, n)
    nInner = dr.zeros(UInt32, n)
    nLeaves = dr.zeros(UInt32, n)
    nTris = dr.zeros(UInt32, n)
    nIter = dr.zeros(UInt32, n)

    while (nodeAddr != ENTRYPOINT_SENTINEL) | (curLeaf < 0):
        if (curLeaf >= 0) & (nodeAddr >= 0) & (nodeAddr != ENTRYPOINT_SENTINEL):
            addr = UInt32(nodeAddr)
            n0 = dr.gather(Array4f, nodes, addr)
            n1 = dr.gather(Array4f, nodes, addr + 1)
            n2 = dr.gather(Array4f, nodes, addr + 2)
            n3 = dr.gather(Array4f, nodes, addr + 3)
            c0min, c0max, c1min, c1max = intersect_children(n0, n1, n2, idir, ood, tmin, hitT,
                                                            int_minmax)
            traverseChild0 = c0max >= c0min
            traverseChild1 = c1max >= c1min
            child0 = dr.reinterpret_array(Int32, n3.x)
            child1 = dr.reinterpret_array(Int32, n3.y)
            if ~traverseChild0 & ~traverseChild1:
                nodeAddr = stack[stackPtr]
                stackPtr -= 1
            else:
                nodeAddr = dr.select(traverseChild0, child0, child1)
                if traverseChild0 & traverseChild1:
                    swap = c1min < c0min
                    nodeAddr = dr.select(swap, child1, child0)
                    stackPtr += 1
                    stack[stackPtr] = dr.select(swap, child0, child1)
            if stats:
                nInner += 1
        if (curLeaf >= 0) & (nodeAddr < 0):
            curLeaf = nodeAddr
            triAddr = ~curLeaf
            nodeAddr = stack[stackPtr]
            stackPtr -= 1
            if stats:
                nLeaves += 1
        if curLeaf < 0:
            terminator, hit, tt = test_slot(triangle_test, tris, verts, UInt32(triAddr), o, d,
                                            tmin, hitT, setup)
            if stats:
                nTris += dr.select(terminator, 0, 1)
            if hit:
                hitT = tt
                hitAddr = triAddr
                if any_hit:
                    nodeAddr = Int32(ENTRYPOINT_SENTINEL)
                    terminator = hit
            if terminator:
                curLeaf = Int32(0)
            else:
                triAddr += 3
        if stats:
            nIter += 1

    counters = None
    if stats:
        counters = {"inner_nodes": nInner, "leaves": nLeaves, "triangle_tests": nTris,
                    "iterations": nIter}
    return hitT, hitAddr, counters
