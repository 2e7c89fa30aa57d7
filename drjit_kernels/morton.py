"""Morton (Z-order) codes: 2D for primary-ray pixel order, 6D for sorting secondary rays."""

from __future__ import annotations

import numpy as np


def _spread(x: np.ndarray, bits: int, stride: int) -> np.ndarray:
    """Place bit i of x at bit i * stride (x has ``bits`` bits)."""
    x = x.astype(np.uint64)
    out = np.zeros_like(x)
    for i in range(bits):
        out |= ((x >> np.uint64(i)) & np.uint64(1)) << np.uint64(i * stride)
    return out


def morton2d(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return _spread(x, 16, 2) | (_spread(y, 16, 2) << np.uint64(1))


def morton_pixel_order(width: int, height: int) -> np.ndarray:
    """Pixel indices y * width + x of a width x height image in 2D Morton order."""
    y, x = np.divmod(np.arange(width * height, dtype=np.int64), width)
    return np.argsort(morton2d(x, y), kind="stable").astype(np.uint32)


def morton6d_keys(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """60-bit keys interleaving 10 bits of each origin coordinate (normalised to the box
    lo..hi) and each direction component (normalised from [-1, 1])."""
    span = np.where(hi > lo, hi - lo, 1.0)
    q = np.concatenate([(o - lo) / span, (d + 1.0) * 0.5], axis=1)
    q = np.clip(np.nan_to_num(q), 0.0, 1.0)
    c = np.minimum((q * 1024.0).astype(np.uint64), np.uint64(1023))
    key = np.zeros(len(o), np.uint64)
    for k in range(6):
        key |= _spread(c[:, k], 10, 6) << np.uint64(k)
    return key
