"""Ray intersections with the analytic leaf primitives (build/analytic.py): the ray moved
into the primitive's object space, where each is a unit shape, then solved there; t is the
same in both spaces (the map is affine).

The quadratics are solved from the ray's closest approach to the axis (cylinder) or centre
(sphere): with b the t of that point and f its position, the half chord is
sqrt((1 - |f|^2) / |d|^2) (Hearn and Baker; Haines et al., Ray Tracing Gems, ch. 7), which
avoids the cancellation of b^2 - 4ac for small or distant shapes. A hit is the nearer root
in (tmin, hitT), else the farther (a ray from inside leaves through the far side), as
Mitsuba's shapes report.
"""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from ..build.analytic import CYLINDER, DISK, SPHERE
from ..layout.fetch import fetch4


def object_ray(prims, k, o, d, active=True):
    """(o', d', kind) of the rays in primitive k's object space: o' = L^-1 (o - T)."""
    t = backend()
    r0, r1, r2, r3 = (fetch4(prims, 4 * k + j, active) for j in range(4))
    q = o - t.Array3f(r0.w, r1.w, r2.w)
    rows = [t.Array3f(r.x, r.y, r.z) for r in (r0, r1, r2)]
    oo = t.Array3f(*(dr.dot(row, q) for row in rows))
    dd = t.Array3f(*(dr.dot(row, d) for row in rows))
    return oo, dd, t.UInt32(r3.x)


def intersect_analytic(prims, k, ray, hitT, active=True):
    """(hit, t) of the rays against analytic primitive k (UInt32), tmin < t < hitT."""
    o, d, kind = object_ray(prims, k, ray.o, ray.d, active)
    tmin = ray.tmin
    sphere, disk, cylinder = kind == SPHERE, kind == DISK, kind == CYLINDER
    # sphere (all three axes) and cylinder (x, y): closest approach, half chord
    zs = dr.select(sphere, 1.0, 0.0)
    a = d.x * d.x + d.y * d.y + zs * d.z * d.z
    b = -(o.x * d.x + o.y * d.y + zs * o.z * d.z) / a
    fx, fy, fz = dr.fma(d.x, b, o.x), dr.fma(d.y, b, o.y), dr.fma(d.z, b, o.z)
    disc = 1.0 - (fx * fx + fy * fy + zs * fz * fz)
    h = dr.sqrt(dr.maximum(disc, 0.0) / a)
    t0, t1 = b - h, b + h
    ok0 = (disc >= 0.0) & (t0 > tmin) & (t0 < hitT)
    ok1 = (disc >= 0.0) & (t1 > tmin) & (t1 < hitT)
    z0, z1 = dr.fma(d.z, t0, o.z), dr.fma(d.z, t1, o.z)
    ok0 &= sphere | ((z0 >= 0.0) & (z0 <= 1.0))
    ok1 &= sphere | ((z1 >= 0.0) & (z1 <= 1.0))
    # disk: the plane z = 0
    td = -o.z / d.z
    px, py = dr.fma(d.x, td, o.x), dr.fma(d.y, td, o.y)
    okd = (px * px + py * py <= 1.0) & (td > tmin) & (td < hitT)
    hit = dr.select(disk, okd, ok0 | ok1) & (sphere | disk | cylinder)
    tt = dr.select(disk, td, dr.select(ok0, t0, t1))
    return hit, tt


def analytic_uv(prims, k, o, d, t):
    """Mitsuba's (u, v) of the hits at t on analytic primitive k: sphere (phi / 2 pi,
    theta / pi), disk (r, phi / 2 pi), cylinder (phi / 2 pi, z), in object space."""
    oo, dd, kind = object_ray(prims, k, o, d)
    p = dr.fma(dd, t, oo)
    phi = dr.atan2(p.y, p.x)
    phi = dr.select(phi < 0.0, phi + 2.0 * dr.pi, phi) * (0.5 / dr.pi)
    theta = dr.acos(dr.clip(p.z / dr.norm(p), -1.0, 1.0)) * (1.0 / dr.pi)
    r = dr.sqrt(p.x * p.x + p.y * p.y)
    u = dr.select(kind == SPHERE, phi, dr.select(kind == DISK, r, phi))
    v = dr.select(kind == SPHERE, theta, dr.select(kind == DISK, phi, p.z))
    return u, v
