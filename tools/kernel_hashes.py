"""Dr.Jit kernel hashes of two source trees' trace kernels, to show a refactor (or a new
flag at its default) leaves the compiled kernels byte for byte as they were.

    git archive OLD drjit_kernels plugin scenes src pyproject.toml | tar -x -C /tmp/old
    python tools/kernel_hashes.py --trees /tmp/old . --variant llvm_ad_rgb --out hashes.txt

Each tree runs in its own process (its packages first on PYTHONPATH, as tools/ab_bench.py)
and traces one fixed random scene with each config of --configs, closest and any hit, with
and without counters, recording the hash of every kernel dk.trace launches (ray set-up,
trace, hits). The hash is Dr.Jit's of the kernel's IR, so equal hashes are equal code.
Exit status 0 when every hash matches, 1 otherwise. Texture-fetch kernels of trees from before
the texture's memory was aligned differ between two runs on LLVM (CONTRIBUTING).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from ab_bench import OWN_CODE, tree_env, tree_id  # noqa: E402

DEFAULT_CONFIGS = ("baseline", "auto", "kepler", "baseline:loop=if_if:persistent=true", "baseline:layout=cwbvh8",
                   "baseline:layout=cwbvh8:int_minmax=true", "baseline:layout=cwbvh8:loop=if_if",
                   "baseline:layout=cwbvh8:persistent=true", "baseline:layout=cwbvh8:packet=4",
                   "baseline:layout=cwbvh8:packet=8", "baseline:packet=4",
                   "baseline:node_fetch=texture:triangle_fetch=texture", "baseline:layout=cwbvh8:node_fetch=texture")

TRACE = """
import sys, warnings
warnings.simplefilter("ignore", DeprecationWarning)
import mitsuba as mi
mi.set_variant(sys.argv[1])
import numpy as np, drjit as dr
import drjit_kernels as dk
{own}
rng = np.random.default_rng(1)
n = 500
c = rng.random((n, 3)) * 10
v = (c[:, None, :] + 0.3 * rng.normal(size=(n, 3, 3))).reshape(-1, 3).astype(np.float32)
f = np.arange(3 * n, dtype=np.uint32).reshape(-1, 3)
bvh = dk.build(v, f, "sah", cache=False)
accels = {{}}
o = rng.random((2000, 3)) * 10
d = rng.normal(size=(2000, 3))
rays = dk.Rays.from_numpy(o.astype(np.float32), d.astype(np.float32), 0.0, 3.0)
dr.set_flag(dr.JitFlag.KernelHistory, True)
for spec in sys.argv[2:]:
    cfg = dk.config.parse_config_spec(spec)
    acc = accels.setdefault(cfg.layout, dk.pack(bvh, layout=cfg.layout))
    for any_hit in (False, True):
        for stats in (False, True):
            dr.kernel_history()
            dk.trace(acc, rays, cfg, any_hit=any_hit, stats=stats)
            ks = [k["hash"] for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
            print(spec, "any" if any_hit else "closest", "stats" if stats else "plain", *ks)
"""


def hashes(tree: Path, variant: str, configs) -> list[str]:
    code = TRACE.format(own=OWN_CODE.format(tree=str(tree.resolve())))
    with tempfile.TemporaryDirectory() as tmp:      # not the checkout: ``-c`` puts the cwd first on sys.path
        out = subprocess.run([sys.executable, "-c", code, variant, *configs], env=tree_env(tree),
                             capture_output=True, text=True, cwd=tmp)
    if out.returncode:
        raise SystemExit(f"{tree}: {out.stderr.strip()[-2000:]}")
    return out.stdout.splitlines()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trees", nargs=2, required=True, metavar=("OLD", "NEW"), type=Path)
    p.add_argument("--variant", default="llvm_ad_rgb")
    p.add_argument("--configs", default=",".join(DEFAULT_CONFIGS))
    p.add_argument("--labels", help="what the result file calls the two trees (default: their commits)")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    configs = args.configs.split(",")
    old, new = (hashes(t, args.variant, configs) for t in args.trees)
    differ = [(a, b) for a, b in zip(old, new) if a != b]
    verdict = ("IDENTICAL" if not differ and len(old) == len(new) else f"{len(differ)} of {len(old)} DIFFER")
    names = args.labels.split(",") if args.labels else [tree_id(t) for t in args.trees]
    lines = [f"# kernel hashes ({args.variant}) of {names[0]} (old) and {names[1]} (new): {verdict}",
             "## old", *old, "## new", *new]
    text = "\n".join(lines) + "\n"
    if args.out:
        args.out.write_text(text)
    print(lines[0])
    for a, b in differ:
        print(f"- {a}\n+ {b}")
    return 0 if verdict == "IDENTICAL" else 1


if __name__ == "__main__":
    sys.exit(main())
