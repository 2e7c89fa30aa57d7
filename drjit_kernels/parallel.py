"""Row-parallel numpy on the host's cores: numpy releases the GIL inside its loops, so threads
working on disjoint row ranges of the same arrays run in parallel, without copies."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

MAX_WORKERS = 8
"""Threads at most (each chunk's temporaries are sized for a core's cache: memory.PACK_CHUNK_BYTES)."""


def cores() -> int:
    """CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def over_rows(m: int, chunk: int, fn) -> None:
    """``fn(part)`` for the consecutive row slices of at most ``chunk`` rows that cover range(m),
    on up to MAX_WORKERS threads (in this thread when there is one slice)."""
    parts = [slice(i, min(i + chunk, m)) for i in range(0, m, chunk)]
    if len(parts) <= 1:
        for part in parts:
            fn(part)
        return
    with ThreadPoolExecutor(max_workers=min(MAX_WORKERS, cores())) as pool:
        list(pool.map(fn, parts))
