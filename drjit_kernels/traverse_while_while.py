"""The while-while traversal kernel (Aila & Laine 2009, Sec. 3; the 2012 kernels' skeleton).

An outer loop alternates two inner loops: the first walks inner nodes until the lane
reaches a leaf (or runs out of work), the second tests the leaf's triangles, and those
of any leaf popped right after it. Each lane keeps its own stack in local memory, with
the entrypoint sentinel at the bottom.

Speculative traversal (``postpone`` = 1 or 2): a lane that reaches a leaf parks it in
``leafAddr`` (``leafAddr2``), pops, and keeps walking inner nodes; it leaves the node loop
when it meets one leaf more than it can park, or its stack is empty. The CUDA kernels also
leave the loop as soon as every lane of the warp holds a leaf (``__any``); Dr.Jit has no
warp vote, so here each lane decides for itself, and the loop runs while any lane of the
SIMD packet (LLVM) or warp (CUDA) still walks nodes, which is what the hardware does
with a divergent loop.
"""

from __future__ import annotations

import drjit as dr

from .backend import backend
from .ray_box import intersect_children, inverse_direction
from .syntax import syntax
from .triangle_test import ray_setup, test_slot

#: bottom-of-stack marker of the 2012 kernels; never a valid node or leaf address.
ENTRYPOINT_SENTINEL = 0x76543210


@syntax
def trace_while_while(nodes, tris, verts, o, d, tmin, tmax, active, any_hit: bool,
                      int_minmax: bool, stack_size: int, postpone: int, triangle_test: str,
                      stats: bool):
    """(hitT, hitAddr, counters) per ray: the hit distance, the float4 slot of the hit
    triangle's record (-1 on a miss) and, with ``stats``, per-ray work counters (else
    None). Rays must be canonical (see trace.canonical_rays); inactive lanes start at
    the sentinel and report a miss."""
    t = backend()
    Int32, UInt32, Float, Array4f = t.Int32, t.UInt32, t.Float, t.Array4f
    n = dr.width(tmax)

    idir = inverse_direction(d)
    ood = o * idir
    setup = ray_setup(triangle_test, d)
    hitT = Float(tmax)
    hitAddr = dr.full(Int32, -1, n)
    nodeAddr = dr.select(active, dr.zeros(Int32, n), ENTRYPOINT_SENTINEL)
    leafAddr = dr.zeros(Int32, n)       # parked leaves: < 0 holds one
    leafAddr2 = dr.zeros(Int32, n)
    curLeaf = dr.zeros(Int32, n)
    triAddr = dr.zeros(Int32, n)
    stackPtr = dr.zeros(UInt32, n)
    stack = dr.alloc_local(Int32, stack_size)
    stack[stackPtr] = dr.full(Int32, ENTRYPOINT_SENTINEL, n)
    nInner = dr.zeros(UInt32, n)
    nLeaves = dr.zeros(UInt32, n)
    nTris = dr.zeros(UInt32, n)
    nIter = dr.zeros(UInt32, n)

    while (nodeAddr != ENTRYPOINT_SENTINEL) | (leafAddr < 0):
        # Inner nodes: descend into the nearer hit child, push the farther one.
        while (nodeAddr >= 0) & (nodeAddr != ENTRYPOINT_SENTINEL):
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
        curLeaf = dr.zeros(Int32, n)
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

    counters = None
    if stats:
        counters = {"inner_nodes": nInner, "leaves": nLeaves, "triangle_tests": nTris,
                    "iterations": nIter}
    return hitT, hitAddr, counters
