"""What stream compaction could save the per-ray kernel on the CPU, from the loop iterations
each ray really takes: an upper bound, before the compaction's own costs.

    python tools/compaction_bound.py sibenik crytek_sponza --rays ao,diffuse --res 512x384 \\
        --spp2 8 --builder dsbvh+treelet --out results/llvm/compaction_bound.json

A SIMD packet of W lanes (the LLVM target's width) runs its loop until its slowest ray is
done, so it pays W x max(iterations) for sum(iterations) of work (bench.work_counters' SIMD
efficiency). Stream traversal (Barringer & Akenine-Moeller 2014) stops the kernel after K
iterations, compacts the rays still running (dr.compress keeps their order) and goes on
with full packets. For cuts K1 < K2 < ..., this prints the packet iterations that would
remain, as a share of today's, and the share of rays whose state (stack included) would
have to be written out and read back at each cut: the costs the bound leaves out.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

#: the cuts tried: one, two and three relaunches.
CUTS = ((6,), (8,), (10,), (12,), (16,), (20,), (8, 16), (10, 20), (6, 12, 18), (8, 16, 24))


def packet_slots(it: np.ndarray, width: int) -> int:
    """Lane-iterations a kernel pays for rays taking ``it`` iterations, ``width`` to a packet."""
    n = len(it) // width * width
    rest = it[n:]
    full = it[:n].reshape(-1, width).max(axis=1).sum() * width
    return int(full + (rest.max() * width if len(rest) else 0))


def with_cuts(it: np.ndarray, cuts, width: int) -> tuple[int, list[float]]:
    """(lane-iterations, share of rays carried over at each cut) with relaunches at ``cuts``."""
    total, done, carried, left = 0, 0, [], it
    for cut in (*cuts, None):
        if cut is None:
            total += packet_slots(left, width)
            break
        step = cut - done
        total += packet_slots(np.minimum(left, step), width)
        left = left[left > step] - step
        carried.append(len(left) / len(it))
        done = cut
    return total, carried


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scenes", nargs="+")
    p.add_argument("--rays", default="ao,diffuse")
    p.add_argument("--config", default="auto")
    p.add_argument("--res", default="512x384")
    p.add_argument("--spp2", type=int, default=8)
    p.add_argument("--builder", default="sah")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)

    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    from travlab.drjit_kernels.config import parse_config_spec
    from travlab.plugin import bench as B
    from travlab.plugin.cli_args import resolution
    from travlab.plugin.intersectors import TravlabIntersector
    from travlab.scenes.search import resolve

    width = B.simd_width()
    rows = []
    for scene in args.scenes:
        for ray_type in args.rays.split(","):
            opts = B.BenchOptions(ray_types=(ray_type,), configs=(args.config,), resolution=resolution(args.res),
                                  spp2=args.spp2, builder=args.builder)
            setup = B.prepare_scene(resolve(scene), opts, B._NullProgress())
            cfg = parse_config_spec(args.config, ray_type)
            inter = TravlabIntersector(setup.data, cfg)
            it = np.concatenate([np.array(inter.counters(inter.prepare(b), ray_type == "ao")["iterations"], np.int64)
                                 for b in setup.sets[ray_type]])
            base = packet_slots(it, width)
            row = {"scene": scene, "ray_type": ray_type, "rays": len(it), "mean_iterations": float(it.mean()),
                   "simd_efficiency": float(it.sum() / base), "cuts": []}
            for cuts in CUTS:
                total, carried = with_cuts(it, cuts, width)
                row["cuts"].append({"at": list(cuts), "packet_iterations_share": total / base,
                                    "rays_carried_over": carried})
            best = min(row["cuts"], key=lambda c: c["packet_iterations_share"])
            print(f"{scene} {ray_type}: SIMD efficiency {row['simd_efficiency']:.3f}; best cuts {best['at']}: "
                  f"{best['packet_iterations_share']:.3f} of today's packet iterations, carrying "
                  f"{', '.join(f'{c:.0%}' for c in best['rays_carried_over'])} of the rays over")
            rows.append(row)
    if args.out:
        from travlab.drjit_kernels.cpu_target import llvm_target
        doc = {"what": __doc__.split("\n\n")[0], "simd_width": width, "config": args.config,
               "builder": args.builder, "resolution": args.res, "spp2": args.spp2,
               "cpu_target": llvm_target(), "rows": rows}
        args.out.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
