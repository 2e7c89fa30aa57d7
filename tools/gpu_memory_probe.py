"""On the GPU machine: free CUDA memory (cuMemGetInfo) after a device build, then after
gc.collect(), after each dr.sync_thread() + dr.flush_malloc_cache(), and after a pause, with the
live JIT variables' footprint (dr.whos) and Dr.Jit's peak (malloc_watermark), to see what
holds the memory that memory._check saw missing when it refused a second 20M-triangle dsbvh
build in one process. Each build runs with the memory checks on.
    PYTHONPATH=...:src:. python3 tools/gpu_memory_probe.py [SCENE] [BUILDER]"""
import gc
import sys
import time

sys.path[:0] = ["src", "."]
from travlab import plugin

plugin.use_variant("cuda_ad_rgb")
import drjit as dr
import mitsuba as mi

from travlab import drjit_kernels as dk
from travlab.drjit_kernels import memory
from travlab.plugin.builders_report import scene_mesh


def gib(n):
    return f"{n / 2**30:.2f}" if n is not None else "?"


def report(label):
    whos = dr.whos(True) or ""
    tail = [line for line in whos.splitlines() if line.strip()][-3:]
    print(f"  {label:28s} free {gib(memory._cuda_free())} GiB, watermark "
          f"{gib(dr.detail.malloc_watermark(dr.JitBackend.CUDA))} GiB | " + " / ".join(tail), flush=True)


scene = sys.argv[1] if len(sys.argv) > 1 else "hall:5M"
builder = sys.argv[2] if len(sys.argv) > 2 else "dsbvh"
ref, v, f = scene_mesh(scene, mi.variant())
n = int(f.shape[0])
print(scene, builder, "triangles", n, "device estimate", gib(memory.device_build_bytes(n, builder)[1]), "GiB")
report("loaded")
for k in range(2):
    t0 = time.time()
    try:
        bvh = dk.build(v, f, builder=builder, cache=False)
        print(f"build {k}: {time.time() - t0:.1f} s", flush=True)
    except MemoryError as e:
        print(f"build {k}: refused: {e}", flush=True)
    report("after build")
    gc.collect()
    report("after gc.collect")
    dr.flush_malloc_cache()
    report("after flush (as _check)")
    for j in range(2):
        dr.sync_thread()
        dr.flush_malloc_cache()
        report(f"after sync+flush {j + 1}")
    time.sleep(1.0)
    dr.flush_malloc_cache()
    report("after 1 s pause + flush")
