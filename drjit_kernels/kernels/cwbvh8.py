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
from ..layout.cwbvh8 import ROOT_GROUP
from ..layout.fetch import fetch4
from .inputs import kernel_inputs
from .instance import enter_instance
from .lane_state import LevelState, begin, refill, results
from .node_cwbvh8 import child_order, new_stack, new_top, pop, push, start, visit_wide_node
from .syntax import syntax
from .triangle import instance_reference, intersect_record

#: node groups with no inner child left have bits <= this.
NO_INNER = 0x00FFFFFF


def highest_bit(bits):
    return 31 - dr.lzcnt(bits)


@syntax
def take_nearest(nodeBase, nodeBits, octinv, stack, stackPtr, top):
    """(nodeIdx, nodeBits, stackPtr, top): the node group's highest inner-child bit taken
    (its nearest remaining child in octant order) and that child's node index; the rest of
    the group is pushed if anything is left."""
    UInt32 = backend().UInt32
    bit = highest_bit(nodeBits)
    nodeBits &= ~(UInt32(1) << UInt32(bit))
    slot = (UInt32(bit) - 24) ^ octinv
    nodeIdx = nodeBase + dr.popcnt(nodeBits & ((UInt32(1) << slot) - 1))
    if nodeBits > NO_INNER:
        stackPtr, top = push(stack, stackPtr, top, nodeBase, nodeBits)
    return nodeIdx, nodeBits, stackPtr, top


def next_triangle(cfg, buf, triBase, triBits, nodeBits, stackPtr, ray, hitT, hitAddr,
                  any_hit: bool, prims=None, instanced: bool = False):
    """Test the primitive of the lowest bit of the triangle group (so that, as in bvh2's
    leaves, of two triangles at exactly the same distance the first in leaf order wins);
    returns the updated (triBits, nodeBits, stackPtr, hitT, hitAddr), whether it hit, and
    with ``instanced`` whether the record was an instance reference and which (else False,
    None). An any-hit ray ends at its first hit."""
    UInt32, Int32 = backend().UInt32, backend().Int32
    bit = UInt32(dr.tzcnt(triBits))
    triBits = triBits & (triBits - 1)
    triAddr = 3 * (triBase + bit)
    r0 = fetch4(buf, triAddr)
    hit, tt = intersect_record(cfg, buf, triAddr, r0, ray, hitT, prims=prims, instanced=instanced)
    reference, index = instance_reference(r0) if instanced else (False, None)
    hitT = dr.select(hit, tt, hitT)
    hitAddr = dr.select(hit, Int32(triAddr), hitAddr)
    if any_hit:
        triBits = dr.select(hit, 0, triBits)
        nodeBits = dr.select(hit, 0, nodeBits)
        stackPtr = dr.select(hit, 0, stackPtr)
    return triBits, nodeBits, stackPtr, hitT, hitAddr, hit, reference, index


