"""Möller–Trumbore ray-triangle test on raw vertices (v0, v1, v2)."""

from __future__ import annotations

import drjit as dr


def intersect_moller_trumbore(v0, v1, v2, o, d, tmin, hitT):
    """(hit, t): hit means tmin < t < hitT and inside (edges included)."""
    e1, e2 = v1 - v0, v2 - v0
    p = dr.cross(d, e2)
    det = dr.dot(e1, p)
    inv = dr.rcp(det)
    s = o - v0
    u = dr.dot(s, p) * inv
    q = dr.cross(s, e1)
    v = dr.dot(d, q) * inv
    t = dr.dot(e2, q) * inv
    hit = (det != 0.0) & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (t > tmin) & (t < hitT)
    return hit, t
