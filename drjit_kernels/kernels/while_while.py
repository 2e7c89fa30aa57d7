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

Persistent lanes: see persistent.py.
"""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from .lane_state import ENTRYPOINT_SENTINEL, LevelState, begin, refill, results
from ..layout.instances import INSTANCE_EXIT
from .instance import enter_instance
from .node_bvh2 import descend, new_stack, pop, push, start, visit_node
from .inputs import kernel_inputs
from .syntax import syntax
from .triangle import intersect_slot


@syntax
def trace_while_while(accel, rays, cfg, any_hit: bool, stats: bool):
    """(hitT, hitAddr, counters, hitInst) per ray: the hit distance, the float4 slot of the
    hit primitive's record (-1 on a miss), with ``stats`` per-ray work counters (else None)
    and in a scene with instances the instance of the hit (-1: the top level; else None).
    ``rays`` = (o, d, tmin, tmax, valid), canonical (trace.canonical_rays); invalid rays miss.

    An instance reference in a leaf pushes the node to visit after the leaf, the rest of the
    leaf and INSTANCE_EXIT, and goes on at its group tree's root with the ray in the group's
    frame; popping INSTANCE_EXIT brings the world ray back. (Speculative traversal does not
    apply: a parked leaf would have to remember its level.)"""
    Int32, UInt32 = backend().Int32, backend().UInt32
    nodes, buf, visit, prims, instances = kernel_inputs(accel, cfg, visit_node)
    order = cfg.traversal_order(any_hit)
    instanced = instances is not None
    stack = new_stack(cfg)
    work, alive, ray, hitT, hitAddr, count = begin(rays, cfg, stats, instanced)
    nodeAddr, stackPtr = start(ray, stack)
    leafAddr = dr.zeros(Int32, dr.width(alive))      # parked leaves: < 0 holds one
    leafAddr2 = dr.zeros(Int32, dr.width(alive))
    curLeaf = dr.zeros(Int32, dr.width(alive))
    triAddr = dr.zeros(Int32, dr.width(alive))
    lvl = LevelState.top(ray) if instanced else None

    while alive:
        if cfg.persistent:
            if (nodeAddr == ENTRYPOINT_SENTINEL) & (leafAddr >= 0):
                work, alive, ray, hitT, hitAddr, count = refill(rays, work, hitT, hitAddr, count,
                                                                cfg, stats, lvl.hitInst if instanced else None)
                nodeAddr, stackPtr = start(ray, stack)
                lvl = LevelState.top(ray) if instanced else lvl

        # Inner nodes: descend into the nearer hit child, push the farther one.
        while (nodeAddr >= 0) & (nodeAddr != ENTRYPOINT_SENTINEL):
            leaving = (nodeAddr == INSTANCE_EXIT) if instanced else False
            if leaving:
                ray, lvl = lvl.world, lvl.replace(inst=Int32(-1))
                nodeAddr, stackPtr = pop(stack, stackPtr)
            else:
                nodeAddr, stackPtr = descend(visit, nodes, stack, stackPtr, nodeAddr, ray, hitT, cfg,
                                             order=order)
                if cfg.postpone >= 1:
                    if (nodeAddr < 0) & (leafAddr >= 0):
                        leafAddr = nodeAddr
                        nodeAddr, stackPtr = pop(stack, stackPtr)
                if cfg.postpone >= 2:
                    if (nodeAddr < 0) & (leafAddr2 >= 0):
                        leafAddr2 = nodeAddr
                        nodeAddr, stackPtr = pop(stack, stackPtr)
                if stats:
                    count = count.add(inner_nodes=1, iterations=1)

        # Leaves: the parked ones first, then the one in nodeAddr and any popped after it.
        while (curLeaf < 0) | (leafAddr < 0) | (nodeAddr < 0):
            if curLeaf >= 0:
                if leafAddr < 0:
                    curLeaf = leafAddr
                    leafAddr = leafAddr2
                    leafAddr2 = Int32(0)
                else:
                    curLeaf = nodeAddr
                    nodeAddr, stackPtr = pop(stack, stackPtr)
                triAddr = ~curLeaf
                if stats:
                    count = count.add(leaves=1)
            terminator, hit, tt, enter, index = intersect_slot(cfg, buf, UInt32(triAddr), ray, hitT,
                                                               prims=prims, instanced=instanced)
            if stats:
                count = count.add(triangle_tests=dr.select(terminator, 0, 1), iterations=1)
            if hit:
                hitT = tt
                hitAddr = triAddr
                lvl = lvl.replace(hitInst=lvl.inst) if instanced else lvl
                if any_hit:
                    nodeAddr = Int32(ENTRYPOINT_SENTINEL)
                    leafAddr = Int32(0)
                    leafAddr2 = Int32(0)
                    terminator = hit
            if instanced and (enter & ~hit):
                stackPtr = push(stack, stackPtr, nodeAddr)           # the node popped on entering the leaf
                stackPtr = push(stack, stackPtr, ~(triAddr + 3))    # the rest of this leaf
                stackPtr = push(stack, stackPtr, Int32(INSTANCE_EXIT))
                nodeAddr, ray = enter_instance(instances, index, lvl.world, cfg)
                lvl = lvl.replace(inst=Int32(index))
                terminator = enter
            if terminator:
                curLeaf = Int32(0)
            else:
                triAddr += 3

        if not cfg.persistent:
            alive = (nodeAddr != ENTRYPOINT_SENTINEL) | (leafAddr < 0)

    return results(cfg, stats, work, hitT, hitAddr, count, lvl.hitInst if instanced else None)
