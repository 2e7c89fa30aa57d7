"""Memory estimates for builds, packs and traces, checked against what the machine has
before the work starts, so that a job too big stops with a clear message instead of
being killed by the kernel's OOM killer or failing inside a CUDA allocation.

Host needs were measured with ``tools/memory_coefficients.py`` (tracemalloc peaks, which
include numpy's allocations) on random soups of 1k to 300k triangles and on sibenik,
crytek_sponza and bunny:

    builder  peak bytes per input triangle        coefficient used
    sah      357 - 651 (1,800 at 1k: fixed cost)  900
    sweep    331 - 509                            550
    sbvh     409 - 1,083 (1.38 references/tri)    1,500
    pack     425 - 479 per triangle reference     550 (bvh2 425, cwbvh8's collapse and
                                                  pack 456 - 479, on a soup of 1M)

plus FIXED_BYTES for the interpreter's working set (and for a pack PACK_CHUNK_BYTES, the
temporaries of its record workers). The device builders (lbvh, ploc, dsbvh) hold
their arrays on the active backend's device and the finished tree on the host: peak
resident growth on LLVM, where both are host memory, was 356 (lbvh) and 456 (ploc) bytes
per triangle on a random soup of 1M triangles (single-triangle leaves: the most nodes), and
2,020 (dsbvh, 1.07 references per triangle) to 2,417 (dsbvh+treelet, 1.87: near its default
budget of 2) on denser soups of 1M;
DEVICE_BUILD_BYTES_PER_TRIANGLE splits a rounded-up figure into the host's and the
device's share. Device bytes of a pack are the
exact sizes of the bvh2 buffers. A trace of N rays holds the ray buffers (32 B a ray),
their canonical copies (33 B), the kernel's output (8 B) and the hits (17 B), with
``stats`` four more UInt32 counters and their copies (32 B): TRACE_BYTES_PER_RAY rounds
that up (peak resident growth measured on LLVM for 4M rays: 80 B a ray, 97 with stats).

Available memory: the host's is MemAvailable of /proc/meminfo, lowered to the room
left under a cgroup memory limit; the CUDA device's is cuMemGetInfo's free memory
(after handing Dr.Jit's allocation cache back to the driver when that is short). On the LLVM backend the
"device" is the host. ``TRAVLAB_MEMORY_LIMIT`` (bytes, or with a unit: 512M, 2G, 1.5GiB)
replaces every measured amount, to force the error in tests or to go past an estimate
known to be pessimistic; ``off`` turns the checks off.
"""

from __future__ import annotations

import ctypes
import os
import re

BUILD_BYTES_PER_TRIANGLE = {"sah": 900, "sweep": 550, "sbvh": 1500}
DEVICE_BUILD_BYTES_PER_TRIANGLE = {"lbvh": (150, 350), "ploc": (150, 450), "dsbvh": (300, 2200)}   # (host, device)
#: the packs' host peak (tools/memory_coefficients.py, tracemalloc, a 1M-triangle soup): bvh2's
#: pack_arrays 425 B, cwbvh8's collapse and pack_arrays 456 (binned SAH) to 479 (PLOC) per reference.
PACK_HOST_BYTES_PER_REFERENCE = 550
#: layout/woop.triangle_records' workers: up to 8 chunks in flight, 24 MiB of temporaries each.
PACK_CHUNK_BYTES = 8 * (24 << 20)
FIXED_BYTES = 64 << 20
TRACE_BYTES_PER_RAY = 128
TRACE_STATS_BYTES_PER_RAY = 32

ENV = "TRAVLAB_MEMORY_LIMIT"
_UNITS = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}


class InsufficientMemoryError(MemoryError):
    """The work would need more memory than is available (``needed``, ``available`` in
    bytes, ``where`` is 'host' or 'device')."""

    def __init__(self, message, needed: int, available: int, where: str):
        super().__init__(message)
        self.needed, self.available, self.where = needed, available, where


