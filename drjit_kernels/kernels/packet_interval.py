"""Interval culling of a packet's node tests (Boulos, Wald, Shirley et al. 2006, "Geometric
and Arithmetic Culling Methods for Entire Ray Packets"; Wald, Boulos & Shirley 2007): one
slab test per child box for the whole packet, on the bounds of its rays' origins, inverse
directions and t intervals, instead of one test per ray.

Per axis the packet's active rays span origins [omin, omax] and inverse directions
[imin, imax]. Where they all go the way of the first active ray (the octant that orders
the children), the near plane P of a box is the same for all of them, and the least slab
distance over every ray the bounds allow is a corner of the interval product
``s (P - o) * s idir`` (s the axis' sign, so that ``s idir`` > 0): with x = sP - max(s o)
and y = s idir in [ylo, yhi], ``x * (ylo if x >= 0 else yhi)``; the far planes' greatest
distance likewise. An axis along which the packet's rays go both ways does not cull. The
span ``[max(near, least tmin), min(far, greatest hitT)]`` is widened by 2^-20 of its
ends (multiplied, so that infinite ends stay infinite; two roundings each, 2^-23 relative), so a child that any ray's exact slab test
hits is always kept: the packet visits a superset of its rays' nodes, and each ray still
tests each triangle against its own t interval, so hits are those of per-ray traversal.
Inverse directions are finite (ray_box.inverse_direction), so no product is NaN.
"""

from __future__ import annotations

from typing import NamedTuple

import drjit as dr

from ..backend import backend
from ..layout.cwbvh8 import WIDTH
from .node_cwbvh8 import WideWords
from .ray_box import vmax, vmin

#: relative widening of an interval span's ends (>= 2 roundings of 2^-24, with margin).
WIDEN = 2.0 ** -20


class PacketBounds(NamedTuple):
    """A packet's ray bounds, per axis in the frame where its first active ray goes
    positive (``sign`` * coordinate)."""
    sign: list       # +1.0 or -1.0 per axis (Float)
    uniform: list    # per axis: every active ray goes the first one's way (Bool)
    o_lo: list       # per axis, min over the rays of sign * o
    o_hi: list       # max of sign * o
    y_lo: list       # min of sign * idir (> 0 where uniform)
    y_hi: list
    tmin: object     # the least tmin


def packet_bounds(ray, active, octinv) -> PacketBounds:
    """The bounds of the active rays among ``ray`` (K RayStates); ``octinv``: the packet's
    (its first active ray's) ray_octant_inverse."""
    t = backend()
    Float = t.Float
    inf = float("inf")
    lanes = dr.width(octinv)
    sign, uniform, o_lo, o_hi, y_lo, y_hi = [], [], [], [], [], []
    for a in range(3):
        neg = ((7 - octinv) >> (2 - a)) & 1 == 1
        s = dr.select(neg, Float(-1.0), Float(1.0))
        same, lo, hi = t.Bool(True), dr.full(Float, inf, lanes), dr.full(Float, -inf, lanes)
        ylo, yhi = dr.full(Float, inf, lanes), dr.full(Float, -inf, lanes)
        for r, on in zip(ray, active):
            so, sy = s * r.o[a], s * r.idir[a]
            same &= ~on | ((r.idir[a] < 0.0) == neg)
            lo, hi = dr.select(on, dr.minimum(lo, so), lo), dr.select(on, dr.maximum(hi, so), hi)
            ylo, yhi = dr.select(on, dr.minimum(ylo, sy), ylo), dr.select(on, dr.maximum(yhi, sy), yhi)
        sign.append(s), uniform.append(same), o_lo.append(lo), o_hi.append(hi), y_lo.append(ylo), y_hi.append(yhi)
    tmin = dr.full(Float, inf, lanes)
    for r, on in zip(ray, active):
        tmin = dr.select(on, dr.minimum(tmin, r.tmin), tmin)
    return PacketBounds(sign, uniform, o_lo, o_hi, y_lo, y_hi, tmin)


def packet_far(hitT, active):
    """The greatest hitT of the active rays (-inf where none is left)."""
    Float = backend().Float
    far = dr.full(Float, -float("inf"), dr.width(hitT[0]))
    for h, on in zip(hitT, active):
        far = dr.select(on, dr.maximum(far, h), far)
    return far


def interval_child_hits(w: WideWords, b: PacketBounds, octinv, hitFar, stats: bool = False):
    """(hitmask, leafMask) as node_cwbvh8.child_hits gives them for one ray, for the
    packet of bounds ``b`` (see module); ``leafMask`` (with ``stats``, else None) has bit c
    set for each hit leaf child c."""
    t = backend()
    UInt32, Float = t.UInt32, t.Float
    inf = float("inf")
    neg = [b.sign[a] < 0.0 for a in range(3)]
    near = [tuple(dr.select(neg[a], w.qhi[a][h], w.qlo[a][h]) for h in range(2)) for a in range(3)]
    far = [tuple(dr.select(neg[a], w.qlo[a][h], w.qhi[a][h]) for h in range(2)) for a in range(3)]
    s_scale = [b.sign[a] * w.scale[a] for a in range(3)]
    s_p = [b.sign[a] * w.n0[a] for a in range(3)]
    width = dr.width(octinv)
    hitmask = dr.zeros(UInt32, width)
    leafMask = dr.zeros(UInt32, width) if stats else None
    for c in range(WIDTH):
        h, shift = c // 4, 8 * (c % 4)
        plane = lambda words, a: dr.fma(Float((words[a][h] >> shift) & 0xFF), s_scale[a], s_p[a])
        tnear, tfar = [], []
        for a in range(3):
            x_lo = plane(near, a) - b.o_hi[a]
            x_hi = plane(far, a) - b.o_lo[a]
            tn = x_lo * dr.select(x_lo >= 0.0, b.y_lo[a], b.y_hi[a])
            tf = x_hi * dr.select(x_hi >= 0.0, b.y_hi[a], b.y_lo[a])
            tnear.append(dr.select(b.uniform[a], tn, -inf))
            tfar.append(dr.select(b.uniform[a], tf, inf))
        entry = vmax(vmax(tnear[0], tnear[1]), vmax(tnear[2], b.tmin))
        exit_ = vmin(vmin(tfar[0], tfar[1]), vmin(tfar[2], hitFar))
        hit = entry * dr.select(entry > 0.0, 1.0 - WIDEN, 1.0 + WIDEN) <= \
            exit_ * dr.select(exit_ > 0.0, 1.0 + WIDEN, 1.0 - WIDEN)
        m = (w.meta[h] >> shift) & 0xFF
        inner = (m & 0x18) == 0x18
        bitIndex = dr.select(inner, m ^ octinv, m) & 0x1F
        hitmask |= dr.select(hit, (m >> 5) << bitIndex, 0)
        if stats:
            leafMask |= dr.select(hit & ~inner & (m != 0), 1 << c, 0)
    return hitmask, leafMask
