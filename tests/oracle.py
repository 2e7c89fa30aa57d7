"""Independent oracles: brute force over all triangles in float64 (Möller–Trumbore), and
Crossings, which also says how far a float32 kernel may be off on each ray and triangle
(the hostile-input tests). Nothing here uses the kernels' code."""

from __future__ import annotations

import numpy as np

from travlab.drjit_kernels.build.analytic import DISK, SPHERE, AnalyticPrims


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


# --- hostile inputs: the README's ray rules and a float32 error model ------------------------------

EPS32 = 2.0 ** -24
ERR = 64.0       # rounding a float32 kernel may accumulate, in units of EPS32 * coordinate scale
NO_HIT = 0xFFFFFFFF


def canonical_rays64(o, d, tmin, tmax):
    """The README's rules for rays, in float64: (o, d, tmin, tmax, valid).

    tmin < 0 (and -0.0) becomes +0; a ray with a non-finite origin or direction, a zero
    direction, a NaN tmin or tmax, or tmax <= tmin is invalid (a miss)."""
    o = np.asarray(o, np.float32).astype(np.float64)
    d = np.asarray(d, np.float32).astype(np.float64)
    n = len(o)
    tmin = np.broadcast_to(np.asarray(tmin, np.float32), (n,)).astype(np.float64)
    tmax = np.broadcast_to(np.asarray(tmax, np.float32), (n,)).astype(np.float64)
    with np.errstate(invalid="ignore"):
        t0 = np.where(tmin > 0, tmin, 0.0)
        valid = (np.isfinite(o).all(1) & np.isfinite(d).all(1) & (np.abs(d).max(1, initial=0) > 0)
                 & ~np.isnan(tmin) & (tmax > t0))
    return o, d, t0, tmax, valid


def _exact_zero_area(p0, p1, p2) -> bool:
    from fractions import Fraction
    a = [Fraction(float(y)) - Fraction(float(x)) for x, y in zip(p0, p1)]
    b = [Fraction(float(y)) - Fraction(float(x)) for x, y in zip(p0, p2)]
    return a[1] * b[2] == a[2] * b[1] and a[2] * b[0] == a[0] * b[2] and a[0] * b[1] == a[1] * b[0]


def triangle_classes(vertices, faces, exact=True):
    """(hittable, excluded, degenerate) masks per triangle: excluded = a non-finite vertex (left
    out of the tree), degenerate = exactly zero area in the float32 input (never a hit), in
    rational arithmetic, or without ``exact`` a zero float64 cross product (fast)."""
    v = np.asarray(vertices, np.float32)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    excluded = ~np.isfinite(v[f]).all(axis=(1, 2))
    if exact:
        degenerate = np.array([not x and _exact_zero_area(*v[tri]) for tri, x in zip(f, excluded)], bool)
    else:
        w = v[f].astype(np.float64)
        with np.errstate(invalid="ignore"):
            degenerate = ~excluded & ~np.cross(w[:, 1] - w[:, 0], w[:, 2] - w[:, 0]).any(axis=1)
    return ~excluded & ~degenerate, excluded, degenerate.reshape(len(f))


def _point_segment(p, a, b):
    ab = b - a
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.clip(np.nan_to_num(np.sum((p - a) * ab, -1) / np.sum(ab * ab, -1)), 0, 1)
    return np.linalg.norm(p - (a + s[..., None] * ab), axis=-1)


def _segment_segment(p0, p1, q0, q1):
    """Distance between segments p0p1 and q0q1: at the interior critical point when it lies in
    [0, 1]^2, else the best of the four endpoint-to-segment distances."""
    u, v, w = p1 - p0, q1 - q0, p0 - q0
    a, b, c = np.sum(u * u, -1), np.sum(u * v, -1), np.sum(v * v, -1)
    dd, e = np.sum(u * w, -1), np.sum(v * w, -1)
    den = a * c - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (b * e - c * dd) / den
        t = (a * e - b * dd) / den
        inside = (den > 0) & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
        gap = np.linalg.norm(np.nan_to_num(w + s[..., None] * u - t[..., None] * v), axis=-1)
    ends = np.minimum(np.minimum(_point_segment(p0, q0, q1), _point_segment(p1, q0, q1)),
                      np.minimum(_point_segment(q0, p0, p1), _point_segment(q1, p0, p1)))
    return np.minimum(np.where(inside, gap, np.inf), ends)


