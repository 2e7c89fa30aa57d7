"""Shared helpers of the analysis notebooks: where the result files are, how each figure and
table names its source, the paper's published numbers and the peak FP32 of the cards.

Every number a notebook shows comes from one of three places, and its label says which:
  - a committed result file under results/ (ResultFile.label: file, device, variant, date),
  - a fresh measurement made while the notebook runs (Fresh.label: device, variant, date, size),
  - the paper / the project's reference notes (PAPER_SOURCE, ANCHORS_SOURCE), copied below.

Environment:
  TRAVLAB_NOTEBOOK_FAST=1     small fresh measurements (what CI runs; tests/test_notebooks.py sets it)
  TRAVLAB_NOTEBOOK_VARIANT    Mitsuba variant of the fresh measurements (default llvm_ad_rgb)
  TRAVLAB_RESULTS             folder of result files (default: the repository's results/)
"""

from __future__ import annotations

import datetime
import glob
import json
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

NB_DIR = Path(__file__).resolve().parent
REPO = NB_DIR.parent
RESULTS = Path(os.environ.get("TRAVLAB_RESULTS") or REPO / "results")
FAST = os.environ.get("TRAVLAB_NOTEBOOK_FAST", "").strip().lower() not in ("", "0", "false", "no", "off")
VARIANT = os.environ.get("TRAVLAB_NOTEBOOK_VARIANT") or "llvm_ad_rgb"
SHARED = REPO.parent / "shared"
SHARED_SCENES = SHARED / "scenes"
RAY_TYPES = ("primary", "ao", "diffuse")
PRESETS = ("baseline", "tesla", "fermi", "kepler", "auto")

if str(REPO) not in sys.path:          # travlab is installed editable, but be safe
    sys.path.insert(0, str(REPO))

# ---------------------------------------------------------------------------------------------
# The paper's numbers

PAPER_SOURCE = ("Aila, Laine, Karras 2012, 'Understanding the Efficiency of Ray Traversal on GPUs - "
                "Kepler and Fermi Addendum', Table 1 (GTX285 column from HPG 2009)")
#: MRays/s (primary, AO, diffuse) of Table 1 of the addendum, per paper scene and card.
PAPER_TABLE1 = {
    "Conference":   {"triangles": 283_000,    "GTX285": (142.2, 134.5, 60.9), "GTX480": (272.1, 284.1, 126.1),
                     "GTX680": (432.6, 518.2, 245.4)},
    "Fairy Forest": {"triangles": 174_000,    "GTX285": (74.6, 92.5, 40.8),   "GTX480": (154.6, 163.6, 73.2),
                     "GTX680": (250.8, 317.6, 156.6)},
    "Sibenik":      {"triangles": 80_000,     "GTX285": (117.5, 119.6, 46.8), "GTX480": (243.4, 244.1, 94.7),
                     "GTX680": (388.2, 441.2, 192.5)},
    "San Miguel":   {"triangles": 10_700_000, "GTX285": None,                 "GTX480": (76.9, 94.5, 33.3),
                     "GTX680": (131.7, 187.9, 58.8)},
}
#: our benchmark scene -> the paper's scene. Only sibenik is one of the paper's scenes:
#: crytek_sponza is not, and meeting_room is NOT Ward's Conference room.
PAPER_SCENE_OF = {"sibenik": "Sibenik"}
#: card -> (architecture, peak FP32 TFLOP/s), as in ANCHORS.md.
PAPER_CARDS = {"GTX285": ("Tesla", 0.7), "GTX480": ("Fermi", 1.35), "GTX680": ("Kepler", 3.09)}

ANCHORS_SOURCE = "../shared/reference/ANCHORS.md ('Measured on an H100', 2026-12-14)"
#: Reference measurements of ANCHORS.md on an H100 (not travlab result files; MRays/s P/AO/D).
ANCHORS_H100 = {
    "device": "NVIDIA H100 80GB HBM3", "date": "2026-12-14",
    "2012 CUDA kernels (sm_90 port)": {"sibenik": (5227, 5222, 3099), "crytek_sponza": (3482, 4559, 2163)},
    "Mitsuba 3.9.1 OptiX": {"sibenik": (2129, 2901, 1077), "crytek_sponza": (1258, 2139, 772)},
    "Dr.Jit probe kernel": {"sibenik": (4441, 4221, 2583), "crytek_sponza": (3013, 4642, 1946)},
}


def check_paper_numbers() -> str:
    """Check that every number of PAPER_TABLE1 occurs in the seed text (when the seed is there)."""
    texts = [Path(p).read_text(errors="replace") for p in glob.glob(str(SHARED / "seeds" / "*.txt"))]
    if not texts:
        return "seed text not found beside the repository: paper numbers as copied in notebooks/_common.py"
    text = "\n".join(texts)
    missing = [f"{scene} {card} {x}" for scene, row in PAPER_TABLE1.items()
               for card in PAPER_CARDS if row[card] for x in row[card] if f"{x}" not in text]
    if missing:
        raise AssertionError(f"paper numbers not found in the seed text: {missing}")
    n = sum(len(row[c]) for row in PAPER_TABLE1.values() for c in PAPER_CARDS if row[c])
    return f"all {n} paper numbers checked against the seed text ({len(texts)} file(s) in ../shared/seeds)"


