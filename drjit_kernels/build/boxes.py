"""Box arithmetic the builders share, vectorised over nodes and references with numpy.

Boxes are rows (6, ...): lo xyz, hi xyz. ``sortable`` maps float32 to int32 of the same
order, so that one integer running minimum serves all six bounds of (lo, -hi) boxes.
"""

from __future__ import annotations

import numpy as np

from .sah import half_area

_REDUCEAT_MIN_SEGMENT = 16


def triangle_bounds(vertices: np.ndarray, faces: np.ndarray):
    """Boxes of the triangles whose vertices are all finite.

    Returns ``(ids, box)``: the kept triangle ids (uint32) and a float32 table (6, M) of
    their boxes. Degenerate triangles simply get thin or point boxes.
    """
    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces).astype(np.intp, copy=False)
    finite = np.isfinite(v).all(axis=1)[f].all(axis=1)
    ids = np.flatnonzero(finite)
    corner = [f[ids, j] for j in range(3)]
    box = np.empty((6, ids.shape[0]), np.float32)
    for k in range(3):
        p = v[:, k]
        a, b, c = p[corner[0]], p[corner[1]], p[corner[2]]
        np.minimum(np.minimum(a, b, out=box[k]), c, out=box[k])
        np.maximum(np.maximum(a, b, out=box[3 + k]), c, out=box[3 + k])
    return ids.astype(np.uint32), box


def centroids(box: np.ndarray) -> np.ndarray:
    """(3, R) float32 centres of boxes (6, R), as lo / 2 + hi / 2 (no overflow)."""
    c = np.multiply(box[:3], np.float32(0.5))
    c += box[3:6] * np.float32(0.5)
    return c


def segment_bounds(rows: np.ndarray, seg: np.ndarray, off: np.ndarray):
    """Min and max of each row over the node segments (sorted ``seg``, starts ``off``).

    ``reduceat`` is fast for long segments, the local scatter of ``ufunc.at``
    for many short ones.
    """
    n = off.shape[0]
    if rows.shape[1] >= _REDUCEAT_MIN_SEGMENT * n:
        return np.minimum.reduceat(rows, off, axis=1), np.maximum.reduceat(rows, off, axis=1)
    lo = np.full((rows.shape[0], n), np.inf, np.float32)
    hi = np.full((rows.shape[0], n), -np.inf, np.float32)
    for k in range(rows.shape[0]):
        np.minimum.at(lo[k], seg, rows[k])
        np.maximum.at(hi[k], seg, rows[k])
    return lo, hi


def area_dtype(lo: np.ndarray, hi: np.ndarray, n: int):
    """float32 for the sweeps' areas and costs (half the memory traffic) unless the
    scene's extent could overflow or underflow them, then float64."""
    extent = float(np.max(hi.astype(np.float64) - lo))
    return np.float32 if 1e-12 < extent and 3.0 * extent * extent * n < 1e36 else np.float64


def sortable(x: np.ndarray) -> np.ndarray:
    """float32 -> int32 with the same order (for non-NaN values)."""
    b = np.ascontiguousarray(x, np.float32).view(np.int32)
    return b ^ ((b >> 31) & np.int32(0x7FFFFFFF))


def unsortable(s: np.ndarray) -> np.ndarray:
    """The inverse of ``sortable``."""
    s = np.ascontiguousarray(s, np.int32)
    return (s ^ ((s >> 31) & np.int32(0x7FFFFFFF))).view(np.float32)


def centroid_keys(box: np.ndarray, axis: int) -> np.ndarray:
    """Order-preserving int64 keys of the box centroids on ``axis`` (no overflow for huge boxes)."""
    c = box[axis] * np.float32(0.5) + box[3 + axis] * np.float32(0.5)
    return sortable(c).astype(np.int64) + (1 << 31)


def neg_areas(b: np.ndarray, dtype) -> np.ndarray:
    """Half surface areas of boxes stored as ``sortable`` rows (6, ...): lo xyz, -hi xyz."""
    b = unsortable(b)
    if b.dtype != dtype:
        b = b.astype(dtype)
    ex = b[0] + b[3]
    ey = b[1] + b[4]
    ez = b[2] + b[5]
    area = ex * ey
    ex += ey
    ex *= ez
    area += ex
    return area


def running_min(g: np.ndarray, rows: bool):
    """Prefix and suffix running minimum of ``g`` (6, L, m) along its L references.

    ``rows``: step over the L rows with one vector minimum each (fast for
    many short nodes); else run ``ufunc.accumulate`` along each long node.
    """
    if rows:
        prefix = np.empty_like(g)
        suffix = np.empty_like(g)
        prefix[:, 0], suffix[:, -1] = g[:, 0], g[:, -1]
        for i in range(1, g.shape[1]):
            np.minimum(prefix[:, i - 1], g[:, i], out=prefix[:, i])
            np.minimum(suffix[:, -i], g[:, -i - 1], out=suffix[:, -i - 1])
        return prefix, suffix
    prefix = np.minimum.accumulate(g, axis=1)
    suffix = np.minimum.accumulate(g[:, ::-1], axis=1)[:, ::-1]
    return prefix, suffix


__all__ = ["triangle_bounds", "primitive_boxes", "centroids", "segment_bounds", "area_dtype", "sortable", "unsortable",
           "centroid_keys", "neg_areas", "running_min", "half_area"]


def outward32(boxes) -> np.ndarray:
    """(6, E) float32 of float64 boxes (E, 6) (lo xyz, hi xyz), rounded outwards: each
    float32 box contains its float64 one."""
    b = np.asarray(boxes, np.float64).reshape(-1, 6)
    lo, hi = b[:, :3].astype(np.float32), b[:, 3:].astype(np.float32)
    with np.errstate(invalid="ignore"):
        lo = np.where(lo > b[:, :3], np.nextafter(lo, np.float32(-np.inf)), lo)
        hi = np.where(hi < b[:, 3:], np.nextafter(hi, np.float32(np.inf)), hi)
    return np.concatenate([lo, hi], axis=1).T.astype(np.float32)


def primitive_boxes(vertices, faces, extra, ids) -> np.ndarray:
    """(N, 6) float32 boxes (lo xyz, hi xyz) of primitives ``ids``: triangle id < M (the faces)
    from its vertices, primitive M + k the k-th of ``extra`` (6, E) (frame.extra_boxes: the
    analytic primitives, the instances); all in the coordinates the arguments are in."""
    ids = np.asarray(ids, np.int64)
    m = int(np.shape(faces)[0])
    out = np.empty((len(ids), 6), np.float32)
    tri = ids < m
    corners = np.asarray(vertices, np.float32)[np.asarray(faces, np.int64)[ids[tri]]]
    out[tri, :3], out[tri, 3:] = corners.min(axis=1), corners.max(axis=1)
    if (~tri).any():
        out[~tri] = np.asarray(extra, np.float32).T[ids[~tri] - m]
    return out
