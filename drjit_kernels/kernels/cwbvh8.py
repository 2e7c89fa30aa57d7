"""The cwbvh8 traversal kernel (Ylitie, Karras & Laine 2017, Sec. 4 and Algorithm 1).

A lane holds a node group (inner children still to visit) and a triangle group (the
triangles of the hit leaf children of the last node), and a stack of node groups. Each
step takes the highest bit of the node group: the nearest remaining child in octant
order. The rest of the group is pushed if anything is left; the child is fetched and
tested, giving the next two groups.

``loop = "while_while"``: after each node, a lane tests all triangles of its triangle
group in an inner loop. ``"if_if"``: one loop, each iteration either one node or one
triangle, so lanes at different phases share iterations.

The paper's triangle postponing (push the triangle group when fewer than a fraction of
the warp's lanes would test triangles) needs a warp vote, which Dr.Jit has not; it is
left out. Persistent lanes work as in the bvh2 kernels (persistent.py).
"""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from .lane_state import finish_and_fetch, output_buffers, results
from ..layout.cwbvh8 import ROOT_GROUP
from .persistent import first_rays
from .syntax import syntax
from .triangle import intersect_record
from .node_cwbvh8 import ray_octant_inverse, visit_wide_node

#: node groups with no inner child left have bits <= this.
NO_INNER = 0x00FFFFFF


def start_wide(valid, lanes: int):
    """(nodeBase, nodeBits, triBase, triBits, stackPtr, busy) of lanes starting at the root;
    invalid rays start with nothing to do."""
    UInt32 = backend().UInt32
    zero = dr.zeros(UInt32, lanes)
    return (zero, dr.select(valid, UInt32(ROOT_GROUP), 0), dr.zeros(UInt32, lanes),
            dr.zeros(UInt32, lanes), dr.zeros(UInt32, lanes), backend().Bool(valid))


def highest_bit(bits):
    return 31 - dr.lzcnt(bits)


def next_triangle(triangle_test, buf, triBase, triBits, nodeBits, stackPtr, o, d, tmin, hitT,
                  hitAddr, setup, any_hit: bool):
    """Test the triangle of the lowest bit of the triangle group (so that, as in bvh2's
    leaves, of two triangles at exactly the same distance the first in leaf order wins);
    returns the updated (triBits, nodeBits, stackPtr, hitT, hitAddr). An any-hit ray ends
    at its first hit."""
    UInt32, Int32 = backend().UInt32, backend().Int32
    bit = UInt32(dr.tzcnt(triBits))
    triBits = triBits & (triBits - 1)
    triAddr = 3 * (triBase + bit)
    hit, tt = intersect_record(triangle_test, buf, triAddr, None, o, d, tmin, hitT, setup)
    hitT = dr.select(hit, tt, hitT)
    hitAddr = dr.select(hit, Int32(triAddr), hitAddr)
    if any_hit:
        triBits = dr.select(hit, 0, triBits)
        nodeBits = dr.select(hit, 0, nodeBits)
        stackPtr = dr.select(hit, 0, stackPtr)
    return triBits, nodeBits, stackPtr, hitT, hitAddr


@syntax
def trace_cwbvh8(nodes, tris, verts, rays, any_hit: bool, int_minmax: bool, stack_size: int,
                 loop: str, triangle_test: str, stats: bool, lanes: int = 0):
    """(hitT, hitAddr, counters), as trace_while_while: hitAddr is the float4 slot
    (3 x triangle index) of the hit triangle's record, -1 on a miss."""
    t = backend()
    Int32, UInt32, Float = t.Int32, t.UInt32, t.Float
    n = dr.width(rays[3])
    persistent = lanes > 0
    if_if = loop == "if_if"
    L = lanes if persistent else n
    counter = dr.zeros(UInt32, 1)
    rayIdx, alive, o, d, tmin, tmax, valid, idir, ood, setup = first_rays(rays, lanes,
                                                                          triangle_test)
    hitT = Float(tmax)
    hitAddr = dr.full(Int32, -1, L)
    stackBase = dr.alloc_local(UInt32, stack_size)
    stackBits = dr.alloc_local(UInt32, stack_size)
    nodeBase, nodeBits, triBase, triBits, stackPtr, busy = start_wide(valid, L)
    octinv = ray_octant_inverse(idir)
    buf = tris if triangle_test == "woop" else verts
    conservative = triangle_test == "watertight"    # watertight needs a conservative box test
    nInner, nLeaves, nTris, nIter = (dr.zeros(UInt32, L) for _ in range(4))
    outputs = output_buffers(n, persistent, stats)

    while alive:
        if persistent:
            if ~busy:
                (rayIdx, alive, o, d, tmin, tmax, valid, idir, ood, setup, hitT, hitAddr,
                 nodeBase, nodeBits, triBase, triBits, stackPtr, busy,
                 (nInner, nLeaves, nTris, nIter)) = finish_and_fetch(
                    rays, counter, rayIdx, hitT, hitAddr, (nInner, nLeaves, nTris, nIter),
                    outputs, None, triangle_test, stats, start=start_wide)
                octinv = ray_octant_inverse(idir)

        # Next node: the highest inner-child bit of the node group.
        step = nodeBits > NO_INNER
        if if_if:
            step &= triBits == 0
        if step:
            bit = highest_bit(nodeBits)
            nodeBits &= ~(UInt32(1) << UInt32(bit))
            slot = (UInt32(bit) - 24) ^ octinv
            nodeIdx = nodeBase + dr.popcnt(nodeBits & ((UInt32(1) << slot) - 1))
            if nodeBits > NO_INNER:
                stackBase[stackPtr] = nodeBase
                stackBits[stackPtr] = nodeBits
                stackPtr += 1
            nodeBase, nodeBits, triBase, triBits, leafHits = visit_wide_node(
                nodes, nodeIdx, idir, ood, octinv, tmin, hitT, int_minmax, stats,
                o if conservative else None)
            if stats:
                nInner += 1
                nLeaves += leafHits

        # Triangles of the group: all of them (while-while) or one (if-if).
        if if_if:
            if triBits != 0:
                triBits, nodeBits, stackPtr, hitT, hitAddr = next_triangle(
                    triangle_test, buf, triBase, triBits, nodeBits, stackPtr, o, d, tmin, hitT,
                    hitAddr, setup, any_hit)
                if stats:
                    nTris += 1
        else:
            while triBits != 0:
                triBits, nodeBits, stackPtr, hitT, hitAddr = next_triangle(
                    triangle_test, buf, triBase, triBits, nodeBits, stackPtr, o, d, tmin, hitT,
                    hitAddr, setup, any_hit)
                if stats:
                    nTris += 1
                    nIter += 1

        if (nodeBits <= NO_INNER) & (triBits == 0):
            if stackPtr > 0:
                stackPtr -= 1
                nodeBase = stackBase[stackPtr]
                nodeBits = stackBits[stackPtr]
            else:
                busy = t.Bool(False)
        if stats:
            nIter += dr.select(step, 1, 0)

        if not persistent:
            alive = busy

    return results(persistent, stats, hitT, hitAddr, (nInner, nLeaves, nTris, nIter), outputs)
