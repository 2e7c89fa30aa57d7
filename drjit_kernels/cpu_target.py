"""The CPU code the LLVM backend generates (target CPU, instruction set, vector width), and
narrowing it to AVX2 on an AVX-512 machine: the vector width of an AVX2 machine on the same
cores, for the per-ray vs packet question and the gap to Embree at 8 lanes. Embree's side is
restricted by tools/embree_config.c (preloaded: Mitsuba creates Embree's device itself)."""

from __future__ import annotations

import ctypes
import os

import drjit as dr

ISAS = ("native", "avx2")
"""Instruction sets the LLVM backend can be held to: the host's, or AVX2 (8 lanes)."""

_SYMBOLS = {"cpu": "_Z19jit_llvm_target_cpuv", "features": "_Z24jit_llvm_target_featuresv",
            "width": "_Z21jit_llvm_vector_widthv", "set": "_Z19jit_llvm_set_targetPKcS0_j"}


def _core():
    """Dr.Jit's core library (its LLVM target functions are not in the Python API)."""
    lib = ctypes.CDLL(os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so"))
    f = {k: getattr(lib, v, None) for k, v in _SYMBOLS.items()}
    if None in f.values():
        return None
    f["cpu"].restype = f["features"].restype = ctypes.c_char_p
    f["width"].restype = ctypes.c_uint32
    f["set"].argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32]
    return f


def _isa(features: str) -> str:
    on = {x[1:] for x in features.split(",") if x.startswith("+")}
    for name, flag in (("avx512", "avx512f"), ("avx2", "avx2"), ("avx", "avx"), ("sse4.2", "sse4.2")):
        if flag in on:
            return name
    return "other"


def host_isa() -> str | None:
    """The widest of ISAS' vector instruction sets this CPU has (from /proc/cpuinfo)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        return None
    return _isa(",".join("+" + x.replace("_", ".") for x in flags))


def llvm_target() -> dict | None:
    """{cpu, isa, vector_width, host_isa, embree} of the LLVM backend's code, or None where
    this Dr.Jit build does not say (or the backend is not initialised); ``embree`` is what
    embree_config() reports, else "native"."""
    f = _core()
    if f is None or not f["width"]():
        return None
    features = (f["features"]() or b"").decode()
    return {"cpu": (f["cpu"]() or b"").decode(), "isa": _isa(features), "vector_width": int(f["width"]()),
            "host_isa": host_isa(), "embree": embree_config() or "native"}


def restrict_llvm(isa: str) -> dict:
    """Hold the LLVM backend to ``isa`` (see ISAS) for every kernel compiled from now on and
    return llvm_target(). Call after the backend is initialised (Mitsuba's variant set) and
    before the first kernel: kernels compiled before keep their code. ``avx2`` keeps the host
    CPU's tuning and turns every AVX-512 feature off, at 8 lanes."""
    if isa not in ISAS:
        raise ValueError(f"instruction set {isa!r} is not one of {', '.join(ISAS)}")
    f = _core()
    if f is None:
        raise RuntimeError("this Dr.Jit build does not expose its LLVM target (jit_llvm_set_target)")
    dr.zeros(dr.llvm.Float, 1)                  # makes sure the backend is initialised
    if isa != "native":
        features = (f["features"]() or b"").decode().split(",")
        if "+avx2" not in features:
            raise RuntimeError(f"this CPU has no AVX2; its LLVM features: {','.join(features)}")
        narrowed = ["-" + x[1:] if x.startswith("+") and x[1:].startswith(("avx512", "evex512", "avx10"))
                    else x for x in features]
        f["set"](f["cpu"](), ",".join(narrowed).encode(), 8)
    return llvm_target()


def embree_config() -> str | None:
    """The configuration tools/embree_config.c added to Mitsuba's Embree device (for example
    ``max_isa=avx2``), or None where it is not preloaded or Embree not yet started."""
    try:
        f = ctypes.CDLL(None).travlab_embree_config
    except AttributeError:
        return None
    f.restype = ctypes.c_char_p
    value = f()
    return value.decode() if value else None
