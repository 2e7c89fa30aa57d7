"""Same-run timing of the host-side packing in two source trees: for each scene, one tree's
BVH (built once, from the shared disk cache) packed in both layouts by each tree in turn, in
its own process, A B A B, and one result file with the seconds per tree, layout and round.

    git archive OLD drjit_kernels plugin scenes src pyproject.toml | tar -x -C /tmp/old
    python tools/pack_ab.py --trees /tmp/old . --rounds 2 --builder ploc \\
        --out results/llvm/pack_ab.json hall:2M hall:20M

Packing (Woop records, the 8-wide collapse and quantisation, the upload) runs on the host
for every backend, so this is what a large scene waits for before its first ray on the GPU
too; the trace kernels are not involved.
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

from ab_bench import OWN_CODE, tree_env, tree_id

PACK = f"OWN_CODE = {OWN_CODE!r}\n" + textwrap.dedent("""
    import json, sys, time, warnings
    warnings.simplefilter("ignore", DeprecationWarning)
    from plugin.builders_report import scene_mesh
    import drjit_kernels as dk
    from drjit_kernels.device import device_name
    name, builder, out, tree = sys.argv[1:5]
    exec(OWN_CODE.format(tree=tree))
    ref, v, f = scene_mesh(name, "llvm_ad_rgb")
    bvh = dk.build(v, f, builder=builder)
    row = {"scene": ref.name, "triangles": int(len(f)), "builder": builder, "device": device_name("llvm_ad_rgb")}
    for layout in ("bvh2", "cwbvh8"):
        t0 = time.perf_counter()
        accel = dk.pack(bvh, layout=layout)
        row[layout + "_seconds"] = time.perf_counter() - t0
        del accel
    open(out, "w").write(json.dumps(row))
""")


def pack_once(tree: Path, scene: str, builder: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "row.json"
        subprocess.run([sys.executable, "-c", PACK, scene, builder, str(out), str(tree.resolve())],
                       check=True, cwd=tmp, env=tree_env(tree))
        return json.loads(out.read_text())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("--trees", nargs=2, type=Path, required=True, metavar=("OLD", "NEW"))
    ap.add_argument("--labels", default="old,new")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--builder", default="ploc")
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args(argv)
    labels = args.labels.split(",")
    doc = {"what": __doc__.split("\n\n")[0], "labels": labels, "trees": [tree_id(t) for t in args.trees],
           "builder": args.builder, "rounds": args.rounds,
           "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), "runs": []}
    for scene in args.scenes:
        for r in range(args.rounds):
            for label, tree in zip(labels, args.trees):
                row = pack_once(tree, scene, args.builder)
                row.update(tree=label, round=r + 1)
                doc["runs"].append(row)
                doc["device"] = row["device"]
                print(f"{scene} round {r + 1} {label}: bvh2 {row['bvh2_seconds']:.2f} s, "
                      f"cwbvh8 {row['cwbvh8_seconds']:.2f} s", flush=True)
                tmp = args.out.with_suffix(".partial")
                tmp.write_text(json.dumps(doc, indent=1))
                tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
