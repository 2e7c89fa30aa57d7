"""Writes the analysis notebooks of this folder (without outputs) from the cell sources below.

    .venv/bin/python notebooks/make_notebooks.py

Edit the cells here and rerun, or edit a notebook in Jupyter and strip its outputs before
committing (tests/test_notebooks.py checks that the committed notebooks carry none).
"""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent


def md(text):
    return new_markdown_cell(text.strip("\n"))


def code(text):
    return new_code_cell(text.strip("\n"))


# =============================================================================================
TABLE1 = [
    md("""
# Table 1 today: MRays/s per scene and ray type

The addendum's Table 1 measured primary, ambient-occlusion and diffuse rays on GTX285, GTX480 and
GTX680 and claims that traversal speed *follows peak FLOPS*. This notebook puts the committed
travlab results beside it:

* every preset (`baseline`, `tesla`, `fermi`, `kepler`) and `auto`, with Mitsuba's rate **from the
  same run** (same rays, same machine), one table per result file;
* the paper's published numbers where the scene is one of the paper's (only **sibenik**:
  crytek_sponza is not a paper scene), and those numbers scaled by peak FP32 to the device of the
  result file, to see how far "follows peak FLOPS" carries.

Sources: `results/*/bench_*.json` (each table and figure names its file, device and date), the
paper's Table 1 (copied in `_common.py`, checked against the seed text), and the H100 reference
measurements of `../shared/reference/ANCHORS.md`. Nothing is measured here.
"""),
    code("""
import math
import matplotlib.pyplot as plt
import numpy as np
import _common as C

files = [f for f in C.result_files() if not f.name.startswith(("ablation_", "tun"))]
for f in files:
    print(f"{f.label}: {len(f.runs)} runs ({f.resolution()})")
if not files:
    C.note("No benchmark result file under results/: run `./travlab bench ... --json` (see notebooks/README.md).")
if not any(f.backend == "cuda" for f in files):
    C.note("NO CUDA RESULT FILE: results/cuda/ holds no benchmark result yet (the GPU machine has been "
           "unavailable), so every table below is the LLVM backend's. tools/gpu_suite.sh makes the CUDA "
           "files in one GPU session.")
print(C.check_paper_numbers())
"""),
    md("""
## Every preset and `auto`, beside Mitsuba from the same run

MRays/s, trace kernels only (median of repeats). **Bold**: the fastest travlab config of the row.
`ours/Mitsuba` compares that fastest config with Mitsuba's intersector (Embree on LLVM, OptiX on
CUDA) on the same rays.
"""),
    code("""
def configs_of(f):
    names = list(dict.fromkeys(r["config"] for r in f.runs))
    return [c for c in C.PRESETS if c in names] + [c for c in names if c not in C.PRESETS]

def keys_of(f):
    return list(dict.fromkeys((r["scene"], r["ray_type"]) for r in f.runs))

def by_key(f):
    return {(r["scene"], r["ray_type"], r["config"]): r for r in f.runs}

def best_run(f, scene, ray_type):
    runs = [r for r in f.runs if r["scene"] == scene and r["ray_type"] == ray_type and C.rate(r)]
    return max(runs, key=C.rate) if runs else None

def mitsuba_rate(f, scene, ray_type):
    return next((r["mitsuba_mrays_per_s"] for r in f.runs if r["scene"] == scene
                 and r["ray_type"] == ray_type and r.get("mitsuba_mrays_per_s")), None)

for f in files:
    cfgs, by = configs_of(f), by_key(f)
    rows, errors = [], []
    for scene, rt in keys_of(f):
        best, mi_rate = best_run(f, scene, rt), mitsuba_rate(f, scene, rt)
        cells = []
        for c in cfgs:
            r = by.get((scene, rt, c))
            if r is None:
                cells.append("–")
            elif C.rate(r) is None:
                cells.append("error")
                errors.append(f"{scene} {rt} {c}: {r.get('error', 'no rate')}")
            else:
                s = C.fmt(C.rate(r), 2)
                cells.append(f"**{s}**" if r is best else s)
        agree = [r["hit_agreement"] for c in cfgs if (r := by.get((scene, rt, c))) and r.get("hit_agreement") is not None]
        n_rays = next(r["rays"] for r in f.runs if r["scene"] == scene and r["ray_type"] == rt)
        rows.append([scene, rt, f"{n_rays:,}", *cells, C.fmt(mi_rate, 2),
                     f"{C.rate(best) / mi_rate:.2f}x" if best and mi_rate else "–",
                     f"{100 * min(agree):.3f}%" if agree else "–"])
    C.show_table(["scene", "rays", "count", *cfgs, "Mitsuba", "ours/Mitsuba", "min hit agreement"], rows,
                 caption=f"{f.label} - {f.resolution()}, {f.doc.get('timing', '')}",
                 align=["l", "l"] + ["r"] * (len(cfgs) + 4))
    for e in errors:
        print("failed config:", e)
"""),
    md("""
### What `auto` ran, and how noisy a file is

`auto` picks a preset per device (from `travlab tune` results when there are any). Where it ran
exactly the flags of a preset, the two rows of the table timed the *same kernel* twice, so their
difference is a direct measure of the run-to-run noise of that file.
"""),
    code("""
for f in files:
    by = by_key(f)
    autos = [r for r in f.runs if r["config"] == "auto" and C.rate(r)]
    if not autos:
        print(f"{f.rel}: no `auto` runs in this file")
        continue
    spread = []
    for r in autos:
        twins = [c for c in C.PRESETS[:-1] if (t := by.get((r["scene"], r["ray_type"], c)))
                 and t["flags"] == r["flags"] and C.rate(t)]
        flags = {k: v for k, v in r["flags"].items() if k in ("loop", "postpone", "int_minmax", "persistent",
                                                            "node_fetch", "triangle_fetch", "triangle_test")}
        line = f"{f.rel}: {r['scene']} {r['ray_type']}: auto = {flags}"
        if twins:
            other = C.rate(by[(r["scene"], r["ray_type"], twins[0])])
            spread.append(abs(C.rate(r) / other - 1))
            line += f" = the flags of `{twins[0]}`; same kernel, {C.rate(r):.2f} vs {other:.2f} MRays/s"
        print(line)
    if spread:
        print(f"  => identical kernels differ by {100 * np.median(spread):.0f}% (median) and up to "
              f"{100 * max(spread):.0f}% within {f.rel}: differences between configs smaller than that "
              "are noise on this machine.")
"""),
    code("""
for f in files:
    keys = keys_of(f)
    scenes = list(dict.fromkeys(s for s, _ in keys))
    cfgs = configs_of(f)
    by = by_key(f)
    fig, axes = plt.subplots(1, len(scenes), figsize=(5.2 * len(scenes), 3.9), squeeze=False)
    width = 0.8 / (len(cfgs) + 1)
    colors = plt.cm.viridis(np.linspace(0.05, 0.85, len(cfgs)))
    for ax, scene in zip(axes[0], scenes):
        rts = [rt for s, rt in keys if s == scene]
        x = np.arange(len(rts))
        for i, c in enumerate(cfgs):
            vals = [C.rate(by[(scene, rt, c)]) if (scene, rt, c) in by and C.rate(by[(scene, rt, c)]) else 0 for rt in rts]
            ax.bar(x + i * width, vals, width, label=c, color=colors[i])
        ax.bar(x + len(cfgs) * width, [mitsuba_rate(f, scene, rt) or 0 for rt in rts], width,
               label="Mitsuba (same run)", color="0.75", edgecolor="k", hatch="//")
        ax.set_xticks(x + 0.4 - width / 2, rts)
        ax.set_yscale("log")
        ax.set_ylabel("MRays/s (log)")
        ax.set_title(f"{scene} ({by[next(k for k in by if k[0] == scene)]['triangles']:,} triangles)")
        ax.grid(axis="y", alpha=0.3, which="both")
    axes[0][0].legend(fontsize=7, ncol=2)
    fig.suptitle(f"travlab presets vs Mitsuba on {f.device} ({f.doc.get('variant')})", fontsize=11)
    C.source_caption(fig, f.label + " - " + f.resolution())
    plt.show()
"""),
    md("""
## Beside the paper, and scaled by peak FP32

The paper's numbers appear only for the paper's own scene, **sibenik** (ours: 76,529 triangles of
the same cathedral; the paper's Sibenik has 80K and 5 camera views averaged, ours one view).
*Scaled* = published MRays/s x (peak FP32 of the result file's device) / (peak FP32 of that card):
what the seed's "traversal follows peak FLOPS" predicts for our device. For a CPU the peak is an
estimate (see the printed line); for the H100/H200 it is ANCHORS.md's.
"""),
    code("""
CARDS = list(C.PAPER_CARDS)
compared = 0
for f in files:
    peak, how = C.peak_fp32(f.device)
    scenes = [s for s in dict.fromkeys(r["scene"] for r in f.runs) if s in C.PAPER_SCENE_OF]
    others = sorted({r["scene"] for r in f.runs} - set(scenes))
    print(f"{f.rel}: peak FP32 of {f.device}: {how}")
    if others:
        print(f"  not paper scenes (no paper numbers shown): {', '.join(others)}")
    for scene in scenes:
        paper = C.PAPER_TABLE1[C.PAPER_SCENE_OF[scene]]
        rows = []
        for i, rt in enumerate(C.RAY_TYPES):
            best, mi_rate = best_run(f, scene, rt), mitsuba_rate(f, scene, rt)
            if best is None:
                continue
            pub = [paper[c][i] if paper[c] else None for c in CARDS]
            scaled = [p * peak / C.PAPER_CARDS[c][1] if p and peak else None for p, c in zip(pub, CARDS)]
            ref = scaled[-1]
            rows.append([rt, *[C.fmt(p) for p in pub], *[C.fmt(s, 1 if s and s < 100 else 0) for s in scaled],
                         f"{C.rate(best):.2f} ({best['config']})", C.fmt(mi_rate, 2),
                         f"{C.rate(best) / ref:.3f}" if ref else "–", f"{mi_rate / ref:.3f}" if ref and mi_rate else "–"])
            compared += 1
        dev = f.device if len(f.device) < 40 else f.device[:37] + "..."
        C.show_table(["ray type", *[f"{c} (paper)" for c in CARDS], *[f"{c} scaled to {dev}" for c in CARDS],
                      "travlab best (config)", "Mitsuba", "travlab / scaled GTX680", "Mitsuba / scaled GTX680"], rows,
                     caption=f"{scene} vs the paper's Sibenik, MRays/s. Ours: {f.label}. Paper: {C.PAPER_SOURCE}. "
                             f"Scaling: {how}")
if not compared:
    C.note("No result file has a paper scene (sibenik): no paper comparison.")
"""),
    md("""
### How far does "follows peak FLOPS" hold?

MRays/s per peak TFLOP/s for sibenik: if traversal followed peak FLOPS exactly, every bar of a
ray type would be equally high. The GTX bars are the paper's; the H100 bars are the reference
measurements recorded in ANCHORS.md (the 2012 CUDA kernels ported to sm_90, and OptiX, on an
H100 80GB HBM3; not a travlab result file); the rest are the result files'.
"""),
    code("""
bars = []   # (label, source, (p, ao, diffuse) MRays/s, peak TFLOP/s)
sib = C.PAPER_TABLE1["Sibenik"]
for card, (arch, tf) in C.PAPER_CARDS.items():
    bars.append((f"{card} ({arch}), paper", "paper", sib[card], tf))
a = C.ANCHORS_H100
for what in ("2012 CUDA kernels (sm_90 port)", "Mitsuba 3.9.1 OptiX"):
    bars.append((f"H100: {what}", "ANCHORS.md", a[what]["sibenik"], 67.0))
for f in files:
    peak, _ = C.peak_fp32(f.device)
    if peak is None or "sibenik" not in {r["scene"] for r in f.runs}:
        continue
    best = [best_run(f, "sibenik", rt) for rt in C.RAY_TYPES]
    mi_rates = [mitsuba_rate(f, "sibenik", rt) for rt in C.RAY_TYPES]
    short = f.device.split(" (")[0]
    bars.append((f"travlab best, {short}", f.rel, tuple(C.rate(b) if b else None for b in best), peak))
    bars.append((f"Mitsuba, {short}", f.rel, tuple(mi_rates), peak))

rows = [[lbl, src, C.fmt(tf, 2), *[C.fmt(v / tf if v else None, 1) for v in vals]] for lbl, src, vals, tf in bars]
C.show_table(["", "source", "peak TFLOP/s", "primary", "AO", "diffuse"], rows,
             caption="sibenik: MRays/s per peak FP32 TFLOP/s")

fig, ax = plt.subplots(figsize=(10, 4.4))
x = np.arange(3)
w = 0.85 / len(bars)
colors = plt.cm.tab10(np.arange(len(bars)) % 10)
for i, (lbl, src, vals, tf) in enumerate(bars):
    ax.bar(x + i * w, [v / tf if v else 0 for v in vals], w, label=lbl, color=colors[i],
           hatch="//" if "Mitsuba" in lbl or "OptiX" in lbl else None, edgecolor="k", linewidth=0.3)
ax.set_xticks(x + 0.425 - w / 2, ["primary", "AO", "diffuse"])
ax.set_yscale("log")
ax.set_ylabel("MRays/s per peak TFLOP/s (log)")
ax.set_title("sibenik: rays per peak FLOP - the paper's cards, an H100, and the result files' devices")
ax.legend(fontsize=7, ncol=2)
ax.grid(axis="y", alpha=0.3, which="both")
srcs = [f"paper: {C.PAPER_SOURCE}", f"H100 bars: {C.ANCHORS_SOURCE}"]
srcs += [f.label for f in files if C.peak_fp32(f.device)[0] and "sibenik" in {r['scene'] for r in f.runs}]
C.source_caption(fig, *srcs)
plt.show()

g285, g680 = sib["GTX285"], sib["GTX680"]
flops = C.PAPER_CARDS["GTX680"][1] / C.PAPER_CARDS["GTX285"][1]
print(f"Within the paper (GTX285 -> GTX680): peak FP32 x{flops:.1f}; sibenik primary x{g680[0] / g285[0]:.1f}, "
      f"AO x{g680[1] / g285[1]:.1f}, diffuse x{g680[2] / g285[2]:.1f}: rates grew "
      f"{100 * min(g680[i] / g285[i] for i in range(3)) / flops:.0f}-{100 * max(g680[i] / g285[i] for i in range(3)) / flops:.0f}% "
      "as much as peak FP32.")
h = a["2012 CUDA kernels (sm_90 port)"]["sibenik"]
print(f"GTX680 -> H100 (ANCHORS.md, same 2012 kernels): peak FP32 x{67.0 / C.PAPER_CARDS['GTX680'][1]:.1f}; "
      f"sibenik primary x{h[0] / g680[0]:.1f}, AO x{h[1] / g680[1]:.1f}, diffuse x{h[2] / g680[2]:.1f}: "
      f"{100 * h[0] / g680[0] / (67.0 / 3.09):.0f}-{100 * max(h[i] / g680[i] for i in range(3)) / (67.0 / 3.09):.0f}% "
      "of what peak FLOPS predicts.")
for lbl, src, vals, tf in bars[5:]:
    pred = [g680[i] * tf / C.PAPER_CARDS["GTX680"][1] for i in range(3)]
    got = ", ".join(f"{rt} {100 * v / p:.0f}%" for rt, v, p in zip(C.RAY_TYPES, vals, pred) if v)
    print(f"{lbl} ({src}): {got} of the GTX680 rate scaled by peak FP32 ({tf:.2f} TFLOP/s).")
"""),
]

