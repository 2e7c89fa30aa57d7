"""The Dr.Jit backend the kernels run on, and its array types.

drjit_kernels does not import Mitsuba. It uses the AD array types of the active
backend (``drjit.llvm.ad`` or ``drjit.cuda.ad``) so that rays and hits mix freely
with Mitsuba's ``mi.Float`` & co. ``plugin`` selects the backend from the Mitsuba
variant; standalone use picks LLVM unless told otherwise.
"""

from __future__ import annotations

import types

import drjit as dr
import numpy as np

BACKENDS = ("llvm", "cuda")

_active = None


def set_backend(name: str, ad: bool = True) -> types.SimpleNamespace:
    """Select 'llvm' or 'cuda' (AD or plain array types) and return its type namespace."""
    global _active
    if name not in BACKENDS:
        raise ValueError(f"backend {name!r} is not one of {', '.join(BACKENDS)}")
    if _active is None or _active.name != name or _active.ad != ad:
        mod = dr.cuda if name == "cuda" else dr.llvm
        mod = mod.ad if ad else mod
        _active = types.SimpleNamespace(
            name=name, ad=ad,
            Float=mod.Float, UInt32=mod.UInt32, Int32=mod.Int32, Bool=mod.Bool,
            Array2f=mod.Array2f, Array3f=mod.Array3f, Array4f=mod.Array4f,
            Array4i=mod.Array4i, Array4u=mod.Array4u, Array3u=mod.Array3u, ArrayXf=mod.ArrayXf,
            ArrayXi=mod.ArrayXi, ArrayXu=mod.ArrayXu,
            Texture2f=getattr(mod, "Texture2f", None),
            TensorXf=mod.TensorXf,
        )
    return _active


def backend() -> types.SimpleNamespace:
    """The active backend's types (LLVM if none was chosen)."""
    return _active if _active is not None else set_backend("llvm")


def plain_types() -> types.SimpleNamespace:
    """The active backend's plain (non-AD) array types, with the 64-bit ones the device
    builders and the device ray sort use."""
    mod = dr.cuda if backend().name == "cuda" else dr.llvm
    return types.SimpleNamespace(Float=mod.Float, Float64=mod.Float64, UInt32=mod.UInt32, UInt64=mod.UInt64,
                                 Int32=mod.Int32, Bool=mod.Bool, Array3f=mod.Array3f, Array3f64=mod.Array3f64)


def backend_of(x) -> str:
    """'cuda' or 'llvm': the backend a Dr.Jit array lives on."""
    return "cuda" if dr.backend_v(x) == dr.JitBackend.CUDA else "llvm"


def aligned(a: np.ndarray, alignment: int = 64) -> np.ndarray:
    """A C-contiguous copy of ``a`` whose data starts on an ``alignment``-byte boundary.

    Dr.Jit uses numpy memory in place on LLVM; numpy's default 16-byte alignment
    turns every packet gather (``dr.gather(Array4f, ...)``) into scalar gathers.
    """
    a = np.ascontiguousarray(a)
    raw = np.empty(a.nbytes + alignment, dtype=np.uint8)
    offset = (-raw.ctypes.data) % alignment
    out = raw[offset:offset + a.nbytes].view(a.dtype).reshape(a.shape)
    out[...] = a
    return out


def aligned_zeros(shape, dtype, alignment: int = 64) -> np.ndarray:
    """Zeros whose data starts on an ``alignment``-byte boundary: a buffer that
    ``upload(..., fresh=True)`` hands to Dr.Jit without a copy."""
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    raw = np.zeros(nbytes + alignment, dtype=np.uint8)
    offset = (-raw.ctypes.data) % alignment
    return raw[offset:offset + nbytes].view(dtype).reshape(shape)


def upload(a: np.ndarray, dtype, fresh: bool = False):
    """A flat numpy array as a Dr.Jit array of ``dtype`` (Float/UInt32/...), 64-byte aligned.

    ``fresh``: nothing writes ``a`` afterwards, so an aligned contiguous ``a`` goes to Dr.Jit
    as it is (on LLVM Dr.Jit then uses its memory in place) instead of as an aligned copy."""
    flat = np.ascontiguousarray(a).reshape(-1)
    if not (fresh and flat.ctypes.data % 64 == 0):
        flat = aligned(flat)
    out = dtype(flat)
    dr.eval(out)
    return out


def concat(parts):
    """The 1D arrays ``parts`` (one type) one after another. Unlike dr.concat, the offsets
    enter the kernels as opaque values, so that parts of new sizes compile no new kernel."""
    parts = [p for p in parts if dr.width(p)] or parts[:1]
    if len(parts) == 1:
        return parts[0]
    kind = type(parts[0])
    index = dr.uint32_array_t(kind)
    out = dr.zeros(kind, sum(dr.width(p) for p in parts))
    offset = 0
    for p in parts:
        dr.scatter(out, p, dr.opaque(index, offset) + dr.arange(index, dr.width(p)))
        offset += dr.width(p)
    dr.eval(out)
    return out
