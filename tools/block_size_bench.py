"""How Dr.Jit's LLVM work units (blocks) share a trace among the CPU's threads, for travlab's
kernels and for Mitsuba's Embree alike: the same rays timed at several block sizes, in turn.

    python tools/block_size_bench.py sibenik crytek_sponza --rays primary --res 512x384 \\
        --configs auto --block-sizes 0,4096,1024,256 --rounds 3 --out results/llvm/block_size.json

Dr.Jit splits a launch of n lanes into work units for its thread pool: one SIMD packet each
while there are fewer packets than threads, then exactly one contiguous block per thread up to
2 x 16384 x threads lanes, then blocks of 16384 lanes (drjit-core, LLVMThreadState::launch).
A camera-ray launch of packets of 4 on 16 threads (49152 lanes at 512x384) is therefore one
block per thread, and a trace takes as long as its costliest stretch of the image. A block
size given here (a power of two, at least the vector width; 0: Dr.Jit's default) is set for
every kernel of a measurement, Mitsuba's included, so each row compares like with like; the
file has every intersector at every block size (MRays/s and hits), and the ratios to Mitsuba
at its default (the first size, where that is 0).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))


def block_size_api():
    """(get, set) of Dr.Jit's LLVM block size (not in its Python API)."""
    import drjit as dr
    lib = ctypes.CDLL(os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so"))
    get, put = lib._Z19jit_llvm_block_sizev, lib._Z23jit_llvm_set_block_sizej
    get.restype, put.argtypes = ctypes.c_uint32, [ctypes.c_uint32]
    return get, put


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scenes", nargs="+")
    p.add_argument("--rays", default="primary")
    p.add_argument("--configs", default="auto")
    p.add_argument("--res", default="512x384")
    p.add_argument("--spp2", type=int, default=8)
    p.add_argument("--builder", default="sah")
    p.add_argument("--block-sizes", default="0,4096,1024,256")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)

    import drjit as dr
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    from travlab.drjit_kernels.config import parse_config_spec
    from travlab.drjit_kernels.cpu_target import llvm_target
    from travlab.plugin import bench as B
    from travlab.plugin.cli_args import resolution
    from travlab.plugin.intersectors import MitsubaIntersector, TravlabIntersector
    from travlab.scenes.search import resolve

    import datetime
    date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    get, put = block_size_api()
    default = int(get())
    sizes = [int(s) for s in args.block_sizes.split(",")]
    for s in sizes:
        if s and (s & (s - 1) or s < B.simd_width()):
            raise SystemExit(f"--block-sizes: {s} is not 0 or a power of two >= the vector width {B.simd_width()}")
    rows = []
    for scene in args.scenes:
        for ray_type in args.rays.split(","):
            opts = B.BenchOptions(ray_types=(ray_type,), configs=tuple(args.configs.split(",")),
                                  resolution=resolution(args.res), spp2=args.spp2, builder=args.builder,
                                  repeats=args.repeats)
            setup = B.prepare_scene(resolve(scene), opts, B._NullProgress())
            batches, any_hit = setup.sets[ray_type], ray_type == "ao"
            n = sum(len(b) for b in batches)
            inters = {"mitsuba": MitsubaIntersector(setup.data, coherent=ray_type == "primary")}
            for spec in opts.configs:
                inters[spec] = TravlabIntersector(setup.data, parse_config_spec(spec, ray_type))
            timings = {(k, s): B.Timing(i, batches, any_hit, opts) for k, i in inters.items() for s in sizes}
            for r in range(args.rounds):
                for s in sizes:
                    put(s or default)
                    for k in inters:
                        timings[k, s].round()
                    put(default)
                print(f"{scene} {ray_type}: round {r + 1} of {args.rounds}", flush=True)
            mrays = {key: n / (statistics.median(t.samples) * 1e3) for key, t in timings.items()}
            hits = {key: int(sum(h["hit"].sum() for h in t.result()[1])) for key, t in timings.items()}
            for s in sizes:
                for k in opts.configs:
                    row = {"scene": scene, "ray_type": ray_type, "config": k, "rays": n,
                           "block_size": s or default, "dr_default": s == 0,
                           "mrays_per_s": mrays[k, s], "mitsuba_mrays_per_s": mrays["mitsuba", s],
                           "mitsuba_default_mrays_per_s": mrays["mitsuba", sizes[0]] if sizes[0] == 0 else None,
                           "hits": hits[k, s], "mitsuba_hits": hits["mitsuba", s]}
                    row["ratio"] = row["mrays_per_s"] / row["mitsuba_mrays_per_s"]
                    if row["mitsuba_default_mrays_per_s"]:
                        row["ratio_to_mitsuba_default"] = row["mrays_per_s"] / row["mitsuba_default_mrays_per_s"]
                    rows.append(row)
                    print(f"{scene:14s} {ray_type:8s} {k:10s} block {s or default:6d}: travlab {row['mrays_per_s']:7.2f} "
                          f"Mitsuba {row['mitsuba_mrays_per_s']:7.2f} ratio {row['ratio']:.3f}"
                          + (f" (to Mitsuba at Dr.Jit's default {row['ratio_to_mitsuba_default']:.3f})"
                             if "ratio_to_mitsuba_default" in row else ""), flush=True)
    if args.out:
        from travlab.drjit_kernels.device import device_name
        doc = {"what": __doc__.split("\n\n")[0], "device": device_name("llvm_ad_rgb"), "date": date,
               "mitsuba_version": mi.__version__, "drjit_version": dr.__version__, "threads": dr.thread_count(),
               "cpu_target": llvm_target(), "dr_default_block_size": default, "options": vars(args) | {"out": args.out.name},
               "rows": rows}
        args.out.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
