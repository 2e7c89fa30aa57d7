"""The benchmark's result document (DESIGN.md's JSON schema) and its terminal table."""

from __future__ import annotations

import dataclasses
from importlib import metadata

import drjit as dr
import mitsuba as mi

from travlab.drjit_kernels.cpu_target import llvm_target
from travlab.drjit_kernels.device import device_name


def travlab_version() -> str:
    try:
        return metadata.version("travlab")
    except metadata.PackageNotFoundError:
        return "0.1.0+source"


def result_document(rows, variant, opts, started) -> dict:
    return {
        "travlab_version": travlab_version(),
        "variant": variant,
        "device": device_name(variant),
        "date": started.isoformat(timespec="seconds"),
        "mitsuba_version": mi.__version__,
        "drjit_version": dr.__version__,
        **({"cpu_target": llvm_target()} if variant.startswith("llvm") else {}),
        "options": {k: (list(v) if isinstance(v, tuple) else v)
                    for k, v in dataclasses.asdict(opts).items()},
        "timing": "trace kernels only (Dr.Jit kernel history), median of repeats after warm-up"
                  + (f", over {opts.rounds} rounds in which Mitsuba and every config ran in turn"
                     if opts.rounds > 1 else ""),
        "runs": rows,
    }


def _pct(x):
    return "-" if x is None else f"{100 * x:.3f}%"


#: what each column of the benchmark table measures (the table's caption, the README, --help).
COLUMNS = """\
travlab, Mitsuba: MRays/s of the trace kernels alone, on the same rays; ratio = travlab / Mitsuba.
hit agree: share of rays on which both hit something or both miss.
tri agree: of the rays both hit, the share on the same triangle or at the same distance (a tie).
max rel t err: the largest |t - t_Mitsuba| / t_Mitsuba over the rays both hit on the same
triangle: the single worst ray (grazing rays have an ill-conditioned t), not a typical error."""


def resolved_presets(runs) -> list[str]:
    """A line per config of ``runs`` named after the ``auto`` preset: the flags it ran with
    (those that differ from TraversalConfig's defaults) per ray type, which may differ."""
    from travlab.drjit_kernels.config import TraversalConfig
    default = TraversalConfig().flags()
    lines = {}
    for r in runs:
        if not str(r.get("config", "")).startswith("auto") or not isinstance(r.get("flags"), dict):
            continue
        flags = ", ".join(f"{k}={str(v).lower()}" for k, v in r["flags"].items() if v != default.get(k)) or "defaults"
        lines.setdefault(r["config"], {}).setdefault(flags, []).append(r["ray_type"])
    return [f"{name}: " + "; ".join(f"{', '.join(dict.fromkeys(rts))} rays {flags}" for flags, rts in by.items())
            for name, by in lines.items()]


def print_table(console, doc):
    from rich.table import Table
    table = Table(title=f"travlab {doc['travlab_version']} on {doc['device']} ({doc['variant']})")
    table.caption = "\n".join([COLUMNS, *resolved_presets(doc["runs"])])
    for col, just in (("scene", "left"), ("rays", "left"), ("config", "left"), ("count", "right"),
                      ("travlab", "right"), ("Mitsuba", "right"), ("ratio", "right"),
                      ("hit agree", "right"), ("tri agree", "right"), ("max rel t err", "right")):
        table.add_column(col, justify=just, overflow="fold")
    several = len({r.get("builder") for r in doc["runs"]}) > 1
    for r in doc["runs"]:
        ours, theirs = r["mrays_per_s"], r["mitsuba_mrays_per_s"]
        config = f"{r['config']} ({r.get('builder')})" if several else r["config"]
        table.add_row(r["scene"], r["ray_type"], config, f"{r['rays']:,}",
                      f"{ours:.1f}" if ours else "-", f"{theirs:.1f}" if theirs else "-",
                      f"{ours / theirs:.2f}x" if ours and theirs else "-",
                      _pct(r["hit_agreement"]), _pct(r["triangle_agreement"]),
                      "-" if r["max_rel_t_error"] is None else f"{r['max_rel_t_error']:.1e}")
    console.print(table)


def print_ablation(console, doc, base):
    """Per scene and ray type: each single-flag change of ``base`` as a speed ratio."""
    from rich.table import Table
    runs = doc["runs"]
    keys = list(dict.fromkeys((r["scene"], r["ray_type"]) for r in runs))
    table = Table(title=f"ablation of {base}: MRays/s relative to {base} (>1 faster)")
    table.add_column("change")
    for scene, ray_type in keys:
        table.add_column(f"{scene} {ray_type}", justify="right")
    rate = {(r["scene"], r["ray_type"], r["config"]): r["mrays_per_s"] for r in runs}
    for spec in dict.fromkeys(r["config"] for r in runs):
        cells = []
        for scene, ray_type in keys:
            b, x = rate.get((scene, ray_type, base)), rate.get((scene, ray_type, spec))
            cells.append(f"{b:.1f}" if spec == base and b else (f"{x / b:.2f}" if b and x else "-"))
        table.add_row(spec[len(base) + 1:] if spec.startswith(base + ":") else spec, *cells)
    console.print(table)
