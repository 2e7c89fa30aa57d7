"""Secondary rays and their 6D Morton sort as Dr.Jit kernels on the active backend: the
rays of secondary.py, operation for operation in the same precision (float64 for the
directions, float32 for the keys), sorted per batch by ``dr.argsort`` (stable, like the
host's ``np.argsort(kind="stable")``), so that the rays and their order are the host's.
The inputs (hit points, normals, view directions, pixel ids) still come from the host.
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from ..backend import aligned, backend, plain_types
from .secondary import BATCH_SIZE, ORIGIN_OFFSET, radical_inverse


def _vec64(t, a):
    a = np.asarray(a, np.float64).reshape(-1, 3)
    return t.Array3f64(*[t.Float64(aligned(np.ascontiguousarray(a[:, k]))) for k in range(3)])


def _norm(t, v):
    """|v| as numpy's ``np.linalg.norm(v, axis=1)``: sqrt((x*x + y*y) + z*z), no fused ops."""
    return dr.sqrt((v.x * v.x + v.y * v.y) + v.z * v.z)


def _pixel_hash(t, p):
    """secondary.pixel_hash (lowbias32) on UInt32."""
    x = t.UInt32(p)
    x ^= x >> 16
    x *= 0x7FEB352D
    x ^= x >> 15
    x *= 0x846CA68B
    x ^= x >> 16
    return t.Float64(x) / 4294967296.0


def secondary_rays_device(points, normals, view_dirs, pixels, n_per_hit: int, scene_lo, scene_hi):
    """(origins, directions, primary index) as secondary.secondary_rays, on the device:
    Array3f, Array3f and UInt32 of K * n_per_hit rays (the inputs are (K, 3) and (K,) numpy)."""
    t = plain_types()
    k_hits = int(np.shape(points)[0])
    if k_hits == 0 or n_per_hit == 0:
        return t.Array3f(), t.Array3f(), t.UInt32()
    p, n, view = _vec64(t, points), _vec64(t, normals), _vec64(t, view_dirs)
    n = n / dr.maximum(_norm(t, n), 1e-30)
    flip = ((n.x * view.x + n.y * view.y) + n.z * view.z) > 0
    n = dr.select(flip, -n, n)
    diag = float(np.linalg.norm(np.asarray(scene_hi, np.float64) - np.asarray(scene_lo, np.float64)))
    eps = ORIGIN_OFFSET * max(diag, 1e-30) + 1e-7 * dr.maximum(dr.maximum(dr.abs(p.x), dr.abs(p.y)), dr.abs(p.z))
    origins = p + n * eps
    dr.eval(origins, n)

    i = dr.arange(t.UInt32, k_hits * n_per_hit)
    hit, j = i // n_per_hit, i % n_per_hit
    k = np.arange(1, n_per_hit + 1)
    u1 = dr.gather(t.Float64, t.Float64(radical_inverse(k, 2)), j)
    u2 = dr.gather(t.Float64, t.Float64(radical_inverse(k, 3)), j)
    pix = t.UInt32(aligned(np.asarray(pixels, np.uint64).astype(np.uint32)))
    phi = (2.0 * np.pi) * (u2 + _pixel_hash(t, dr.gather(t.UInt32, pix, hit)))
    r = dr.sqrt(u1)
    s, c = dr.sincos(phi)
    lx, ly, lz = r * c, r * s, dr.sqrt(dr.maximum(0.0, 1.0 - u1))
    nn = dr.gather(t.Array3f64, n, hit)
    sign = dr.select(nn.z >= 0, 1.0, -1.0)
    a = -1.0 / (sign + nn.z)
    b = nn.x * nn.y * a
    tx = t.Array3f64(1.0 + sign * (nn.x * nn.x) * a, sign * b, -sign * nn.x)
    bx = t.Array3f64(b, sign + (nn.y * nn.y) * a, -nn.y)
    d = (tx * lx + bx * ly) + nn * lz
    d = d / _norm(t, d)
    o = t.Array3f(dr.gather(t.Array3f64, origins, hit))
    d = t.Array3f(d)
    dr.eval(o, d, hit)
    return o, d, hit


def _spread10(x):
    """Bit i of the 10-bit ``x`` (UInt64) moved to bit 6i."""
    out = dr.zeros(type(x), dr.width(x))
    for i in range(10):
        out |= ((x >> i) & 1) << (6 * i)
    return out


def morton6d_keys_device(o, d, lo, hi):
    """morton.morton6d_keys on the device (UInt64 keys of Array3f origins and directions)."""
    t = plain_types()
    lo32 = np.asarray(lo, np.float32)
    hi32 = np.asarray(hi, np.float32)
    span = np.where(hi32 > lo32, hi32 - lo32, np.float32(1.0)).astype(np.float32)
    # Opaque: Dr.Jit turns a division by a literal into a product with its reciprocal,
    # which rounds differently from the host's division.
    q = [(o[k] - dr.opaque(t.Float, float(lo32[k]))) / dr.opaque(t.Float, float(span[k])) for k in range(3)]
    q += [(d[k] + 1.0) * 0.5 for k in range(3)]
    key = dr.zeros(t.UInt64, dr.width(o.x))
    for k in range(6):
        v = dr.select(dr.isnan(q[k]), 0.0, q[k])
        v = dr.clip(v, 0.0, 1.0)
        c = dr.minimum(t.UInt32(v * 1024.0), 1023)
        key |= _spread10(t.UInt64(c)) << k
    return key


def sorted_batches_device(o, d, scene_lo, scene_hi, batch_size: int = BATCH_SIZE, sort: bool = True):
    """secondary.sorted_batches on the device: UInt32 index arrays of consecutive batches of
    at most ``batch_size`` rays, each sorted by its rays' 6D Morton key when ``sort``."""
    t = plain_types()
    n = dr.width(o.x)
    out = []
    for start in range(0, n, batch_size):
        idx = start + dr.arange(t.UInt32, min(batch_size, n - start))
        if sort:
            key = morton6d_keys_device(dr.gather(type(o), o, idx), dr.gather(type(d), d, idx), scene_lo, scene_hi)
            dr.eval(key)
            idx = dr.gather(t.UInt32, idx, dr.argsort(key))
        dr.eval(idx)
        out.append(idx)
    return out


def gathered_rays(o, d, index, tmin: float = 0.0, tmax: float = np.inf):
    """buffers.Rays of the rays ``index`` (UInt32) of device origins and directions ``o``,
    ``d``, each with the interval (tmin, tmax): what Rays.from_numpy makes of the host's."""
    from .buffers import Rays
    t = backend()
    n = dr.width(index)
    out = Rays(t.Array3f(dr.gather(type(o), o, index)), t.Array3f(dr.gather(type(d), d, index)),
               dr.full(t.Float, float(np.float32(tmin)), n), dr.full(t.Float, float(np.float32(tmax)), n))
    return out.eval()
