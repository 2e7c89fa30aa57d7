"""What a traversal lane carries, and how a persistent lane hands in a finished ray and
takes the next one (shared by the while-while and if-if kernels)."""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from .persistent import load_ray

#: bottom-of-stack marker of the 2012 kernels; never a valid node or leaf address.
ENTRYPOINT_SENTINEL = 0x76543210


def output_buffers(n: int, persistent: bool, stats: bool):
    """(outT, outAddr, outStats): where persistent lanes write finished rays (size-1
    placeholders otherwise, as Dr.Jit loop state may not be empty)."""
    t = backend()
    size = n if persistent else 1
    return (dr.zeros(t.Float, size), dr.zeros(t.Int32, size),
            tuple(dr.zeros(t.UInt32, n if persistent and stats else 1) for _ in range(4)))


def start_traversal(valid, stack, lanes: int):
    """(nodeAddr, stackPtr) of lanes starting a ray at the root: the sentinel pushed first;
    invalid rays start at the sentinel, i.e. finished."""
    t = backend()
    stackPtr = dr.zeros(t.UInt32, lanes)
    stack[stackPtr] = dr.full(t.Int32, ENTRYPOINT_SENTINEL, lanes)
    return dr.select(valid, t.Int32(0), ENTRYPOINT_SENTINEL), stackPtr


def finish_and_fetch(rays, counter, rayIdx, hitT, hitAddr, counters, outputs, stack,
                     triangle_test: str, stats: bool, start=None):
    """Write the lane's finished ray (if it had one; its counters too with ``stats``) and
    take the next from ``counter``.

    Returns (rayIdx, alive, ray constants (8), hitT, hitAddr, traversal start state,
    counters, reset to zero with ``stats``). The start state is ``start(valid, lanes)``,
    by default bvh2's (nodeAddr, stackPtr) from start_traversal."""
    t = backend()
    n, lanes = dr.width(rays[3]), dr.width(rayIdx)
    outT, outAddr, outStats = outputs
    had = rayIdx < n
    dr.scatter(outT, hitT, rayIdx, had)
    dr.scatter(outAddr, hitAddr, rayIdx, had)
    if stats:
        for buf, c in zip(outStats, counters):
            dr.scatter(buf, c, rayIdx, had)
        counters = tuple(dr.zeros(t.UInt32, lanes) for _ in counters)
    rayIdx = dr.scatter_inc(counter, dr.zeros(t.UInt32, lanes))
    alive = rayIdx < n
    ray = load_ray(rays, rayIdx, alive, triangle_test)
    begin = start(ray[4], lanes) if start else start_traversal(ray[4], stack, lanes)
    return ((rayIdx, alive) + ray + (t.Float(ray[3]), dr.full(t.Int32, -1, lanes)) + tuple(begin)
            + (counters,))


def results(persistent: bool, stats: bool, hitT, hitAddr, counters, outputs):
    """(hitT, hitAddr, counters dict or None) a kernel returns."""
    names = ("inner_nodes", "leaves", "triangle_tests", "iterations")
    if persistent:
        hitT, hitAddr, counters = outputs[0], outputs[1], outputs[2]
    return hitT, hitAddr, dict(zip(names, counters)) if stats else None
