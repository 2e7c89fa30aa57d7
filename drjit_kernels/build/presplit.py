"""Triangle splitting before a device build (Karras & Aila 2013, "Fast Parallel Construction
of High-Quality Bounding Volume Hierarchies", Sec. 5), as Dr.Jit kernels.

Large triangles that cross an important plane of the scene's power-of-two grid get more
references, each bounding a piece of the triangle, so that an object-partition builder
(LBVH, PLOC) can separate what the SAH would rather keep apart; SBVH's spatial splits do
the same during a top-down build.

Each triangle's priority is ``(w * (A_box - A_ideal)) ** (1/3)``, the paper's with X^i as
``w``: the cell size of the coarsest grid plane crossing its box (relative to the scene's
extent), A_box the box's surface area and A_ideal = twice the triangle's area (what its
pieces' boxes would approach when split ever finer). The budget ``fraction * M`` extra
references is shared out in proportion to priority (rounding down). Then, level by level
over all pieces at once, a piece with more than one reference to go is cut at the coarsest
grid plane crossing its box along its longest axis (its midpoint where rounding leaves no
grid plane inside); each side gets the box of the triangle's part on it (the vertices on
that side and the edges' crossing points, widened by a few float32 steps, clipped to the
piece's box) and a share of the references in proportion to the sides' longest extents.
Every piece's box holds its part of the triangle, so the union of a triangle's boxes holds
it whole: a ray that hits the triangle enters one of them.
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from ..backend import concat as cat, plain_types
from .device_prims import MORTON_BITS, inverse_extent, triangle_corners

KARRAS_AILA_FRACTION = 0.3
"""The paper's budget: at most 30% more references than triangles."""

MAX_LEVELS = 64
"""Levels of cutting at most; a piece still holding references after it stays whole."""

#: relative widening of a crossing point's coordinates (a few float32 steps).
WIDEN = 8.0 * 2.0 ** -24


def _box_union(lo_a, hi_a, lo_b, hi_b, use_b):
    return (dr.select(use_b, dr.minimum(lo_a, lo_b), lo_a), dr.select(use_b, dr.maximum(hi_a, hi_b), hi_a))


def _largest_axis(e):
    return dr.select((e.x >= e.y) & (e.x >= e.z), 0, dr.select(e.y >= e.z, 1, 2))


def component(v, axis):
    """The ``axis`` coordinate (UInt32 0, 1, 2 per lane) of Array3f ``v``."""
    return dr.select(axis == 0, v.x, dr.select(axis == 1, v.y, v.z))


def _grid_cut(t, lo, hi, axis, g_lo, g_ext):
    """(position, cell): the coarsest plane of the scene's 2^MORTON_BITS grid strictly inside
    [lo, hi] along ``axis``, and the size of the grid cell whose boundary it is (relative to
    the scene's largest extent); the midpoint and cell 0 where there is none."""
    a_lo, a_hi = component(lo, axis), component(hi, axis)
    o, ext = component(g_lo, axis), component(g_ext, axis)
    cells = float(1 << MORTON_BITS)
    step = dr.select(ext > 0, ext / cells, 1.0)
    q_lo = t.UInt32(dr.clip(dr.floor((a_lo - o) / step), 0.0, cells - 1))
    q_hi = t.UInt32(dr.clip(dr.floor((a_hi - o) / step), 0.0, cells - 1))
    diff = q_lo ^ q_hi
    bit = 31 - dr.lzcnt(diff)
    q = (q_hi >> t.UInt32(bit)) << t.UInt32(bit)
    pos = o + t.Float(q) * step
    inside = (diff != 0) & (pos > a_lo) & (pos < a_hi)
    mid = a_lo * 0.5 + a_hi * 0.5
    cell = dr.select(inside, dr.power(2.0, t.Float(bit) - MORTON_BITS) * ext, 0.0)
    return dr.select(inside, pos, mid), cell


def _priority(t, p0, p1, p2, lo, hi, g_lo, g_ext, scale):
    """Karras & Aila's splitting priority (see module), in units of the scene's extent."""
    e = (hi - lo) * scale
    box_area = 2.0 * (e.x * e.y + e.z * (e.x + e.y))
    n = dr.cross((p1 - p0) * scale, (p2 - p0) * scale)
    ideal = dr.norm(n)                                  # twice the triangle's area
    weight = t.Float(0.0)
    for axis in range(3):
        _, cell = _grid_cut(t, lo, hi, t.UInt32(axis), g_lo, g_ext)
        weight = dr.maximum(weight, cell * scale)
    return dr.cbrt(dr.maximum(weight * (box_area - ideal), 0.0))


def side_boxes(t, p, axis, pos, lo, hi):
    """The boxes of the triangle ``p`` (three Array3f) on either side of the plane ``pos``
    along ``axis``, clipped to [lo, hi] (empty boxes have lo > hi)."""
    inf = float("inf")
    l_lo, l_hi = t.Array3f(inf), t.Array3f(-inf)
    r_lo, r_hi = t.Array3f(inf), t.Array3f(-inf)
    c = [component(q, axis) for q in p]
    for k in range(3):
        l_lo, l_hi = _box_union(l_lo, l_hi, p[k], p[k], c[k] <= pos)
        r_lo, r_hi = _box_union(r_lo, r_hi, p[k], p[k], c[k] >= pos)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        crosses = ((c[a] < pos) & (c[b] > pos)) | ((c[a] > pos) & (c[b] < pos))
        s = dr.select(crosses, (pos - c[a]) / (c[b] - c[a]), 0.0)
        x = dr.fma(p[b] - p[a], s, p[a])
        pad = dr.abs(x) * WIDEN + dr.abs(p[b] - p[a]) * WIDEN
        x_lo, x_hi = x - pad, x + pad
        l_lo, l_hi = _box_union(l_lo, l_hi, x_lo, x_hi, crosses)
        r_lo, r_hi = _box_union(r_lo, r_hi, x_lo, x_hi, crosses)
    for k in range(3):
        on = axis == k
        l_hi[k] = dr.select(on, dr.minimum(l_hi[k], pos), l_hi[k])
        r_lo[k] = dr.select(on, dr.maximum(r_lo[k], pos), r_lo[k])
    l_lo, l_hi = dr.maximum(l_lo, lo), dr.minimum(l_hi, hi)
    r_lo, r_hi = dr.maximum(r_lo, lo), dr.minimum(r_hi, hi)
    return l_lo, l_hi, r_lo, r_hi


