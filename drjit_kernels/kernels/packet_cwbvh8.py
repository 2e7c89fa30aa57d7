"""Packet traversal on the cwbvh8 layout: the packets of kernels/packet.py over the node
groups of kernels/cwbvh8.py (Ylitie, Karras & Laine 2017).

A lane traces ``cfg.packet`` = K consecutive rays with one stack of node groups. Each node
is fetched once per packet and its header decoded once; each active ray tests the eight
child boxes against its own t interval, and the packet's node group and triangle group
are the union of its rays' hits. Children are ordered by the octant of the packet's
first active ray (any-hit rays: in the order TraversalConfig.any_hit_order names; the order
decides only which child comes first, never which are visited). Each triangle of the group
is fetched once and tested against every active ray; a ray whose t bound excludes a child
did not add it, but tests its triangles when another ray did, which cannot change its
closest hit (the test keeps t inside the ray's own interval). Any-hit: a ray that has found
its hit drops out; the packet ends when none is left. Counters as in packet.py, ``packet_rays`` counting the active rays that hit each
visited node (any of its children).
"""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from ..layout.cwbvh8 import ROOT_GROUP
from ..layout.fetch import fetch4
from .cwbvh8 import NO_INNER, take_nearest
from .inputs import kernel_inputs
from .node_cwbvh8 import child_hits, child_order, decode_for_ray, fetch_wide_words, new_stack, new_top, pop, \
    visit_wide_node
from .packet import PACKET_COUNTERS, any_of, packet_results, packet_rays, test_packet_record
from .syntax import syntax


def packet_child_order(ray, active, order: str = "nearest"):
    """child_order of each lane's first active ray."""
    if order == "slot":
        return child_order(ray[0].idir, order, dr.width(active[0]))
    octinv = child_order(ray[-1].idir, order, dr.width(active[0]))
    for r, a in zip(reversed(ray[:-1]), reversed(active[:-1])):
        octinv = dr.select(a, child_order(r.idir, order, dr.width(a)), octinv)
    return octinv


@syntax
def trace_packet_cwbvh8(accel, rays, cfg, any_hit: bool, stats: bool):
    """(hitT, hitAddr, counters, None) per ray, hitAddr the float4 slot of the hit
    triangle's record (see module)."""
    t = backend()
    UInt32, Int32 = t.UInt32, t.Int32
    K = cfg.packet
    nodes, buf, _, _, _ = kernel_inputs(accel, cfg, visit_wide_node)
    lanes, ray, hitT, hitAddr, active = packet_rays(rays, cfg)
    anyActive = any_of(active)

    octinv = packet_child_order(ray, active, cfg.traversal_order(any_hit))
    stack = new_stack(cfg)
    stackPtr = dr.zeros(UInt32, lanes)
    top = new_top(cfg, lanes)
    nodeBase = dr.zeros(UInt32, lanes)
    nodeBits = dr.select(anyActive, UInt32(ROOT_GROUP), 0)
    triBase = dr.zeros(UInt32, lanes)
    triBits = dr.zeros(UInt32, lanes)
    busy = t.Bool(anyActive)
    count = [dr.zeros(UInt32, lanes) for _ in PACKET_COUNTERS] if stats else None

    while busy:
        # Next node: one fetch, K rays' child tests, the union of their hits.
        if nodeBits > NO_INNER:
            nodeIdx, nodeBits, stackPtr, top = take_nearest(nodeBase, nodeBits, octinv, stack, stackPtr, top)
            words = fetch_wide_words(nodes, nodeIdx)
            hitmask = dr.zeros(UInt32, lanes)
            leafMask = dr.zeros(UInt32, lanes)
            rays_in = dr.zeros(UInt32, lanes)
            for j in range(K):
                node = decode_for_ray(words, ray[j].idir, ray[j].ood)
                m, lh = child_hits(node, ray[j], octinv, hitT[j], cfg, stats, active[j], leaf_mask=True)
                hitmask |= m
                if stats:
                    leafMask |= lh
                    rays_in += dr.select(m != 0, 1, 0)
            nodeBase = words.childBase
            nodeBits = (hitmask & 0xFF000000) | words.imask
            triBase = words.triBase
            triBits = hitmask & 0x00FFFFFF
            if stats:
                count = [count[0] + 1, count[1] + dr.popcnt(leafMask), count[2], count[3] + 1, count[4] + rays_in]

        # The triangle group: each record fetched once, tested against every active ray.
        while triBits != 0:
            tbit = UInt32(dr.tzcnt(triBits))
            triBits = triBits & (triBits - 1)
            triAddr = 3 * (triBase + tbit)
            r0, r1, r2 = (fetch4(buf, triAddr + k) for k in range(3))
            hitT, hitAddr, active, found = test_packet_record(cfg, r0, r1, r2, Int32(triAddr), ray, hitT,
                                                              hitAddr, active, any_hit)
            if any_hit:
                triBits = dr.select(found, triBits, 0)
                nodeBits = dr.select(found, nodeBits, 0)
                stackPtr = dr.select(found, stackPtr, 0)
            if stats:
                count = [count[0], count[1], count[2] + 1, count[3] + 1, count[4]]

        if (nodeBits <= NO_INNER) & (triBits == 0):
            if stackPtr > 0:
                nodeBase, nodeBits, stackPtr, top = pop(stack, stackPtr, top)
            else:
                busy = t.Bool(False)

    return packet_results(hitT, hitAddr, count, dr.width(rays[3]), stats)
