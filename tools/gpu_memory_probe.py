"""On the GPU machine: free CUDA memory (cuMemGetInfo) after a device build, then after each
dr.sync_thread() + dr.flush_malloc_cache(), to see whether repeated flushes return what Dr.Jit
keeps (the memory check refused a second 20M-triangle dsbvh build in one process; see notes).
    PYTHONPATH=...:src:. python3 tools/gpu_memory_probe.py [SCENE]"""
import sys, time
sys.path[:0] = ["src", "."]
from travlab import plugin
plugin.use_variant("cuda_ad_rgb")
import drjit as dr, mitsuba as mi
from travlab.drjit_kernels.memory import _cuda_free
from travlab.plugin.builders_report import scene_mesh
from travlab import drjit_kernels as dk
G = lambda: f"{_cuda_free() / 2**30:.2f}"
ref, v, f = scene_mesh(sys.argv[1] if len(sys.argv) > 1 else "hall:5M", mi.variant())
print("loaded", G(), flush=True)
for b in ["dsbvh", "dsbvh"]:
    bvh = dk.build(v, f, builder=b, cache=False)
    out = [G()]
    for k in range(3):
        dr.sync_thread(); dr.flush_malloc_cache(); out.append(G())
    time.sleep(0.5); dr.flush_malloc_cache(); out.append(G())
    print(b, "free after build, then after each sync+flush, then after a pause:", out, flush=True)
