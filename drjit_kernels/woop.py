"""Woop's unit-triangle transform (Woop, Benthin, Wald 2004), as the 2012 kernels store it.

The affine map with columns (v0 - v2, v1 - v2, n, v2) takes the unit triangle to the
world triangle; its inverse takes a ray to unit-triangle space, where the hit is the
crossing of the plane w = 0. Three float4 rows per triangle:
w0 = (row2.xyz, -row2.w), w1 = row0, w2 = row1.
"""

from __future__ import annotations

import numpy as np

#: bit pattern of the float4.x that ends a leaf's triangle list (-0.0).
TERMINATOR_BITS = 0x80000000


def woopify(v0: np.ndarray, v1: np.ndarray, v2: np.ndarray) -> np.ndarray:
    """(M, 3, 4) float32 Woop rows of M triangles, computed in float64.

    A degenerate triangle (singular transform) gets w0 = (0, 0, 0, 1): its plane distance
    is then +-inf for every ray, so it is never hit. A w0.x of -0.0 is stored as +0.0 so
    that it cannot be mistaken for the leaf terminator.
    """
    v0, v1, v2 = (np.asarray(a, np.float64) for a in (v0, v1, v2))
    e0, e1 = v0 - v2, v1 - v2
    n = np.cross(e0, e1)
    m = np.stack([e0, e1, n], axis=-1)               # columns e0, e1, n
    det = np.linalg.det(m)
    scale = np.linalg.norm(e0, axis=1) * np.linalg.norm(e1, axis=1) * np.linalg.norm(n, axis=1)
    ok = np.isfinite(det) & (np.abs(det) > 1e-12 * scale) & (scale > 0)
    minv = np.zeros_like(m)
    minv[ok] = np.linalg.inv(m[ok])
    w = -np.einsum("mij,mj->mi", minv, v2)           # translation column of the inverse
    rows = np.empty((len(v0), 3, 4), np.float64)
    rows[:, 0, :3], rows[:, 0, 3] = minv[:, 2], -w[:, 2]
    rows[:, 1, :3], rows[:, 1, 3] = minv[:, 0], w[:, 0]
    rows[:, 2, :3], rows[:, 2, 3] = minv[:, 1], w[:, 1]
    rows[~ok] = 0.0
    rows[~ok, 0, 3] = 1.0
    out = rows.astype(np.float32)
    out[..., 0] += np.float32(0.0)                   # -0.0 -> +0.0
    return out
