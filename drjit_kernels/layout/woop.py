"""Woop's unit-triangle transform (Woop, Benthin, Wald 2004), as the 2012 kernels store it.

The affine map with columns (v0 - v2, v1 - v2, n, v2) takes the unit triangle to the
world triangle; its inverse takes a ray to unit-triangle space, where the hit is the
crossing of the plane w = 0. Three float4 rows per triangle:
w0 = (row2.xyz, -row2.w), w1 = row0, w2 = row1.
"""

from __future__ import annotations

import numpy as np

from ..parallel import over_rows

#: bit pattern of the float4.x that ends a leaf's triangle list (-0.0).
TERMINATOR_BITS = 0x80000000


def _cross(a, b):
    return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


#: triangles per chunk of triangle_records: its float64 temporaries stay in the CPU's caches.
CHUNK = 1 << 16


def triangle_records(v0: np.ndarray, v1: np.ndarray, v2: np.ndarray):
    """triangle_records_of, in chunks of CHUNK triangles on the CPU's cores (numpy releases the
    GIL in its loops): the same records, 3-5x faster for millions of triangles."""
    return _in_chunks(len(v0), lambda part: (v0[part], v1[part], v2[part]))


def face_records(vertices: np.ndarray, faces: np.ndarray, prims: np.ndarray, out=None):
    """triangle_records of triangles ``prims`` of the mesh, each chunk gathering its own corners
    (on the cores, like the records), written into ``out`` = (woop, verts) if given."""
    v = np.asarray(vertices, np.float32)

    def corners(part):
        f = faces[prims[part]].astype(np.int64, copy=False)
        return v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return _in_chunks(len(prims), corners, out)


def _in_chunks(m: int, corners, out=None):
    """Records of m triangles, chunk by chunk on the cores; ``corners(part)`` gives a chunk's
    (v0, v1, v2)."""
    woop, verts = out if out is not None else (np.empty((m, 3, 4), np.float32), np.empty((m, 3, 4), np.float32))

    def chunk(part):
        woop[part], verts[part] = triangle_records_of(*corners(part))

    over_rows(m, CHUNK, chunk)
    return woop, verts


def triangle_records_of(v0: np.ndarray, v1: np.ndarray, v2: np.ndarray):
    """(woop, verts): the (M, 3, 4) float32 Woop rows of M triangles, computed in float64,
    and their raw vertex records (v0, v1, v2 as xyz, w = 0).

    A degenerate triangle (a singular transform, or one whose rows do not fit float32) gets
    Woop rows w0 = (0, 0, 0, 1): its plane distance is then +-inf for every ray, so it is
    never hit; its vertex record is NaN, so that the tests on vertices (Möller–Trumbore,
    watertight) never hit it either, where rounding would otherwise give a sliver. -0.0 is
    stored as +0.0 so that it cannot be mistaken for the leaf terminator.
    """
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):   # non-finite: never hit
        p0, p1, p2 = (np.asarray(a, np.float64).T.copy() for a in (v0, v1, v2))    # (3, M): a row per axis
        e0, e1 = p0 - p2, p1 - p2
        n = _cross(e0, e1)
        # The inverse of the matrix with columns e0, e1, n by its adjugate: rows e1 x n, n x e0,
        # e0 x e1 = n over det = n . n (an LU inverse's values to float64 rounding).
        det = _dot(n, n)
        scale = np.sqrt(_dot(e0, e0) * _dot(e1, e1) * det)
        ok = np.isfinite(det) & (np.abs(det) > 1e-12 * scale) & (scale > 0)
        inv_det = np.where(ok, 1.0 / det, 0.0)
        inv = [_cross(e1, n) * inv_det, _cross(n, e0) * inv_det, n * inv_det]
        inv = [np.where(ok, r, 0.0) for r in inv]
        w = [-_dot(r, p2) for r in inv]                  # translation column of the inverse
        big = np.finfo(np.float32).max
        for r, t in zip(inv, w):
            ok &= (np.abs(r) <= big).all(axis=0) & (np.abs(t) <= big)
    woop = np.empty((len(ok), 3, 4), np.float32)
    with np.errstate(over="ignore", invalid="ignore"):   # rows beyond float32: not ok, replaced below
        for k, (r, t) in enumerate(((inv[2], -w[2]), (inv[0], w[0]), (inv[1], w[1]))):
            woop[:, k, :3], woop[:, k, 3] = r.T, t
    woop[~ok] = 0.0
    woop[~ok, 0, 3] = 1.0
    woop[..., 0] += np.float32(0.0)                  # -0.0 -> +0.0
    verts = np.zeros((len(ok), 3, 4), np.float32)
    for k, v in enumerate((v0, v1, v2)):
        verts[:, k, :3] = np.asarray(v, np.float32) + np.float32(0.0)
    verts[~ok, :, :3] = np.nan
    return woop, verts


def woopify(v0: np.ndarray, v1: np.ndarray, v2: np.ndarray) -> np.ndarray:
    """(M, 3, 4) float32 Woop rows of M triangles (triangle_records' first half)."""
    return triangle_records(v0, v1, v2)[0]


#: ``x`` of the first float4 of an analytic primitive's record: +inf, which no Woop row and no
#: vertex record holds (their values are finite, or NaN for a degenerate triangle), and which
#: comes back from a texture fetch unchanged. The record is (+inf, kind, index, 0), 0, 0.
ANALYTIC_MARK = np.inf


#: the kind of an instance reference's marker record (analytic kinds are 1..3).
INSTANCE = 4


def primitive_records(vertices, faces, analytic, prims, analytic_offset: int = 0, out=None):
    """(woop, verts): the (N, 3, 4) float32 records of primitives ``prims`` (ids: triangles
    0..M-1 of ``faces``, then analytic primitives M..M+K-1 of ``analytic``, then instance
    references), in both triangle arrays (``out``, if given: written there). An analytic
    primitive's or instance's is a marker record (ANALYTIC_MARK, kind or INSTANCE, index): its
    analytic record is number ``analytic_offset + k`` of the scene's, an instance's its index."""
    prims = np.asarray(prims, np.int64)
    faces = np.asarray(faces)
    m = int(faces.shape[0])
    if not len(prims) or prims.max() < m:
        return face_records(vertices, faces, prims, out)
    woop, verts = out if out is not None else (np.empty((len(prims), 3, 4), np.float32),
                                               np.empty((len(prims), 3, 4), np.float32))
    tri = prims < m
    woop[tri], verts[tri] = face_records(vertices, faces, prims[tri])
    k = prims[~tri] - m
    n_analytic = len(analytic) if analytic is not None else 0
    inst = k >= n_analytic
    kind = np.where(inst, INSTANCE, analytic.kind[np.minimum(k, n_analytic - 1)] if n_analytic else 0)
    index = np.where(inst, k - n_analytic, k + analytic_offset)
    mark = np.stack([np.full(len(k), ANALYTIC_MARK), kind, index, np.zeros(len(k))], axis=1)
    woop[~tri] = verts[~tri] = 0.0
    woop[~tri, 0] = verts[~tri, 0] = mark.astype(np.float32)
    return woop, verts


def analytic_records(analytic) -> np.ndarray:
    """(4K, 4) float32: per analytic primitive its world-to-object map as three rows
    (L^-1 row i, T_i) and (kind, 0, 0, 0): object = L^-1 (p - T)."""
    inv = analytic.inverse_linear()
    out = np.zeros((len(analytic), 4, 4), np.float32)
    out[:, :3, :3] = inv
    out[:, :3, 3] = analytic.translation
    out[:, 3, 0] = analytic.kind
    return out.reshape(-1, 4)
