"""The frame the BVH, the triangle records and the rays live in: the scene's coordinates
shifted by an origin near the scene, so that float32 arithmetic sees magnitudes of the
scene's size, not of its distance from the world origin.

Per axis the origin is the float32 centre ``c`` of the finite vertices' range, where every
coordinate ``x`` of that axis lies in [c/2, 2c] (same sign as c); then ``x - c`` is exact
in float32 (Sterbenz's lemma), so the shifted triangles are exactly the input triangles and
no test loses a bit to the shift. On an axis where the scene reaches within a factor 2 of
the world origin the shift is 0: there it would buy nothing, and the input stays
bit-identical. A ray origin ``o`` becomes ``o - c`` rounded once (exact where ``o`` is in
that window too). Distances ``t`` along a ray do not change.
"""

from __future__ import annotations

import numpy as np



def frame_origin(vertices, extra_boxes=None) -> np.ndarray:
    """(3,) float64 holding float32 values: the frame origin of these vertices and of the
    corners of ``extra_boxes`` (6, E) (analytic primitives, instances; see module)."""
    v = np.asarray(vertices, np.float32).reshape(-1, 3)
    if extra_boxes is not None and np.shape(extra_boxes)[1]:
        b = np.asarray(extra_boxes, np.float32)
        v = np.concatenate([v, b[:3].T, b[3:].T])
    v = v[np.isfinite(v).all(axis=1)]
    origin = np.zeros(3)
    if not len(v):
        return origin
    lo, hi = v.min(axis=0).astype(np.float64), v.max(axis=0).astype(np.float64)
    for a in range(3):
        c = float(np.float32(0.5 * (lo[a] + hi[a])))
        if c > 0 and lo[a] >= 0.5 * c and hi[a] <= 2.0 * c:
            origin[a] = c
        elif c < 0 and hi[a] <= 0.5 * c and lo[a] >= 2.0 * c:
            origin[a] = c
    return origin


def extra_boxes(analytic, instances, origin=(0.0, 0.0, 0.0)):
    """(6, E) float32 boxes, in the frame of ``origin`` and rounded outwards, of the
    primitives that follow the triangles: the analytic ones, then the instances; None if
    there are none."""
    from .boxes import outward32
    boxes = [x.boxes() for x in (analytic, instances) if x is not None]
    if not boxes:
        return None
    return outward32(np.concatenate(boxes) - np.tile(np.asarray(origin, np.float64), 2))


def to_frame(vertices, origin) -> np.ndarray:
    """(V, 3) float32 vertices minus ``origin`` (exact for the vertices frame_origin was
    computed from; non-finite coordinates stay non-finite)."""
    v = np.asarray(vertices, np.float32)
    if not np.any(origin):
        return v
    return (v - np.asarray(origin, np.float32)).astype(np.float32)


def woop_error_ratio(vertices, faces) -> float:
    """Woop's error bound at the scene's radius relative to the median triangle: the
    float32 rounding its records carry, ERR * EPS32 times the largest coordinate magnitude
    in the frame (``vertices`` are frame coordinates), over the median of the triangles'
    smallest altitudes. 0 for a scene without a triangle of non-zero area."""
    from .. import precision
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if not len(f):
        return 0.0
    heights, radius = [], 0.0
    for i in range(0, len(f), 1 << 16):              # chunks whose temporaries stay in cache
        t = v[f[i:i + (1 << 16)]]
        t = t[np.isfinite(t).all(axis=(1, 2))]
        if not len(t):
            continue
        area2 = np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
        longest = np.max(np.linalg.norm(t - np.roll(t, 1, axis=1), axis=2), axis=1)
        keep = area2 > 0
        heights.append(area2[keep] / longest[keep])
        radius = max(radius, float(np.abs(t).max()))
    h = np.concatenate(heights) if heights else np.zeros(0)
    if not len(h):
        return 0.0
    return precision.ERR * precision.EPS32 * radius / np.median(h)