def _point_triangle(p, v0, v1, v2):
    n = np.cross(v1 - v0, v2 - v0)
    nn = np.sum(n * n, -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        h = np.sum((p - v0) * n, -1) / nn
        q = p - h[..., None] * n
        w1 = np.sum(np.cross(v2 - v0, q - v0) * -n, -1) / nn    # weights of v1 and v2 at q
        w2 = np.sum(np.cross(v1 - v0, q - v0) * n, -1) / nn
        inside = (nn > 0) & (w1 >= 0) & (w2 >= 0) & (w1 + w2 <= 1)
    edges = np.minimum(np.minimum(_point_segment(p, v0, v1), _point_segment(p, v1, v2)),
                       _point_segment(p, v2, v0))
    return np.where(inside, np.abs(h) * np.sqrt(nn), edges)


def segment_triangle_distance(p0, p1, v0, v1, v2):
    """Distance between segment p0p1 and triangle (v0, v1, v2): 0 where the segment passes
    through it, else the least of endpoint-to-triangle and segment-to-edge distances."""
    n = np.cross(v1 - v0, v2 - v0)
    s0, s1 = np.sum((p0 - v0) * n, -1), np.sum((p1 - v0) * n, -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        x = p0 + np.nan_to_num(s0 / (s0 - s1))[..., None] * (p1 - p0)
    through = (s0 * s1 <= 0) & (s0 != s1) & (_point_triangle(x, v0, v1, v2) == 0)
    best = np.minimum(np.minimum(_point_triangle(p0, v0, v1, v2), _point_triangle(p1, v0, v1, v2)),
                      np.minimum(np.minimum(_segment_segment(p0, p1, v0, v1), _segment_segment(p0, p1, v1, v2)),
                                 _segment_segment(p0, p1, v2, v0)))
    return np.where(through, 0.0, best)


def coordinate_scale(test, O, v0, v1, v2, origin):
    """S per (ray, triangle) of drjit_kernels/precision.py's statement, computed here from its
    words: in the frame of ``origin``, for ``woop`` the largest coordinate magnitude of the ray
    origin and the triangle; for the tests on vertices the larger of the ray origin's distance
    to the first vertex and the longest edge, plus the ray origin's magnitude in the frame when
    shifting it rounded it; for ``test=None`` (no particular test) the world-space scale of all
    of them, the model used before the frame existed."""
    c = np.asarray(origin, np.float64)
    Ol = O - c
    V = np.stack([v0, v1, v2]) - c                         # (3, 1, M, 3) frame coordinates
    frame_size = np.abs(V).max(axis=(0, 3))                # (1, M)
    if test is None:
        return np.maximum(np.abs(O).max(-1), np.abs(np.stack([v0, v1, v2])).max(axis=(0, 3)))
    if test == "woop":
        return np.maximum(np.abs(Ol).max(-1), frame_size)
    edges = np.stack([v1 - v0, v2 - v1, v0 - v2])
    longest = np.abs(edges).max(axis=(0, 3))
    rounded = (O.astype(np.float32) - np.asarray(origin, np.float32)).astype(np.float64) != Ol
    return (np.maximum(np.abs(O - v0).max(-1), longest)
            + np.where(rounded.any(-1), np.abs(Ol).max(-1), 0.0))


class Crossings:
    """Every ray against every triangle in float64, with the uncertainty a float32 kernel has
    on each pair.

    For ray r and triangle j: ``t``, barycentrics ``b1, b2`` (Mitsuba's u, v) and ``margin``
    (the smallest barycentric, < 0 outside) of the ray's crossing with the triangle's plane.
    Error model: a float32 kernel sees positions ERR * EPS32 * S off (``pos``), S the coordinate
    scale of the triangle ``test`` in the frame of ``origin`` (coordinate_scale; the stated
    bounds of drjit_kernels/precision.py); the triangle's normal then tilts by pos / h
    (h: its smallest altitude; ``pos_factor`` scales pos, e.g. by the condition number of the
    map that brought the ray into an instance's space), so the cosine between ray and normal is known only down to
    cos_lo = cos - pos / h. A pair with cos_lo <= 0 is GRAZING (the ray runs nearly in the
    plane, or the triangle is a sliver); otherwise t is known to ``dt = pos / (|d| cos_lo)``
    and the barycentrics to ``db = pos / (h cos_lo)``.

    robust[r, j]  valid ray, hittable triangle (finite vertices, nonzero area), not grazing,
                  margin > db and tmin + dt < t < tmax - dt: a correct kernel must find it.
    near[r, j]    valid ray, hittable triangle and either not grazing with margin >= -db, or
                  grazing with the ray's line within 4 pos of the triangle. A kernel may report
                  (j, t_kernel) when near and, unless grazing, |t_kernel - t| <= dt.
    """

    def __init__(self, o, d, tmin, tmax, vertices, faces, exact=True, near=True, test=None,
                 origin=(0.0, 0.0, 0.0), pos_factor=1.0):
        self.o, self.d, self.tmin, self.tmax, self.valid = canonical_rays64(o, d, tmin, tmax)
        self.f = np.asarray(faces, np.int64).reshape(-1, 3)
        self.hittable, self.excluded, self.degenerate = triangle_classes(vertices, faces, exact)
        w = np.nan_to_num(np.asarray(vertices, np.float32)[self.f].astype(np.float64), nan=0, posinf=0, neginf=0)
        self.v0, self.v1, self.v2 = w[:, 0], w[:, 1], w[:, 2]
        O, D = np.nan_to_num(self.o, posinf=0, neginf=0)[:, None], np.nan_to_num(self.d, posinf=0, neginf=0)[:, None]
        v0, v1, v2 = self.v0[None], self.v1[None], self.v2[None]
        e1, e2 = v1 - v0, v2 - v0
        edge = lambda a, b: np.linalg.norm(a - b, axis=-1)
        with np.errstate(all="ignore"):
            nrm = np.cross(self.v1 - self.v0, self.v2 - self.v0)
            area2 = np.linalg.norm(nrm, axis=-1)
            longest = np.maximum(np.maximum(edge(self.v1, self.v0), edge(self.v2, self.v1)), edge(self.v0, self.v2))
            p = np.cross(D, e2)
            det = np.sum(e1 * p, -1)
            s = O - v0
            self.b1 = np.sum(s * p, -1) / det
            q = np.cross(s, e1)
            self.b2 = np.sum(D * q, -1) / det
            self.t = np.sum(e2 * q, -1) / det
            self.margin = np.minimum(np.minimum(self.b1, self.b2), 1 - self.b1 - self.b2)
            h = area2 / longest
            dn = np.linalg.norm(D, axis=-1)
            cos = np.abs(np.sum(D * nrm[None], -1)) / (dn * area2[None])
            size = np.abs(np.stack([self.v0, self.v1, self.v2])).max(axis=(0, 2), initial=0)
            self.pos = ERR * EPS32 * pos_factor * coordinate_scale(test, O, v0, v1, v2, origin)
            cos_lo = cos - self.pos / h[None]
            self.grazing = ~(cos_lo > 0) | ~np.isfinite(self.t)
            self.dt = np.where(self.grazing, np.inf, self.pos / (dn * cos_lo))
            self.db = np.where(self.grazing, np.inf, self.pos / (h[None] * cos_lo))
            self.sin = area2 / (edge(self.v1, self.v0) * edge(self.v2, self.v0))
            ok = self.valid[:, None] & self.hittable[None]
            self.robust = (ok & ~self.grazing & (self.margin > self.db)
                           & (self.t > self.tmin[:, None] + self.dt) & (self.t < self.tmax[:, None] - self.dt))
            #: per ray: the farthest a correct closest hit may lie (inf: no robust crossing)
            self.closest_bound = np.where(self.robust, self.t + self.dt, np.inf).min(axis=1, initial=np.inf)
            if not near:     # the robust bound alone (large meshes, chunk by chunk)
                return
            self.near = ok & ~self.grazing & (self.margin >= -self.db)
            r, j = np.nonzero(ok & self.grazing)
            far = 8.0 * (np.abs(O[r, 0]).max(-1) + size[j]) / dn[r, 0]
            a, b = O[r, 0] - far[:, None] * D[r, 0], O[r, 0] + far[:, None] * D[r, 0]
            self.near[r, j] = segment_triangle_distance(a, b, self.v0[j], self.v1[j], self.v2[j]) <= 4 * self.pos[r, j]
            #: per ray: whether some triangle may be hit at some t in (tmin, tmax)
            self.any_near = (self.near & (self.grazing | ((self.t > self.tmin[:, None] - self.dt)
                                                          & (self.t < self.tmax[:, None] + self.dt)))).any(axis=1)

    def possible(self, r, j, t_kernel):
        """Whether a kernel may report triangle j for ray r at t_kernel (arrays or scalars)."""
        r, j, t_kernel = np.asarray(r), np.asarray(j), np.asarray(t_kernel, np.float64)
        inside = (j >= 0) & (j < len(self.f))
        jj = np.where(inside, j, 0)
        if len(self.f) == 0:
            return np.zeros(r.shape, bool)
        with np.errstate(invalid="ignore"):
            close = self.grazing[r, jj] | (np.abs(t_kernel - self.t[r, jj]) <= self.dt[r, jj])
        return inside & self.near[r, jj] & close


def closest_hit_failures(x: Crossings, hit, tri, t, u=None, v=None):
    """{reason: ray indices} where a closest-hit answer breaks the rules; {} is agreement.

    invalid_hit   an invalid ray did not get a clean miss (hit False, t inf, tri NO_HIT)
    missed        no hit, but a robust crossing exists
    not_a_hit     the reported (triangle, t) is not a possible crossing
    out_of_range  the reported t is not strictly inside (max(tmin, 0), tmax) in float32
    not_closest   a robust crossing lies nearer than the reported t, beyond its uncertainty
    barycentrics  u, v differ from float64's at the reported t by more than their uncertainty
                  (ERR * EPS32 / sin^2 for the Gram solve, plus 4 db; not checked when grazing)
    """
    hit, tri, t = np.asarray(hit, bool), np.asarray(tri, np.int64), np.asarray(t, np.float64)
    out = {}
    out["invalid_hit"] = np.flatnonzero(~x.valid & (hit | (tri != NO_HIT) | ~(t == np.inf)))
    out["missed"] = np.flatnonzero(x.valid & ~hit & np.isfinite(x.closest_bound))
    r = np.flatnonzero(x.valid & hit)
    j, tk = tri[r], t[r]
    ok = x.possible(r, j, tk)
    out["not_a_hit"] = r[~ok]
    r, j, tk = r[ok], j[ok], tk[ok]
    t32 = tk.astype(np.float32)
    out["out_of_range"] = r[~((t32 > x.tmin[r].astype(np.float32)) & (t32 < x.tmax[r].astype(np.float32)))]
    out["not_closest"] = r[tk > x.closest_bound[r]]
    if u is not None:
        keep = ~x.grazing[r, j]
        r, j, tk = r[keep], j[keep], tk[keep]
        e1, e2 = x.v1[j] - x.v0[j], x.v2[j] - x.v0[j]
        ep = x.o[r] + tk[:, None] * x.d[r] - x.v0[j]
        g11, g12, g22 = (np.sum(a * b, -1) for a, b in ((e1, e1), (e1, e2), (e2, e2)))
        p1, p2 = np.sum(ep * e1, -1), np.sum(ep * e2, -1)
        den = g11 * g22 - g12 * g12
        bu, bv = (g22 * p1 - g12 * p2) / den, (g11 * p2 - g12 * p1) / den
        tol = ERR * EPS32 / x.sin[j] ** 2 + 4 * x.db[r, j]
        uu, vv = np.asarray(u, np.float64)[r], np.asarray(v, np.float64)[r]
        out["barycentrics"] = r[~((np.abs(uu - bu) <= tol) & (np.abs(vv - bv) <= tol))]
    return {k: a.tolist() for k, a in out.items() if len(a)}


def any_hit_failures(x: Crossings, hit):
    """{reason: ray indices} where an any-hit answer breaks the rules: ``invalid_hit`` (an
    invalid ray hit), ``missed`` (no hit, but a robust crossing exists), ``no_crossing`` (a
    hit, but no triangle is near the ray within (tmin, tmax))."""
    hit = np.asarray(hit, bool)
    out = {"invalid_hit": np.flatnonzero(~x.valid & hit),
           "missed": np.flatnonzero(x.valid & ~hit & np.isfinite(x.closest_bound)),
           "no_crossing": np.flatnonzero(x.valid & hit & ~x.any_near)}
    return {k: a.tolist() for k, a in out.items() if len(a)}


class AnalyticOracle:
    """Every ray against every primitive in float64, with the uncertainty of a float32 kernel.

    In object space (where each shape is a unit one) a float32 kernel knows the ray to
    ``pos = ERR * EPS32 * (|o'| + 1) * cond(L)`` (the map into object space, cond its
    condition number). A crossing is ``robust`` when it is clear of tangency (1 - |f|^2 >
    4 pos, f the closest approach), of rims (disk radius, cylinder ends) and of tmin / tmax
    by more than that, so a correct kernel must find it; a kernel may report a primitive
    only where the ray comes within that uncertainty of it (``near``)."""

    def __init__(self, prims: AnalyticPrims, o, d, tmin, tmax):
        o = np.asarray(o, np.float32).astype(np.float64)
        d = np.asarray(d, np.float32).astype(np.float64)
        inv = prims.inverse_linear()
        T = prims.translation
        oo = np.einsum("kij,rkj->rki", inv, o[:, None, :] - T[None])          # (R, K, 3)
        dd = np.einsum("kij,rj->rki", inv, d)
        with np.errstate(all="ignore"):
            cond = np.linalg.cond(prims.linear)
            pos = ERR * EPS32 * (np.abs(oo).max(-1) + 1.0) * cond[None]
            kind = prims.kind[None]
            zs = (kind == SPHERE).astype(np.float64)
            a = dd[..., 0] ** 2 + dd[..., 1] ** 2 + zs * dd[..., 2] ** 2
            b = -(oo[..., 0] * dd[..., 0] + oo[..., 1] * dd[..., 1] + zs * oo[..., 2] * dd[..., 2]) / a
            f = oo + b[..., None] * dd
            disc = 1.0 - (f[..., 0] ** 2 + f[..., 1] ** 2 + zs * f[..., 2] ** 2)
            h = np.sqrt(np.maximum(disc, 0.0) / a)
            roots = np.stack([b - h, b + h], -1)
            z = oo[..., 2:3] + roots * dd[..., 2:3]
            dn = np.sqrt(a)[..., None]
            dt = pos[..., None] / (dn * np.sqrt(np.maximum(disc, 1e-300))[..., None])  # root sensitivity
            zpos = pos[..., None] + np.abs(dd[..., 2:3]) * dt
            in_z = (kind[..., None] == SPHERE) | ((z >= 0) & (z <= 1))
            rim = np.where(kind[..., None] == SPHERE, np.inf, np.minimum(z, 1 - z))
            robust_root = (disc[..., None] > 4 * pos[..., None]) & (rim > zpos)
            near_root = (disc[..., None] > -4 * pos[..., None]) & (rim > -zpos)
            # disk: the plane z = 0
            td = -oo[..., 2] / dd[..., 2]
            px = oo[..., 0] + td * dd[..., 0]
            py = oo[..., 1] + td * dd[..., 1]
            r2 = px ** 2 + py ** 2
            cosd = np.abs(dd[..., 2]) / np.linalg.norm(dd, axis=-1)
            dtd = pos / (np.linalg.norm(dd, axis=-1) * cosd)
            rpos = pos / cosd
            disk = kind[..., None] == DISK
            roots = np.where(disk, td[..., None], roots)
            dt = np.broadcast_to(np.where(disk, dtd[..., None], dt), roots.shape).copy()
            in_z = np.where(disk, r2[..., None] <= 1, in_z & (disc[..., None] >= 0))
            robust_root = np.where(disk, ((1 - np.sqrt(r2)) > 2 * rpos)[..., None] & (cosd > 1e-3)[..., None],
                                   robust_root)
            near_root = np.where(disk, ((1 - np.sqrt(r2)) > -2 * rpos)[..., None], near_root)
            if_disk_one = disk & (np.arange(2) == 1)                     # a disk has one root
            in_z &= ~if_disk_one
            robust_root &= ~if_disk_one
            near_root &= ~if_disk_one
            tmin, tmax = (np.broadcast_to(np.asarray(x, np.float64), (len(o),))[:, None, None] for x in (tmin, tmax))
            ok = np.isfinite(prims.inverse_linear()).all(axis=(1, 2))[None, :, None]
            in_range = (roots > tmin) & (roots < tmax)
            self.roots, self.dt = roots, dt
            self.valid = in_z & in_range & ok                              # float64 crossings
            clear = (roots > tmin + dt) & (roots < tmax - dt)
            self.robust = self.valid & robust_root & clear & ok
            self.near = near_root & (roots > tmin - dt) & (roots < tmax + dt) & ok
            # the first float64 crossing of each (ray, prim), and whether it is robust and
            # clear of the second (a ray near tmin may take either root)
            first = np.where(self.valid[..., 0], 0, 1)
            self.t = np.where(self.valid.any(-1), np.take_along_axis(roots, first[..., None], -1)[..., 0], np.inf)
            firm = np.take_along_axis(self.robust, first[..., None], -1)[..., 0]
            ambiguous = (np.abs(roots[..., 0] - tmin[..., 0]) <= dt[..., 0]) & ~disk[..., 0]
            self.firm = firm & ~ambiguous
            tdt = np.take_along_axis(dt, first[..., None], -1)[..., 0]
            self.closest_bound = np.where(self.firm, self.t + tdt, np.inf).min(axis=1)

    def failures(self, hit, prim, t, n_triangles=0):
        hit = np.asarray(hit, bool)
        k = np.asarray(prim, np.int64) - n_triangles
        out = {"missed": np.flatnonzero(~hit & np.isfinite(self.closest_bound))}
        r = np.flatnonzero(hit)
        kk, tk = k[r], np.asarray(t, np.float64)[r]
        inside = (kk >= 0) & (kk < self.roots.shape[1])
        kk = np.where(inside, kk, 0)
        close = (np.abs(self.roots[r, kk] - tk[:, None]) <= self.dt[r, kk] + 1e-6 * np.abs(tk[:, None])) \
            & self.near[r, kk]
        out["not_a_hit"] = r[~(inside & close.any(-1))]
        out["not_closest"] = r[tk > self.closest_bound[r]]
        return {key: v.tolist() for key, v in out.items() if len(v)}