# =============================================================================================
TABLE2 = [
    md("""
# Table 2 today: what each kernel flag buys on each backend

The addendum's Table 2 says which kernel features pay off on Tesla, Fermi and Kepler. Here the
ablation result files (`results/*/ablation_*.json`, made by `travlab bench --ablate BASE`)
answer the same question for today's backends: every single-flag change of the base config, and
the presets, as a **speed ratio against the base config** (>1: faster), per scene and ray type.
One chart per result file (i.e. per backend and device). Nothing is measured here.
"""),
    code("""
import matplotlib.pyplot as plt
import numpy as np
import _common as C

ablations = C.result_files("*/ablation_*.json")
for f in ablations:
    print(f"{f.label}: {len(f.runs)} runs, base {f.doc.get('ablation_base', 'baseline')!r} ({f.resolution()})")
if not ablations:
    C.note("NO ABLATION RESULT FILE under results/*/ablation_*.json yet. Make the LLVM one with\\n"
           "  ./travlab bench sibenik crytek_sponza --res 512x384 --spp2 8 --configs baseline,tesla,fermi,kepler "
           "--ablate baseline --json results/llvm/ablation_baseline.json\\n"
           "and the CUDA one with tools/gpu_suite.sh (phase 2). The cells below show nothing until then.")
if not any(f.backend == "cuda" for f in ablations):
    C.note("No CUDA ablation file (results/cuda/ablation_*.json): the GPU machine has been unavailable; "
           "charts below are for the files listed above only.")
"""),
    code("""
def base_of(f):
    return f.doc.get("ablation_base") or "baseline"

def change_name(spec, base):
    return spec[len(base) + 1:] if spec.startswith(base + ":") else spec

def ratios(f):
    \"\"\"{(scene, ray_type): {spec: ratio or None}}, the specs in file order, and errors.\"\"\"
    base = base_of(f)
    rates = {(r["scene"], r["ray_type"], r["config"]): r for r in f.runs}
    keys = list(dict.fromkeys((r["scene"], r["ray_type"]) for r in f.runs))
    specs = [s for s in dict.fromkeys(r["config"] for r in f.runs) if s != base]
    out, errors = {}, {}
    for k in keys:
        b = rates.get((*k, base))
        out[k] = {}
        for s in specs:
            r = rates.get((*k, s))
            if r is not None and r.get("error"):
                errors[s] = r["error"]
            out[k][s] = C.rate(r) / C.rate(b) if r and b and C.rate(r) and C.rate(b) else None
    return keys, specs, out, errors

for f in ablations:
    base = base_of(f)
    keys, specs, out, errors = ratios(f)
    rates = {(r["scene"], r["ray_type"], r["config"]): r for r in f.runs}
    head = ["change of " + base] + [f"{s} {rt}" for s, rt in keys]
    rows = [[f"{base} (MRays/s)"] + [C.fmt(C.rate(rates[(*k, base)]) if (*k, base) in rates else None, 2) for k in keys]]
    for s in specs:
        rows.append([change_name(s, base)] + [("**%.2f**" % v if v >= 1.05 else "%.2f" % v) if v else
                                              ("not run" if s in errors else "–") for v in (out[k][s] for k in keys)])
    C.show_table(head, rows, caption=f"speed ratio vs {base} (bold: >= 5% faster). {f.label} - {f.resolution()}")
    for s, e in errors.items():
        print(f"not run: {s}: {e}")
"""),
    md("""
### Noise: identical kernels timed twice

Some rows are the same kernel under two names (e.g. `tesla` is `baseline` with `postpone=1`).
Their ratio to each other should be 1; how far it is from 1 is the noise of that file, and a flag
change whose effect is inside that band cannot be told from noise. The band is drawn in the charts.
"""),
    code("""
import json

def noise(f):
    \"\"\"Relative spread of rates of runs with identical flags (same scene and ray type) and the pairs.\"\"\"
    groups = {}
    for r in f.runs:
        if C.rate(r):
            groups.setdefault((r["scene"], r["ray_type"], json.dumps(r["flags"], sort_keys=True)), []).append(r)
    spread, pairs = [], set()
    for runs in groups.values():
        if len(runs) > 1:
            rates = [C.rate(r) for r in runs]
            spread.append(max(rates) / min(rates) - 1)
            pairs.add(" = ".join(sorted(r["config"] for r in runs)))
    return spread, sorted(pairs)

NOISE = {}
for f in ablations:
    spread, pairs = noise(f)
    NOISE[f.rel] = float(np.median(spread)) if spread else None
    if spread:
        print(f"{f.rel}: identical kernels {', '.join(pairs)}: rates differ by {100 * np.median(spread):.0f}% "
              f"(median over {len(spread)} scene/ray-type pairs), up to {100 * max(spread):.0f}%.")
    else:
        print(f"{f.rel}: no two configs with identical flags: no noise estimate from this file.")
"""),
    code("""
RT_COLORS = {"primary": "#4c72b0", "ao": "#dd8452", "diffuse": "#55a868"}
for f in ablations:
    base = base_of(f)
    keys, specs, out, errors = ratios(f)
    scenes = list(dict.fromkeys(s for s, _ in keys))
    fig, axes = plt.subplots(len(scenes), 1, figsize=(11, 3.3 * len(scenes) + 1.6), squeeze=False)
    for ax, scene in zip(axes[:, 0], scenes):
        rts = [rt for s, rt in keys if s == scene]
        x = np.arange(len(specs))
        w = 0.8 / len(rts)
        for j, rt in enumerate(rts):
            vals = [out[(scene, rt)][s] for s in specs]
            C.ratio_bars(ax, x + j * w, vals, w, label=rt, color=RT_COLORS.get(rt))
            for xi, v in zip(x, vals):
                if v is None:
                    ax.text(xi + j * w, 1.0, "not run", rotation=90, ha="center", va="bottom", fontsize=7, color="0.3")
        C.ratio_axis(ax, [v for rt in rts for v in out[(scene, rt)].values()], f"MRays/s / {base} (log)")
        if NOISE.get(f.rel):
            m = NOISE[f.rel]
            ax.axhspan(1 / (1 + m), 1 + m, color="0.85", zorder=0, label=f"noise band (+-{100 * m:.0f}%)")
        ax.set_title(f"{scene}", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        ax.set_xticks(x + 0.4 - w / 2, [change_name(s, base) for s in specs], rotation=35, ha="right", fontsize=8)
        ax.tick_params(labelbottom=True)
    axes[0, 0].legend(fontsize=8, ncol=3)
    fig.suptitle(f"Ablation of {base} on {f.device} ({f.doc.get('variant')}): speed ratio per flag change",
                 fontsize=11)
    C.source_caption(fig, f.label + " - " + f.resolution())
    plt.show()
"""),
    md("""
## The paper's Table 2 beside today's ratios

Each row of the addendum's Table 2, with the flag change that stands for it here and the measured
ratio against the base config, as the geometric mean over the file's scenes per ray type.
"""),
    code("""
TABLE2_ROWS = [
    ("Speculative traversal", "postpone=1",
     "Tesla: nearly always useful. Fermi: a small win for incoherent rays and large scenes. Kepler: one or two-slot postpone buffer is beneficial for incoherent rays."),
    ("Speculative traversal", "postpone=2", "Kepler: one or two-slot postpone buffer."),
    ("VMIN, VMAX", "int_minmax=true", "Tesla: not available. Fermi: a trivial +10%. Kepler: +5%."),
    ("Persistent threads", "persistent=true",
     "Tesla: doubles performance. Fermi: not beneficial. Kepler: replace terminated rays below 60% active lanes, +10% for incoherent rays."),
    ("Data fetches", "node_fetch=texture", "Tesla: nodes through texture. Fermi: nodes through L1. Kepler: all data via texture."),
    ("Data fetches", "triangle_fetch=texture", "Tesla: triangles from global memory. Fermi and Kepler: triangles via texture."),
]

def gmean(v):
    v = [x for x in v if x]
    return float(np.exp(np.mean(np.log(v)))) if v else None

for f in ablations:
    base = base_of(f)
    keys, specs, out, errors = ratios(f)
    rows = []
    for row, change, paper in TABLE2_ROWS:
        spec = f"{base}:{change}"
        if spec not in specs:
            cells = ["(same as base)" if change in base else "not in file"] * 3
        else:
            cells = []
            for rt in C.RAY_TYPES:
                g = gmean([out[k][spec] for k in keys if k[1] == rt])
                cells.append(f"{g:.2f}" if g else ("not run" if spec in errors else "–"))
        rows.append([row, change, paper, *cells])
    C.show_table(["Table 2 row", "flag change here", "paper (addendum Table 2)", "primary", "AO", "diffuse"], rows,
                 caption=f"ratio vs {base}, geometric mean over scenes. {f.label}",
                 align=["l", "l", "l", "r", "r", "r"])
"""),
    code("""
backends = {}
for f in ablations:
    backends.setdefault(f.backend, f)        # the first ablation file of each backend
if len(backends) < 2:
    print(f"One backend only ({', '.join(backends) or 'none'}): the side-by-side comparison of backends needs "
          "an ablation file of each (results/llvm/ and results/cuda/).")
else:
    common = None
    for f in backends.values():
        s = {change_name(x, base_of(f)) for x in ratios(f)[1]}
        common = s if common is None else common & s
    changes = [c for c in (change_name(x, base_of(f)) for x in ratios(f)[1]) if c in common]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.6))
    for ax, rt in zip(axes, C.RAY_TYPES):
        allv = []
        x = np.arange(len(changes))
        w = 0.8 / len(backends)
        for j, (b, f) in enumerate(backends.items()):
            keys, specs, out, _ = ratios(f)
            base = base_of(f)
            vals = [gmean([out[k].get(base + ":" + c if c not in C.PRESETS else c) for k in keys if k[1] == rt]) for c in changes]
            C.ratio_bars(ax, x + j * w, vals, w, label=f"{b}: {f.device}")
            allv += vals
        C.ratio_axis(ax, allv, "ratio vs base (geometric mean)" if rt == "primary" else "")
        ax.set_xticks(x + 0.4 - w / 2, changes, rotation=45, ha="right", fontsize=7)
        ax.set_title(rt)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("The same flag changes on each backend", fontsize=11)
    C.source_caption(fig, *[f.label for f in backends.values()])
    plt.show()
"""),
]

