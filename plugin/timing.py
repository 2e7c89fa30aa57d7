"""Kernel times from Dr.Jit's kernel history: only the kernels a call launches."""

from __future__ import annotations

import statistics

import drjit as dr


def kernel_ms(fn, *args, **kwargs):
    """(result, milliseconds) of ``fn``: the summed execution time of the JIT kernels it
    launched (the caller makes sure its inputs were evaluated before)."""
    dr.sync_thread()
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        dr.kernel_history()                      # drop anything recorded before
        out = fn(*args, **kwargs)
        dr.sync_thread()
        history = dr.kernel_history()
    ms = sum(k["execution_time"] for k in history if k["type"] == dr.KernelType.JIT)
    return out, ms


def median_ms(samples) -> float:
    return float(statistics.median(samples))
