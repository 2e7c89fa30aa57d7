"""The slab test of the 2012 kernels, for the two child boxes of a bvh2 node.

Slab distances are one FMA each, ``bound * idir - ood``. The span of child c is
``[max(min(lo, hi) per axis, tmin), min(max(lo, hi) per axis, hitT)]``; it is hit when
the span is not empty.

With ``int_minmax`` the min/max run on the float bit patterns as signed integers, the
analogue of the VMIN/VMAX trick. Signed-int order equals float order except between two
negative floats; every span is finally maxed with tmin >= +0 or minned with hitT >= +0,
so a wrong negative intermediate never changes the decision. That needs tmin to be +0,
not -0.0 (INT_MIN as an int), and no -0.0 slab distances: the kernel clamps tmin to +0,
and origins and stored bounds carry no -0.0, which rules them out.

Conservative mode (the traversal of the tests on vertices, precision.CONSERVATIVE_BOX_TESTS;
Woop et al. 2013 Sec. 5 after Ize 2013): slab distances are ``(bound - o) * idir``, each
within 3 roundings of its exact
value relative to itself, and the far end of every span is widened by CONSERVATIVE
(>= 1 + 2 gamma_3, with room for CUDA's approximate reciprocal), so a box the ray only
touches, e.g. at the corner where it crosses a shared vertex, is never culled by rounding.
A slab distance of -0.0 (bound == o exactly, idir < 0) can then reach the integer min/max;
as INT_MIN it is ignored as a near end (tmin >= +0 wins) and as a far end it can only
keep a box or drop one the ray touches at t = 0, where no hit counts (t > tmin).
"""

from __future__ import annotations

import drjit as dr

from ..backend import backend

#: |d| below this is replaced by copysign(2^-80, d): a power of two, so idir stays exact.
DIR_EPSILON = 2.0 ** -80
#: far-end widening of conservative spans: 1 + 2^-20 >= 1 + 2 gamma_3 (2^-24 units) with margin.
CONSERVATIVE = 1.0 + 2.0 ** -20


def inverse_direction(d):
    t = backend()
    eps = t.Float(DIR_EPSILON)
    safe = type(d)(*(dr.select(dr.abs(c) > eps, c, dr.copysign(eps, c)) for c in d))
    return dr.rcp(safe)


def vmin(a, b):
    """min as the hardware does it (one vminps / FMNMX): a < b ? a : b.

    Neither IEEE minimum (NaN-propagating ``dr.minimum``) nor minNum (``dr.fmin``) has a
    single x86 instruction; the slab test never sees NaN (finite rays, clamped idir,
    finite boxes), so the plain compare-and-select is exact here."""
    return dr.select(a < b, a, b)


def vmax(a, b):
    return dr.select(a > b, a, b)


def _spans(lo0, hi0, lo1, hi1, tmin, hitT):
    c0min = vmax(vmax(vmin(lo0[0], hi0[0]), vmin(lo0[1], hi0[1])), vmax(vmin(lo0[2], hi0[2]), tmin))
    c0max = vmin(vmin(vmax(lo0[0], hi0[0]), vmax(lo0[1], hi0[1])), vmin(vmax(lo0[2], hi0[2]), hitT))
    c1min = vmax(vmax(vmin(lo1[0], hi1[0]), vmin(lo1[1], hi1[1])), vmax(vmin(lo1[2], hi1[2]), tmin))
    c1max = vmin(vmin(vmax(lo1[0], hi1[0]), vmax(lo1[1], hi1[1])), vmin(vmax(lo1[2], hi1[2]), hitT))
    return c0min, c0max, c1min, c1max


def _spans_int(lo0, hi0, lo1, hi1, tmin, hitT):
    Int32, Float = backend().Int32, backend().Float
    i = lambda x: dr.reinterpret_array(Int32, x)
    f = lambda x: dr.reinterpret_array(Float, x)
    a = [[i(c) for c in v] for v in (lo0, hi0, lo1, hi1)]
    lo0, hi0, lo1, hi1 = a
    tmin, hitT = i(tmin), i(hitT)
    return tuple(f(s) for s in _spans(lo0, hi0, lo1, hi1, tmin, hitT))


def intersect_children(n0, n1, n2, idir, ood, tmin, hitT, int_minmax: bool, o=None):
    """Spans (c0min, c0max, c1min, c1max) of a node's two child boxes.

    ``n0, n1, n2`` are the node's first three float4 (Array4f) in the bvh2 layout. Given
    the ray origin ``o``, the spans are conservative (see the module docstring).
    """
    if o is None:
        slab = lambda b, a: dr.fma(b, idir[a], -ood[a])
    else:
        slab = lambda b, a: (b - o[a]) * idir[a]
    lo0 = (slab(n0.x, 0), slab(n0.z, 1), slab(n2.x, 2))
    hi0 = (slab(n0.y, 0), slab(n0.w, 1), slab(n2.y, 2))
    lo1 = (slab(n1.x, 0), slab(n1.z, 1), slab(n2.z, 2))
    hi1 = (slab(n1.y, 0), slab(n1.w, 1), slab(n2.w, 2))
    spans = (_spans_int if int_minmax else _spans)(lo0, hi0, lo1, hi1, tmin, hitT)
    if o is None:
        return spans
    c0min, c0max, c1min, c1max = spans
    return c0min, c0max * CONSERVATIVE, c1min, c1max * CONSERVATIVE