# =============================================================================================
TRAVERSAL_COST = [
    md("""
# Traversal cost per pixel and per ray: primary vs AO vs diffuse

A **fresh measurement** made while this notebook runs (on `llvm_ad_rgb` unless
`TRAVLAB_NOTEBOOK_VARIANT` says otherwise): sibenik (from `../shared/scenes`; the built-in `hall`
if it is missing) at a small resolution, traced with the `baseline` kernel with its per-ray work
counters compiled in (`dk.trace(..., stats=True)`: inner nodes, leaves, triangle tests, loop
iterations). Primary rays are Morton-ordered, as in the benchmark; each primary hit spawns AO and
diffuse rays in 6D-Morton-sorted batches, and every secondary ray's counters are summed back onto
the pixel whose primary hit it came from. No timing here: the counters are exact, and the same on
any machine for the same rays.
"""),
    code("""
import matplotlib.pyplot as plt
import numpy as np
import _common as C

fresh = C.setup_fresh()
import drjit_kernels as dk
from drjit_kernels.rays.secondary import DEFAULT_AO_FRACTION, secondary_rays, sorted_batches
from plugin.bench import UNBOUNDED
from plugin.primary_rays import primary_rays
from plugin.scene_triangles import load_scene, scene_triangles

W, H = (128, 96) if C.FAST else (512, 384)
SPP2 = 4 if C.FAST else 16            # AO and diffuse rays per primary hit (the benchmark uses 32)
CONFIG = "baseline"
KEYS = ("inner_nodes", "leaves", "triangle_tests", "iterations")

ref = C.find_scene("sibenik", "hall:30k")
if ref.name != "sibenik":
    C.note(f"sibenik not found (no ../shared/scenes): using the built-in {ref.name} instead")
scene = load_scene(ref.xml_path)
soup = scene_triangles(scene)
bvh = dk.build(soup.vertices, soup.faces)
accel = dk.pack(bvh)
LABEL = fresh.label(f"{ref.name} ({soup.n_triangles:,} triangles), {W}x{H}, {SPP2} AO + {SPP2} diffuse rays "
                    f"per primary hit, config {CONFIG}")
print(LABEL)
print(f"BVH: {bvh.stats()['inner_nodes']:,} inner nodes, depth {bvh.stats()['depth']}")
"""),
    code("""
# Primary rays, Morton order; pixel ids map each ray back to its pixel.
prim, pixels = primary_rays(scene, (W, H))
ph = dk.trace(accel, prim, CONFIG, stats=True)
hits = ph.numpy()
stats = {"primary": {k: np.asarray(ph.stats[k], np.int64) for k in KEYS}}
order = {"primary": np.arange(len(pixels))}           # the order the kernel saw the rays in
ray_pixel = {"primary": np.asarray(pixels, np.int64)}

# Secondary rays from the primary hits, as plugin/bench.py makes them.
hit = hits["hit"]
o, d, _, _ = prim.to_numpy()
p = o[hit].astype(np.float64) + d[hit].astype(np.float64) * hits["t"][hit][:, None]
f = soup.faces[hits["tri"][hit]]
v = soup.vertices.astype(np.float64)
normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
lo, hi = soup.vertices.min(0).astype(np.float64), soup.vertices.max(0).astype(np.float64)
so, sd, src = secondary_rays(p, normal, d[hit], pixels[hit], SPP2, lo, hi)
batches = sorted_batches(so, sd, lo, hi)
ao_radius = ref.ao_radius or DEFAULT_AO_FRACTION * float(np.linalg.norm(hi - lo))
for rt, tmax, any_hit in (("ao", ao_radius, True), ("diffuse", UNBOUNDED, False)):
    counters = {k: np.zeros(len(so), np.int64) for k in KEYS}
    for b in batches:
        h = dk.trace(accel, dk.Rays.from_numpy(so[b], sd[b], 0.0, tmax), CONFIG, any_hit=any_hit, stats=True)
        for k in KEYS:
            counters[k][b] = np.asarray(h.stats[k])
    stats[rt] = counters
    order[rt] = np.concatenate(batches)
    ray_pixel[rt] = np.asarray(pixels[hit], np.int64)[src]     # the pixel each secondary ray came from
print(f"{len(pixels):,} primary rays ({hit.mean():.1%} hit), {len(so):,} AO and {len(so):,} diffuse rays "
      f"in {len(batches)} sorted batch(es); AO length {ao_radius:g}")
"""),
    md("""
## Heat maps: work per pixel

Mean counter per ray of the pixel: the pixel's camera ray for *primary*, the mean over that
pixel's AO or diffuse rays otherwise (grey: the camera ray missed, so no secondary rays). Each
panel's colour scale runs to its 99.5th percentile.
"""),
    code("""
def per_pixel(rt, key):
    n = np.bincount(ray_pixel[rt], minlength=W * H).astype(np.float64)
    s = np.bincount(ray_pixel[rt], weights=stats[rt][key], minlength=W * H)
    img = np.full(W * H, np.nan)
    img[n > 0] = s[n > 0] / n[n > 0]
    return img.reshape(H, W)

cmap = plt.get_cmap("inferno").copy()
cmap.set_bad("0.6")
panels = (("inner_nodes", "inner nodes / ray"), ("triangle_tests", "triangle tests / ray"))
fig, axes = plt.subplots(3, 2, figsize=(10, 11.5))
for i, rt in enumerate(stats):
    for j, (key, title) in enumerate(panels):
        img = per_pixel(rt, key)
        vmax = np.nanpercentile(img, 99.5)
        im = axes[i, j].imshow(img, cmap=cmap, vmin=0, vmax=vmax, interpolation="nearest")
        axes[i, j].set_title(f"{rt}: {title} (mean {stats[rt][key].mean():.1f})", fontsize=10)
        axes[i, j].set_xticks([]); axes[i, j].set_yticks([])
        fig.colorbar(im, ax=axes[i, j], fraction=0.035, extend="max")
fig.suptitle(f"{ref.name}: traversal work per pixel, {CONFIG} kernel", fontsize=12)
C.source_caption(fig, LABEL)
plt.show()
"""),
    md("""
## Histograms: cost per ray
"""),
    code("""
fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
colors = {"primary": "#4c72b0", "ao": "#dd8452", "diffuse": "#55a868"}
for ax, key in zip(axes, ("inner_nodes", "triangle_tests", "iterations")):
    top = max(np.percentile(stats[rt][key], 99.9) for rt in stats)
    bins = np.linspace(0, max(top, 1), 60)
    for rt in stats:
        ax.hist(stats[rt][key], bins=bins, histtype="step", density=True, lw=1.5, color=colors[rt],
                label=f"{rt} (mean {stats[rt][key].mean():.1f})")
    ax.set_xlabel(f"{key.replace('_', ' ')} per ray")
    ax.set_ylabel("share of rays (density)")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
fig.suptitle(f"{ref.name}: per-ray cost distributions ({CONFIG} kernel)", fontsize=11)
C.source_caption(fig, LABEL)
plt.show()

rows = []
for rt in stats:
    for key in KEYS:
        x = stats[rt][key]
        rows.append([rt, key, f"{len(x):,}", f"{x.mean():.2f}", f"{np.median(x):.0f}", f"{np.percentile(x, 90):.0f}",
                     f"{np.percentile(x, 99):.0f}", f"{x.max():,}"])
C.show_table(["rays", "counter", "count", "mean", "median", "p90", "p99", "max"], rows,
             caption=f"per-ray counters. {LABEL}", align=["l", "l"] + ["r"] * 6)
"""),
    md("""
## SIMD efficiency: why the rays are sorted

A SIMD packet (16 lanes on LLVM/AVX-512, a 32-lane warp on CUDA) runs its loop until its slowest
ray is done; the share of lane-iterations doing work is the packet's efficiency (the estimate the
benchmark reports as `simd_efficiency_estimate`). With the `baseline` kernel a ray's counters do
not depend on its neighbours, so the same counters regrouped give the efficiency of other ray
orders exactly: the order traced (Morton / sorted batches), the unsorted generation order, and a
random shuffle.
"""),
    code("""
def simd_efficiency(iters, width):
    g = iters[: len(iters) // width * width].reshape(-1, width).astype(np.float64)
    return g.sum() / (g.max(axis=1).sum() * width)

rng = np.random.default_rng(0)
rows = []
for rt in stats:
    it = stats[rt]["iterations"]
    traced = it[order[rt]]
    cells = []
    for width in (16, 32):
        cells += [simd_efficiency(traced, width), simd_efficiency(it, width) if rt != "primary" else None,
                  simd_efficiency(it[rng.permutation(len(it))], width)]
    rows.append([rt, *[C.fmt(c, 3) for c in cells]])
C.show_table(["rays", "16 lanes: traced order", "16: unsorted", "16: shuffled",
              "32 lanes: traced order", "32: unsorted", "32: shuffled"], rows,
             caption=f"SIMD efficiency estimate (iterations of each ray / iterations of its packet's slowest ray). "
                     f"Primary: traced = 2D Morton. {LABEL}")
"""),
    md("""
## The same counters in the committed benchmark

The per-ray means of the committed runs (`bench_presets.json`: 1024x768, 32 secondary rays per
hit; `ablation_*.json`: as the file says) for the same scene and kernel, beside this fresh run,
with the SIMD-efficiency estimate where the file has one (16-lane packets on LLVM, 32-lane warps
on CUDA). They differ only through the rays: the kernel and the tree are the same.
"""),
    code("""
rows = []
for f in C.result_files():
    for r in f.runs:
        if r["scene"] == ref.name and r["config"] == CONFIG and r.get("stats"):
            rows.append([f"{f.rel} ({f.date}, {f.device})", r["ray_type"], f"{r['rays']:,}",
                         *[C.fmt(r["stats"].get(f"{k}_per_ray"), 2) for k in KEYS],
                         C.fmt(r["stats"].get("simd_efficiency_estimate"), 3)])
width = 32 if fresh.variant.startswith("cuda") else 16
for rt in stats:
    rows.append([f"this run (fresh, {W}x{H})", rt, f"{len(stats[rt]['iterations']):,}",
                 *[f"{stats[rt][k].mean():.2f}" for k in KEYS],
                 f"{simd_efficiency(stats[rt]['iterations'][order[rt]], width):.3f}"])
C.show_table(["source", "rays", "count", *[f"{k} / ray" for k in KEYS], "SIMD efficiency"], rows,
             caption=f"{ref.name}, {CONFIG} kernel: mean counters per ray. Fresh rows: {LABEL}",
             align=["l", "l"] + ["r"] * 6)
"""),
]

