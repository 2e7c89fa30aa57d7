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
from .lane_state import begin, refill, results
from .node_cwbvh8 import new_stack, pop, push, start, visit_wide_node
from .syntax import syntax
from .triangle import intersect_record, record_buffer

#: node groups with no inner child left have bits <= this.
NO_INNER = 0x00FFFFFF


def highest_bit(bits):
    return 31 - dr.lzcnt(bits)


def next_triangle(cfg, buf, triBase, triBits, nodeBits, stackPtr, ray, hitT, hitAddr,
                  any_hit: bool, prims=None):
    """Test the triangle of the lowest bit of the triangle group (so that, as in bvh2's
    leaves, of two triangles at exactly the same distance the first in leaf order wins);
    returns the updated (triBits, nodeBits, stackPtr, hitT, hitAddr). An any-hit ray ends
    at its first hit."""
    UInt32, Int32 = backend().UInt32, backend().Int32
    bit = UInt32(dr.tzcnt(triBits))
    triBits = triBits & (triBits - 1)
    triAddr = 3 * (triBase + bit)
    hit, tt = intersect_record(cfg, buf, triAddr, None, ray, hitT, prims=prims)
    hitT = dr.select(hit, tt, hitT)
    hitAddr = dr.select(hit, Int32(triAddr), hitAddr)
    if any_hit:
        triBits = dr.select(hit, 0, triBits)
        nodeBits = dr.select(hit, 0, nodeBits)
        stackPtr = dr.select(hit, 0, stackPtr)
    return triBits, nodeBits, stackPtr, hitT, hitAddr


@syntax
def trace_cwbvh8(accel, rays, cfg, any_hit: bool, stats: bool):
    """(hitT, hitAddr, counters), as trace_while_while: hitAddr is the float4 slot
    (3 x triangle index) of the hit triangle's record, -1 on a miss."""
    t = backend()
    UInt32 = t.UInt32
    if_if = cfg.loop == "if_if"
    nodes, tris, verts = accel.sources(cfg)
    buf = record_buffer(cfg, tris, verts)
    visit = accel.node_step or visit_wide_node
    prims = accel.prims               # None: triangles only, and the triangle-only kernel
    stack = new_stack(cfg)
    work, alive, ray, hitT, hitAddr, count = begin(rays, cfg, stats)
    nodeBase, nodeBits, triBase, triBits, stackPtr, busy, octinv = start(ray)

    while alive:
        if cfg.persistent:
            if ~busy:
                work, alive, ray, hitT, hitAddr, count = refill(rays, work, hitT, hitAddr, count,
                                                                cfg, stats)
                nodeBase, nodeBits, triBase, triBits, stackPtr, busy, octinv = start(ray)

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
                stackPtr = push(stack, stackPtr, nodeBase, nodeBits)
            nodeBase, nodeBits, triBase, triBits, leafHits = visit(nodes, nodeIdx, ray, octinv,
                                                                   hitT, cfg, stats)
            if stats:
                count = count.add(inner_nodes=1, leaves=leafHits)

        # Triangles of the group: all of them (while-while) or one (if-if).
        if if_if:
            if triBits != 0:
                triBits, nodeBits, stackPtr, hitT, hitAddr = next_triangle(
                    cfg, buf, triBase, triBits, nodeBits, stackPtr, ray, hitT, hitAddr, any_hit, prims)
                if stats:
                    count = count.add(triangle_tests=1)
        else:
            while triBits != 0:
                triBits, nodeBits, stackPtr, hitT, hitAddr = next_triangle(
                    cfg, buf, triBase, triBits, nodeBits, stackPtr, ray, hitT, hitAddr, any_hit, prims)
                if stats:
                    count = count.add(triangle_tests=1, iterations=1)

        if (nodeBits <= NO_INNER) & (triBits == 0):
            if stackPtr > 0:
                nodeBase, nodeBits, stackPtr = pop(stack, stackPtr)
            else:
                busy = t.Bool(False)
        if stats:
            count = count.add(iterations=dr.select(step, 1, 0))

        if not cfg.persistent:
            alive = busy

    return results(cfg, stats, work, hitT, hitAddr, count)
