"""The if-if traversal kernel (Aila & Laine 2009, Sec. 3).

One loop; each iteration takes one traversal step if the lane is at an inner node, and
one ray-triangle test if it is inside a leaf, so lanes in different phases still do
useful work in the same iteration. With persistent lanes a lane whose ray is done takes
the next one at the top of any iteration.
"""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from .lane_state import (ENTRYPOINT_SENTINEL, finish_and_fetch, output_buffers, results,
                         start_traversal)
from .persistent import first_rays
from .syntax import syntax
from .node_bvh2 import visit_node
from .triangle import test_slot


@syntax
def trace_if_if(nodes, tris, verts, rays, any_hit: bool, int_minmax: bool, stack_size: int,
                triangle_test: str, stats: bool, lanes: int = 0):
    """(hitT, hitAddr, counters), as trace_while_while."""
    t = backend()
    Int32, UInt32, Float = t.Int32, t.UInt32, t.Float
    n = dr.width(rays[3])
    persistent = lanes > 0
    L = lanes if persistent else n
    counter = dr.zeros(UInt32, 1)
    rayIdx, alive, o, d, tmin, tmax, valid, idir, ood, setup = first_rays(rays, lanes,
                                                                          triangle_test)
    hitT = Float(tmax)
    hitAddr = dr.full(Int32, -1, L)
    stack = dr.alloc_local(Int32, stack_size)
    nodeAddr, stackPtr = start_traversal(valid, stack, L)
    curLeaf = dr.zeros(Int32, L)
    triAddr = dr.zeros(Int32, L)
    nInner, nLeaves, nTris, nIter = (dr.zeros(UInt32, L) for _ in range(4))
    outputs = output_buffers(n, persistent, stats)
    conservative = triangle_test == "watertight"    # watertight needs a conservative box test

    while alive:
        if persistent:
            if (nodeAddr == ENTRYPOINT_SENTINEL) & (curLeaf >= 0):
                (rayIdx, alive, o, d, tmin, tmax, valid, idir, ood, setup, hitT, hitAddr,
                 nodeAddr, stackPtr, (nInner, nLeaves, nTris, nIter)) = finish_and_fetch(
                    rays, counter, rayIdx, hitT, hitAddr, (nInner, nLeaves, nTris, nIter),
                    outputs, stack, triangle_test, stats)

        step = (curLeaf >= 0) & (nodeAddr >= 0) & (nodeAddr != ENTRYPOINT_SENTINEL)
        if step:
            near, far, both, neither = visit_node(nodes, nodeAddr, idir, ood, tmin, hitT,
                                                  int_minmax, o=o if conservative else None)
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

    return results(persistent, stats, hitT, hitAddr, (nInner, nLeaves, nTris, nIter), outputs)