# ---------------------------------------------------------------------------------------------
# Peak FP32 of the device a result came from

def _cpu_info():
    info = {"model": None, "mhz": None, "flags": set(), "cores": set()}
    try:
        with open("/proc/cpuinfo") as f:
            phys = core = None
            for line in f:
                key, _, value = line.partition(":")
                key, value = key.strip(), value.strip()
                if key == "model name" and info["model"] is None:
                    info["model"] = value
                elif key == "cpu MHz" and info["mhz"] is None:
                    info["mhz"] = float(value)
                elif key == "flags" and not info["flags"]:
                    info["flags"] = set(value.split())
                elif key == "physical id":
                    phys = value
                elif key == "core id":
                    core = value
                elif not key and core is not None:
                    info["cores"].add((phys, core))
                    phys = core = None
            if core is not None:
                info["cores"].add((phys, core))
    except OSError:
        pass
    return info


def peak_fp32(device: str):
    """(peak FP32 TFLOP/s or None, how it was found) of a result file's device string."""
    d = device.upper()
    if "H200" in d:
        return 67.0, "H200: ~67 TFLOP/s (ANCHORS.md)"
    if "H100" in d:
        if "PCIE" in d:
            return 51.0, "H100 PCIe: ~51 TFLOP/s (ANCHORS.md)"
        if "NVL" not in d:
            return 67.0, "H100 SXM: ~67 TFLOP/s (ANCHORS.md)"
    for card, (_, tf) in PAPER_CARDS.items():
        if card in d.replace(" ", ""):
            return tf, f"{card}: {tf} TFLOP/s (ANCHORS.md)"
    cpu = _cpu_info()
    m = re.match(r"(.*) \((\d+) threads\)$", device)
    if m and cpu["model"] and m.group(1) == cpu["model"] and cpu["mhz"]:
        # This machine's CPU: cores x clock x FLOP/cycle of one core's FMA units.
        threads = int(m.group(2))
        cores = min(threads, len(cpu["cores"]) or threads)
        if "avx512f" in cpu["flags"]:
            per_cycle, isa = 64, "AVX-512: 2 FMA ports x 16 lanes x 2 FLOP (assumed)"
        elif "avx2" in cpu["flags"] and "fma" in cpu["flags"]:
            per_cycle, isa = 32, "AVX2: 2 FMA ports x 8 lanes x 2 FLOP (assumed)"
        else:
            per_cycle, isa = 16, "SSE: 4 lanes x 2 ops x 2 ports (assumed)"
        tf = cores * cpu["mhz"] * 1e6 * per_cycle / 1e12
        return tf, (f"estimate for this CPU: {cores} cores x {cpu['mhz'] / 1e3:.2f} GHz x {per_cycle} "
                    f"FLOP/cycle ({isa}) = {tf:.2f} TFLOP/s, an upper bound")
    return None, f"peak FP32 of {device!r} unknown"


# ---------------------------------------------------------------------------------------------
# Result files

@dataclass
class ResultFile:
    path: Path
    doc: dict

    @property
    def rel(self) -> str:
        try:
            return str(self.path.resolve().relative_to(REPO))
        except ValueError:
            return str(self.path)

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def backend(self) -> str:
        v = self.doc.get("variant", "")
        return "cuda" if v.startswith("cuda") else "llvm" if v.startswith("llvm") else self.path.parent.name

    @property
    def device(self) -> str:
        return self.doc.get("device", "unknown device")

    @property
    def date(self) -> str:
        return str(self.doc.get("date", "undated"))[:10]

    @property
    def runs(self) -> list:
        return self.doc.get("runs", [])

    @property
    def label(self) -> str:
        return f"{self.rel} | {self.device} ({self.doc.get('variant', '?')}) | {self.date}"

    def resolution(self) -> str:
        res = self.doc.get("options", {}).get("resolution") or (self.runs[0].get("resolution")
                                                               if self.runs else None)
        spp = self.doc.get("options", {}).get("spp2")
        return (f"{res[0]}x{res[1]}" if res else "film resolution") + (f", {spp} secondary rays per hit"
                                                                       if spp else "")


def result_files(pattern: str = "*/*.json") -> list[ResultFile]:
    """The benchmark result documents (runs[] of travlab bench rows: a ray_type and a config
    each) under RESULTS, sorted by path; other JSON there (builder reports, tuning) is skipped."""
    out = []
    for p in sorted(glob.glob(str(RESULTS / pattern))):
        try:
            doc = json.loads(Path(p).read_text())
        except (OSError, ValueError):
            continue
        runs = doc.get("runs") if isinstance(doc, dict) else None
        if isinstance(runs, list) and runs and all(
                isinstance(r, dict) and "ray_type" in r and "config" in r for r in runs):
            out.append(ResultFile(Path(p), doc))
    return out


