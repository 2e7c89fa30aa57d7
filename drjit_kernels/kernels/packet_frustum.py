"""Frustum culling of a packet's node tests (Reshetov, Soupikov & Hurley 2005, "Multi-level ray
tracing algorithm"; Wald et al. 2006's "SIMD ray stream tracing" form): the K rays of a coherent
packet, as camera rays are, lie in one pyramid, and a child box outside any of its four side
planes or beyond its far plane is hit by none of them. One such test of each of a cwbvh8
node's eight children replaces the K rays' own box tests; it keeps every child a ray's own
test keeps (and some that none does), which can change neither a closest nor an any hit,
since each triangle is still tested against each ray's own t interval.

The pyramid: D, the mean of the rays' unit directions, and two axes U, V across it (Frisvad's
basis; nothing needs it orthonormal); direction j projects to (u, v) = (d.U, d.V) / d.D, and
the side planes' normals bound u and v over the active rays, widened by WIDEN. Each plane sits
at the largest offset of the rays' origins along its normal (from the first active ray's
origin A), so that it holds rays whose origins differ, as Mitsuba's camera rays' do (each
starts on the near clip plane): with n.d <= 0, n.(o + t d - A) <= n.(o - A) for t >= 0. The
far plane is D at the packet's largest D.(o - A) + hitT * d.D. A box is outside a plane when
its corner nearest the inside (the n-vertex) is, with a margin of MARGIN times the size of the
terms of that sum (the node origin's distance from A and the node's extent), which covers the
rounding of the corner, of the sum and of each ray's own slab test. Packets whose directions
spread beyond the pyramid's reach (some d.D at most COSINE of |d|) take the rays' own tests.
"""

from __future__ import annotations

from typing import NamedTuple

import drjit as dr

from ..backend import backend
from ..layout.cwbvh8 import WIDTH

#: the pyramid's widening of its (u, v) bounds, relative to 1 + |bound|.
WIDEN = 2.0 ** -14
#: the margin of a box's plane test, relative to the size of its terms.
MARGIN = 2.0 ** -18
#: a packet takes the pyramid only where every direction is within acos(COSINE) of D.
COSINE = 0.1


class Frustum(NamedTuple):
    """A lane's packet pyramid: ``valid`` (it applies), reference point ``A``, four outward
    side-plane normals ``n`` and offsets ``c`` (x is outside plane k when n_k.(x - A) > c_k),
    the axis ``D`` and per ray ``cos`` = d_j.D and ``start`` = D.(o_j - A) (0 for an inactive
    ray)."""
    valid: object
    A: list
    n: list
    c: list
    D: list
    cos: list
    start: list


def packet_frustum(ray, active) -> Frustum:
    """The Frustum of each lane's K rays (``ray``, ``active``: the kernel's lists)."""
    t = backend()
    Float = t.Float
    K = len(ray)
    A = [dr.select(active[K - 1], ray[K - 1].o[a], 0.0) for a in range(3)]
    for j in range(K - 2, -1, -1):
        A = [dr.select(active[j], ray[j].o[a], A[a]) for a in range(3)]
    lanes = dr.width(A[0])
    dot = lambda x, y: dr.fma(x[0], y[0], dr.fma(x[1], y[1], x[2] * y[2]))
    D = [dr.zeros(Float, lanes) for _ in range(3)]
    for j in range(K):
        d = ray[j].d
        inv = dr.rsqrt(dot(d, d))
        D = [D[a] + dr.select(active[j], d[a] * inv, 0.0) for a in range(3)]
    D = [D[a] * dr.rsqrt(dot(D, D)) for a in range(3)]
    # Frisvad's basis around D, in Duff et al.'s branch-free form.
    sign = dr.select(D[2] >= 0.0, 1.0, -1.0)
    ia = -1.0 / (sign + D[2])
    b = D[0] * D[1] * ia
    U = [1.0 + sign * D[0] * D[0] * ia, sign * b, -sign * D[0]]
    V = [b, sign + D[1] * D[1] * ia, -D[1]]
    valid = t.Bool(True)
    umin, umax, vmin, vmax = (dr.full(Float, x, lanes) for x in (dr.inf, -dr.inf, dr.inf, -dr.inf))
    cos = []
    for j in range(K):
        d = ray[j].d
        c = dot(d, D)
        valid &= (c > COSINE * dr.sqrt(dot(d, d))) | ~active[j]
        u, v = dot(d, U) / c, dot(d, V) / c
        umin = dr.select(active[j], dr.minimum(umin, u), umin)
        umax = dr.select(active[j], dr.maximum(umax, u), umax)
        vmin = dr.select(active[j], dr.minimum(vmin, v), vmin)
        vmax = dr.select(active[j], dr.maximum(vmax, v), vmax)
        cos.append(dr.select(active[j], c, 0.0))
    valid &= dr.isfinite(umin) & dr.isfinite(umax) & dr.isfinite(vmin) & dr.isfinite(vmax)
    umin, vmin = (x - WIDEN * (1.0 + dr.abs(x)) for x in (umin, vmin))
    umax, vmax = (x + WIDEN * (1.0 + dr.abs(x)) for x in (umax, vmax))
    # Outward normals: u <= umax is (x - A).(U - umax D) <= c, and so on.
    n = [[U[a] - umax * D[a] for a in range(3)], [umin * D[a] - U[a] for a in range(3)],
         [V[a] - vmax * D[a] for a in range(3)], [vmin * D[a] - V[a] for a in range(3)]]
    c = [dr.zeros(Float, lanes) for _ in range(4)]
    start = []
    for j in range(K):
        oa = [ray[j].o[a] - A[a] for a in range(3)]
        for k in range(4):
            size = dr.fma(dr.abs(n[k][0]), dr.abs(oa[0]), dr.fma(dr.abs(n[k][1]), dr.abs(oa[1]),
                                                                  dr.abs(n[k][2]) * dr.abs(oa[2])))
            c[k] = dr.select(active[j], dr.maximum(c[k], dot(n[k], oa) + MARGIN * size), c[k])
        start.append(dr.select(active[j], dot(D, oa), 0.0))
    return Frustum(valid, A, n, c, D, cos, start)