@syntax
def trace_cwbvh8(accel, rays, cfg, any_hit: bool, stats: bool):
    """(hitT, hitAddr, counters, hitInst), as trace_while_while: hitAddr is the float4 slot
    (3 x primitive index) of the hit primitive's record, -1 on a miss.

    An instance reference in a triangle group pushes the rest of the node group, the rest of
    the triangle group (an entry whose bits hold no inner child) and INSTANCE_EXIT_BASE, and
    goes on at the group tree's root with the ray in the group's frame."""
    t = backend()
    UInt32, Int32 = t.UInt32, t.Int32
    if_if = cfg.loop == "if_if"
    nodes, buf, visit, prims, instances = kernel_inputs(accel, cfg, visit_wide_node)
    instanced = instances is not None
    order = cfg.traversal_order(any_hit)
    stack = new_stack(cfg)
    work, alive, ray, hitT, hitAddr, count = begin(rays, cfg, stats, instanced)
    top = new_top(cfg, dr.width(alive))
    nodeBase, nodeBits, triBase, triBits, stackPtr, busy, octinv = start(ray, order)
    lvl = LevelState.top(ray) if instanced else None

    while alive:
        if cfg.persistent:
            if ~busy:
                work, alive, ray, hitT, hitAddr, count = refill(rays, work, hitT, hitAddr, count,
                                                                cfg, stats, lvl.hitInst if instanced else None)
                nodeBase, nodeBits, triBase, triBits, stackPtr, busy, octinv = start(ray, order)
                lvl = LevelState.top(ray) if instanced else lvl

        # Next node: the highest inner-child bit of the node group.
        step = nodeBits > NO_INNER
        if if_if:
            step &= triBits == 0
        if step:
            nodeIdx, nodeBits, stackPtr, top = take_nearest(nodeBase, nodeBits, octinv, stack, stackPtr, top)
            nodeBase, nodeBits, triBase, triBits, leafHits = visit(nodes, nodeIdx, ray, octinv,
                                                                   hitT, cfg, stats)
            if stats:
                count = count.add(inner_nodes=1, leaves=leafHits)

        # Triangles of the group: all of them (while-while) or one (if-if). An instance
        # reference ends the group's turn; the lane enters the instance below.
        lanes = dr.width(triBits)
        entering, index, restBits, popped = (dr.zeros(t.Bool, lanes), dr.zeros(UInt32, lanes),
                                             dr.zeros(UInt32, lanes), dr.zeros(t.Bool, lanes)) \
            if instanced else (False, None, None, False)
        if if_if:
            if triBits != 0:
                triBits, nodeBits, stackPtr, hitT, hitAddr, hit, reference, slotIndex = next_triangle(
                    cfg, buf, triBase, triBits, nodeBits, stackPtr, ray, hitT, hitAddr, any_hit, prims,
                    instanced)
                if instanced:
                    lvl = lvl.replace(hitInst=dr.select(hit, lvl.inst, lvl.hitInst))
                    entering, index, restBits = reference, slotIndex, triBits
                    triBits = dr.select(reference, 0, triBits)
                if stats:
                    count = count.add(triangle_tests=1)
        else:
            while triBits != 0:
                triBits, nodeBits, stackPtr, hitT, hitAddr, hit, reference, slotIndex = next_triangle(
                    cfg, buf, triBase, triBits, nodeBits, stackPtr, ray, hitT, hitAddr, any_hit, prims,
                    instanced)
                if instanced:
                    lvl = lvl.replace(hitInst=dr.select(hit, lvl.inst, lvl.hitInst))
                    entering = entering | reference
                    index = dr.select(reference, slotIndex, index)
                    restBits = dr.select(reference, triBits, restBits)
                    triBits = dr.select(reference, 0, triBits)
                if stats:
                    count = count.add(triangle_tests=1, iterations=1)
        if instanced:
            if entering:
                stackPtr, top, nodeBase, nodeBits, triBits, ray, octinv, lvl = enter(
                    instances, index, stack, stackPtr, top, nodeBase, nodeBits, triBase, restBits, lvl, cfg, order)

        if (nodeBits <= NO_INNER) & (triBits == 0):
            if stackPtr > 0:
                nodeBase, nodeBits, stackPtr, top = pop(stack, stackPtr, top)
                if instanced:
                    popped = t.Bool(True)
            else:
                busy = t.Bool(False)
        if instanced:
            if popped & (nodeBits == 0) & (nodeBase == INSTANCE_EXIT_BASE):      # back to the top level
                ray, lvl = lvl.world, lvl.replace(inst=Int32(-1))
                octinv = child_order(ray.idir, order, dr.width(octinv))
            if popped & (nodeBits != 0) & (nodeBits <= NO_INNER):               # the rest of a triangle group
                triBase, triBits, nodeBits = nodeBase, nodeBits, UInt32(0)
        if stats:
            count = count.add(iterations=dr.select(step, 1, 0))

        if not cfg.persistent:
            alive = busy

    return results(cfg, stats, work, hitT, hitAddr, count, lvl.hitInst if instanced else None)


#: the base of the stack entry that ends an instance (its bits are 0).
INSTANCE_EXIT_BASE = 0xFFFFFFFF


@syntax
def enter(instances, index, stack, stackPtr, top, nodeBase, nodeBits, triBase, triBits, lvl, cfg, order):
    """Enter instance ``index``: push the rest of the node group, the rest of the triangle
    group and the exit entry; returns (stackPtr, top, nodeBase, nodeBits, triBits, ray,
    octinv, lvl) at the group tree's root, octinv for ``order`` in the group's frame."""
    UInt32 = backend().UInt32
    if nodeBits > NO_INNER:
        stackPtr, top = push(stack, stackPtr, top, nodeBase, nodeBits)
    if triBits != 0:
        stackPtr, top = push(stack, stackPtr, top, triBase, triBits)
    stackPtr, top = push(stack, stackPtr, top, UInt32(INSTANCE_EXIT_BASE), UInt32(0))
    root, ray = enter_instance(instances, index, lvl.world, cfg)
    octinv = child_order(ray.idir, order, dr.width(stackPtr))
    return (stackPtr, top, UInt32(root), UInt32(ROOT_GROUP), UInt32(0), ray, octinv,
            lvl.replace(inst=backend().Int32(index)))
