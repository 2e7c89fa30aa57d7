"""Independent oracles: brute force over all triangles in float64 (Möller–Trumbore)."""

from __future__ import annotations

import numpy as np


def brute_force(o, d, tmin, tmax, vertices, faces, chunk=256):
    """Per ray: (t, triangle id or -1, edge margin of that hit). Closest hit over ALL
    triangles with tmin < t < tmax, in float64. margin = min barycentric of the hit
    (small: the ray passes near an edge, where float32 kernels may legitimately differ)."""
    o = np.asarray(o, np.float64); d = np.asarray(d, np.float64)
    n = len(o)
    tmin = np.broadcast_to(np.asarray(tmin, np.float64), (n,))
    tmax = np.broadcast_to(np.asarray(tmax, np.float64), (n,))
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    best_t = np.full(n, np.inf); best_i = np.full(n, -1); best_m = np.zeros(n)
    if len(f) == 0:
        return best_t, best_i, best_m
    v0, v1, v2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e1, e2 = v1 - v0, v2 - v0
    for s in range(0, n, chunk):
        O, D = o[s:s + chunk, None, :], d[s:s + chunk, None, :]
        with np.errstate(all="ignore"):
            p = np.cross(D, e2[None])
            det = np.sum(e1[None] * p, -1)
            inv = 1.0 / det
            sv = O - v0[None]
            u = np.sum(sv * p, -1) * inv
            q = np.cross(sv, e1[None])
            w = np.sum(D * q, -1) * inv
            t = np.sum(e2[None] * q, -1) * inv
            ok = (det != 0) & (u >= 0) & (w >= 0) & (u + w <= 1) & \
                 (t > tmin[s:s + chunk, None]) & (t < tmax[s:s + chunk, None])
            t = np.where(ok, t, np.inf)
        i = np.argmin(t, axis=1)
        r = np.arange(len(i))
        tt = t[r, i]
        hit = np.isfinite(tt)
        best_t[s:s + chunk] = tt
        best_i[s:s + chunk] = np.where(hit, i, -1)
        best_m[s:s + chunk] = np.where(hit, np.minimum(np.minimum(u[r, i], w[r, i]),
                                                        1 - u[r, i] - w[r, i]), 0.0)
    return best_t, best_i, best_m


def hit_margin(o, d, tri, vertices, faces):
    """(t, margin) of each ray against one given triangle each, in float64 (margin < 0:
    outside by that much in barycentric units)."""
    o = np.asarray(o, np.float64); d = np.asarray(d, np.float64)
    v = np.asarray(vertices, np.float64); f = np.asarray(faces, np.int64)[tri]
    v0, v1, v2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e1, e2 = v1 - v0, v2 - v0
    with np.errstate(all="ignore"):
        p = np.cross(d, e2); det = np.sum(e1 * p, -1); inv = 1.0 / det
        sv = o - v0; u = np.sum(sv * p, -1) * inv
        q = np.cross(sv, e1); w = np.sum(d * q, -1) * inv; t = np.sum(e2 * q, -1) * inv
    return t, np.minimum(np.minimum(u, w), 1 - u - w)


EDGE = 1e-5      # barycentric margin within which float32 and float64 may disagree
T_REL = 2e-5     # relative t error allowed for the same triangle / counted as a tie


def unexplained_mismatches(o, d, tmin, tmax, vertices, faces, hit, tri, t):
    """Indices of rays where the kernel's closest hit differs from brute force in a way
    that neither a tie in t nor a near-edge crossing explains."""
    bt, bi, bm = brute_force(o, d, tmin, tmax, vertices, faces)
    ours = np.where(hit, np.asarray(tri, np.int64), -1)
    # float32 positions carry an absolute error of a few ulps of the scene's extent
    scale = float(np.max(np.abs(vertices))) if len(vertices) else 1.0
    t_abs = 1e-6 * (scale + np.max(np.abs(o), axis=1)) / np.maximum(np.linalg.norm(d, axis=1), 1e-30)
    tol = lambda k, ref: T_REL * abs(ref) + t_abs[k]
    with np.errstate(invalid="ignore"):
        t_off = (ours >= 0) & ~(np.abs(t - bt) <= T_REL * np.abs(bt) + t_abs)
    bad = []
    for k in np.flatnonzero((ours != bi) | t_off):
        if ours[k] >= 0:
            ot, om = hit_margin(o[k:k + 1], d[k:k + 1], ours[k:k + 1], vertices, faces)
            real = om[0] > -EDGE and abs(ot[0] - t[k]) <= tol(k, ot[0])
            if bi[k] < 0:
                ok = real and om[0] < EDGE
            else:
                tie = abs(t[k] - bt[k]) <= tol(k, bt[k])
                ok = real and (tie or bm[k] < EDGE or om[0] < EDGE)
        else:
            ok = bm[k] < EDGE
        if not ok:
            bad.append(k)
    return np.array(bad, np.int64)
