"""Measure the host memory the BVH builders and the bvh2 packer need, to set the
coefficients of drjit_kernels/memory.py.

    .venv/bin/python tools/memory_coefficients.py [SCENE_XML ...] [--soup N ...]

For each mesh and builder: the tracemalloc peak of the build (numpy reports its
allocations to tracemalloc) in bytes per input triangle, and the peak of
bvh2's ``pack_arrays`` and of cwbvh8's collapse and ``pack_arrays`` in bytes per triangle
reference. Prints one line per run.
"""

from __future__ import annotations

import argparse
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from travlab.drjit_kernels.build import BUILDERS  # noqa: E402
from travlab.drjit_kernels.build.collapse_wide import collapse_to_wide  # noqa: E402
from travlab.drjit_kernels.layout import cwbvh8  # noqa: E402
from travlab.drjit_kernels.layout.bvh2 import pack_arrays  # noqa: E402


def soup(n, seed=0, size=0.05):
    rng = np.random.default_rng(seed)
    c = rng.random((n, 1, 3))
    v = (c + (rng.random((n, 3, 3)) - 0.5) * size).astype(np.float32).reshape(-1, 3)
    return v, np.arange(3 * n, dtype=np.uint32).reshape(-1, 3)


def scene_mesh(xml):
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    from travlab.plugin.scene_triangles import scene_triangles
    s = scene_triangles(str(xml))
    return s.vertices, s.faces


def peak(fn, *args):
    tracemalloc.start()
    t0 = time.perf_counter()
    out = fn(*args)
    seconds = time.perf_counter() - t0
    _, top = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return out, top, seconds


def main():
    p = argparse.ArgumentParser()
    p.add_argument("scenes", nargs="*")
    p.add_argument("--soup", type=int, nargs="*", default=[])
    p.add_argument("--builders", default=",".join(BUILDERS))
    args = p.parse_args()
    meshes = [(f"soup{n}", lambda n=n: soup(n)) for n in args.soup]
    meshes += [(Path(x).parent.name, lambda x=x: scene_mesh(x)) for x in args.scenes]
    for name, make in meshes:
        v, f = make()
        n = len(f)
        for builder in args.builders.split(","):
            bvh, top, seconds = peak(BUILDERS[builder], v, f)
            refs = len(bvh.prim_index)
            _, ptop, _ = peak(pack_arrays, bvh, v, f)
            wide = lambda: cwbvh8.pack_arrays(collapse_to_wide(bvh, width=cwbvh8.WIDTH, max_leaf=cwbvh8.MAX_LEAF,
                                                               vertices=v, faces=f), v, f)
            _, wtop, _ = peak(wide)
            print(f"{name:14s} {builder:6s} triangles {n:9d} build {top / n:7.1f} B/triangle "
                  f"({top / 2**20:8.1f} MiB, {seconds:6.1f} s) references {refs / n:5.2f}/triangle "
                  f"pack bvh2 {ptop / max(refs, 1):6.1f}, cwbvh8 {wtop / max(refs, 1):6.1f} B/reference", flush=True)


if __name__ == "__main__":
    main()
