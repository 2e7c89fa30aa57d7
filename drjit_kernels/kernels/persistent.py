"""Persistent lanes (Aila & Laine 2009, Sec. 4): fewer lanes than rays, each taking the
next ray from a global counter when its ray is done.

The 2012 Kepler kernel also leaves the traversal loops early to refill once fewer than
60% of a warp's lanes still have work, which needs a warp vote (``__popc(__ballot())``).
Dr.Jit has none, and it cannot read back inside a loop what other lanes atomically wrote,
so here a lane refills at the top of the outer loop, i.e. once the SIMD packet (LLVM) or
warp (CUDA) it belongs to has left both inner loops.
"""

from __future__ import annotations

import ctypes

import drjit as dr

from ..backend import backend
from .ray_box import inverse_direction
from .triangle import ray_setup

#: lanes per LLVM worker thread: Dr.Jit splits LLVM kernels into blocks of this size.
LLVM_LANES_PER_THREAD = 16384
#: resident threads per CUDA streaming multiprocessor (sm_70 .. sm_90).
CUDA_THREADS_PER_SM = 2048


def _cuda_sm_count() -> int:
    try:
        lib = ctypes.CDLL("libcuda.so.1")
        count = ctypes.c_int(0)
        lib.cuInit(0)
        dev = ctypes.c_int(0)
        lib.cuDeviceGet(ctypes.byref(dev), 0)
        lib.cuDeviceGetAttribute(ctypes.byref(count), 16, dev)  # MULTIPROCESSOR_COUNT
        if count.value > 0:
            return count.value
    except OSError:
        pass
    return 132


def persistent_lanes(n_rays: int) -> int:
    """As many lanes as the device keeps resident (never more than there are rays)."""
    if backend().name == "cuda":
        lanes = _cuda_sm_count() * CUDA_THREADS_PER_SM
    else:
        lanes = max(1, dr.thread_count()) * LLVM_LANES_PER_THREAD
    return max(1, min(lanes, n_rays))


def ray_constants(o, d, tmin, tmax, valid, triangle_test: str):
    """o, d, tmin, tmax, valid, and what a kernel precomputes per ray: idir, ood and the
    triangle test's setup."""
    idir = inverse_direction(d)
    return o, d, tmin, tmax, valid, idir, o * idir, ray_setup(triangle_test, d)


def load_ray(rays, index, active, triangle_test: str, valid_from_interval: bool = False):
    """ray_constants of ray ``index`` (of ``rays`` = (o, d, tmin, tmax, valid), as
    trace.canonical_rays gives them) for the lanes in ``active``; inactive lanes get an invalid
    ray. ``valid_from_interval``: validity read as ``tmax > tmin`` (canonical rays' invariant)
    instead of from the Bool array, whose gather the LLVM backend emits lane by lane."""
    t = backend()
    o_all, d_all, tmin_all, tmax_all, valid_all = rays
    o = dr.gather(t.Array3f, o_all, index, active)
    d = dr.gather(t.Array3f, d_all, index, active)
    tmin = dr.gather(t.Float, tmin_all, index, active)
    tmax = dr.gather(t.Float, tmax_all, index, active)
    if valid_from_interval:
        valid = (tmax > tmin) & active
    else:
        valid = dr.gather(t.Bool, valid_all, index, active) & active
    d = dr.select(valid, d, t.Array3f(1.0, 1.0, 1.0))
    return ray_constants(o, d, tmin, tmax, valid, triangle_test)
