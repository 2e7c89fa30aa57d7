"""Watertight ray-triangle test (Woop, Benthin, Wald, JCGT 2013).

The ray is sheared so it runs along +z through the origin; the triangle's 2D edge
functions U, V, W are then computed from the same vertex values by every triangle that
shares an edge, so a ray through a shared edge hits at least one of them. Edge
functions that come out exactly 0 are recomputed in double precision, as in the paper.
"""

from __future__ import annotations

import drjit as dr

from ..backend import backend


def _pick(a, k):
    return dr.select(k == 0, a.x, dr.select(k == 1, a.y, a.z))


def watertight_setup(d):
    """Per-ray shear constants (kx, ky, kz, Sx, Sy, Sz)."""
    t = backend()
    ad = dr.abs(d)
    kz = dr.select((ad.x >= ad.y) & (ad.x >= ad.z), t.UInt32(0), dr.select(ad.y >= ad.z, t.UInt32(1), t.UInt32(2)))
    kx = dr.select(kz == 2, t.UInt32(0), kz + 1)
    ky = dr.select(kx == 2, t.UInt32(0), kx + 1)
    dz = _pick(d, kz)
    flip = dz < 0.0           # keep the winding: swap kx and ky
    kx, ky = dr.select(flip, ky, kx), dr.select(flip, kx, ky)
    Sz = dr.rcp(dz)
    Sx = _pick(d, kx) * Sz
    Sy = _pick(d, ky) * Sz
    return kx, ky, kz, Sx, Sy, Sz


def _edge64(ax, ay, bx, by):
    F64 = dr.float64_array_t(type(ax))
    return type(ax)(F64(ax) * F64(by) - F64(ay) * F64(bx))


def intersect_watertight(v0, v1, v2, o, setup, tmin, hitT):
    """(hit, t) of one triangle; hit means tmin < t < hitT, inside or on an edge."""
    kx, ky, kz, Sx, Sy, Sz = setup
    A, B, C = v0 - o, v1 - o, v2 - o
    Az, Bz, Cz = _pick(A, kz), _pick(B, kz), _pick(C, kz)
    Ax, Ay = dr.fma(-Sx, Az, _pick(A, kx)), dr.fma(-Sy, Az, _pick(A, ky))
    Bx, By = dr.fma(-Sx, Bz, _pick(B, kx)), dr.fma(-Sy, Bz, _pick(B, ky))
    Cx, Cy = dr.fma(-Sx, Cz, _pick(C, kx)), dr.fma(-Sy, Cz, _pick(C, ky))
    U = Cx * By - Cy * Bx
    V = Ax * Cy - Ay * Cx
    W = Bx * Ay - By * Ax
    zero = (U == 0.0) | (V == 0.0) | (W == 0.0)
    U = dr.select(zero, _edge64(Cx, Cy, Bx, By), U)
    V = dr.select(zero, _edge64(Ax, Ay, Cx, Cy), V)
    W = dr.select(zero, _edge64(Bx, By, Ax, Ay), W)
    outside = ((U < 0.0) | (V < 0.0) | (W < 0.0)) & ((U > 0.0) | (V > 0.0) | (W > 0.0))
    det = U + V + W
    T = Sz * (U * Az + V * Bz + W * Cz)
    t = T * dr.rcp(det)
    hit = ~outside & (det != 0.0) & (t > tmin) & (t < hitT)
    return hit, t
