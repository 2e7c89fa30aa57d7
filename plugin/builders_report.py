"""BVH quality and build speed per builder and scene, as one JSON document.

    python -m travlab.plugin.builders_report --out results/llvm/builders.json sibenik crytek_sponza lego

Every (scene, builder) is built afresh (the disk cache is bypassed, so the
times are build times) and reported with ``BVH.stats()``: SAH cost under the
paper's cost model (node 1, triangle 1), node, leaf and reference counts,
average leaf size, duplication, depth, build seconds. The device builders
(lbvh, ploc, dsbvh) run on the ``--variant``'s backend, after one warm-up build that
compiles their kernels (a one-time cost per machine: Dr.Jit caches them on
disk). The document records the CPU, the GPU where one is used, the load
average around the run and the date, since build times depend on them.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
from time import perf_counter

import numpy as np

BUILDERS = ("sah", "sweep", "sbvh", "lbvh", "ploc", "lbvh+treelet", "ploc+treelet", "ploc+split",
            "lbvh+split+treelet", "ploc+split+treelet", "dsbvh", "dsbvh+treelet")


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (or platform.processor())."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def load_average():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def scene_mesh(name: str, variant: str = "llvm_ad_rgb"):
    """(SceneRef, vertices, faces) of a scene name or path, as travlab's benchmark loads it."""
    from travlab import plugin
    from travlab.plugin.scene_triangles import scene_triangles
    from travlab.scenes.search import resolve

    plugin.use_variant(variant)
    ref = resolve(name)
    soup = scene_triangles(str(ref.xml_path))
    return ref, soup.vertices, soup.faces


def builder_spec(spec: str):
    """(builder name, options) of ``NAME[:option=value...]``, e.g. ``ploc+split:presplit=0.05``."""
    name, *pairs = spec.split(":")
    options = {}
    for pair in pairs:
        key, eq, value = pair.partition("=")
        if not eq:
            raise ValueError(f"builder spec {spec!r}: {pair!r} is not option=value")
        try:
            options[key] = int(value)
        except ValueError:
            try:
                options[key] = float(value)
            except ValueError:
                options[key] = value
    return name, options


def measure(vertices, faces, builder: str) -> dict:
    """One uncached build's statistics (``builder``: a builder_spec)."""
    from travlab import drjit_kernels as dk

    name, options = builder_spec(builder)
    bvh = dk.build(vertices, faces, builder=name, cache=False, **options)
    stats = bvh.stats()
    stats["options"] = bvh.options
    return stats


def warm_up(builders) -> None:
    """Build a small soup once with each device builder, so that its kernels are compiled."""
    from travlab import drjit_kernels as dk
    from travlab.drjit_kernels.memory import DEVICE_BUILD_BYTES_PER_TRIANGLE

    rng = np.random.default_rng(0)
    v = rng.random((3000, 3)).astype(np.float32)
    f = np.arange(3000, dtype=np.uint32).reshape(-1, 3)
    for b in builders:
        if b.partition("+")[0] in DEVICE_BUILD_BYTES_PER_TRIANGLE:
            name, options = builder_spec(b)
            dk.build(v, f, builder=name, cache=False, **options)


def report(scenes, builders=BUILDERS, echo=print, variant: str = "llvm_ad_rgb") -> dict:
    from travlab.drjit_kernels.device import device_name

    rows = []
    started = datetime.datetime.now(datetime.timezone.utc)
    load_before = load_average()
    warmed = False
    for name in scenes:
        t0 = perf_counter()
        ref, v, f = scene_mesh(name, variant)
        load_seconds = perf_counter() - t0
        if not warmed:
            warm_up(builders)
            warmed = True
        for builder in builders:
            stats = measure(v, f, builder)
            rows.append({"scene": ref.name, "triangles": int(f.shape[0]), **stats, "builder": builder})
            echo(f"{ref.name:16s} {builder:12s} SAH {stats['sah_cost']:9.3f}  nodes {stats['nodes']:9d}  "
                 f"leaves {stats['leaves']:8d}  avg leaf {stats['avg_leaf_size']:5.2f}  "
                 f"dup {stats['duplication']:5.3f}  depth {stats['depth']:3d}  "
                 f"{stats['build_seconds']:8.2f} s  (scene load {load_seconds:.1f} s)")
    by_scene = {}
    for row in rows:
        by_scene.setdefault(row["scene"], {})[row["builder"]] = row["sah_cost"]
    relative = {scene: {b: c / costs["sah"] for b, c in costs.items()}
                for scene, costs in by_scene.items() if costs.get("sah")}
    return {
        "about": "BVH quality and build time per builder and scene: SAH cost under the paper's GPU cost "
                 "model (node 1, triangle 1, areas relative to the root), node/leaf/reference counts, "
                 "duplication = references / triangles, depth, build seconds (sah, sweep, sbvh: numpy "
                 "on the host; lbvh, ploc: Dr.Jit on the variant's backend, kernels compiled beforehand; "
                 "one process, uncached; other work on the machine makes times noisy: see load_average)",
        "variant": variant,
        "device": device_name(variant),
        "date": started.isoformat(timespec="seconds"),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "load_average": {"before": load_before, "after": load_average()},
        "python": platform.python_version(),
        "numpy": np.__version__,
        "builders": list(builders),
        "sah_cost_relative_to_sah": relative,
        "runs": rows,
    }


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m travlab.plugin.builders_report", description=__doc__.split("\n\n")[0])
    p.add_argument("scenes", nargs="+", metavar="SCENE", help="scene name (from $TRAVLAB_SCENES) or path")
    p.add_argument("--out", required=True, help="JSON file to write (atomically)")
    p.add_argument("--builders", default=",".join(BUILDERS),
                   help="comma-separated builders, each NAME[:option=value...] (e.g. ploc+split:presplit=0.05)")
    p.add_argument("--variant", default="llvm_ad_rgb",
                   help="Mitsuba variant whose backend the device builders run on: llvm_ad_rgb | cuda_ad_rgb")
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    from travlab.drjit_kernels.build import BUILDER_NAMES as AVAILABLE

    from .atomic_file import write_json

    builders = tuple(b.strip() for b in args.builders.split(",") if b.strip())
    unknown = [b for b in builders if builder_spec(b)[0] not in AVAILABLE]
    if unknown or not builders:
        print(f"unknown builder(s) {', '.join(unknown) or '(none given)'}; valid: {', '.join(AVAILABLE)}",
              file=sys.stderr)
        return 2
    doc = report(args.scenes, builders, variant=args.variant)
    write_json(args.out, doc)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
