"""The if-if traversal kernel (Aila & Laine 2009, Sec. 3).

One loop; each iteration takes one traversal step if the lane is at an inner node, and
one ray-triangle test if it is inside a leaf, so lanes in different phases still do
useful work in the same iteration. With persistent lanes a lane whose ray is done takes
the next one at the top of any iteration.
"""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from .lane_state import ENTRYPOINT_SENTINEL, begin, refill, results
from .node_bvh2 import new_stack, pop, push, start, visit_node
from .syntax import syntax
from .triangle import intersect_slot, record_buffer


@syntax
def trace_if_if(accel, rays, cfg, any_hit: bool, stats: bool):
    """(hitT, hitAddr, counters), as trace_while_while."""
    t = backend()
    Int32, UInt32 = t.Int32, t.UInt32
    nodes, tris, verts = accel.sources(cfg)
    buf = record_buffer(cfg, tris, verts)
    visit = accel.node_step or visit_node
    prims = accel.prims               # None: triangles only, and the triangle-only kernel
    stack = new_stack(cfg)
    work, alive, ray, hitT, hitAddr, count = begin(rays, cfg, stats)
    nodeAddr, stackPtr = start(ray, stack)
    curLeaf = dr.zeros(Int32, dr.width(alive))
    triAddr = dr.zeros(Int32, dr.width(alive))

    while alive:
        if cfg.persistent:
            if (nodeAddr == ENTRYPOINT_SENTINEL) & (curLeaf >= 0):
                work, alive, ray, hitT, hitAddr, count = refill(rays, work, hitT, hitAddr, count,
                                                                cfg, stats)
                nodeAddr, stackPtr = start(ray, stack)

        step = (curLeaf >= 0) & (nodeAddr >= 0) & (nodeAddr != ENTRYPOINT_SENTINEL)
        if step:
            near, far, both, neither = visit(nodes, nodeAddr, ray, hitT, cfg)
            if neither:
                nodeAddr, stackPtr = pop(stack, stackPtr)
            else:
                nodeAddr = near
                if both:
                    stackPtr = push(stack, stackPtr, far)
        enter = (curLeaf >= 0) & (nodeAddr < 0)
        if enter:
            curLeaf = nodeAddr
            triAddr = ~nodeAddr
            nodeAddr, stackPtr = pop(stack, stackPtr)

        inLeaf = curLeaf < 0
        terminator = dr.zeros(t.Bool, dr.width(inLeaf))
        if inLeaf:
            terminator, hit, tt = intersect_slot(cfg, buf, UInt32(triAddr), ray, hitT, prims=prims)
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
            count = count.add(inner_nodes=dr.select(step, 1, 0), leaves=dr.select(enter, 1, 0),
                              triangle_tests=dr.select(inLeaf & ~terminator, 1, 0), iterations=1)

        if not cfg.persistent:
            alive = (nodeAddr != ENTRYPOINT_SENTINEL) | (curLeaf < 0)

    return results(cfg, stats, work, hitT, hitAddr, count)