def frustum_far(fr: Frustum, hitT, active):
    """The far plane's offset along D: the largest D.(o_j - A) + hitT_j * d_j.D of the
    packet's active rays, widened (an inactive ray's hitT may be inf and its cos 0)."""
    far = dr.zeros(backend().Float, dr.width(hitT[0]))
    for h, c, s, a in zip(hitT, fr.cos, fr.start, active):
        far = dr.maximum(far, dr.select(a, dr.fma(h, c, s), 0.0))
    return far + WIDEN * dr.abs(far)


def frustum_child_hits(words, fr: Frustum, far, octinv, stats: bool = False):
    """(hitmask, leafMask): the hitmask (as node_cwbvh8.child_hits builds it) of the children
    of the node of ``words`` that the pyramid ``fr`` does not cull, up to ``far`` along its
    axis; with ``stats``, bit c of leafMask is set for each kept leaf child c (else None)."""
    t = backend()
    UInt32, Float = t.UInt32, t.Float
    n0, scale, qlo, qhi = words.n0, words.scale, words.qlo, words.qhi
    po = [n0[a] - fr.A[a] for a in range(3)]
    planes = fr.n + [fr.D]
    neg = [[p[a] < 0.0 for a in range(3)] for p in planes]
    extent = [255.0 * scale[a] + dr.abs(po[a]) for a in range(3)]
    slack = [MARGIN * dr.fma(dr.abs(p[0]), extent[0], dr.fma(dr.abs(p[1]), extent[1], dr.abs(p[2]) * extent[2]))
             for p in planes]
    bound = [fr.c[k] + slack[k] for k in range(4)] + [far + slack[4]]
    hitmask = dr.zeros(UInt32, dr.width(octinv))
    leafMask = dr.zeros(UInt32, dr.width(octinv)) if stats else None
    for c in range(WIDTH):
        h, shift = c // 4, 8 * (c % 4)
        byte = lambda words, a: Float((words[a][h] >> shift) & 0xFF)
        lo = [dr.fma(byte(qlo, a), scale[a], po[a]) for a in range(3)]
        hi = [dr.fma(byte(qhi, a), scale[a], po[a]) for a in range(3)]
        inside = None
        for k, p in enumerate(planes):
            corner = [dr.select(neg[k][a], hi[a], lo[a]) for a in range(3)]
            s = dr.fma(p[0], corner[0], dr.fma(p[1], corner[1], p[2] * corner[2]))
            inside = (s <= bound[k]) if inside is None else inside & (s <= bound[k])
        m = (words.meta[h] >> shift) & 0xFF
        isInner = (m & 0x18) == 0x18
        bitIndex = dr.select(isInner, m ^ octinv, m) & 0x1F
        hitmask |= dr.select(inside, (m >> 5) << bitIndex, 0)
        if stats:
            leafMask |= dr.select(inside & ~isInner & (m != 0), 1 << c, 0)
    return hitmask, leafMask
