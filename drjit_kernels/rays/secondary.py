"""Ambient-occlusion and diffuse rays from primary hits, as in the paper's setup.

N rays per primary hit, cosine-weighted around the geometric normal (turned towards the
viewer), from a Halton (2, 3) sequence whose azimuth is rotated per pixel by a hashed
angle. Origins are offset along the normal so no ray can re-hit its own surface. Batches
of rays are sorted by a 6D Morton key of origin and direction, as the paper's CPU sort.
"""

from __future__ import annotations

import numpy as np

#: the offset of secondary origins along the normal, relative to the scene's diagonal.
ORIGIN_OFFSET = 1e-5
#: AO ray length relative to the scene's diagonal when the scene names none.
DEFAULT_AO_FRACTION = 0.05
#: rays per sorted batch, as the paper's 2^20.
BATCH_SIZE = 1 << 20


def radical_inverse(i: np.ndarray, base: int) -> np.ndarray:
    i = np.asarray(i, np.int64).copy()
    out = np.zeros(i.shape, np.float64)
    f = 1.0 / base
    while np.any(i > 0):
        out += f * (i % base)
        i //= base
        f /= base
    return out


def pixel_hash(p: np.ndarray) -> np.ndarray:
    """A well-mixed 32-bit hash of pixel indices (lowbias32), as a float in [0, 1)."""
    x = np.asarray(p, np.uint64) & np.uint64(0xFFFFFFFF)
    m = np.uint64(0xFFFFFFFF)
    x ^= x >> np.uint64(16); x = (x * np.uint64(0x7FEB352D)) & m
    x ^= x >> np.uint64(15); x = (x * np.uint64(0x846CA68B)) & m
    x ^= x >> np.uint64(16)
    return x.astype(np.float64) / 4294967296.0


def _frame(n: np.ndarray):
    """Orthonormal tangents of unit normals (Duff et al. 2017)."""
    s = np.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (s + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + s * n[:, 0] ** 2 * a, s * b, -s * n[:, 0]], axis=1)
    bt = np.stack([b, s + n[:, 1] ** 2 * a, -n[:, 1]], axis=1)
    return t, bt


def secondary_rays(points, normals, view_dirs, pixels, n_per_hit: int, scene_lo, scene_hi):
    """(origins, directions, primary index) of n_per_hit rays per primary hit (numpy, float32).

    points, normals, view_dirs: (K, 3) hit points, geometric normals and the primary ray
    directions; pixels: (K,) pixel ids that seed the per-pixel rotation.
    """
    points = np.asarray(points, np.float64)
    n = np.asarray(normals, np.float64)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    n = np.where((np.sum(n * view_dirs, axis=1) > 0)[:, None], -n, n)
    diag = float(np.linalg.norm(np.asarray(scene_hi, np.float64) - np.asarray(scene_lo, np.float64)))
    eps = ORIGIN_OFFSET * max(diag, 1e-30) + 1e-7 * np.max(np.abs(points), axis=1, keepdims=True)
    origins = points + n * eps
    k = np.arange(1, n_per_hit + 1)
    u1, u2 = radical_inverse(k, 2), radical_inverse(k, 3)
    phi = 2.0 * np.pi * (u2[None, :] + pixel_hash(pixels)[:, None])
    r = np.sqrt(u1)[None, :]
    lx, ly, lz = r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0.0, 1.0 - u1))[None, :]
    t, b = _frame(n)
    d = t[:, None, :] * lx[..., None] + b[:, None, :] * ly[..., None] + n[:, None, :] * lz[..., None]
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    o = np.broadcast_to(origins[:, None, :], d.shape)
    src = np.repeat(np.arange(len(points)), n_per_hit)
    return o.reshape(-1, 3).astype(np.float32), d.reshape(-1, 3).astype(np.float32), src


def sorted_batches(o, d, scene_lo, scene_hi, batch_size: int = BATCH_SIZE, sort: bool = True):
    """Index arrays of consecutive batches of at most batch_size rays, each sorted by
    its rays' 6D Morton key when ``sort``."""
    from .morton import morton6d_keys
    out = []
    for start in range(0, len(o), batch_size):
        idx = np.arange(start, min(start + batch_size, len(o)))
        if sort:
            key = morton6d_keys(o[idx], d[idx], np.asarray(scene_lo), np.asarray(scene_hi))
            idx = idx[np.argsort(key, kind="stable")]
        out.append(idx.astype(np.uint32))
    return out
