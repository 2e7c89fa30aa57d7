"""The while-while traversal kernel (Aila & Laine 2009, Sec. 3; the 2012 kernels' skeleton).

An outer loop alternates two inner loops: the first walks inner nodes until the lane
reaches a leaf (or runs out of work), the second tests the leaf's triangles, and those
of any leaf popped right after it. Each lane keeps its own stack in local memory, with
the entrypoint sentinel at the bottom.
"""

from __future__ import annotations

import drjit as dr

from .backend import backend
from .ray_box import intersect_children, inverse_direction
from .triangle_woop import intersect_woop
from .syntax import syntax
from .woop import TERMINATOR_BITS

#: bottom-of-stack marker of the 2012 kernels; never a valid node or leaf address.
ENTRYPOINT_SENTINEL = 0x76543210


@syntax
def trace_while_while(nodes, tris, o, d, tmin, tmax, active, any_hit: bool, int_minmax: bool,
                      stack_size: int):
    """(hitT, hitAddr) per ray: the hit distance and the float4 slot of the hit triangle's
    Woop record (-1 on a miss). Rays must have canonical values (see trace.canonical_rays);
    inactive lanes start at the sentinel and report a miss."""
    t = backend()
    Int32, UInt32, Float, Array4f = t.Int32, t.UInt32, t.Float, t.Array4f
    n = dr.width(tmax)

    idir = inverse_direction(d)
    ood = o * idir
    hitT = Float(tmax)
    hitAddr = dr.full(Int32, -1, n)
    nodeAddr = dr.select(active, dr.zeros(Int32, n), ENTRYPOINT_SENTINEL)
    triAddr = dr.zeros(Int32, n)
    stackPtr = dr.zeros(UInt32, n)
    stack = dr.alloc_local(Int32, stack_size)
    stack[stackPtr] = dr.full(Int32, ENTRYPOINT_SENTINEL, n)

    while nodeAddr != ENTRYPOINT_SENTINEL:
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
                    far = dr.select(swap, child0, child1)
                    nodeAddr = dr.select(swap, child1, child0)
                    stackPtr += 1
                    stack[stackPtr] = far
        triAddr = ~nodeAddr

        # Leaves: test triangles until the terminator, then pop; a popped leaf goes on here.
        while nodeAddr < 0:
            slot = UInt32(triAddr)
            w0 = dr.gather(Array4f, tris, slot)
            if dr.reinterpret_array(UInt32, w0.x) == TERMINATOR_BITS:
                nodeAddr = stack[stackPtr]
                stackPtr -= 1
                triAddr = ~nodeAddr
            else:
                w1 = dr.gather(Array4f, tris, slot + 1)
                w2 = dr.gather(Array4f, tris, slot + 2)
                hit, tt, _, _ = intersect_woop(w0, w1, w2, o, d, tmin, hitT)
                if hit:
                    hitT = tt
                    hitAddr = triAddr
                    if any_hit:
                        nodeAddr = Int32(ENTRYPOINT_SENTINEL)
                triAddr += 3
    return hitT, hitAddr
