"""The while-while traversal kernel (Aila & Laine 2009, Sec. 3; the 2012 kernels' skeleton).

An outer loop alternates two inner loops: the first walks inner nodes until the lane
reaches a leaf (or runs out of work), the second tests the leaf's triangles, and those
of any leaf popped right after it. Each lane keeps its own stack in local memory, with
the entrypoint sentinel at the bottom.

Speculative traversal (``postpone`` = 1 or 2): a lane that reaches a leaf parks it in
``leafAddr`` (``leafAddr2``), pops, and keeps walking inner nodes; it leaves the node loop
when it meets one leaf more than it can park, or its stack is empty. The CUDA kernels also
leave the loop as soon as every lane of the warp holds a leaf (``__any``); Dr.Jit has no
warp vote, so each lane decides for itself, and the loop runs while any lane of the SIMD
packet (LLVM) or warp (CUDA) still walks nodes, which is what the hardware does with a
divergent loop.

Persistent lanes (``lanes`` > 0): see persistent.py.
"""

from __future__ import annotations

import drjit as dr

from .backend import backend
from .persistent import first_rays, load_ray
from .syntax import syntax
from .traversal_step import visit_node
from .triangle_test import test_slot

#: bottom-of-stack marker of the 2012 kernels; never a valid node or leaf address.
ENTRYPOINT_SENTINEL = 0x76543210


@syntax
def trace_while_while(nodes, tris, verts, rays, any_hit: bool, int_minmax: bool,
                      stack_size: int, postpone: int, triangle_test: str, stats: bool,
                      lanes: int = 0):
    """(hitT, hitAddr, counters) per ray: the hit distance, the float4 slot of the hit
    triangle's record (-1 on a miss) and, with ``stats``, per-ray work counters (else
    None). ``rays`` = (o, d, tmin, tmax, valid), canonical (trace.canonical_rays); invalid
    rays miss. ``lanes`` > 0: that many persistent lanes share the rays."""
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
    leafAddr = dr.zeros(Int32, L)       # parked leaves: < 0 holds one
    leafAddr2 = dr.zeros(Int32, L)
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
            if (nodeAddr == ENTRYPOINT_SENTINEL) & (leafAddr >= 0):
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

        # Inner nodes: descend into the nearer hit child, push the farther one.
        while (nodeAddr >= 0) & (nodeAddr != ENTRYPOINT_SENTINEL):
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
            if postpone >= 1:
                if (nodeAddr < 0) & (leafAddr >= 0):
                    leafAddr = nodeAddr
                    nodeAddr = stack[stackPtr]
                    stackPtr -= 1
            if postpone >= 2:
                if (nodeAddr < 0) & (leafAddr2 >= 0):
                    leafAddr2 = nodeAddr
                    nodeAddr = stack[stackPtr]
                    stackPtr -= 1
            if stats:
                nInner += 1
                nIter += 1

        # Leaves: the parked ones first, then the one in nodeAddr and any popped after it.
        curLeaf = dr.zeros(Int32, L)
        if leafAddr < 0:
            curLeaf = leafAddr
            leafAddr = leafAddr2
            leafAddr2 = Int32(0)
        elif nodeAddr < 0:
            curLeaf = nodeAddr
            nodeAddr = stack[stackPtr]
            stackPtr -= 1
        triAddr = ~curLeaf
        if stats:
            nLeaves += dr.select(curLeaf < 0, 1, 0)

        while curLeaf < 0:
            terminator, hit, tt = test_slot(triangle_test, tris, verts, UInt32(triAddr), o, d,
                                            tmin, hitT, setup)
            if stats:
                nTris += dr.select(terminator, 0, 1)
                nIter += 1
            if hit:
                hitT = tt
                hitAddr = triAddr
                if any_hit:
                    nodeAddr = Int32(ENTRYPOINT_SENTINEL)
                    leafAddr = Int32(0)
                    leafAddr2 = Int32(0)
                    terminator = hit
            if terminator:
                curLeaf = Int32(0)
                if leafAddr < 0:
                    curLeaf = leafAddr
                    leafAddr = leafAddr2
                    leafAddr2 = Int32(0)
                elif nodeAddr < 0:
                    curLeaf = nodeAddr
                    nodeAddr = stack[stackPtr]
                    stackPtr -= 1
                triAddr = ~curLeaf
                if stats:
                    nLeaves += dr.select(curLeaf < 0, 1, 0)
            else:
                triAddr += 3

        if not persistent:
            alive = (nodeAddr != ENTRYPOINT_SENTINEL) | (leafAddr < 0)

    counters = None
    if persistent:
        hitT, hitAddr = outT, outAddr
        if stats:
            counters = dict(zip(("inner_nodes", "leaves", "triangle_tests", "iterations"), outStats))
    elif stats:
        counters = {"inner_nodes": nInner, "leaves": nLeaves, "triangle_tests": nTris,
                    "iterations": nIter}
    return hitT, hitAddr, counters
