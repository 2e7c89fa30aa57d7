"""Morton (Z-order) codes: 2D for primary-ray pixel order, 6D for sorting secondary rays."""

from __future__ import annotations

import numpy as np


_TABLES = {}


def _spread(x: np.ndarray, bits: int, stride: int) -> np.ndarray:
    """Place bit i of x at bit i * stride (x has ``bits`` bits), by table lookup."""
    table = _TABLES.get((bits, stride))
    if table is None:
        v = np.arange(1 << bits, dtype=np.uint64)
        table = np.zeros_like(v)
        for i in range(bits):
            table |= ((v >> np.uint64(i)) & np.uint64(1)) << np.uint64(i * stride)
        _TABLES[(bits, stride)] = table
    return table[np.asarray(x, np.int64)]


def morton2d(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return _spread(x, 16, 2) | (_spread(y, 16, 2) << np.uint64(1))


def morton_pixel_order(width: int, height: int) -> np.ndarray:
    """Pixel indices y * width + x of a width x height image in 2D Morton order."""
    y, x = np.divmod(np.arange(width * height, dtype=np.int64), width)
    return np.argsort(morton2d(x, y), kind="stable").astype(np.uint32)


def morton6d_keys(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """60-bit keys interleaving 10 bits of each origin coordinate (normalised to the box
    lo..hi) and each direction component (normalised from [-1, 1])."""
    lo = np.asarray(lo, np.float32)
    span = np.where(hi > lo, np.asarray(hi, np.float32) - lo, 1.0).astype(np.float32)
    q = np.concatenate([(np.asarray(o, np.float32) - lo) / span,
                        (np.asarray(d, np.float32) + 1.0) * 0.5], axis=1)
    q = np.clip(np.nan_to_num(q, copy=False), 0.0, 1.0)
    c = np.minimum((q * 1024.0).astype(np.int64), 1023)
    key = np.zeros(len(o), np.uint64)
    for k in range(6):
        key |= _spread(c[:, k], 10, 6) << np.uint64(k)
    return key