# =============================================================================================
SCALING = [
    md("""
# Scaling with triangle count: MRays/s and BVH build time

Two sources, kept apart in every table and figure:

* the committed result files (`results/*/bench_*.json`): the benchmark scenes at the full protocol;
* a **fresh measurement** made while this notebook runs: the built-in procedural scene `hall` at
  several sizes (the same room, more finely tessellated clutter), plus the benchmark scenes when
  `../shared/scenes` is there, at a small resolution (fast mode: 256x192, 2 secondary rays per
  hit, median of 3 timed repeats; MRays/s at so few rays carry launch overhead and noise, so read the trend,
  not the digits). Build times are fresh, uncached builds (`drjit_kernels.build(..., cache=False)`,
  binned SAH).
"""),
    code("""
import matplotlib.pyplot as plt
import numpy as np
import _common as C

fresh = C.setup_fresh()
import drjit_kernels as dk
from plugin.bench import BenchOptions, bench_scene
from plugin.scene_triangles import scene_triangles

RES, SPP2 = ((256, 192), 2) if C.FAST else ((512, 384), 8)
SIZES = ["hall:30k", "hall:100k", "hall:300k"] + ([] if C.FAST else ["hall:1M", "hall:3M"])
BENCH_SCENES = ["sibenik", "crytek_sponza"]
REPEATS = 3
LABEL = fresh.label(f"{RES[0]}x{RES[1]}, {SPP2} secondary rays per hit, baseline kernel, 1 warm-up + median of "
                    f"{REPEATS} repeats")
print(LABEL)
"""),
    code("""
fresh_rows = []   # one per scene: triangles, build seconds, MRays/s per ray type (ours, Mitsuba), counters
for spec in SIZES + BENCH_SCENES:
    try:
        ref = C.find_scene(spec)
    except LookupError:
        print(f"{spec}: not found, skipped")
        continue
    soup = scene_triangles(str(ref.xml_path))
    bvh = dk.build(soup.vertices, soup.faces, cache=False)     # a real build: bvh.build_seconds is its time
    runs = bench_scene(ref, BenchOptions(resolution=RES, spp2=SPP2, warmup=1, repeats=REPEATS, configs=("baseline",)))
    row = {"scene": ref.name, "triangles": soup.n_triangles, "build_s": bvh.build_seconds,
           "sah_cost": bvh.stats()["sah_cost"], "depth": bvh.stats()["depth"],
           "runs": {r["ray_type"]: r for r in runs}}
    fresh_rows.append(row)
    print(f"{ref.name}: {soup.n_triangles:,} triangles, build {bvh.build_seconds:.2f} s (uncached), "
          + ", ".join(f"{rt} {C.fmt(C.rate(r), 2)} MRays/s" for rt, r in row["runs"].items()))
"""),
    code("""
file_rows = []    # from the committed files: baseline per scene
for f in C.result_files("*/bench_*.json"):
    for scene in dict.fromkeys(r["scene"] for r in f.runs):
        runs = {r["ray_type"]: r for r in f.runs if r["scene"] == scene and r["config"] == "baseline"}
        if runs:
            any_run = next(iter(runs.values()))
            file_rows.append({"file": f, "scene": scene, "triangles": any_run["triangles"],
                              "build_s": any_run["build_seconds"],
                              # files before load_seconds existed hold the cache-load time there
                              "cached": any_run["bvh"].get("cached") and "load_seconds" not in any_run["bvh"],
                              "runs": runs})

rows = []
for r in fresh_rows:
    rows.append(["fresh", r["scene"], f"{r['triangles']:,}", f"{r['build_s']:.2f}",
                 f"{r['triangles'] / r['build_s'] / 1e6:.2f}", f"{r['depth']}",
                 *[C.fmt(C.rate(r["runs"][rt]), 2) if rt in r["runs"] else "–" for rt in C.RAY_TYPES],
                 *[C.fmt(r["runs"][rt]["mitsuba_mrays_per_s"], 2) if rt in r["runs"] else "–" for rt in C.RAY_TYPES]])
for r in file_rows:
    b = f"{r['build_s']:.2f}" if not r["cached"] else f"(cache load {r['build_s']:.2f})"
    rows.append([r["file"].rel, r["scene"], f"{r['triangles']:,}", b,
                 "–" if r["cached"] else f"{r['triangles'] / r['build_s'] / 1e6:.2f}", r["runs"][next(iter(r["runs"]))]["bvh"]["depth"],
                 *[C.fmt(C.rate(r["runs"][rt]), 2) if rt in r["runs"] else "–" for rt in C.RAY_TYPES],
                 *[C.fmt(r["runs"][rt]["mitsuba_mrays_per_s"], 2) if rt in r["runs"] else "–" for rt in C.RAY_TYPES]])
C.show_table(["source", "scene", "triangles", "build s", "Mtris/s", "depth", "primary", "AO", "diffuse",
              "Mitsuba primary", "Mitsuba AO", "Mitsuba diffuse"], rows,
             caption="baseline kernel, MRays/s. fresh = " + LABEL + "; file rows: "
                     + "; ".join(dict.fromkeys(r["file"].label for r in file_rows)),
             align=["l", "l"] + ["r"] * 10)
if any(r["cached"] for r in file_rows):
    print("Result-file build_seconds marked 'cache load' are the time to load a cached tree (bvh.cached = true), "
          "not a build: they are left out of the build-time plot.")
"""),
    code("""
colors = {"primary": "#4c72b0", "ao": "#dd8452", "diffuse": "#55a868"}
hall = sorted([r for r in fresh_rows if r["scene"].startswith("hall")], key=lambda r: r["triangles"])
other = [r for r in fresh_rows if not r["scene"].startswith("hall")]
fig, axes = plt.subplots(2, 2, figsize=(12, 8.5))

ax = axes[0, 0]
for rt in C.RAY_TYPES:
    n = [r["triangles"] for r in hall]
    ax.plot(n, [C.rate(r["runs"][rt]) for r in hall], "o-", color=colors[rt], label=f"travlab {rt} (fresh, hall)")
    ax.plot(n, [r["runs"][rt]["mitsuba_mrays_per_s"] for r in hall], "o--", color=colors[rt], alpha=0.5,
            label=f"Mitsuba {rt} (fresh, hall)")
    ax.plot([r["triangles"] for r in other], [C.rate(r["runs"][rt]) for r in other], "D", color=colors[rt], mfc="none")
    for r in file_rows:
        if rt in r["runs"] and C.rate(r["runs"][rt]):
            ax.plot(r["triangles"], C.rate(r["runs"][rt]), "*", ms=11, color=colors[rt], mec="k", mew=0.5)
ax.plot([], [], "D", color="k", mfc="none", label="travlab, benchmark scenes (fresh)")
ax.plot([], [], "*", ms=11, color="w", mec="k", label="travlab, result files (full protocol)")
ax.set_xscale("log"); ax.set_yscale("log")
ax.set_xlabel("triangles"); ax.set_ylabel("MRays/s (log)")
ax.set_title("trace rate, baseline kernel")
ax.legend(fontsize=6.5, ncol=2)
ax.grid(alpha=0.3, which="both")

ax = axes[0, 1]
n = np.array([r["triangles"] for r in hall], float)
s = np.array([r["build_s"] for r in hall])
ax.plot(n, s, "o-", color="k", label="fresh build, hall")
ax.plot([r["triangles"] for r in other], [r["build_s"] for r in other], "D", color="k", mfc="none",
        label="fresh build, benchmark scenes")
for r in file_rows:
    if not r["cached"]:
        ax.plot(r["triangles"], r["build_s"], "*", ms=11, color="0.5", mec="k", label=f"{r['file'].rel}")
if len(n) >= 2:
    k = np.polyfit(np.log(n), np.log(s), 1)[0]
    ref_line = s[0] * (n * np.log(n)) / (n[0] * np.log(n[0]))
    ax.plot(n, ref_line, ":", color="0.5", label="~ N log N through the first point")
    ax.set_title(f"BVH build time (binned SAH): ~N^{k:.2f}")
ax.set_xscale("log"); ax.set_yscale("log")
ax.set_xlabel("triangles"); ax.set_ylabel("seconds (log)")
ax.legend(fontsize=7)
ax.grid(alpha=0.3, which="both")

ax = axes[1, 0]
for rt in C.RAY_TYPES:
    ax.plot([r["triangles"] for r in hall], [r["runs"][rt]["stats"]["inner_nodes_per_ray"] for r in hall], "o-",
            color=colors[rt], label=f"{rt} (fresh, hall)")
    ax.plot([r["triangles"] for r in other], [r["runs"][rt]["stats"]["inner_nodes_per_ray"] for r in other], "D",
            color=colors[rt], mfc="none")
    for r in file_rows:
        if rt in r["runs"] and r["runs"][rt].get("stats"):
            ax.plot(r["triangles"], r["runs"][rt]["stats"]["inner_nodes_per_ray"], "*", ms=11, color=colors[rt],
                    mec="k", mew=0.5)
ax.set_xscale("log")
ax.set_xlabel("triangles"); ax.set_ylabel("inner nodes per ray")
ax.set_title("work per ray")
ax.legend(fontsize=7)
ax.grid(alpha=0.3, which="both")

ax = axes[1, 1]
for rt in C.RAY_TYPES:
    ax.plot([r["triangles"] for r in hall], [C.rate(r["runs"][rt]) / r["runs"][rt]["mitsuba_mrays_per_s"] for r in hall],
            "o-", color=colors[rt], label=f"{rt} (fresh, hall)")
    ax.plot([r["triangles"] for r in other], [C.rate(r["runs"][rt]) / r["runs"][rt]["mitsuba_mrays_per_s"] for r in other],
            "D", color=colors[rt], mfc="none")
    for r in file_rows:
        if rt in r["runs"] and C.rate(r["runs"][rt]) and r["runs"][rt].get("mitsuba_mrays_per_s"):
            ax.plot(r["triangles"], C.rate(r["runs"][rt]) / r["runs"][rt]["mitsuba_mrays_per_s"], "*", ms=11,
                    color=colors[rt], mec="k", mew=0.5)
ax.set_xscale("log")
ax.set_xlabel("triangles"); ax.set_ylabel("travlab / Mitsuba")
ax.set_title("travlab / Mitsuba on the same rays")
ax.legend(fontsize=7)
ax.grid(alpha=0.3, which="both")

all_n = [r["triangles"] for r in fresh_rows + file_rows]
ticks = [t for t in (1e4, 3e4, 1e5, 3e5, 1e6, 3e6, 1e7) if min(all_n) / 1.5 <= t <= max(all_n) * 1.5]
for ax in axes.flat:
    ax.set_xticks(ticks, [f"{t / 1e6:g}M" if t >= 1e6 else f"{t / 1e3:g}k" for t in ticks])
    ax.xaxis.set_minor_formatter(plt.NullFormatter())
fig.suptitle("Scaling with triangle count (lines: hall, fresh; diamonds: benchmark scenes, fresh; "
             "stars: result files)", fontsize=11)
C.source_caption(fig, LABEL, *dict.fromkeys(r["file"].label + " - " + r["file"].resolution() for r in file_rows))
plt.show()
"""),
]

