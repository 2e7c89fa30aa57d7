"""Camera rays made more coherent: travlab against Mitsuba's Embree on a scene's Morton-ordered
camera rays, on the same count of rays taken from a small tile of them repeated (the memory
footprint of a few paths), and on one ray repeated (every SIMD packet of identical rays).

    python tools/coherence_probe.py sibenik crytek_sponza --res 512x384 --builder dsbvh+treelet \\
        --configs auto --rounds 5 --out results/llvm/coherence_probe.json

A tile's rays cost what they cost (travlab's counters per ray are in each row), so compare the
ratio rather than the rates: if it barely moves from the image to the tile, the gap is not the
memory footprint; what Embree gains on identical rays is what its packets share (one traversal
decision and node fetch for the SIMD lanes' rays). Each ray set is timed for travlab and Embree
in turn, ``--rounds`` times (``--repeats`` launches a round), medians.
"""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

#: the ray sets: (name, pixel indices of the Morton-ordered camera rays for each of n rays)
SETS = (("image", lambda n, tile: np.arange(n)),
        ("tile repeated", lambda n, tile: n // 2 + np.arange(n) % tile),
        ("one ray repeated", lambda n, tile: np.full(n, n // 2)))


def probe(ref, opts, configs, rounds: int, tile: int, log=print) -> list[dict]:
    import drjit as dr
    import mitsuba as mi
    from travlab.drjit_kernels import Rays
    from travlab.drjit_kernels.config import parse_config_spec
    from travlab.plugin.bench import Timing, _NullProgress, prepare_scene
    from travlab.plugin.intersectors import MitsubaIntersector, TravlabIntersector

    setup = prepare_scene(ref, opts, _NullProgress())
    camera = setup.sets["primary"][0]
    o, d, tmax = (np.array(x) for x in (camera.o, camera.d, camera.tmax))
    n = tmax.shape[0]
    rows = []
    for name, pick in SETS:
        idx = pick(n, tile)
        rays = Rays(mi.Point3f(*[mi.Float(o[k][idx]) for k in range(3)]),
                    mi.Vector3f(*[mi.Float(d[k][idx]) for k in range(3)]),
                    dr.zeros(mi.Float, n), mi.Float(tmax[idx])).eval()
        timings = {"mitsuba": Timing(MitsubaIntersector(setup.data, coherent=True), [rays], False, opts)}
        for spec in configs:
            timings[spec] = Timing(TravlabIntersector(setup.data, parse_config_spec(spec, "primary")), [rays], False,
                                   opts)
        for _ in range(rounds):
            for t in timings.values():
                t.round()
        results = {k: t.result() for k, t in timings.items()}
        embree_ms, embree_hits = results.pop("mitsuba")
        for spec, (ms, hits) in results.items():
            agree = float(np.mean(hits[0]["hit"] == embree_hits[0]["hit"]))
            timing = timings[spec]
            work = {k: float(np.mean(np.array(v))) for k, v in timing.inter.counters(timing.prepared[0], False).items()}
            row = {"scene": ref.name, "rays": name, "count": n, "tile": tile if name == "tile repeated" else None,
                   "config": spec, "mrays_per_s": n / ms / 1e3, "mitsuba_mrays_per_s": n / embree_ms / 1e3,
                   "ratio": embree_ms / ms, "hit_agreement": agree,
                   **{f"{k}_per_ray": v for k, v in work.items()}}
            rows.append(row)
            log(f"{ref.name:14s} {name:17s} {spec:12s} travlab {row['mrays_per_s']:6.1f} MRays/s, "
                f"Embree {row['mitsuba_mrays_per_s']:6.1f}, ratio {row['ratio']:.2f}, hits agree {agree:.4f}, "
                f"{work['inner_nodes']:.1f} nodes / {work['triangle_tests']:.1f} triangles a ray")
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scenes", nargs="+")
    p.add_argument("--res", default="512x384")
    p.add_argument("--builder", default="sah")
    p.add_argument("--configs", default="auto")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--tile", type=int, default=64, help="rays of the repeated tile (default 64)")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    from travlab.drjit_kernels.cpu_target import llvm_target
    from travlab.drjit_kernels.device import device_name
    from travlab.plugin.bench import BenchOptions
    from travlab.plugin.cli_args import resolution
    from travlab.plugin.atomic_file import write_json
    from travlab.scenes.search import resolve

    opts = BenchOptions(resolution=resolution(args.res), ray_types=("primary",), builder=args.builder,
                        repeats=args.repeats, warmup=1)
    rows = []
    for ref in [resolve(name) for name in args.scenes]:
        rows += probe(ref, opts, [c for c in args.configs.split(",") if c], args.rounds, args.tile)
    if args.out:
        doc = {"what": __doc__.split("\n\n")[0].replace("\n", " "), "device": device_name("llvm_ad_rgb"),
               "cpu_target": llvm_target(), "date": datetime.datetime.now(datetime.timezone.utc).isoformat(
                   timespec="seconds"), "options": vars(args) | {"out": str(args.out)}, "rows": rows}
        write_json(args.out, doc)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