def nonempty(lo, hi):
    """Whether boxes hold a point (lo <= hi on every axis)."""
    return (lo.x <= hi.x) & (lo.y <= hi.y) & (lo.z <= hi.z)


def presplit(vertices, faces, ids, lo, hi, fraction: float = KARRAS_AILA_FRACTION):
    """(ids, lo, hi) with the triangles among ``ids`` (those < M) split into pieces (see
    module); other primitives pass through. At most ``fraction * M`` references are added."""
    t = plain_types()
    m = int(np.shape(faces)[0])
    n = dr.width(ids)
    if fraction <= 0 or n == 0 or m == 0:
        return ids, lo, hi
    corners = triangle_corners(vertices, faces)
    is_tri = ids < dr.opaque(t.UInt32, m)       # not a literal: one kernel for every scene
    g_lo = t.Array3f(dr.min(lo.x), dr.min(lo.y), dr.min(lo.z))
    g_ext = t.Array3f(dr.max(hi.x), dr.max(hi.y), dr.max(hi.z)) - g_lo
    dr.make_opaque(g_lo, g_ext)
    scale = inverse_extent(lo, hi)
    p = corners(ids)
    prio = dr.select(is_tri, _priority(t, *p, lo, hi, g_lo, g_ext, scale), 0.0)
    dr.eval(prio)
    total = float(dr.sum(t.Float64(prio)).numpy()[0])
    if total <= 0:
        return ids, lo, hi
    share = dr.opaque(t.Float64, fraction * m / total)
    count = 1 + t.UInt32(dr.floor(t.Float64(prio) * share))
    dr.eval(count)

    done_ids, done_lo, done_hi = [], [], []
    level = 0
    while True:
        whole = count == 1
        if level == MAX_LEVELS:
            whole = t.Bool(True)
        keep = dr.compress(whole)
        if len(keep):
            done_ids.append(dr.gather(t.UInt32, ids, keep))
            done_lo.append(dr.gather(t.Array3f, lo, keep))
            done_hi.append(dr.gather(t.Array3f, hi, keep))
        cut = dr.compress(~whole)
        if len(cut) == 0:
            break
        ids, lo, hi, count = (dr.gather(type(x), x, cut) for x in (ids, lo, hi, count))
        axis = _largest_axis(hi - lo)
        pos, _ = _grid_cut(t, lo, hi, axis, g_lo, g_ext)
        l_lo, l_hi, r_lo, r_hi = side_boxes(t, corners(ids), axis, pos, lo, hi)
        l_ok, r_ok = nonempty(l_lo, l_hi), nonempty(r_lo, r_hi)
        l_ext, r_ext = dr.max(l_hi - l_lo), dr.max(r_hi - r_lo)
        l_ext, r_ext = dr.select(l_ok, dr.maximum(l_ext, 0.0), 0.0), dr.select(r_ok, dr.maximum(r_ext, 0.0), 0.0)
        both = l_ok & r_ok
        neither = ~l_ok & ~r_ok                 # rounding left no box: the piece stays whole
        part = t.Float(count) * l_ext / dr.maximum(l_ext + r_ext, 1e-30)
        l_count = dr.select(both, dr.clip(t.UInt32(part), 1, count - 1), dr.select(l_ok, count, 0))
        r_count = count - l_count
        l_lo, l_hi = dr.select(neither, lo, l_lo), dr.select(neither, hi, l_hi)
        l_count = dr.select(neither, 1, l_count)
        r_count = dr.select(neither, 0, r_count)
        # Children side by side; an empty side (the triangle does not reach into it) is dropped.
        k = dr.width(ids)
        two = dr.arange(t.UInt32, 2 * k)
        half, right = two >> 1, (two & 1) == 1
        c_ids = dr.gather(t.UInt32, ids, half)
        c_lo = dr.select(right, dr.gather(t.Array3f, r_lo, half), dr.gather(t.Array3f, l_lo, half))
        c_hi = dr.select(right, dr.gather(t.Array3f, r_hi, half), dr.gather(t.Array3f, l_hi, half))
        c_count = dr.select(right, dr.gather(t.UInt32, r_count, half), dr.gather(t.UInt32, l_count, half))
        dr.eval(c_ids, c_lo, c_hi, c_count)
        alive = dr.compress(c_count > 0)
        ids, lo, hi, count = (dr.gather(type(x), x, alive) for x in (c_ids, c_lo, c_hi, c_count))
        dr.eval(ids, lo, hi, count)
        level += 1
    out_lo = t.Array3f(*[cat([x[k] for x in done_lo]) for k in range(3)])
    out_hi = t.Array3f(*[cat([x[k] for x in done_hi]) for k in range(3)])
    out = cat(done_ids), out_lo, out_hi
    dr.eval(*out)
    return out