# =============================================================================================
LAYOUTS = [
    md("""
# Layouts: the paper's 2-wide nodes against the compressed 8-wide BVH

Ylitie, Karras and Laine (2017) report 1.9-2.1x faster incoherent traversal than the Aila-Laine
kernels with 8-wide nodes of 80 bytes (8-bit child boxes). travlab has both layouts (`bvh2`,
`cwbvh8`); this notebook puts the committed measurements side by side:

* speed of each layout relative to Mitsuba's intersector **from the same run**, per scene and ray type;
* the work each layout does per ray: node visits, child-box tests (visits x width), node bytes read
  (visits x node size) and triangle tests, from the kernels' counters;
* the memory of each layout per triangle.

Sources: `results/*/cwbvh8*.json` and `results/*/builders*.json` (each figure names its file, device
and date). Nothing is measured here.
"""),
    code("""
import matplotlib.pyplot as plt
import numpy as np
import _common as C

files = [f for f in C.result_files() if f.name.startswith(("cwbvh8", "builders"))]
for f in files:
    print(f"{f.label}: {len(f.runs)} runs ({f.resolution()})")
if not files:
    C.note("No layout result file under results/ (cwbvh8*.json, builders*.json): run "
           "`./travlab bench SCENE --configs baseline,baseline:layout=cwbvh8 --json results/llvm/cwbvh8.json`.")

WIDTH = {"bvh2": 2, "cwbvh8": 8}
NODE_BYTES = {"bvh2": 64, "cwbvh8": 80}

def layout(run):
    return run.get("flags", {}).get("layout", "bvh2")

def name(run):
    return run.get("variant_name") or (run["config"] + (f" ({run['builder']})" if run.get("builder") else ""))

def mitsuba(f):
    # Mitsuba's rate per (scene, ray type, builder) of the file: the same rays as the rows
    out = {}
    for r in f.runs:
        if r.get("mitsuba_mrays_per_s"):
            out.setdefault((r["scene"], r["ray_type"]), r["mitsuba_mrays_per_s"])
    return out
"""),
    md("""
## Speed relative to Mitsuba, per layout

Bars: MRays/s of each configuration over Mitsuba's on the same rays (above 1: faster than
Embree / OptiX). Blue bars are bvh2 rows, orange bars cwbvh8 rows.
"""),
    code("""
for f in files:
    mi_rate = mitsuba(f)
    keys = list(dict.fromkeys((r["scene"], r["ray_type"]) for r in f.runs))
    names = list(dict.fromkeys(name(r) for r in f.runs))
    fig, ax = plt.subplots(figsize=(min(18, 6.5 + 0.3 * len(keys) * len(names)), 4.4))
    w = 0.8 / len(names)
    ratios = []
    hatches = ["", "//", "..", "xx", "\\\\", "++", "--", "oo", "**"]
    for j, n in enumerate(names):
        vals, colors = [], []
        for k in keys:
            row = next((r for r in f.runs if (r["scene"], r["ray_type"]) == k and name(r) == n), None)
            m = mi_rate.get(k)
            vals.append(C.rate(row) / m if row and C.rate(row) and m else None)
            colors.append("#dd8452" if row and layout(row) == "cwbvh8" else "#4c72b0")
        ratios += vals
        C.ratio_bars(ax, np.arange(len(keys)) + (j - (len(names) - 1) / 2) * w, vals, w * 0.95, color=colors,
                     hatch=hatches[j % len(hatches)], edgecolor="white", label=n)
    C.ratio_axis(ax, ratios, "MRays/s / Mitsuba's")
    ax.legend(fontsize=7, ncol=2, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
    ax.set_xticks(np.arange(len(keys)), [f"{s}\\n{t}" for s, t in keys], fontsize=8)
    ax.set_title(f"{f.device} ({f.doc.get('variant')}): bvh2 (blue) and cwbvh8 (orange), {len(names)} configs per group",
                 fontsize=10)
    C.source_caption(fig, f.label + " - " + f.resolution())
    plt.show()
"""),
    md("""
## The work per ray behind it

For each file's rows: node visits per ray, child-box tests per ray (visits x node width), node
bytes read per ray (visits x node size) and triangle tests per ray, with MRays/s. The wide layout
trades fewer visits and fewer bytes for more box tests: which of the two the device pays for
decides the winner (memory on the CPU, instructions on a GPU whose L2 holds the scene).
"""),
    code("""
for f in files:
    rows = []
    for r in f.runs:
        st = r.get("stats") or {}
        nodes = st.get("inner_nodes_per_ray")
        if nodes is None:
            continue
        L = layout(r)
        rows.append([r["scene"], r["ray_type"], name(r), L, C.fmt(C.rate(r), 1), C.fmt(nodes, 1),
                     C.fmt(nodes * WIDTH[L], 0), C.fmt(nodes * NODE_BYTES[L], 0),
                     C.fmt(st.get("triangle_tests_per_ray"), 1), C.fmt(r.get("bytes_per_triangle"), 0)])
    if rows:
        C.show_table(["scene", "rays", "config", "layout", "MRays/s", "nodes/ray", "box tests/ray",
                      "node bytes/ray", "tris/ray", "bytes/tri"], rows, caption=f.label,
                     align=["l", "l", "l", "l"] + ["r"] * 6)
"""),
    code("""
for f in files:
    pts = [(layout(r), r["ray_type"], (r.get("stats") or {}).get("inner_nodes_per_ray"), C.rate(r))
           for r in f.runs if (r.get("stats") or {}).get("inner_nodes_per_ray")]
    if not pts:
        continue
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    marker = {"primary": "o", "ao": "s", "diffuse": "^"}
    for L, rt, nodes, mr in pts:
        c = "#dd8452" if L == "cwbvh8" else "#4c72b0"
        axes[0].scatter(nodes * WIDTH[L], mr, color=c, marker=marker[rt])
        axes[1].scatter(nodes * NODE_BYTES[L], mr, color=c, marker=marker[rt])
    axes[0].set_xlabel("child-box tests per ray")
    axes[1].set_xlabel("node bytes read per ray")
    for ax in axes:
        ax.set_ylabel("MRays/s")
        ax.grid(alpha=0.3)
    axes[0].set_title("speed against box tests (blue bvh2, orange cwbvh8; o primary, s AO, ^ diffuse)", fontsize=9)
    axes[1].set_title("speed against node traffic", fontsize=9)
    fig.suptitle(f"{f.device} ({f.doc.get('variant')})", fontsize=10)
    C.source_caption(fig, f.label)
    plt.show()
"""),
]



NOTEBOOKS = {
    "table1_today.ipynb": TABLE1,
    "table2_today.ipynb": TABLE2,
    "traversal_cost.ipynb": TRAVERSAL_COST,
    "scaling.ipynb": SCALING,
    "layouts.ipynb": LAYOUTS,
}


def main():
    for name, cells in NOTEBOOKS.items():
        nb = new_notebook(cells=cells, metadata={
            "kernelspec": {"display_name": "Python 3 (ipykernel)", "language": "python", "name": "python3"},
            "language_info": {"name": "python"},
        })
        for i, cell in enumerate(nb.cells):      # stable ids: regenerating gives the same files
            cell["id"] = f"{Path(name).stem.replace('_', '-')}-{i:02d}"
        nbformat.validate(nb)
        nbformat.write(nb, HERE / name)
        print("wrote", HERE / name)


if __name__ == "__main__":
    main()
