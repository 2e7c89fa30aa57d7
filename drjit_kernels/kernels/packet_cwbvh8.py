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
its hit drops out; the packet ends when none is left. Counters as in packet.py, ``packet_rays``
counting the active rays that hit each visited node (any of its children).

``packet_planes``: the node's plane bytes are converted to floats once for the packet, in the
sign order of its first active ray, and each child's planes are tested against every ray before
the next child's (shared_plane_hits); a SIMD group holding a packet whose rays' signs differ
takes a branch that orders each slab per ray.
"""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from ..layout.cwbvh8 import ROOT_GROUP, WIDTH
from ..layout.fetch import fetch4
from .cwbvh8 import NO_INNER, take_nearest
from .inputs import kernel_inputs
from .node_cwbvh8 import box_bits, child_byte, child_hits, child_order, decode_for_ray, fetch_wide_words, \
    group_bits, interval_hit, new_stack, new_top, packet_planes, plane_floats, pop, slab_distance, visit_wide_node
from .packet import PACKET_COUNTERS, any_of, packet_results, packet_rays, test_packet_record
from .ray_box import vmax, vmin
from .syntax import syntax


def packet_child_order(ray, active, order: str = "nearest"):
    """child_order of each lane's first active ray."""
    if order == "slot":
        return child_order(ray[0].idir, order, dr.width(active[0]))
    octinv = child_order(ray[-1].idir, order, dr.width(active[0]))
    for r, a in zip(reversed(ray[:-1]), reversed(active[:-1])):
        octinv = dr.select(a, child_order(r.idir, order, dr.width(a)), octinv)
    return octinv


def packet_signs(ray, active):
    """(neg, mixed): per axis whether the lane's first active ray goes negative (the signs
    packet_planes orders a node's planes by), and whether any active ray's signs differ."""
    neg = [ray[-1].idir[a] < 0.0 for a in range(3)]
    for r, a in zip(reversed(ray[:-1]), reversed(active[:-1])):
        neg = [dr.select(a, r.idir[k] < 0.0, neg[k]) for k in range(3)]
    mixed = dr.zeros(backend().Bool, dr.width(active[0]))
    for r, a in zip(ray, active):
        mixed |= a & ((r.idir[0] < 0.0) ^ neg[0] | (r.idir[1] < 0.0) ^ neg[1] | (r.idir[2] < 0.0) ^ neg[2])
    return neg, mixed


def packet_hits(words, ray, octinv, hitT, active, cfg, stats: bool):
    """(hitmask, leafMask, rays_in): the union of the K rays' child hits at a node, each ray
    decoding the node for itself; the hit leaf children (with stats) and the rays that hit any
    child (with stats)."""
    UInt32 = backend().UInt32
    lanes = dr.width(octinv)
    hitmask, leafMask, rays_in = dr.zeros(UInt32, lanes), dr.zeros(UInt32, lanes), dr.zeros(UInt32, lanes)
    for j in range(len(ray)):
        node = decode_for_ray(words, ray[j].idir, ray[j].ood)
        m, lh = child_hits(node, ray[j], octinv, hitT[j], cfg, stats, active[j], leaf_mask=True)
        hitmask |= m
        if stats:
            leafMask |= lh
            rays_in += dr.select(m != 0, 1, 0)
    return hitmask, leafMask, rays_in


def shared_plane_hits(words, planes, ray, octinv, hitT, active, cfg, stats: bool, ordered: bool):
    """packet_hits on the packet's ``planes`` (packet_planes), child by child: each child's six
    planes tested against every ray in turn, so that one child's planes are live at a time and
    not the node's 48, and the union of the rays' hits turned into the group bits once.
    ``ordered``: the planes are every ray's near and far ones, else each slab's ends are ordered
    per ray (min / max give the values of the ray's own near and far planes, the slab distance
    being monotonic in the plane)."""
    t = backend()
    UInt32 = t.UInt32
    lanes = dr.width(octinv)
    dec, lower, upper = ray_intervals(words, ray, hitT, active, cfg)
    hitmask, leafMask, rays_in = dr.zeros(UInt32, lanes), dr.zeros(UInt32, lanes), dr.zeros(UInt32, lanes)
    rayHit = [dr.zeros(t.Bool, lanes) for _ in ray] if stats else None
    for c in range(WIDTH):
        hits, bits, leaf = test_child(words, planes, c, dec, ray, lower, upper, octinv, cfg, ordered)
        hitmask |= bits
        if stats:
            rayHit = [h | hit for h, hit in zip(rayHit, hits)]
            leafMask |= dr.select(leaf, 1 << c, 0)
    if stats:
        for hit in rayHit:
            rays_in += dr.select(hit, 1, 0)
    return hitmask, leafMask, rays_in


