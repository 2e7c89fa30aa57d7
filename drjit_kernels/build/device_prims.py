"""The primitives of a device build (lbvh.py, ploc.py) on the active Dr.Jit backend: their
boxes, and their order along a 63-bit Morton curve of the box centres (21 bits per axis;
Lauterbach et al. 2009, Karras 2012), sorted by ``dr.argsort`` (a stable radix sort).

Boxes are those of build/boxes.py (the triangles' vertex ranges, then the extra boxes of
analytic primitives and instances): the same float32 values on both backends. Triangles
with a non-finite vertex, and non-finite extra boxes, are left out.
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from ..backend import concat, plain_types, upload

MORTON_BITS = 21
"""Bits per axis of the Morton codes (3 x 21 = 63 of a UInt64)."""


def inverse_extent(lo, hi):
    """1 / the largest extent of the boxes' union (1 where it is empty), an opaque scalar:
    box extents times it give areas that neither overflow nor underflow float32."""
    extent = dr.maximum(dr.maximum(dr.max(hi.x) - dr.min(lo.x), dr.max(hi.y) - dr.min(lo.y)),
                        dr.max(hi.z) - dr.min(lo.z))
    scale = dr.select(extent > 0, 1.0 / extent, 1.0)
    dr.make_opaque(scale)
    return scale


def scaled_half_area(lo, hi, scale):
    """Half surface area of valid boxes (lo <= hi) with their extents times ``scale``
    (inverse_extent: the area of any box of the scene in float32 without overflow)."""
    e = (hi - lo) * scale
    return e.x * e.y + e.z * (e.x + e.y)


def triangle_corners(vertices, faces):
    """The mesh on the device, as a function ids -> the three corners (Array3f) of those
    triangles; an id of another primitive (>= M) reads triangle 0 (the caller masks it)."""
    t = plain_types()
    m = int(np.shape(faces)[0])
    if not m:
        return lambda ids: [dr.zeros(t.Array3f, dr.width(ids)) for _ in range(3)]
    v = upload(np.asarray(vertices, np.float32), t.Float)
    f = upload(np.asarray(faces).astype(np.uint32, copy=False), t.UInt32)
    count = dr.opaque(t.UInt32, m)          # not a literal: one kernel for every scene

    def corners(ids):
        tri = dr.select(ids < count, ids, 0)
        return [dr.gather(t.Array3f, v, dr.gather(t.UInt32, f, 3 * tri + k)) for k in range(3)]
    return corners


def primitive_boxes(vertices, faces, extra_boxes=None):
    """(ids, lo, hi): the kept primitives' ids (UInt32; triangle id < M, extra box k as M + k)
    and their boxes (Array3f), on the device."""
    t = plain_types()
    m = int(np.shape(faces)[0])
    ids = t.UInt32()
    lo, hi = t.Array3f(), t.Array3f()
    if m:
        p = triangle_corners(vertices, faces)(dr.arange(t.UInt32, m))
        finite = t.Bool(True)
        for q in p:
            finite &= dr.isfinite(q.x) & dr.isfinite(q.y) & dr.isfinite(q.z)
        lo = dr.minimum(dr.minimum(p[0], p[1]), p[2])
        hi = dr.maximum(dr.maximum(p[0], p[1]), p[2])
        dr.eval(lo, hi, finite)
        keep = dr.compress(finite)
        ids = keep
        lo, hi = dr.gather(t.Array3f, lo, keep), dr.gather(t.Array3f, hi, keep)
    e = 0 if extra_boxes is None else int(np.shape(extra_boxes)[1])
    if e:
        b = np.asarray(extra_boxes, np.float32)
        keep = np.flatnonzero(np.isfinite(b).all(axis=0))
        ex_lo = t.Array3f(*[upload(b[k, keep], t.Float) for k in range(3)])
        ex_hi = t.Array3f(*[upload(b[3 + k, keep], t.Float) for k in range(3)])
        ex_ids = upload((m + keep).astype(np.uint32), t.UInt32)
        ids, lo, hi = concat([ids, ex_ids]), _concat3(t, lo, ex_lo), _concat3(t, hi, ex_hi)
    dr.eval(ids, lo, hi)
    return ids, lo, hi


def _concat3(t, a, b):
    return t.Array3f(*[concat([a[k], b[k]]) for k in range(3)])


def _spread21(x):
    """Bit i of the 21-bit ``x`` (UInt64) moved to bit 3i."""
    x &= 0x1FFFFF
    x = (x | (x << 32)) & 0x1F00000000FFFF
    x = (x | (x << 16)) & 0x1F0000FF0000FF
    x = (x | (x << 8)) & 0x100F00F00F00F00F
    x = (x | (x << 4)) & 0x10C30C30C30C30C3
    x = (x | (x << 2)) & 0x1249249249249249
    return x


def morton_codes(lo, hi):
    """63-bit Morton codes (UInt64) of the box centres, quantised over the centres' bounds."""
    t = plain_types()
    c = lo * 0.5 + hi * 0.5
    code = dr.zeros(t.UInt64, len(c.x))
    scale = float((1 << MORTON_BITS) - 1)
    for k in range(3):
        cmin, cmax = dr.min(c[k]), dr.max(c[k])
        extent = cmax - cmin
        q = dr.select(extent > 0, (c[k] - cmin) / extent, 0.0)
        code |= _spread21(t.UInt64(t.UInt32(dr.clip(q * scale, 0.0, scale)))) << k
    return code


def sorted_primitives(vertices, faces, extra_boxes=None, presplit: float = 0.0):
    """(ids, lo, hi, codes, kept) of the kept primitives in Morton order (ties in id order),
    and how many primitives were kept; with ``presplit`` > 0 the triangles are split first
    (presplit.py: up to that fraction more references, ids repeating)."""
    ids, lo, hi = primitive_boxes(vertices, faces, extra_boxes)
    kept = len(ids)
    if presplit > 0:
        from .presplit import presplit as split
        ids, lo, hi = split(vertices, faces, ids, lo, hi, presplit)
    if len(ids) == 0:
        return ids, lo, hi, plain_types().UInt64(), kept
    codes = morton_codes(lo, hi)
    dr.eval(codes)
    perm = dr.argsort(codes)
    t = plain_types()
    out = (dr.gather(t.UInt32, ids, perm), dr.gather(t.Array3f, lo, perm), dr.gather(t.Array3f, hi, perm),
           dr.gather(t.UInt64, codes, perm))
    dr.eval(*out)
    return (*out, kept)
