"""Packet traversal on the bvh2 layout (Wald, Slusallek, Benthin, Wagner 2001; Günther,
Popov, Seidel, Slusallek 2007 for the GPU form with one shared stack): a lane traces
``cfg.packet`` = K rays that are consecutive in the ray order (2D Morton order for
primary rays, the 6D-sorted order for secondary ones), with one stack, one node fetch and
one traversal decision per step.

At an inner node each of the K rays tests both child boxes against its own t interval
(its closest hit so far: a ray whose bound excludes a box does not count for it); the
packet goes into a child that any active ray hits, the nearer first as the first active
ray sees them (any-hit rays: as TraversalConfig.any_hit_order says), and pushes the other. At a leaf every record is fetched once and tested
against all K rays. Any-hit: a ray that has found its hit drops out, and the packet ends
when none is left. Per-ray hitT, hit records and (from trace.finish_hits) ids, u, v are
those of per-ray traversal; counters are the packet's, charged to each of its rays, plus
``packet_rays``: the active rays that hit each visited inner node (the packet analogue of
the paper's SIMD efficiency is packet_rays / (K * inner_nodes)).

Per-lane state is K copies of the ray and its hit, updated with selects (never a list
item rebound inside a conditional: Dr.Jit's symbolic ``if`` would apply it to every lane).
"""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from ..layout.fetch import fetch4, fetch16
from ..layout.woop import TERMINATOR_BITS
from ..precision import CONSERVATIVE_BOX_TESTS
from .inputs import kernel_inputs
from .lane_state import ENTRYPOINT_SENTINEL, RayState
from .node_bvh2 import new_stack, pop, push, visit_node
from .persistent import load_ray
from .ray_box import intersect_children
from .syntax import syntax
from .triangle import test_record

#: the counters of a packet kernel (lane_state.COUNTERS plus the rays that hit each node).
PACKET_COUNTERS = ("inner_nodes", "leaves", "triangle_tests", "iterations", "packet_rays")


def packet_rays(rays, cfg):
    """(lanes, ray, hitT, hitAddr, active): lane i holds rays i * K + j, j < K (K =
    cfg.packet), as K RayStates and their hitT, hitAddr and active masks."""
    t = backend()
    K = cfg.packet
    n = dr.width(rays[3])
    lanes = (n + K - 1) // K
    lane = dr.arange(t.UInt32, lanes)
    ray, hitT, hitAddr, active = [], [], [], []
    for j in range(K):
        index = lane * K + j
        r = RayState(**dict(zip(RayState.DRJIT_STRUCT, load_ray(rays, index, index < n, cfg.triangle_test,
                                                                  valid_from_interval=True))))
        ray.append(r)
        hitT.append(t.Float(r.tmax))
        hitAddr.append(dr.full(t.Int32, -1, lanes))
        active.append(t.Bool(r.valid))
    return lanes, ray, hitT, hitAddr, active


def any_of(masks):
    out = masks[0]
    for m in masks[1:]:
        out = out | m
    return out


def test_packet_record(cfg, r0, r1, r2, addr, ray, hitT, hitAddr, active, any_hit: bool, valid=None):
    """(hitT, hitAddr, active, found): the record fetched as ``r0, r1, r2`` (at Int32
    ``addr``) tested against each of a lane's K rays (``valid``: where it is a record at
    all); an any-hit ray that hits drops out, and ``found`` says whether any ray is left."""
    found = dr.zeros(backend().Bool, dr.width(addr))
    newT, newAddr, newActive = [], [], []
    for j in range(len(ray)):
        h, tt = test_record(cfg, r0, r1, r2, ray[j], hitT[j])
        h = h & active[j]
        if valid is not None:
            h = h & valid
        newT.append(dr.select(h, tt, hitT[j]))
        newAddr.append(dr.select(h, addr, hitAddr[j]))
        newActive.append(active[j] & ~h if any_hit else active[j])
        found = found | newActive[j]
    return newT, newAddr, newActive, found


def packet_results(hitT, hitAddr, count, n: int, stats: bool):
    """(hitT, hitAddr, counters, None) per ray from a packet loop's K outputs per lane.

    Ray i = lane * K + j takes output j of its lane: ``dr.ravel`` of the K outputs writes them
    interleaved from the trace kernel itself (one kernel; K scatters into one array would
    evaluate the loop once per scatter, and a gather kernel after the loop cost sibenik's camera
    rays 7% of their trace), each lane's counters once per ray. A partial last packet's
    outputs past ray n are cut off, after evaluation: Dr.Jit 1.5's ``dr.reshape(..., shrink=True)``
    of a ravel not yet evaluated reads memory the scatters have not written
    (tools/repro/drjit_shrink_ravel.py)."""
    t = backend()
    K = len(hitT)
    outT = dr.ravel(t.ArrayXf(*hitT))
    outAddr = dr.ravel(t.ArrayXi(*hitAddr))
    outCount = [dr.ravel(t.ArrayXu(*([c] * K))) for c in count] if stats else None
    if dr.width(outT) != n:
        dr.eval(outT, outAddr, outCount)
        cut = lambda x: dr.reshape(type(x), x, n, shrink=True)
        outT, outAddr = cut(outT), cut(outAddr)
        outCount = [cut(c) for c in outCount] if stats else None
    return outT, outAddr, dict(zip(PACKET_COUNTERS, outCount)) if stats else None, None


