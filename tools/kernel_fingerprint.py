"""Hashes of the kernels ``dk.trace`` generates for every flag combination, layout,
closest/any hit and with/without counters: two commits whose fingerprints match generate
byte-identical kernels (Dr.Jit's kernel hash is a hash of the IR/PTX), so a refactor that
keeps them equal cannot change speed.

    python tools/kernel_fingerprint.py [--variant llvm_ad_rgb|cuda_ad_rgb] --out FILE
    python tools/kernel_fingerprint.py --compare A.json B.json

Uses only the public API (dk.build, dk.pack, dk.trace), so it runs on old commits too.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys

import numpy as np


def _dk():
    """The engine of the tree on PYTHONPATH by its old name (which commits from before the
    travlab namespace have, and which later ones keep as an alias of their own
    travlab.drjit_kernels), else the installed travlab's."""
    import warnings
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            import drjit_kernels
    except ImportError:
        from travlab import drjit_kernels
    return drjit_kernels


def combos():
    """Every valid TraversalConfig that differs from the default in the kernel flags
    (packets included where the commit has them)."""
    dk = _dk()
    space = {
        "layout": ("bvh2", "cwbvh8"),
        "loop": ("while_while", "if_if"),
        "postpone": (0, 1, 2),
        "persistent": (False, True),
        "int_minmax": (False, True),
        "node_fetch": ("gather", "texture"),
        "triangle_fetch": ("gather", "texture"),
        "triangle_test": ("woop", "moller_trumbore", "watertight"),
    }
    fields = getattr(dk.TraversalConfig, "__dataclass_fields__", {})
    if "packet" in fields:
        space["packet"] = (1, 4, 8, 16)         # commits from before packets have per-ray kernels only
    if "stack_top" in fields:
        space["stack_top"] = (0, 3)             # the default and auto's on LLVM (cwbvh8 only)
    if "any_hit_order" in fields:
        space["any_hit_order"] = ("nearest", "slot", "farthest")
    names = list(space)
    for values in itertools.product(*space.values()):
        flags = dict(zip(names, values))
        try:
            yield dk.TraversalConfig(**flags)
        except ValueError:
            continue
    # 32-bit word fetches (where the commit has them), on each kernel family rather than in the
    # product above, which they would make 2.25 times as large.
    for layout, packet, loop, fetches in itertools.product(
            ("bvh2", "cwbvh8"), space.get("packet", (1,)), ("while_while", "if_if"),
            (("words", "gather"), ("gather", "words"), ("words", "words"))):
        try:
            yield dk.TraversalConfig(layout=layout, packet=packet, loop=loop, node_fetch=fetches[0],
                                     triangle_fetch=fetches[1])
        except ValueError:
            continue
    # packet_planes (where the commit has it) on the 8-wide packets it changes, with each
    # any-hit order, stack top, min/max form and triangle test (watertight's box test is the
    # conservative one); each in both of child_loop's forms where the commit has that.
    if "packet_planes" in fields:
        loops = (False, True) if "child_loop" in fields else (False,)
        for packet, order, stack_top, int_minmax, test, loop in itertools.product(
                (4, 8, 16), space["any_hit_order"], space["stack_top"], (False, True), space["triangle_test"], loops):
            yield dk.TraversalConfig(layout="cwbvh8", packet=packet, packet_planes=True, any_hit_order=order,
                                     stack_top=stack_top, int_minmax=int_minmax, triangle_test=test,
                                     **({"child_loop": True} if loop else {}))


def fingerprint(variant: str) -> dict:
    import drjit as dr
    import mitsuba as mi
    mi.set_variant(variant)
    dk = _dk()
    dk.set_backend("cuda" if variant.startswith("cuda") else "llvm")
    rng = np.random.default_rng(7)
    centres = rng.random((400, 3)) * 10
    v = (centres[:, None, :] + rng.normal(scale=0.3, size=(400, 3, 3))).reshape(-1, 3).astype(np.float32)
    f = np.arange(len(v), dtype=np.uint32).reshape(-1, 3)
    bvh = dk.build(v, f, builder="sah", cache=False)
    o = (rng.random((4096, 3)) * 10).astype(np.float32)
    d = rng.normal(size=(4096, 3)).astype(np.float32)
    rays = dk.Rays.from_numpy(o, d, 0.0, 1e30)
    out = {}
    for cfg in combos():
        for any_hit in (False, True):
            for stats in (False, True):
                key = ",".join(f"{k}={v}" for k, v in sorted(cfg.flags().items())) + \
                      f",any_hit={any_hit},stats={stats}"
                accel = dk.pack(bvh, layout=cfg.layout)     # fresh: no state from earlier configs
                dk.trace(accel, rays, cfg, any_hit=any_hit, stats=stats)
                dr.sync_thread()        # first call: textures and other one-off set-up
                with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
                    dr.kernel_history()
                    hits = dk.trace(accel, rays, cfg, any_hit=any_hit, stats=stats)
                    dr.eval(hits.t)
                    dr.sync_thread()
                    h = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
                main = max(h, key=lambda k: k["operation_count"])
                out[key] = {"trace": main["hash"], "ops": main["operation_count"],
                            "all": sorted(k["hash"] for k in h),
                            "hits": int(np.count_nonzero(np.array(hits.hit)))}
    return out


def compare(a: dict, b: dict, verbose: bool = False) -> int:
    """Counts of kernels with the same hash (byte-identical), the same operation count and
    hits (the same computation in another order), and different ones (listed)."""
    counts = {"identical": 0, "same ops and hits": 0, "different": 0, "missing": 0}
    for key in sorted(set(a) | set(b)):
        if key not in a or key not in b:
            print(f"only in {'B' if key not in a else 'A'}: {key}")
            counts["missing"] += 1
        elif a[key]["trace"] == b[key]["trace"]:
            counts["identical"] += 1
        elif a[key]["ops"] == b[key]["ops"] and a[key]["hits"] == b[key]["hits"]:
            counts["same ops and hits"] += 1
        else:
            counts["different"] += 1
            print(f"differs: {key}: ops {a[key]['ops']} vs {b[key]['ops']}, "
                  f"hits {a[key]['hits']} vs {b[key]['hits']}")
    print(", ".join(f"{v} {k}" for k, v in counts.items()))
    return 1 if counts["different"] or counts["missing"] else 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variant", default="llvm_ad_rgb")
    p.add_argument("--out")
    p.add_argument("--compare", nargs=2, metavar=("A", "B"))
    args = p.parse_args()
    if args.compare:
        a, b = (json.load(open(x))["kernels"] for x in args.compare)
        return compare(a, b)
    doc = {"variant": args.variant, "kernels": fingerprint(args.variant)}
    text = json.dumps(doc, indent=1)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
