"""Woop's ray-triangle test on the three float4 rows of a bvh2 triangle record."""

from __future__ import annotations

import drjit as dr


def intersect_woop(w0, w1, w2, o, d, tmin, hitT):
    """(hit, t, u, v) of a ray against one Woop record; hit means tmin < t < hitT and
    inside. u, v are the weights of the triangle's first and second vertex."""
    Oz = w0.w - dr.fma(o.x, w0.x, dr.fma(o.y, w0.y, o.z * w0.z))
    invDz = dr.rcp(dr.fma(d.x, w0.x, dr.fma(d.y, w0.y, d.z * w0.z)))
    t = Oz * invDz
    Ox = w1.w + dr.fma(o.x, w1.x, dr.fma(o.y, w1.y, o.z * w1.z))
    Dx = dr.fma(d.x, w1.x, dr.fma(d.y, w1.y, d.z * w1.z))
    u = dr.fma(t, Dx, Ox)
    Oy = w2.w + dr.fma(o.x, w2.x, dr.fma(o.y, w2.y, o.z * w2.z))
    Dy = dr.fma(d.x, w2.x, dr.fma(d.y, w2.y, d.z * w2.z))
    v = dr.fma(t, Dy, Oy)
    hit = (t > tmin) & (t < hitT) & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0)
    return hit, t, u, v
