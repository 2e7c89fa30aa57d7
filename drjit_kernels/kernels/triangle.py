"""One triangle slot of a leaf: the terminator check and the chosen ray-triangle test."""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from ..layout.fetch import fetch4
from .triangle_moller_trumbore import intersect_moller_trumbore
from .triangle_watertight import intersect_watertight, watertight_setup
from .triangle_woop import intersect_woop
from ..layout.woop import TERMINATOR_BITS


def ray_setup(test: str, d):
    """Per-ray constants a test precomputes once (the watertight shear), or None."""
    return watertight_setup(d) if test == "watertight" else None


def test_slot(test: str, accel_tris, accel_verts, slot, o, d, tmin, hitT, setup, active=True):
    """(terminator, hit, t) for the record at float4 ``slot`` (lanes in ``active`` fetch)."""
    UInt32 = backend().UInt32
    buf = accel_tris if test == "woop" else accel_verts
    r0 = fetch4(buf, slot, active)
    terminator = dr.reinterpret_array(UInt32, r0.x) == TERMINATOR_BITS
    hit, t = intersect_record(test, buf, slot, r0, o, d, tmin, hitT, setup, active & ~terminator)
    return terminator, hit & ~terminator, t


def intersect_record(test: str, buf, slot, r0, o, d, tmin, hitT, setup, active=True):
    """(hit, t) of the triangle record at float4 ``slot`` of ``buf`` (Woop rows for
    ``woop``, else raw vertices), whose first float4 ``r0`` is already fetched (or None)."""
    Array3f = backend().Array3f
    if r0 is None:
        r0 = fetch4(buf, slot, active)
    r1 = fetch4(buf, slot + 1, active)
    r2 = fetch4(buf, slot + 2, active)
    if test == "woop":
        hit, t, _, _ = intersect_woop(r0, r1, r2, o, d, tmin, hitT)
        return hit, t
    v0, v1, v2 = (Array3f(r.x, r.y, r.z) for r in (r0, r1, r2))
    if test == "moller_trumbore":
        return intersect_moller_trumbore(v0, v1, v2, o, d, tmin, hitT)
    return intersect_watertight(v0, v1, v2, o, setup, tmin, hitT)