@syntax
def trace_packet(accel, rays, cfg, any_hit: bool, stats: bool):
    """(hitT, hitAddr, counters, None) per ray, as the per-ray kernels (see module)."""
    t = backend()
    Int32, UInt32 = t.Int32, t.UInt32
    K = cfg.packet
    nodes, buf, _, _, _ = kernel_inputs(accel, cfg, visit_node)
    lanes, ray, hitT, hitAddr, active = packet_rays(rays, cfg)
    conservative = cfg.triangle_test in CONSERVATIVE_BOX_TESTS
    anyActive = any_of(active)
    # Whether the second child goes first, from the first active ray's entry distances
    # (TraversalConfig.any_hit_order for any-hit rays).
    child1_first = {"nearest": lambda k0, k1: k1 < k0, "farthest": lambda k0, k1: k1 > k0,
                    "slot": lambda k0, k1: False}[cfg.traversal_order(any_hit)]

    stack = new_stack(cfg)
    stackPtr = dr.zeros(UInt32, lanes)
    stack[stackPtr] = dr.full(Int32, ENTRYPOINT_SENTINEL, lanes)
    nodeAddr = dr.select(anyActive, Int32(0), ENTRYPOINT_SENTINEL)
    triAddr = dr.zeros(Int32, lanes)
    inLeaf = dr.zeros(t.Bool, lanes)
    count = [dr.zeros(UInt32, lanes) for _ in PACKET_COUNTERS] if stats else None

    while nodeAddr != ENTRYPOINT_SENTINEL:
        # Inner nodes: one fetch, K box tests, one decision.
        while (nodeAddr >= 0) & (nodeAddr != ENTRYPOINT_SENTINEL):
            addr = UInt32(nodeAddr)
            n0, n1, n2, n3 = fetch16(nodes, addr)
            hit0 = dr.zeros(t.Bool, lanes)
            hit1 = dr.zeros(t.Bool, lanes)
            key0 = dr.full(t.Float, dr.inf, lanes)
            key1 = dr.full(t.Float, dr.inf, lanes)
            first = dr.zeros(t.Bool, lanes)
            rays_in = dr.zeros(UInt32, lanes)
            for j in range(K):
                c0min, c0max, c1min, c1max = intersect_children(
                    n0, n1, n2, ray[j].idir, ray[j].ood, ray[j].tmin, hitT[j], cfg.int_minmax,
                    ray[j].o if conservative else None)
                h0 = active[j] & (c0max >= c0min)
                h1 = active[j] & (c1max >= c1min)
                take = active[j] & ~first
                key0 = dr.select(take, dr.select(h0, c0min, dr.inf), key0)
                key1 = dr.select(take, dr.select(h1, c1min, dr.inf), key1)
                first = first | active[j]
                hit0 = hit0 | h0
                hit1 = hit1 | h1
                if stats:
                    rays_in = rays_in + UInt32(h0 | h1)
            child0 = dr.reinterpret_array(Int32, n3.x)
            child1 = dr.reinterpret_array(Int32, n3.y)
            both = hit0 & hit1
            swap = both & child1_first(key0, key1)
            if ~hit0 & ~hit1:
                nodeAddr, stackPtr = pop(stack, stackPtr)
            else:
                nodeAddr = dr.select(hit0 & ~swap, child0, child1)
                if both:
                    stackPtr = push(stack, stackPtr, dr.select(swap, child0, child1))
            if stats:
                count = [count[0] + 1, count[1], count[2], count[3] + 1, count[4] + rays_in]

        # Leaves: each record fetched once and tested against every active ray.
        while nodeAddr < 0:
            if ~inLeaf:
                triAddr = ~nodeAddr
                inLeaf = dr.full(t.Bool, True, lanes)
                if stats:
                    count = [count[0], count[1] + 1, count[2], count[3], count[4]]
            slot = UInt32(triAddr)
            r0 = fetch4(buf, slot)
            terminator = dr.reinterpret_array(UInt32, r0.x) == TERMINATOR_BITS
            r1 = fetch4(buf, slot + 1, ~terminator)
            r2 = fetch4(buf, slot + 2, ~terminator)
            hitT, hitAddr, active, found = test_packet_record(cfg, r0, r1, r2, triAddr, ray, hitT, hitAddr,
                                                              active, any_hit, ~terminator)
            if stats:
                count = [count[0], count[1], count[2] + dr.select(terminator, 0, 1), count[3] + 1, count[4]]
            if terminator | ~found:
                inLeaf = dr.zeros(t.Bool, lanes)
                nodeAddr, stackPtr = pop(stack, stackPtr)
                if ~found:
                    nodeAddr = Int32(ENTRYPOINT_SENTINEL)
            else:
                triAddr = triAddr + 3

    return packet_results(hitT, hitAddr, count, dr.width(rays[3]), stats)
