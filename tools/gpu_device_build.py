"""On the GPU machine: the device builders (lbvh, ploc, dsbvh, +treelet) and the device secondary
rays on cuda_ad_rgb, checked and timed in one process, written as one JSON document.

    python3 tools/gpu_device_build.py --out OUT.json [--variant cuda_ad_rgb] SCENE...

Checks (recorded, and the exit status is 1 if one fails): every device builder's tree is
valid (tests/checks.check_any) on a random soup with huge triangles, and its closest hits
equal float64 brute force (tests/oracle.unexplained_mismatches); the device secondary rays
and their sorted order equal the host's, bit for bit. Then per scene and builder: build
seconds (kernels compiled beforehand, median of ``--repeats`` uncached builds), SAH cost,
depth. pytest is not needed (the one helper checks.py takes from it is replaced).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import types
from pathlib import Path
from time import perf_counter

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO / "src"), str(REPO), str(REPO / "tests")]

try:
    import pytest  # noqa: F401
except ImportError:
    class _Approx:
        def __init__(self, value, rel=1e-6):
            self.value, self.rel = value, rel

        def __eq__(self, other):
            return math.isclose(other, self.value, rel_tol=self.rel, abs_tol=1e-12)
    sys.modules["pytest"] = types.SimpleNamespace(approx=_Approx)

import numpy as np  # noqa: E402

DEVICE_BUILDERS = ("lbvh", "ploc", "lbvh+treelet", "ploc+treelet", "dsbvh", "dsbvh+treelet")


def checks(echo) -> dict:
    from checks import check_any, random_soup, rays
    from oracle import unexplained_mismatches
    from travlab import drjit_kernels as dk
    from travlab.drjit_kernels.rays.device import secondary_rays_device, sorted_batches_device
    from travlab.drjit_kernels.rays.secondary import secondary_rays, sorted_batches

    out = {}
    v, f = random_soup(6000, seed=3, size=0.08)
    rng = np.random.default_rng(4)
    big = rng.uniform(-1.5, 1.5, (4, 3, 3)).astype(np.float32)
    v = np.concatenate([v, big.reshape(-1, 3)])
    f = np.concatenate([f, len(v) - 12 + np.arange(12, dtype=np.uint32).reshape(-1, 3)])
    o, d = rays(5, 20000, v)
    for b in DEVICE_BUILDERS:
        bvh = dk.build(v, f, builder=b, cache=False)
        try:
            check_any(b, bvh, v, f)
            valid = True
        except AssertionError as e:
            valid = f"invalid: {e}"
        h = dk.trace(dk.pack(bvh), dk.Rays.from_numpy(o, d)).numpy()
        bad = unexplained_mismatches(o, d, 0.0, np.inf, v, f, h["hit"], h["tri"], h["t"])
        out[b] = {"tree_valid": valid, "rays": len(o), "hits": int(h["hit"].sum()),
                  "unexplained_mismatches": int(len(bad)), "sah_cost": bvh.sah_cost}
        echo(f"check {b}: valid={valid} mismatches={len(bad)}")

    p = rng.normal(size=(50000, 3)) * 10 + 1e3
    n = rng.normal(size=(50000, 3))
    view = rng.normal(size=(50000, 3))
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    pix = rng.integers(0, 2 ** 32, 50000, dtype=np.uint64)
    lo, hi = p.min(axis=0), p.max(axis=0)
    ho, hd, _ = secondary_rays(p, n, view, pix, 8, lo, hi)
    do, dd, _ = secondary_rays_device(p, n, view, pix, 8, lo, hi)
    host = sorted_batches(ho, hd, lo, hi)
    dev = sorted_batches_device(do, dd, lo, hi)
    out["secondary_rays"] = {
        "rays": len(ho),
        "origins_differ": int((np.array(do).T != ho).any(axis=1).sum()),
        "directions_differ": int((np.array(dd).T != hd).any(axis=1).sum()),
        "order_differs": int(sum((a != b.numpy()).sum() for a, b in zip(host, dev))),
    }
    echo(f"check secondary rays: {out['secondary_rays']}")
    return out


def timings(scenes, builders, repeats, echo) -> list:
    from travlab import drjit_kernels as dk
    from travlab.plugin.builders_report import scene_mesh, warm_up

    import mitsuba as mi
    rows = []
    warm_up(builders)
    for name in scenes:
        ref, v, f = scene_mesh(name, mi.variant())
        for b in builders:
            seconds, bvh = [], None
            try:
                for _ in range(repeats if b in DEVICE_BUILDERS else 1):
                    t0 = perf_counter()
                    bvh = dk.build(v, f, builder=b, cache=False)
                    seconds.append(perf_counter() - t0)
            except MemoryError as e:                  # the memory check refused it: say so, go on
                rows.append({"scene": ref.name, "triangles": int(len(f)), "builder": b, "error": str(e)})
                echo(f"{ref.name} {b}: {e}")
                continue
            rows.append({"scene": ref.name, "triangles": int(len(f)), "builder": b,
                         "build_seconds": statistics.median(seconds), "build_seconds_all": seconds,
                         "sah_cost": bvh.sah_cost, "depth": bvh.depth, "nodes": bvh.n_nodes})
            echo(f"{ref.name} {b}: {statistics.median(seconds):.3f} s  SAH {bvh.sah_cost:.2f}")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="*")
    ap.add_argument("--out", required=True)
    ap.add_argument("--variant", default="cuda_ad_rgb")
    ap.add_argument("--builders", default="sah,lbvh,ploc,lbvh+treelet,ploc+treelet,dsbvh,dsbvh+treelet")
    ap.add_argument("--host-builders-up-to", type=int, default=3_000_000,
                    help="run the numpy builders only on scenes up to this many triangles")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-checks", action="store_true", help="time only (the checks ran in an earlier call)")
    args = ap.parse_args(argv)
    from travlab import plugin
    from travlab.drjit_kernels.device import device_name
    plugin.use_variant(args.variant)
    echo = lambda s: print(s, flush=True)
    doc = {"about": __doc__.split("\n\n")[0], "variant": args.variant, "device": device_name(args.variant)}
    doc["checks"] = {} if args.no_checks else checks(echo)
    builders = [b for b in args.builders.split(",") if b]
    doc["timings"] = []
    for name in args.scenes:
        from travlab.scenes.search import resolve
        big = resolve(name).triangles
        use = [b for b in builders if b in DEVICE_BUILDERS or not big or big <= args.host_builders_up_to]
        doc["timings"] += timings([name], use, args.repeats, echo)
        Path(args.out).write_text(json.dumps(doc, indent=1, default=str))
    Path(args.out).write_text(json.dumps(doc, indent=1, default=str))
    c = doc["checks"]
    ok = args.no_checks or all(c[b]["tree_valid"] is True and c[b]["unexplained_mismatches"] == 0 for b in DEVICE_BUILDERS)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
