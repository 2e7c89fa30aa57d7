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

from ..backend import backend
from .lane_state import (ENTRYPOINT_SENTINEL, finish_and_fetch, output_buffers, results,
                         start_traversal)
from .persistent import first_rays
from .syntax import syntax
from .node_bvh2 import visit_node
from .triangle import test_slot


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
    counter = dr.zeros(UInt32, 1)
    rayIdx, alive, o, d, tmin, tmax, valid, idir, ood, setup = first_rays(rays, lanes,
                                                                          triangle_test)
    hitT = Float(tmax)
    hitAddr = dr.full(Int32, -1, L)
    stack = dr.alloc_local(Int32, stack_size)
    nodeAddr, stackPtr = start_traversal(valid, stack, L)
    leafAddr = dr.zeros(Int32, L)       # parked leaves: < 0 holds one
    leafAddr2 = dr.zeros(Int32, L)
    curLeaf = dr.zeros(Int32, L)
    triAddr = dr.zeros(Int32, L)
    nInner, nLeaves, nTris, nIter = (dr.zeros(UInt32, L) for _ in range(4))
    outputs = output_buffers(n, persistent, stats)
    conservative = triangle_test == "watertight"    # watertight needs a conservative box test

    while alive:
        if persistent:
            if (nodeAddr == ENTRYPOINT_SENTINEL) & (leafAddr >= 0):
                (rayIdx, alive, o, d, tmin, tmax, valid, idir, ood, setup, hitT, hitAddr,
                 nodeAddr, stackPtr, (nInner, nLeaves, nTris, nIter)) = finish_and_fetch(
                    rays, counter, rayIdx, hitT, hitAddr, (nInner, nLeaves, nTris, nIter),
                    outputs, stack, triangle_test, stats)

        # Inner nodes: descend into the nearer hit child, push the farther one.
        while (nodeAddr >= 0) & (nodeAddr != ENTRYPOINT_SENTINEL):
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
        while (curLeaf < 0) | (leafAddr < 0) | (nodeAddr < 0):
            if curLeaf >= 0:
                if leafAddr < 0:
                    curLeaf = leafAddr
                    leafAddr = leafAddr2
                    leafAddr2 = Int32(0)
                else:
                    curLeaf = nodeAddr
                    nodeAddr = stack[stackPtr]
                    stackPtr -= 1
                triAddr = ~curLeaf
                if stats:
                    nLeaves += 1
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
            else:
                triAddr += 3

        if not persistent:
            alive = (nodeAddr != ENTRYPOINT_SENTINEL) | (leafAddr < 0)

    return results(persistent, stats, hitT, hitAddr, (nInner, nLeaves, nTris, nIter), outputs)