@syntax
def shared_plane_hits_loop(words, planes, ray, octinv, hitT, active, cfg, stats: bool, ordered: bool):
    """shared_plane_hits with the eight children in a loop (``child_loop``): one child's tests
    in the kernel instead of eight, about half the instructions for packets of 8 on LLVM."""
    UInt32 = backend().UInt32
    lanes = dr.width(octinv)
    dec, lower, upper = ray_intervals(words, ray, hitT, active, cfg)
    hitmask = dr.zeros(UInt32, lanes)
    leafMask = dr.zeros(UInt32, lanes)
    rayBits = dr.zeros(UInt32, lanes)
    c = dr.zeros(UInt32, lanes)
    while c < WIDTH:
        hits, bits, leaf = test_child(words, planes, c, dec, ray, lower, upper, octinv, cfg, ordered)
        hitmask |= bits
        if stats:
            for j in range(len(hits)):
                rayBits |= dr.select(hits[j], UInt32(1 << j), 0)
            leafMask |= dr.select(leaf, UInt32(1) << c, 0)
        c += 1
    rays_in = dr.popcnt(rayBits) if stats else None
    return hitmask, leafMask, rays_in


def test_child(words, planes, c, dec, ray, lower, upper, octinv, cfg, ordered: bool):
    """(hits, bits, leaf): child ``c`` (a slot, or per lane) of the packet's ``planes`` tested
    against each ray (``dec``, ``lower``, ``upper``: ray_intervals), the child's group bits where
    any ray hits it, and whether it is a leaf some ray hits (for the counters)."""
    near, far = plane_floats(planes[0], c), plane_floats(planes[1], c)
    anyHit = dr.zeros(backend().Bool, dr.width(octinv))
    hits = []
    for j, r in enumerate(ray):
        hits.append(plane_box_hit(dec[j], r, near, far, lower[j], upper[j], cfg, ordered))
        anyHit |= hits[j]
    m = child_byte(words.meta, c)
    inner, bits = group_bits(m, octinv, anyHit)
    return hits, bits, anyHit & ~inner & (m != 0)


def ray_intervals(words, ray, hitT, active, cfg):
    """(dec, lower, upper) per ray: the node decoded for it, and its t interval as the box
    test compares it (float bits with int_minmax); an inactive ray's is empty (entry +max, exit
    -max), so that no child test reads its mask."""
    t = backend()
    dec = [decode_for_ray(words, r.idir, r.ood) for r in ray]
    if cfg.int_minmax:
        empty = (t.Int32(0x7FFFFFFF), t.Int32(-0x80000000))
    else:
        empty = (t.Float(dr.inf), t.Float(-dr.inf))
    lower = [dr.select(a, box_bits(r.tmin, cfg), empty[0]) for r, a in zip(ray, active)]
    upper = [dr.select(a, box_bits(h, cfg), empty[1]) for h, a in zip(hitT, active)]
    return dec, lower, upper


def plane_box_hit(d, r, near, far, lower, upper, cfg, ordered: bool):
    """Whether ray ``r`` (``d``: the node decoded for it) meets the child box of the ``near`` /
    ``far`` planes within its interval [lower, upper]; conservative for the tests on vertices
    (child_hits)."""
    slab = slab_distance(d, r, cfg)
    tnear = [slab(near[a], a) for a in range(3)]
    tfar = [slab(far[a], a) for a in range(3)]
    if not ordered:
        tnear, tfar = [vmin(x, y) for x, y in zip(tnear, tfar)], [vmax(x, y) for x, y in zip(tnear, tfar)]
    return interval_hit([box_bits(x, cfg) for x in tnear], tfar, lower, upper, cfg)


def node_hits(words, signs, ray, octinv, hitT, active, cfg, stats: bool):
    """packet_hits of a fetched node: each ray converting the plane bytes itself, or with
    ``cfg.packet_planes`` once for the packet (``signs``: packet_signs)."""
    if not cfg.packet_planes:
        return packet_hits(words, ray, octinv, hitT, active, cfg, stats)
    return packet_plane_hits(words, packet_planes(words, signs[0]), signs[1], ray, octinv, hitT, active, cfg,
                             stats)


@syntax
def packet_plane_hits(words, planes, mixed, ray, octinv, hitT, active, cfg, stats: bool):
    """shared_plane_hits in the first ray's order where every ray has its signs, else (a
    branch, taken where a SIMD group holds a packet of mixed signs) ordered per ray."""
    test = shared_plane_hits_loop if cfg.child_loop else shared_plane_hits
    if mixed:
        hitmask, leafMask, rays_in = test(words, planes, ray, octinv, hitT, active, cfg, stats, False)
    else:
        hitmask, leafMask, rays_in = test(words, planes, ray, octinv, hitT, active, cfg, stats, True)
    return hitmask, leafMask, rays_in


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
    signs = packet_signs(ray, active) if cfg.packet_planes else None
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
            hitmask, leafMask, rays_in = node_hits(words, signs, ray, octinv, hitT, active, cfg, stats)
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