def parse_bytes(text: str) -> int:
    """'123', '512M', '2G', '1.5GiB', '2 GB' -> bytes (units are powers of 1024)."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:e[+-]?[0-9]+)?)\s*([kmgt]?)(?:i?b)?\s*", str(text), re.I)
    if not m:
        raise ValueError(f"{ENV}={text!r}: expected a number of bytes, optionally with a unit "
                         f"(K, M, G, T), e.g. 2G, or 'off'")
    return int(float(m.group(1)) * _UNITS[m.group(2).lower()])


def format_bytes(n: float) -> str:
    for unit, size in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if abs(n) >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} B"


def _override():
    """(bytes, source) from TRAVLAB_MEMORY_LIMIT; (None, 'off') when off; None when unset."""
    text = os.environ.get(ENV, "").strip()
    if not text:
        return None
    if text.lower() in ("off", "none", "no"):
        return None, "off"
    return parse_bytes(text), f"{ENV}={text}"


def _read(path):
    try:
        with open(path) as f:
            return f.read()
    except OSError:
        return None


def _cgroup_room():
    """Bytes left under the tightest cgroup memory limit of this process, or None."""
    rooms = []
    text = _read("/proc/self/cgroup") or ""
    for line in text.splitlines():
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, path = parts
        path = path.lstrip("/")
        if controllers == "":                         # cgroup v2
            bases = [os.path.join("/sys/fs/cgroup", path), "/sys/fs/cgroup"]
            names = ("memory.max", "memory.current", "inactive_file")
        elif "memory" in controllers.split(","):      # cgroup v1
            bases = [os.path.join("/sys/fs/cgroup/memory", path), "/sys/fs/cgroup/memory"]
            names = ("memory.limit_in_bytes", "memory.usage_in_bytes", "total_inactive_file")
        else:
            continue
        for base in bases:
            limit, usage = _read(os.path.join(base, names[0])), _read(os.path.join(base, names[1]))
            if limit is None or usage is None or limit.strip() == "max":
                continue
            try:
                limit, usage = int(limit), int(usage)
            except ValueError:
                continue
            if limit >= 1 << 60:
                continue
            stat = _read(os.path.join(base, "memory.stat")) or ""
            inactive = next((int(x.split()[1]) for x in stat.splitlines() if x.startswith(names[2] + " ")), 0)
            rooms.append(max(limit - usage + inactive, 0))
            break
    return min(rooms) if rooms else None


def host_available():
    """(bytes or None, where the number comes from) for host memory."""
    forced = _override()
    if forced is not None:
        return forced
    avail, source = None, None
    for line in (_read("/proc/meminfo") or "").splitlines():
        if line.startswith("MemAvailable:"):
            avail, source = int(line.split()[1]) * 1024, "MemAvailable in /proc/meminfo"
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
            source = "free physical pages (sysconf)"
        except (ValueError, OSError, AttributeError):
            pass
    room = _cgroup_room()
    if room is not None and (avail is None or room < avail):
        avail, source = room, "room under this process's cgroup memory limit"
    return avail, source


def _cuda_free():
    """Free bytes on the CUDA device Dr.Jit uses, through the driver API, or None."""
    try:
        lib = ctypes.CDLL("libcuda.so.1")
    except OSError:
        return None
    dev, ctx = ctypes.c_int(0), ctypes.c_void_p()
    free, total = ctypes.c_size_t(0), ctypes.c_size_t(0)
    release = getattr(lib, "cuDevicePrimaryCtxRelease_v2", None) or lib.cuDevicePrimaryCtxRelease
    # Dr.Jit runs on device 0 (of CUDA_VISIBLE_DEVICES) in its primary context: retain that one.
    if lib.cuInit(0) != 0 or lib.cuDeviceGet(ctypes.byref(dev), 0) != 0:
        return None
    if lib.cuDevicePrimaryCtxRetain(ctypes.byref(ctx), dev) != 0:
        return None
    try:
        if lib.cuCtxPushCurrent_v2(ctx) != 0:
            return None
        try:
            ok = lib.cuMemGetInfo_v2(ctypes.byref(free), ctypes.byref(total)) == 0
        finally:
            lib.cuCtxPopCurrent_v2(ctypes.byref(ctypes.c_void_p()))
    finally:
        release(dev)
    return free.value if ok else None


def device_available(backend: str | None = None):
    """(bytes or None, source) for the active backend's device memory (LLVM: the host's)."""
    if backend is None:
        from .backend import backend as active
        backend = active().name
    if backend != "cuda":
        return host_available()
    forced = _override()
    if forced is not None:
        return forced
    return _cuda_free(), "free memory of the CUDA device (cuMemGetInfo)"


def release_cached_device_memory():
    """Hand the blocks Dr.Jit keeps for reuse back to the CUDA driver, so that cuMemGetInfo
    counts them as free. One flush is not enough: it frees the cache's blocks asynchronously,
    and the driver sees them only after a sync and a second flush (measured on an H200 after a
    20M-triangle dsbvh build: free 92.7 GiB after the flush, 138.8 after sync + flush;
    results/cuda/memory_probe_hall20M.txt)."""
    import drjit as dr
    for _ in range(2):
        dr.sync_thread()
        dr.flush_malloc_cache()


def _check(needed: int, where: str, what: str, advice, backend: str | None = None):
    """Raise InsufficientMemoryError unless ``needed`` bytes fit; ``advice`` is a sentence, or a
    function of the available bytes giving one."""
    avail, source = host_available() if where == "host" else device_available(backend)
    if avail is None or needed <= avail:
        return
    if where == "device" and source.startswith("free memory"):
        release_cached_device_memory()
        avail, source = device_available(backend)
        if avail is None or needed <= avail:
            return
    place = "host memory" if where == "host" else "device memory"
    advice = advice(avail) if callable(advice) else advice
    raise InsufficientMemoryError(
        f"{what} needs about {format_bytes(needed)} of {place}, but only {format_bytes(avail)} is "
        f"available ({source}). {advice}; or set {ENV} to override this check (e.g. {ENV}=off).",
        needed, avail, where)


def build_bytes(n_triangles: int, builder: str) -> int:
    """Estimated peak host bytes of building a BVH over ``n_triangles`` with a host
    ``builder`` (a device builder: its host and device bytes together)."""
    if builder in DEVICE_BUILD_BYTES_PER_TRIANGLE:
        return sum(device_build_bytes(n_triangles, builder))
    per = BUILD_BYTES_PER_TRIANGLE.get(builder, max(BUILD_BYTES_PER_TRIANGLE.values()))
    return FIXED_BYTES + per * int(n_triangles)


def device_build_bytes(n_triangles: int, builder: str):
    """(host bytes, device bytes) of building over ``n_triangles`` with a device builder."""
    host, device = DEVICE_BUILD_BYTES_PER_TRIANGLE[builder]
    return FIXED_BYTES + host * int(n_triangles), device * int(n_triangles)


def check_build_memory(n_triangles: int, builder: str, backend: str | None = None):
    """Raise InsufficientMemoryError if building over ``n_triangles`` may not fit: in host
    memory, and for a device builder on CUDA in device memory as well."""
    builders = sorted(set(BUILD_BYTES_PER_TRIANGLE) | set(DEVICE_BUILD_BYTES_PER_TRIANGLE),
                      key=lambda b: build_bytes(n_triangles, b))

    def advice(avail):
        fit = [f"'{b}' (about {format_bytes(build_bytes(n_triangles, b))})"
               for b in builders if b != builder and build_bytes(n_triangles, b) <= avail]
        return "Use a smaller scene" + (f", or another builder: {', '.join(fit)}" if fit else "")
    what = (f"building a BVH over {n_triangles:,} triangle{'s' if n_triangles != 1 else ''} with the "
            f"'{builder}' builder")
    if builder not in DEVICE_BUILD_BYTES_PER_TRIANGLE:
        _check(build_bytes(n_triangles, builder), "host", what, advice)
        return
    if backend is None:
        from .backend import backend as active
        backend = active().name
    host, device = device_build_bytes(n_triangles, builder)
    if backend != "cuda":
        _check(host + device, "host", what, advice, backend)
    else:
        _check(host, "host", what, advice, backend)
        _check(device, "device", what, "Use a smaller scene, or a host builder ('sah', 'sweep')", backend)


def bvh2_bytes(bvh):
    """(host bytes, device bytes) of packing ``bvh`` in the bvh2 layout: pack_arrays' peak and
    the exact buffer sizes (nodes 64 B, Woop and vertex records 16 B per float4 slot each,
    tri_index 4 B per slot)."""
    import numpy as np
    refs = int(bvh.prim_index.shape[0])
    leaves = bvh.left < 0
    slots = int(3 * refs + np.count_nonzero(leaves) + 1)
    inner = max(int(np.count_nonzero(~leaves)), 1)
    device = 64 * inner + (16 + 16 + 4) * slots
    return FIXED_BYTES + PACK_CHUNK_BYTES + PACK_HOST_BYTES_PER_REFERENCE * refs + device, device


def cwbvh8_bytes(bvh):
    """(host bytes, device bytes) of collapsing ``bvh`` to 8 wide and packing it as cwbvh8:
    an upper bound on the wide nodes (one per two binary nodes, 80 B), Woop and vertex
    records of 48 B each per reference, tri_index 4 B per reference; the host holds the
    collapse's tables (about as much as bvh2's pack) besides."""
    refs = int(bvh.prim_index.shape[0])
    device = 80 * max(bvh.n_nodes // 2, 1) + (48 + 48 + 4) * max(refs, 1)
    return FIXED_BYTES + PACK_CHUNK_BYTES + PACK_HOST_BYTES_PER_REFERENCE * refs + device, device


def check_pack_memory(host_bytes: int, device_bytes: int, what: str, backend: str | None = None):
    """Raise InsufficientMemoryError if a pack needing these bytes may not fit. On LLVM both
    live in host memory."""
    if backend is None:
        from .backend import backend as active
        backend = active().name
    advice = "Use a smaller scene, or free memory (other processes, other packed scenes)"
    if backend != "cuda":
        _check(host_bytes + device_bytes, "host", what, advice, backend)
    else:
        _check(host_bytes, "host", what, advice, backend)
        _check(device_bytes, "device", what, advice, backend)


def trace_bytes(n_rays: int, stats: bool = False) -> int:
    """Estimated device bytes that trace() holds for ``n_rays`` rays."""
    return int(n_rays) * (TRACE_BYTES_PER_RAY + (TRACE_STATS_BYTES_PER_RAY if stats else 0))


def check_trace_memory(n_rays: int, stats: bool = False, extra_bytes: int = 0, backend: str | None = None):
    """Raise InsufficientMemoryError if tracing ``n_rays`` rays (plus ``extra_bytes`` the caller
    holds, e.g. other ray batches) may not fit in device memory."""
    _check(trace_bytes(n_rays, stats) + int(extra_bytes), "device", f"tracing {int(n_rays):,} rays",
           "Trace fewer rays at once: a smaller --res, fewer --spp2 or --samples, or smaller batches",
           backend)


def check_host_memory(needed: int, what: str, advice: str) -> None:
    """Raise InsufficientMemoryError if ``needed`` bytes of host memory for ``what`` may not fit."""
    _check(int(needed), "host", what, advice)
