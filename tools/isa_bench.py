"""``travlab bench`` on LLVM with travlab's kernels and Mitsuba's Embree both held to one
instruction set, for each of several (``native``, ``avx2``) in turn: what an AVX2 machine's
8 lanes give on the same cores, beside the AVX-512 figures of the same run.

    python tools/isa_bench.py --isas native,avx2 --rounds 2 --out results/llvm/isa.json -- \\
        sibenik crytek_sponza --res 512x384 --spp2 8 --configs auto,baseline:packet=4

Dr.Jit's side is set in the benchmark's process (drjit_kernels/cpu_target.py); Embree's by
preloading tools/embree_config.c, built here with the C compiler (``$CC``, else ``cc``),
which adds ``max_isa=...`` to the device Mitsuba creates. Each ISA gets its own Dr.Jit
kernel cache; all share one TRAVLAB_CACHE (BVHs built once). Rounds alternate the ISAs;
the result file holds every run, and per row and ISA the medians of travlab's and
Mitsuba's MRays/s and their ratio, with the target each run reports.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT / "src"))

from travlab.drjit_kernels.cpu_target import ISAS  # noqa: E402

BOOT = """
import sys, mitsuba as mi
mi.set_variant("llvm_ad_rgb")
from travlab.drjit_kernels.cpu_target import restrict_llvm
print("LLVM target:", restrict_llvm(sys.argv[1]), flush=True)
from travlab.plugin.cli import main
sys.exit(main(sys.argv[2:]))
"""


def build_shim(folder: Path) -> Path:
    """tools/embree_config.c as a shared library in ``folder``."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise SystemExit("isa_bench needs a C compiler to build tools/embree_config.c: install gcc, or set CC")
    out = folder / "embree_config.so"
    subprocess.run([cc, "-shared", "-fPIC", "-O2", "-o", str(out), str(HERE / "embree_config.c"), "-ldl"], check=True)
    return out


def run_bench(isa: str, bench_args: list, shim: Path, work: Path) -> dict:
    out = work / f"bench-{isa}.json"
    env = {**os.environ, "DRJIT_CACHE_DIR": str(work / f"drjit-{isa}"), "TRAVLAB_CACHE": str(work / "travlab")}
    if isa != "native":
        env.update(LD_PRELOAD=str(shim), TRAVLAB_EMBREE_CONFIG=f"max_isa={isa}")
    cmd = [sys.executable, "-c", BOOT, isa, "bench", *bench_args, "--variant", "llvm_ad_rgb", "--json", str(out)]
    subprocess.run(cmd, env=env, check=True, cwd=work)
    doc = json.loads(out.read_text())
    out.unlink()
    target = doc.get("cpu_target") or {}
    if target.get("isa") != (target.get("host_isa") if isa == "native" else isa):
        raise SystemExit(f"the {isa} run reports LLVM target {target}: the restriction did not take")
    if isa != "native" and target.get("embree") != f"max_isa={isa}":
        raise SystemExit(f"the {isa} run reports Embree configuration {target.get('embree')!r}, "
                         f"not max_isa={isa}: the preloaded tools/embree_config.c did not take")
    return doc


def summary(docs: dict, bench_args: list) -> dict:
    rows = {}
    for isa, runs in docs.items():
        for doc in runs:
            for run in doc["runs"]:
                key = (run["scene"], run["ray_type"], run["config"])
                row = rows.setdefault(key, {"scene": key[0], "ray_type": key[1], "config": key[2],
                                            "rays": run["rays"]})
                row.setdefault(f"{isa}_mrays_per_s", []).append(run["mrays_per_s"])
                row.setdefault(f"{isa}_mitsuba_mrays_per_s", []).append(run["mitsuba_mrays_per_s"])
                row.setdefault(f"{isa}_hit_agreement", []).append(run["hit_agreement"])
    for row in rows.values():
        for isa in docs:
            t, m = row.get(f"{isa}_mrays_per_s"), row.get(f"{isa}_mitsuba_mrays_per_s")
            if t and m and all(m):
                row[f"{isa}_travlab_over_mitsuba"] = statistics.median(t) / statistics.median(m)
    first = next(iter(docs.values()))[0]
    return {"what": "travlab bench with travlab's kernels and Embree held to each instruction set in turn, "
                    "alternating; ratio = median travlab / median Mitsuba (Embree) MRays/s of that ISA's runs",
            "isas": list(docs), "bench_args": bench_args, "device": first["device"],
            "targets": {isa: runs[0].get("cpu_target") for isa, runs in docs.items() if runs},
            "travlab_version": first["travlab_version"], "rounds": docs, "rows": list(rows.values())}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    split = argv.index("--") if "--" in argv else len(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--isas", default="native,avx2", help=f"comma-separated, of: {', '.join(ISAS)}")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv[:split])
    isas = args.isas.split(",")
    bad = [x for x in isas if x not in ISAS]
    if bad:
        p.error(f"--isas: {', '.join(bad)} not among {', '.join(ISAS)}")
    bench_args = argv[split + 1:]
    with tempfile.TemporaryDirectory(prefix="travlab-isa-") as tmp:
        work = Path(tmp)
        shim = build_shim(work)
        docs = {isa: [] for isa in isas}
        for r in range(args.rounds):
            for isa in isas:
                print(f"round {r + 1}/{args.rounds}: {isa}", flush=True)
                docs[isa].append(run_bench(isa, bench_args, shim, work))
                doc = summary(docs, bench_args)
                Path(args.out).parent.mkdir(parents=True, exist_ok=True)
                tmp_out = Path(args.out).with_suffix(".json.part")
                tmp_out.write_text(json.dumps(doc, indent=1))
                tmp_out.replace(args.out)                   # after each run: a kill keeps them
    print(f"{'scene':16s} {'rays':8s} {'config':36s} " + " ".join(f"{isa + ' ratio':>13s}" for isa in isas))
    for row in doc["rows"]:
        print(f"{row['scene']:16s} {row['ray_type']:8s} {row['config']:36s} "
              + " ".join(f"{row.get(f'{isa}_travlab_over_mitsuba', float('nan')):13.2f}" for isa in isas))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
