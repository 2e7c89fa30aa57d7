"""A leaf's triangle records: the terminator check and the configured ray-triangle test."""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from ..layout.fetch import fetch4
from ..layout.woop import ANALYTIC_MARK, INSTANCE, TERMINATOR_BITS
from .analytic import intersect_analytic
from .triangle_moller_trumbore import intersect_moller_trumbore
from .triangle_watertight import intersect_watertight, watertight_setup
from .triangle_woop import intersect_woop


def ray_setup(test: str, d):
    """Per-ray constants a test precomputes once (the watertight shear), or None."""
    return watertight_setup(d) if test == "watertight" else None


def record_buffer(cfg, tris, verts):
    """The triangle buffer the configured test reads: Woop rows or raw vertices."""
    return tris if cfg.triangle_test == "woop" else verts


def intersect_slot(cfg, buf, slot, ray, hitT, active=True, prims=None, instanced=False):
    """(terminator, hit, t, enter, index) for the record at float4 ``slot`` of a bvh2 leaf
    (lanes in ``active`` fetch): with ``instanced``, whether the record is an instance
    reference and which (else False, None)."""
    UInt32 = backend().UInt32
    r0 = fetch4(buf, slot, active)
    terminator = dr.reinterpret_array(UInt32, r0.x) == TERMINATOR_BITS
    hit, t = intersect_record(cfg, buf, slot, r0, ray, hitT, active & ~terminator, prims, instanced)
    enter, index = instance_reference(r0) if instanced else (False, None)
    return terminator, hit & ~terminator, t, enter, index


def instance_reference(r0):
    """(enter, index): whether the record whose first float4 is ``r0`` refers to an instance."""
    return (r0.x == ANALYTIC_MARK) & (r0.y == INSTANCE), backend().UInt32(r0.z)


def intersect_record(cfg, buf, slot, r0, ray, hitT, active=True, prims=None, instanced=False):
    """(hit, t) of the primitive record at float4 ``slot`` of ``buf`` (Woop rows for
    ``woop``, else raw vertices), whose first float4 ``r0`` is already fetched (or None).
    With ``prims`` (the scene has analytic primitives) a marker record (woop.ANALYTIC_MARK)
    is tested as its analytic primitive; without, the code is the triangle test alone. An
    instance reference (``instanced``) is no hit here: the kernel enters it."""
    if r0 is None:
        r0 = fetch4(buf, slot, active)
    hit, t = _triangle(cfg, buf, slot, r0, ray, hitT, active)
    if instanced:
        hit &= r0.x != ANALYTIC_MARK
    if prims is None:
        return hit, t
    analytic = r0.x == ANALYTIC_MARK
    if instanced:
        analytic &= r0.y != INSTANCE
    hit_a, t_a = intersect_analytic(prims, backend().UInt32(r0.z), ray, hitT, active & analytic)
    return dr.select(analytic, hit_a, hit), dr.select(analytic, t_a, t)


def _triangle(cfg, buf, slot, r0, ray, hitT, active):
    r1 = fetch4(buf, slot + 1, active)
    r2 = fetch4(buf, slot + 2, active)
    return test_record(cfg, r0, r1, r2, ray, hitT)


def test_record(cfg, r0, r1, r2, ray, hitT):
    """(hit, t) of ``ray`` against the triangle record fetched as ``r0, r1, r2`` (Woop rows
    for ``woop``, else vertices) with the configured test."""
    Array3f = backend().Array3f
    if cfg.triangle_test == "woop":
        hit, t, _, _ = intersect_woop(r0, r1, r2, ray.o, ray.d, ray.tmin, hitT)
        return hit, t
    v0, v1, v2 = (Array3f(r.x, r.y, r.z) for r in (r0, r1, r2))
    if cfg.triangle_test == "moller_trumbore":
        return intersect_moller_trumbore(v0, v1, v2, ray.o, ray.d, ray.tmin, hitT)
    return intersect_watertight(v0, v1, v2, ray.o, ray.setup, ray.tmin, hitT)
