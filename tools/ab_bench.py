"""Same-run benchmark of two source trees (an old and a new commit): ``travlab bench`` from
each, alternating A B A B so that drift on a shared machine hits both alike, and one result
file with every run's MRays/s, Mitsuba's from the same run, and the new/old ratio per row.

    git archive OLD drjit_kernels plugin scenes src pyproject.toml | tar -x -C /tmp/old
    python tools/ab_bench.py --trees /tmp/old . --labels old,new --rounds 2 \\
        --out results/llvm/ab.json -- sibenik crytek_sponza --res 512x384 --spp2 8 --configs baseline,auto

Everything after ``--`` goes to ``travlab bench`` of both trees (each imports its own
drjit_kernels, plugin and scenes through PYTHONPATH); both share one TRAVLAB_CACHE, so
their BVHs are built once.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


#: run in a tree's process after its imports: stop unless the kernels came from that tree (a
#: tree with ``src/travlab`` but without ``pyproject.toml`` resolves its packages through an
#: installed travlab instead, and would time that one).
OWN_CODE = ("import drjit_kernels, pathlib; "
            "_f = pathlib.Path(drjit_kernels.__file__).resolve(); "
            "_t = pathlib.Path({tree!r}); "
            "sys.exit(f'{{_t}}: its drjit_kernels came from {{_f}}, not from the tree (a git archive of a '"
            "'commit with src/travlab needs src and pyproject.toml too)') if _t not in _f.parents else None")


def tree_env(tree: Path, **extra) -> dict:
    """The environment of a process that imports ``tree``'s packages (the tree and its src/
    first on PYTHONPATH), with ``extra`` variables set."""
    path = os.pathsep.join(p for p in (str(tree.resolve()), str(tree.resolve() / "src"),
                                        os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, **extra}


def run_bench(tree: Path, bench_args: list, cache: Path) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.json"
        env = tree_env(tree, TRAVLAB_CACHE=str(cache))
        # the old entry point, which trees from before the travlab namespace have too (later
        # ones load their own travlab from it: tree/src comes before an editable install's)
        boot = ("import sys, warnings; warnings.simplefilter('ignore', DeprecationWarning); "
                "from plugin.cli import main; " + OWN_CODE.format(tree=str(tree.resolve())) +
                "; sys.exit(main())")
        cmd = [sys.executable, "-c", boot,
               "bench", *bench_args, "--json", str(out)]
        subprocess.run(cmd, env=env, check=True, cwd=tmp)
        return json.loads(out.read_text())


def tree_id(tree: Path) -> str:
    """The tree as a result file names it: its commit (``+changes`` when its files differ from
    it), or that git cannot tell (an archive, or no git installed); never its path on this machine."""
    def git(*cmd):
        try:
            r = subprocess.run(["git", "-C", str(tree), *cmd], capture_output=True, text=True)
        except OSError:                 # no git on this machine (the GPU machine may have none)
            return None
        return r.stdout.strip() if r.returncode == 0 else None
    top = git("rev-parse", "--show-toplevel")
    if top is None or Path(top).resolve() != tree.resolve():
        return "a source tree whose commit git cannot tell (a git archive, or no git here)"
    dirty = git("status", "--porcelain", "--untracked-files=no")
    return git("rev-parse", "--short", "HEAD") + (" +changes" if dirty else "")


def summary(docs: dict, labels, tree_ids, bench_args, rounds: int) -> dict:
    """The result document of the runs so far: every run, and per row each tree's MRays/s,
    Mitsuba's, the hits, and the second tree's median over the first's (``tree_ids``: each
    tree's tree_id, taken before the first run)."""
    rows = {}
    for label in labels:
        for doc in docs[label]:
            for run in doc["runs"]:
                key = (run["scene"], run["ray_type"], run["config"])
                row = rows.setdefault(key, {"scene": key[0], "ray_type": key[1], "config": key[2],
                                            "flags": run["flags"], "rays": run["rays"]})
                row.setdefault(f"{label}_mrays_per_s", []).append(run["mrays_per_s"])
                row.setdefault(f"{label}_mitsuba_mrays_per_s", []).append(run["mitsuba_mrays_per_s"])
                row.setdefault(f"{label}_hit_agreement", []).append(run["hit_agreement"])
                row.setdefault(f"{label}_hits", []).append(run.get("hits"))
    a, b = labels
    for row in rows.values():
        if row.get(f"{a}_mrays_per_s") and row.get(f"{b}_mrays_per_s"):
            ma = statistics.median(x for x in row[f"{a}_mrays_per_s"] if x)
            mb = statistics.median(x for x in row[f"{b}_mrays_per_s"] if x)
            row[f"{b}_over_{a}"] = mb / ma
            row["same_hits"] = len(set(row[f"{a}_hits"] + row[f"{b}_hits"])) == 1
    first = docs[a][0]
    return {"what": f"same-run benchmark of two source trees, alternating, {rounds} round(s)",
            "labels": list(labels), "trees": list(tree_ids), "bench_args": bench_args,
            "device": first["device"], "variant": first["variant"],
            "travlab_version": first["travlab_version"], "rounds": docs, "rows": list(rows.values())}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    split = argv.index("--") if "--" in argv else len(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trees", nargs=2, required=True, metavar=("OLD", "NEW"))
    p.add_argument("--labels", default="old,new")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv[:split])
    bench_args = argv[split + 1:]
    labels = args.labels.split(",")
    trees = [Path(t) for t in args.trees]
    tree_ids = [tree_id(t) for t in trees]
    cache = Path(tempfile.mkdtemp(prefix="travlab-ab-"))
    docs = {label: [] for label in labels}
    for r in range(args.rounds):
        for label, tree in zip(labels, trees):
            print(f"round {r + 1}/{args.rounds}: {label} ({tree})", flush=True)
            docs[label].append(run_bench(tree, bench_args, cache))
            doc = summary(docs, labels, tree_ids, bench_args, args.rounds)
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.out).write_text(json.dumps(doc, indent=1))     # after each run: a kill keeps them
    rows = {(r["scene"], r["ray_type"], r["config"]): r for r in doc["rows"]}
    a, b = labels
    print(f"{'scene':16s} {'rays':8s} {'config':40s} {a:>9s} {b:>9s} {b}/{a}  same hits")
    for row in rows.values():
        print(f"{row['scene']:16s} {row['ray_type']:8s} {row['config']:40s} "
              f"{statistics.median(row[f'{a}_mrays_per_s']):9.1f} {statistics.median(row[f'{b}_mrays_per_s']):9.1f} "
              f"{row[f'{b}_over_{a}']:.3f}  {row['same_hits']}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
