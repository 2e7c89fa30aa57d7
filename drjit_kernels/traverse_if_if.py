"""The if-if traversal kernel (Aila & Laine 2009, Sec. 3).

One loop; each iteration takes one traversal step if the lane is at an inner node, and
one ray-triangle test if it is inside a leaf, so lanes in different phases still do
useful work in the same iteration. With persistent lanes a lane whose ray is done takes
the next one at the top of any iteration.
"""

from __future__ import annotations

import drjit as dr

from .backend import backend
from .persistent import first_rays, load_ray
from .syntax import syntax
from .traversal_step import visit_node
from .traverse_while_while import ENTRYPOINT_SENTINEL
from .triangle_test import test_slot


@syntax
def trace_if_if(nodes, tris, verts, rays, any_hit: bool, int_minmax: bool, stack_size: int,
                triangle_test: str, stats: bool, lanes: int = 0):
    """(hitT, hitAddr, counters), as trace_while_while."""
    t = backend()
    Int32, UInt32, Float = t.Int32, t.UInt32, t.Float
    n = dr.width(rays[3])
    persistent = lanes > 0
    L = lanes if persistent else n
    zero = dr.zeros(UInt32, L)
    counter = dr.zeros(UInt32, 1)
    rayIdx, alive, o, d, tmin, tmax, valid, idir, ood, setup = first_rays(rays, lanes,
                                                                          triangle_test)

    hitT = Float(tmax)
    hitAddr = dr.full(Int32, -1, L)
    nodeAddr = dr.select(valid, dr.zeros(Int32, L), ENTRYPOINT_SENTINEL)
    curLeaf = dr.zeros(Int32, L)
    triAddr = dr.zeros(Int32, L)
    stackPtr = dr.zeros(UInt32, L)
    stack = dr.alloc_local(Int32, stack_size)
    stack[stackPtr] = dr.full(Int32, ENTRYPOINT_SENTINEL, L)
    nInner = dr.zeros(UInt32, L)
    nLeaves = dr.zeros(UInt32, L)
    nTris = dr.zeros(UInt32, L)
    nIter = dr.zeros(UInt32, L)
    outT = dr.zeros(Float, n if persistent else 1)
    outAddr = dr.zeros(Int32, n if persistent else 1)
    outStats = [dr.zeros(UInt32, n if persistent and stats else 1) for _ in range(4)]

    while alive:
        if persistent:
            if (nodeAddr == ENTRYPOINT_SENTINEL) & (curLeaf >= 0):
                had = rayIdx < n
                dr.scatter(outT, hitT, rayIdx, had)
                dr.scatter(outAddr, hitAddr, rayIdx, had)
                if stats:
                    for buf, c in zip(outStats, (nInner, nLeaves, nTris, nIter)):
                        dr.scatter(buf, c, rayIdx, had)
                    nInner, nLeaves, nTris, nIter = zero, zero, zero, zero
                rayIdx = dr.scatter_inc(counter, zero)
                alive = rayIdx < n
                o, d, tmin, tmax, valid, idir, ood, setup = load_ray(rays, rayIdx, alive,
                                                                     triangle_test)
                hitT = Float(tmax)
                hitAddr = Int32(-1)
                stackPtr = UInt32(zero)
                stack[stackPtr] = dr.full(Int32, ENTRYPOINT_SENTINEL, L)
                nodeAddr = dr.select(valid, Int32(0), ENTRYPOINT_SENTINEL)

        step = (curLeaf >= 0) & (nodeAddr >= 0) & (nodeAddr != ENTRYPOINT_SENTINEL)
        if step:
            near, far, both, neither = visit_node(nodes, nodeAddr, idir, ood, tmin, hitT,
                                                  int_minmax)
            if neither:
                nodeAddr = stack[stackPtr]
                stackPtr -= 1
            else:
                nodeAddr = near
                if both:
                    stackPtr += 1
                    stack[stackPtr] = far
        enter = (curLeaf >= 0) & (nodeAddr < 0)
        if enter:
            curLeaf = nodeAddr
            triAddr = ~nodeAddr
            nodeAddr = stack[stackPtr]
            stackPtr -= 1

        inLeaf = curLeaf < 0
        terminator = dr.zeros(t.Bool, L)
        if inLeaf:
            terminator, hit, tt = test_slot(triangle_test, tris, verts, UInt32(triAddr), o, d,
                                            tmin, hitT, setup)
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
            nInner += dr.select(step, 1, 0)
            nLeaves += dr.select(enter, 1, 0)
            nTris += dr.select(inLeaf & ~terminator, 1, 0)
            nIter += 1

        if not persistent:
            alive = (nodeAddr != ENTRYPOINT_SENTINEL) | (curLeaf < 0)

    counters = None
    if persistent:
        hitT, hitAddr = outT, outAddr
        if stats:
            counters = dict(zip(("inner_nodes", "leaves", "triangle_tests", "iterations"), outStats))
    elif stats:
        counters = {"inner_nodes": nInner, "leaves": nLeaves, "triangle_tests": nTris,
                    "iterations": nIter}
    return hitT, hitAddr, counters