def rate(run) -> float | None:
    x = run.get("mrays_per_s")
    return float(x) if x else None


# ---------------------------------------------------------------------------------------------
# Fresh measurements

@dataclass
class Fresh:
    variant: str
    device: str
    date: str = field(default_factory=lambda: datetime.datetime.now(datetime.timezone.utc)
                      .isoformat(timespec="minutes"))

    def label(self, what: str = "") -> str:
        return (f"FRESH measurement in this notebook run{': ' + what if what else ''} | {self.device} "
                f"({self.variant}) | {self.date}" + (" | TRAVLAB_NOTEBOOK_FAST=1" if FAST else ""))


def add_shared_scenes() -> None:
    """Put ../shared/scenes on $TRAVLAB_SCENES (as ./travlab does), if it exists."""
    if not SHARED_SCENES.is_dir():
        return
    entries = [e for e in os.environ.get("TRAVLAB_SCENES", "").split(os.pathsep) if e]
    if not any(Path(e).resolve() == SHARED_SCENES.resolve() for e in entries if Path(e).is_dir()):
        os.environ["TRAVLAB_SCENES"] = os.pathsep.join([str(SHARED_SCENES.resolve())] + entries)


def setup_fresh() -> Fresh:
    """Scenes path, Mitsuba variant and kernel backend for fresh measurements."""
    add_shared_scenes()
    import mitsuba as mi
    mi.set_variant(VARIANT)
    from travlab import plugin
    plugin.use_variant(VARIANT)
    from travlab.drjit_kernels.device import device_name
    return Fresh(VARIANT, device_name(VARIANT))


def find_scene(*names):
    """The first of ``names`` that resolves (shared benchmark scenes first, then built-ins)."""
    from travlab.scenes.search import SceneError, resolve
    for name in names:
        try:
            return resolve(name)
        except SceneError:
            continue
    raise LookupError(f"none of the scenes {names} could be found")


# ---------------------------------------------------------------------------------------------
# Output

def fmt(x, nd: int = 1, unit: str = "") -> str:
    if x is None:
        return "–"
    if isinstance(x, str):
        return x
    return f"{x:,.{nd}f}{unit}"


def md_table(headers, rows, align=None) -> str:
    align = align or ["l"] + ["r"] * (len(headers) - 1)
    sep = ["---:" if a == "r" else ":---:" if a == "c" else "---" for a in align]
    esc = lambda c: str(c).replace("|", "\\|")
    lines = ["| " + " | ".join(map(esc, headers)) + " |", "| " + " | ".join(sep) + " |"]
    lines += ["| " + " | ".join(esc(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def show_md(text: str) -> None:
    from IPython.display import Markdown, display
    display(Markdown(text))


def show_table(headers, rows, caption: str = "", align=None) -> None:
    show_md((f"**{caption}**\n\n" if caption else "") + md_table(headers, rows, align))


def note(text: str) -> None:
    """A notice that shows in the notebook and in a plain-text log alike."""
    print(text)


def source_caption(fig, *sources: str, fontsize: float = 7.5) -> None:
    """Write the sources of a figure (file | device | date, or a fresh-measurement label) under it."""
    import textwrap
    lines = []
    for s in sources:
        lines += textwrap.wrap("source: " + s, 150) or [""]
    fig.text(0.005, 0.005, "\n".join(lines), fontsize=fontsize, ha="left", va="bottom", color="0.25")
    h = fig.get_size_inches()[1]
    fig.tight_layout(rect=(0, min(0.4, (0.22 * len(lines) + 0.1) / h), 1, 1))


def ratio_bars(ax, x, values, width, **kw):
    """Bars of speed ratios drawn from 1 (up: faster, down: slower), for a log ratio axis;
    None/NaN values leave a gap."""
    import numpy as np
    v = np.array([np.nan if x_ is None else x_ for x_ in values], float)
    return ax.bar(x, v - 1.0, width, bottom=1.0, **kw)


def ratio_axis(ax, values, label: str):
    """Log-2 ratio axis with readable ticks around 1 covering ``values``."""
    import numpy as np
    v = np.array([x for x in values if x], float)
    lo, hi = (min(v.min(), 0.9), max(v.max(), 1.1)) if v.size else (0.5, 2.0)
    ax.set_yscale("log", base=2)
    ax.set_ylim(lo / 1.15, hi * 1.15)
    steps = (0.125, 0.25, 0.5, 0.8, 1.0, 1.25, 2.0, 4.0, 8.0) if hi / lo < 4 else (0.125, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
    ticks = [t for t in steps if lo / 1.15 <= t <= hi * 1.15]
    ax.set_yticks(ticks, [f"{t:g}" for t in ticks])
    ax.yaxis.set_minor_formatter(__import__("matplotlib").ticker.NullFormatter())
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_ylabel(label)
