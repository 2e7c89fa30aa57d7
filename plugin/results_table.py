"""Markdown tables from committed result files, for the README and notes:

    python -m travlab.plugin.results_table results/llvm/bench_presets.json [--configs kepler,auto]

Every number printed comes from the file, which names the device and holds Mitsuba's
figures from the same run.
"""

from __future__ import annotations

import argparse
import json


def markdown(doc: dict, configs=None) -> str:
    runs = [r for r in doc["runs"] if configs is None or r["config"] in configs]
    lines = [f"{doc['device']}, {doc['variant']}, travlab {doc['travlab_version']}, "
             f"{doc.get('date', '?')[:10]}; MRays/s, trace kernels only",
             "",
             "| scene | rays | config | travlab | Mitsuba | ratio | hit agree | tri agree | nodes/ray | tris/ray "
             "| packet util |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in runs:
        ours, theirs, st = r["mrays_per_s"], r["mitsuba_mrays_per_s"], r.get("stats") or {}
        if ours is None:
            lines.append(f"| {r['scene']} | {r['ray_type']} | {r['config']} | failed: "
                         f"{r.get('error', '?')} | | | | | | | |")
            continue
        ratio = f"{ours / theirs:.2f}x" if ours and theirs else "-"
        tri = "-" if r["triangle_agreement"] is None else f"{100 * r['triangle_agreement']:.3f}%"
        lines.append(
            f"| {r['scene']} | {r['ray_type']} | {r['config']} | {ours:.1f} | "
            f"{theirs:.1f} | {ratio} | {100 * r['hit_agreement']:.3f}% | {tri} | "
            f"{st.get('inner_nodes_per_ray', float('nan')):.1f} | "
            f"{st.get('triangle_tests_per_ray', float('nan')):.1f} | "
            + (f"{st['packet_utilisation']:.2f} |" if "packet_utilisation" in st else "- |"))
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("file")
    p.add_argument("--configs", default=None, help="comma-separated configs to include")
    a = p.parse_args(argv)
    with open(a.file) as f:
        doc = json.load(f)
    print(markdown(doc, a.configs.split(",") if a.configs else None))


if __name__ == "__main__":
    main()
