"""Build times of two source trees in turn, on one machine in one run: each (tree, builder)
in a process of its own, uncached builds after one warm-up, rounds interleaved, so that a
change that should not change speed is timed old beside new.

    git archive OLD drjit_kernels plugin scenes src pyproject.toml | tar -x -C /tmp/old
    python tools/build_ab.py --trees /tmp/old . --labels old,new --rounds 2 \\
        --builders ploc,dsbvh+treelet --out results/llvm/build_ab.json crytek_sponza
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from ab_bench import OWN_CODE, tree_env, tree_id

CHILD = f"OWN_CODE = {OWN_CODE!r}\n" + """
import json, sys, time, warnings
warnings.simplefilter("ignore", DeprecationWarning)
import mitsuba as mi
mi.set_variant(sys.argv[4])
exec(OWN_CODE.format(tree=sys.argv[5]))
from travlab.plugin.builders_report import scene_mesh
from travlab import drjit_kernels as dk
ref, v, f = scene_mesh(sys.argv[1], mi.variant())
dk.build(v, f, builder=sys.argv[2], cache=False)
ts = []
for _ in range(int(sys.argv[3])):
    t0 = time.perf_counter()
    dk.build(v, f, builder=sys.argv[2], cache=False)
    ts.append(time.perf_counter() - t0)
print(json.dumps({"scene": ref.name, "triangles": int(len(f)), "seconds": ts}))
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("--trees", nargs=2, required=True, type=Path)
    ap.add_argument("--labels", default="old,new")
    ap.add_argument("--builders", default="ploc,dsbvh+treelet")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    labels = args.labels.split(",")
    rows = []
    for r in range(args.rounds):
        for scene in args.scenes:
            for tree, label in zip(args.trees, labels):
                for builder in args.builders.split(","):
                    with tempfile.TemporaryDirectory() as tmp:
                        out = subprocess.run([sys.executable, "-c", CHILD, scene, builder, str(args.repeats),
                                              args.variant, str(tree.resolve())],
                                             capture_output=True, text=True, check=True, cwd=tmp, env=tree_env(tree))
                    row = {"round": r, "tree": label, "builder": builder, **json.loads(out.stdout.splitlines()[-1])}
                    rows.append(row)
                    print(f"round {r} {label:4s} {scene} {builder:14s} " + " ".join(f"{x:.3f}" for x in row["seconds"]),
                          flush=True)
    if args.out:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
        from travlab.drjit_kernels.device import device_name
        doc = {"what": "uncached build seconds of two trees in turn (tools/build_ab.py)",
               "variant": args.variant, "device": device_name("cuda" if args.variant.startswith("cuda") else "llvm"),
               "labels": labels, "trees": [tree_id(t) for t in args.trees], "scenes": args.scenes, "builders": args.builders.split(","),
               "rounds": args.rounds, "repeats": args.repeats, "rows": rows}
        args.out.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
