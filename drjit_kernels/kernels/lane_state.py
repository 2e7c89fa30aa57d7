"""What a traversal lane carries across iterations besides the layout's traversal
variables, as named Dr.Jit structures, and how a kernel starts its lanes (``begin``) and a
persistent lane hands in a finished ray and takes the next (``refill``).

    work    Work: the ray a lane holds, the global ray counter, where finished rays go
    ray     RayState: the ray and what the kernel precomputes for it once
    count   Counters: per-ray work counters (compiled in with ``stats`` only)

The loops replace a structure as a whole (``ray = ...``, ``count = count.add(...)``) and
never assign one of its fields: Dr.Jit's symbolic ``if`` tracks variables by name and
undoes in-place changes to arrays, but not a field rebound to another array, so such an
assignment inside a conditional would take effect on every lane.
"""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from .persistent import load_ray, persistent_lanes, ray_constants

#: bottom-of-stack marker of the 2012 kernels; never a valid node or leaf address.
ENTRYPOINT_SENTINEL = 0x76543210

COUNTERS = ("inner_nodes", "leaves", "triangle_tests", "iterations")


class Struct:
    """A Dr.Jit structure (DRJIT_STRUCT) whose fields are given by keyword; Dr.Jit
    rebuilds it without arguments when it passes through a loop or conditional."""
    DRJIT_STRUCT: dict = {}

    def __init__(self, **values):
        for name in self.DRJIT_STRUCT:
            setattr(self, name, values.get(name))

    def replace(self, **changes):
        return type(self)(**{**{k: getattr(self, k) for k in self.DRJIT_STRUCT}, **changes})


class RayState(Struct):
    """A lane's ray: origin, direction, t interval, validity, inverse direction, origin
    times inverse direction (the slab test's ``ood``) and the triangle test's setup."""
    DRJIT_STRUCT = {"o": object, "d": object, "tmin": object, "tmax": object, "valid": object,
                    "idir": object, "ood": object, "setup": object}


class Counters(Struct):
    """Work counters per ray: inner nodes visited, leaves entered, triangles tested, loop
    iterations."""
    DRJIT_STRUCT = {name: object for name in COUNTERS}

    @classmethod
    def zeros(cls, lanes: int) -> "Counters":
        return cls(**{name: dr.zeros(backend().UInt32, lanes) for name in COUNTERS})

    def add(self, **amounts) -> "Counters":
        """The counters with ``amounts`` added (a new structure)."""
        return self.replace(**{k: getattr(self, k) + v for k, v in amounts.items()})

    def values(self) -> tuple:
        return tuple(getattr(self, name) for name in COUNTERS)


class Work(Struct):
    """The ray a lane holds (``rayIdx``), the global ray counter persistent lanes draw
    from, and the buffers they write finished rays to (size-1 placeholders otherwise:
    loop state may not be empty)."""
    DRJIT_STRUCT = {"rayIdx": object, "counter": object, "outT": object, "outAddr": object,
                    "outStats": object, "outInst": object}


class LevelState(Struct):
    """A lane's level in a two-level scene: the world (top-level frame) ray, the instance it
    is in (-1: the top level), and the instance of its closest hit so far."""
    DRJIT_STRUCT = {"world": object, "inst": object, "hitInst": object}

    @classmethod
    def top(cls, ray) -> "LevelState":
        lanes = dr.width(ray.valid)
        return cls(world=ray, inst=dr.full(backend().Int32, -1, lanes),
                   hitInst=dr.full(backend().Int32, -1, lanes))


def begin(rays, cfg, stats: bool, instanced: bool = False):
    """(work, alive, ray, hitT, hitAddr, count) of a kernel's lanes before its loop.

    Without persistent lanes, lane i holds ray i. With them, as many lanes as the device
    keeps resident start with no ray (index n, an invalid ray), so that their first fetch
    happens inside the loop like every later one (``refill``)."""
    t = backend()
    n = dr.width(rays[3])
    lanes = persistent_lanes(n) if cfg.persistent else 0
    size = n if lanes else 1
    work = Work(counter=dr.zeros(t.UInt32, 1), outT=dr.zeros(t.Float, size),
                outAddr=dr.zeros(t.Int32, size), outInst=dr.zeros(t.Int32, size) if instanced else None,
                outStats=tuple(dr.zeros(t.UInt32, n if lanes and stats else 1) for _ in COUNTERS))
    if lanes:
        work.rayIdx = dr.full(t.UInt32, n, lanes)
        ray = load_ray(rays, work.rayIdx, work.rayIdx < n, cfg.triangle_test)
    else:
        work.rayIdx = dr.zeros(t.UInt32, n)
        ray = ray_constants(*rays, cfg.triangle_test)
    L = lanes if lanes else n
    ray = RayState(**dict(zip(RayState.DRJIT_STRUCT, ray)))
    return (work, dr.full(t.Bool, True, L), ray, t.Float(ray.tmax), dr.full(t.Int32, -1, L),
            Counters.zeros(L))


def refill(rays, work, hitT, hitAddr, count, cfg, stats: bool, hitInst=None):
    """Persistent lanes: write the lane's finished ray (if it had one; its counters too
    with ``stats``, its hit's instance with ``hitInst``) and take the next ray from the global
    counter.

    Returns (work, alive, ray, hitT, hitAddr, count) as ``begin``: the new ray, its hit
    state reset, counters reset with ``stats``. The caller restarts its traversal state."""
    t = backend()
    n, lanes = dr.width(rays[3]), dr.width(work.rayIdx)
    had = work.rayIdx < n
    dr.scatter(work.outT, hitT, work.rayIdx, had)
    dr.scatter(work.outAddr, hitAddr, work.rayIdx, had)
    if hitInst is not None:
        dr.scatter(work.outInst, hitInst, work.rayIdx, had)
    if stats:
        for buf, c in zip(work.outStats, count.values()):
            dr.scatter(buf, c, work.rayIdx, had)
        count = Counters.zeros(lanes)
    rayIdx = dr.scatter_inc(work.counter, dr.zeros(t.UInt32, lanes))
    alive = rayIdx < n
    ray = RayState(**dict(zip(RayState.DRJIT_STRUCT, load_ray(rays, rayIdx, alive,
                                                              cfg.triangle_test))))
    return (work.replace(rayIdx=rayIdx), alive, ray, t.Float(ray.tmax),
            dr.full(t.Int32, -1, lanes), count)


def results(cfg, stats: bool, work, hitT, hitAddr, count, hitInst=None):
    """(hitT, hitAddr, counters dict or None, hitInst or None) a kernel returns: hitInst the
    instance of each hit (-1: the top level) where the scene has instances."""
    if cfg.persistent:
        hitT, hitAddr, counters = work.outT, work.outAddr, work.outStats
        hitInst = work.outInst if hitInst is not None else None
    else:
        counters = count.values()
    return hitT, hitAddr, dict(zip(COUNTERS, counters)) if stats else None, hitInst
