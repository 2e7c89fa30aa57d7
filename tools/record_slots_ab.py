"""Same-process A/B of the cwbvh8 layout's triangle records as three float4 (48 bytes) and
padded to four (64 bytes, one 16-word packet gather a lane): both packs of each scene's BVH,
timed in turn round after round with Mitsuba on the benchmark's rays, so that a shared
machine's drift reaches all three alike.

    python tools/record_slots_ab.py --rounds 5 --out ab.json -- sibenik crytek_sponza

Writes per scene, ray type and config the median kernel ms of each, their ratios to
Mitsuba's, and whether both packs gave the same hits (triangle ids and hit flags)."""

from __future__ import annotations

import argparse
import datetime
import sys

import mitsuba as mi


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scenes", nargs="+")
    p.add_argument("--variant", default="llvm_ad_rgb")
    p.add_argument("--configs", default="auto,baseline:layout=cwbvh8")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--res", default="512x384")
    p.add_argument("--spp2", type=int, default=8)
    p.add_argument("--builder", default="dsbvh+treelet")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    mi.set_variant(args.variant)
    import numpy as np
    from travlab import scenes
    from travlab.drjit_kernels.config import parse_config_spec
    from travlab.drjit_kernels.device import device_name
    from travlab.drjit_kernels.layout import cwbvh8
    from travlab.plugin.atomic_file import write_json
    from travlab.plugin.bench import BenchOptions, Timing, _NullProgress, llvm_target, prepare_scene
    from travlab.plugin.intersectors import MitsubaIntersector, TravlabIntersector

    specs = args.configs.split(",")
    w, h = (int(x) for x in args.res.split("x"))
    opts = BenchOptions(configs=tuple(specs), resolution=(w, h), spp2=args.spp2, builder=args.builder)
    rows, own = [], cwbvh8.record_slots
    started = datetime.datetime.now(datetime.timezone.utc)
    try:
        for name in args.scenes:
            setup = prepare_scene(scenes.resolve(name), opts, _NullProgress())
            data = setup.data
            for ray_type in ("primary", "ao", "diffuse"):
                batches, any_hit = setup.sets[ray_type], ray_type == "ao"
                n = sum(len(b) for b in batches)
                timings = {None: Timing(MitsubaIntersector(data, coherent=ray_type == "primary"),
                                        batches, any_hit, opts)}
                for spec in specs:
                    cfg = parse_config_spec(spec, ray_type)
                    for slots in (3, 4):
                        cwbvh8.record_slots = lambda backend_name, s=slots: s
                        data.accels.clear()
                        timings[spec, slots] = Timing(TravlabIntersector(data, cfg), batches, any_hit, opts)
                cwbvh8.record_slots = own
                for _ in range(args.rounds):
                    for t in timings.values():
                        t.round()
                res = {k: t.result() for k, t in timings.items()}
                mi_ms = res[None][0]
                for spec in specs:
                    (ms3, h3), (ms4, h4) = res[spec, 3], res[spec, 4]
                    same = all(np.array_equal(a["tri"], b["tri"]) and np.array_equal(a["hit"], b["hit"])
                               for a, b in zip(h3, h4))
                    rows.append({"scene": name, "ray_type": ray_type, "config": spec, "rays": n,
                                 "ms_48B": ms3, "ms_64B": ms4, "ms_mitsuba": mi_ms, "64B/48B": ms3 / ms4,
                                 "x_mitsuba_48B": mi_ms / ms3, "x_mitsuba_64B": mi_ms / ms4,
                                 "same_hits": bool(same)})
                    print(f"{name:14s} {ray_type:8s} {spec:28s} 48B {n / ms3 / 1e3:6.1f} 64B {n / ms4 / 1e3:6.1f} "
                          f"Mitsuba {n / mi_ms / 1e3:6.1f} MRays/s  64B/48B {ms3 / ms4:.3f}  same hits {same}",
                          flush=True)
    finally:
        cwbvh8.record_slots = own
    write_json(args.out, {"what": __doc__.split("\n\n")[0].replace("\n", " "), "variant": args.variant,
                          "device": device_name(args.variant), "date": started.isoformat(timespec="seconds"),
                          **({"cpu_target": llvm_target()} if args.variant.startswith("llvm") else {}),
                          "rounds": args.rounds, "resolution": [w, h], "spp2": args.spp2,
                          "builder": args.builder, "timing": "trace kernels only, median of 3 repeats "
                          "a round over all rounds", "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
