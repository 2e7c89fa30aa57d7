"""The if-if traversal kernel (Aila & Laine 2009, Sec. 3).

One loop; each iteration takes one traversal step if the lane is at an inner node, and
one ray-triangle test if it is inside a leaf, so lanes in different phases still do
useful work in the same iteration. With persistent lanes a lane whose ray is done takes
the next one at the top of any iteration.
"""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from ..layout.instances import INSTANCE_EXIT
from .instance import enter_instance
from .lane_state import ENTRYPOINT_SENTINEL, LevelState, begin, refill, results
from .node_bvh2 import descend, new_stack, pop, push, start, visit_node
from .inputs import kernel_inputs
from .syntax import syntax
from .triangle import intersect_slot


@syntax
def trace_if_if(accel, rays, cfg, any_hit: bool, stats: bool):
    """(hitT, hitAddr, counters, hitInst), as trace_while_while (instances too)."""
    t = backend()
    Int32, UInt32 = t.Int32, t.UInt32
    nodes, buf, visit, prims, instances = kernel_inputs(accel, cfg, visit_node)
    order = cfg.traversal_order(any_hit)
    instanced = instances is not None
    stack = new_stack(cfg)
    work, alive, ray, hitT, hitAddr, count = begin(rays, cfg, stats, instanced)
    nodeAddr, stackPtr = start(ray, stack)
    curLeaf = dr.zeros(Int32, dr.width(alive))
    triAddr = dr.zeros(Int32, dr.width(alive))
    lvl = LevelState.top(ray) if instanced else None

    while alive:
        if cfg.persistent:
            if (nodeAddr == ENTRYPOINT_SENTINEL) & (curLeaf >= 0):
                work, alive, ray, hitT, hitAddr, count = refill(rays, work, hitT, hitAddr, count,
                                                                cfg, stats, lvl.hitInst if instanced else None)
                nodeAddr, stackPtr = start(ray, stack)
                lvl = LevelState.top(ray) if instanced else lvl

        step = (curLeaf >= 0) & (nodeAddr >= 0) & (nodeAddr != ENTRYPOINT_SENTINEL)
        if step:
            leaving = (nodeAddr == INSTANCE_EXIT) if instanced else False
            if leaving:
                ray, lvl = lvl.world, lvl.replace(inst=Int32(-1))
                nodeAddr, stackPtr = pop(stack, stackPtr)
            else:
                nodeAddr, stackPtr = descend(visit, nodes, stack, stackPtr, nodeAddr, ray, hitT, cfg,
                                             order=order)
        enter = (curLeaf >= 0) & (nodeAddr < 0)
        if enter:
            curLeaf = nodeAddr
            triAddr = ~nodeAddr
            nodeAddr, stackPtr = pop(stack, stackPtr)

        inLeaf = curLeaf < 0
        terminator = dr.zeros(t.Bool, dr.width(inLeaf))
        entering, index = (dr.zeros(t.Bool, dr.width(inLeaf)), dr.zeros(UInt32, dr.width(inLeaf))) if instanced \
            else (False, None)
        if inLeaf:
            terminator, hit, tt, reference, slotIndex = intersect_slot(cfg, buf, UInt32(triAddr), ray, hitT,
                                                                       prims=prims, instanced=instanced)
            if hit:
                hitT = tt
                hitAddr = triAddr
                lvl = lvl.replace(hitInst=lvl.inst) if instanced else lvl
                if any_hit:
                    nodeAddr = Int32(ENTRYPOINT_SENTINEL)
                    terminator = hit
            if instanced:
                entering, index = reference & ~hit, slotIndex
                terminator |= entering
            if terminator:
                curLeaf = Int32(0)
            else:
                triAddr += 3
        if instanced:
            if entering:                # the instance's tree, then the rest of this leaf
                stackPtr = push(stack, stackPtr, nodeAddr)
                stackPtr = push(stack, stackPtr, ~(triAddr + 3))
                stackPtr = push(stack, stackPtr, Int32(INSTANCE_EXIT))
                nodeAddr, ray = enter_instance(instances, index, lvl.world, cfg)
                lvl = lvl.replace(inst=Int32(index))
        if stats:
            count = count.add(inner_nodes=dr.select(step, 1, 0), leaves=dr.select(enter, 1, 0),
                              triangle_tests=dr.select(inLeaf & ~terminator, 1, 0), iterations=1)

        if not cfg.persistent:
            alive = (nodeAddr != ENTRYPOINT_SENTINEL) | (curLeaf < 0)

    return results(cfg, stats, work, hitT, hitAddr, count, lvl.hitInst if instanced else None)
