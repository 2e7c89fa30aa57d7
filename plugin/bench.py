"""The benchmark: one scene's primary, AO and diffuse rays through travlab's kernels and
Mitsuba's intersector, the same ray buffers for both, with agreement and MRays/s.

Follows the paper's protocol (DESIGN.md): Morton-ordered primary rays, N secondary rays
per primary hit in sorted batches of 2^20, AO rays of a fixed length (any hit), diffuse
rays unbounded (closest hit), trace kernels timed alone after warm-up (median of repeats).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import drjit as dr
import numpy as np

import drjit_kernels as dk
from drjit_kernels.config import parse_config_spec
from drjit_kernels.memory import check_trace_memory
from drjit_kernels.rays.secondary import (BATCH_SIZE, DEFAULT_AO_FRACTION, secondary_rays,
                                          sorted_batches)
from drjit_kernels.trace import check_accel, finish_hits, launch, prepare_rays

from .compare import Agreement
from .mitsuba_trace import mitsuba_any, mitsuba_closest
from .primary_rays import primary_rays
from .scene_triangles import finite_box, load_scene, scene_triangles
from .timing import kernel_ms, median_ms

RAY_TYPES = ("primary", "ao", "diffuse")
#: Mitsuba's default ray length, used for "unbounded" diffuse rays by both intersectors.
UNBOUNDED = 3.4028234663852886e38


@dataclass
class BenchOptions:
    ray_types: tuple = RAY_TYPES
    configs: tuple = ("baseline",)
    resolution: tuple | None = None     # None: the scene's film
    spp2: int = 32                      # secondary rays per primary hit
    warmup: int = 1
    repeats: int = 3
    sort: bool = True
    batch_size: int = BATCH_SIZE
    builder: str = "sah"
    ao_radius: float | None = None      # None: the scene manifest's, else a default
    skip_unsupported: bool = False
    drop_nonfinite: bool = False
    overrides: dict = field(default_factory=dict)   # flag overrides applied to every config
    stats: bool = True                  # per-ray work counters from one extra untimed launch
    mitsuba: bool = True                # also trace with Mitsuba (False: travlab timings only)


class _NullProgress:
    def stage(self, text, total=None): pass
    def advance(self, n=1): pass
    def build(self, done, total): pass


def _secondary_sets(soup, prim_rays, pixels, hits, scene_box, opts, ao_radius):
    """The AO and diffuse ray batches (Rays) from the primary hits."""
    hit = hits["hit"]
    o, d, _, _ = prim_rays.to_numpy()
    o, d = o[hit].astype(np.float64), d[hit].astype(np.float64)
    p = o + d * hits["t"][hit][:, None]
    f = soup.faces[hits["tri"][hit]]
    v = soup.vertices.astype(np.float64)
    normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    so, sd, _ = secondary_rays(p, normal, d, pixels[hit], opts.spp2, *scene_box)
    batches = sorted_batches(so, sd, *scene_box, batch_size=opts.batch_size, sort=opts.sort)
    out = {}
    for ray_type, tmax in (("ao", ao_radius), ("diffuse", UNBOUNDED)):
        if ray_type in opts.ray_types:
            out[ray_type] = [dk.Rays.from_numpy(so[b], sd[b], 0.0, tmax) for b in batches]
    return out


def _time_ours(accel, batches, cfg, any_hit, opts):
    prepared = [prepare_rays(b) for b in batches]
    results = None
    samples = []
    for rep in range(opts.warmup + opts.repeats):
        total, results = 0.0, []
        for p in prepared:
            out, ms = kernel_ms(launch, accel, p, cfg, any_hit)
            total += ms
            results.append(out)
        if rep >= opts.warmup:
            samples.append(total)
    hits = [finish_hits(accel, p[0], p[1], r[0], r[1]).numpy() for p, r in zip(prepared, results)]
    counters = None
    if opts.stats:     # one more, untimed launch with the counters compiled in
        sums, busy, slots = {}, 0.0, 0.0
        width = 32 if dk.backend().name == "cuda" else 16
        for p in prepared:
            _, _, c = launch(accel, p, cfg, any_hit, stats=True)
            for k, v in c.items():
                sums[k] = sums.get(k, 0) + int(dr.sum(dr.uint64_array_t(type(v))(v))[0])
            it = np.array(c["iterations"], np.float64)
            groups = it[:len(it) // width * width].reshape(-1, width)
            busy, slots = busy + groups.sum(), slots + groups.max(axis=1).sum() * width
        n = sum(len(p[4]) for p in prepared)
        counters = {f"{k}_per_ray": v / max(n, 1) for k, v in sums.items()}
        if not cfg.persistent and slots:
            # Loop iterations of each ray over those of the slowest ray of its SIMD packet
            # (LLVM: 16 lanes) or warp (CUDA: 32): an estimate of the paper's SIMD efficiency.
            counters["simd_efficiency_estimate"] = busy / slots
    return median_ms(samples), hits, counters


def _time_mitsuba(scene, batches, any_hit, coherent, opts):
    fn = (lambda b: mitsuba_any(scene, b, coherent)) if any_hit else \
         (lambda b: mitsuba_closest(scene, b, coherent))
    samples, results = [], None
    for rep in range(opts.warmup + opts.repeats):
        total, results = 0.0, []
        for b in batches:
            out, ms = kernel_ms(fn, b)
            total += ms
            results.append(out)
        if rep >= opts.warmup:
            samples.append(total)
    return median_ms(samples), results


@dataclass
class SceneSetup:
    """What every configuration of a scene shares: triangles, tree, packed buffers and the
    ray batches (made once per scene and options; secondary rays from the baseline
    kernel's primary hits)."""
    scene: object
    soup: object
    bvh: object
    build_seconds: float
    scene_box: tuple
    ao_radius: float
    sets: dict
    accels: dict = field(default_factory=dict)

    def accel_for(self, cfg):
        key = (cfg.layout, cfg.stack_size)
        if key not in self.accels:
            self.accels[key] = dk.pack(self.bvh, layout=cfg.layout, stack_size=cfg.stack_size)
        check_accel(self.accels[key], cfg)
        return self.accels[key]


_setups = {}
#: scenes whose set-up is kept between calls (tune alternates between its scenes).
KEEP_SETUPS = 2


def prepare_scene(ref, opts: BenchOptions, progress) -> SceneSetup:
    key = (str(ref.xml_path), dk.backend().name, opts.resolution, opts.spp2, opts.sort,
           opts.batch_size, opts.ao_radius, opts.builder, opts.skip_unsupported, opts.drop_nonfinite,
           tuple(opts.ray_types))
    if key in _setups:
        return _setups[key]
    while len(_setups) >= KEEP_SETUPS:
        _setups.pop(next(iter(_setups)))
    progress.stage(f"{ref.name}: loading scene")
    scene = load_scene(ref.xml_path)
    soup = scene_triangles(scene, skip_unsupported=opts.skip_unsupported,
                           drop_nonfinite=opts.drop_nonfinite)
    progress.stage(f"{ref.name}: building BVH ({opts.builder}, {soup.n_triangles:,} triangles)",
                   total=soup.n_triangles)
    t0 = time.perf_counter()
    bvh = dk.build(soup.vertices, soup.faces, builder=opts.builder, progress=progress.build,
                   drop_nonfinite=opts.drop_nonfinite)
    build_seconds = bvh.build_seconds if bvh.cached else time.perf_counter() - t0   # cached: the original build's
    scene_box = finite_box(soup.vertices)
    diag = float(np.linalg.norm(scene_box[1] - scene_box[0]))
    ao_radius = opts.ao_radius or getattr(ref, "ao_radius", None) or DEFAULT_AO_FRACTION * diag
    setup = SceneSetup(scene, soup, bvh, build_seconds, scene_box, ao_radius, {})

    width, height = opts.resolution or scene.sensors()[0].film().crop_size()
    check_trace_memory(width * height)
    prim, pixels = primary_rays(scene, opts.resolution)
    base = dk.TraversalConfig()
    prim_hits = dk.trace(setup.accel_for(base), prim, base).numpy()
    setup.sets["primary"] = [prim]
    if {"ao", "diffuse"} & set(opts.ray_types):
        progress.stage(f"{ref.name}: generating secondary rays")
        n_secondary = int(prim_hits["hit"].sum()) * opts.spp2
        n_types = len({"ao", "diffuse"} & set(opts.ray_types))
        check_trace_memory(min(opts.batch_size, n_secondary), stats=opts.stats,
                           extra_bytes=32 * n_secondary * n_types)
        setup.sets.update(_secondary_sets(soup, prim, pixels, prim_hits, scene_box, opts, ao_radius))
    _setups[key] = setup
    return setup


def bench_scene(ref, opts: BenchOptions, progress=None, rows=None) -> list[dict]:
    """Benchmark rows (DESIGN.md's JSON schema) of one resolved scene for every ray type
    and configuration of ``opts``, appended to ``rows`` (a new list by default) as each is
    measured, so that an interrupted run keeps the ones done."""
    progress = progress or _NullProgress()
    configs = [(spec, parse_config_spec(spec, **opts.overrides)) for spec in opts.configs]
    setup = prepare_scene(ref, opts, progress)
    scene, soup, bvh, sets = setup.scene, setup.soup, setup.bvh, setup.sets
    accel_for, ao_radius, build_seconds = setup.accel_for, setup.ao_radius, setup.build_seconds

    rows = [] if rows is None else rows
    common = {"scene": ref.name, "triangles": soup.n_triangles, "builder": opts.builder,
              "build_seconds": build_seconds,
              "bvh": bvh.stats(), "resolution": list(opts.resolution or
                                                     scene.sensors()[0].film().crop_size()),
              "skipped_shapes": soup.skipped, "nonfinite_shapes": soup.nonfinite}
    for ray_type in opts.ray_types:
        batches = sets[ray_type]
        n_rays = sum(len(b) for b in batches)
        any_hit = ray_type == "ao"
        mi_ms, mi_out, mi_np = 0.0, [], []
        if opts.mitsuba:
            progress.stage(f"{ref.name} {ray_type}: Mitsuba ({n_rays:,} rays)")
            mi_ms, mi_out = _time_mitsuba(soup.scene, batches, any_hit, ray_type == "primary", opts)
        for out in mi_out:
            if any_hit:
                mi_np.append({"hit": np.array(out)})
            else:
                t, shape, prim_index, valid = out
                gid = dr.select(valid, soup.global_ids(shape, prim_index), 0xFFFFFFFF)
                mi_np.append({"hit": np.array(valid), "tri": np.array(gid), "t": np.array(t)})
        for name, cfg in configs:
            progress.stage(f"{ref.name} {ray_type}: travlab {name} ({n_rays:,} rays)")
            try:
                accel = accel_for(cfg)
                ms, hits, counters = _time_ours(accel, batches, cfg, any_hit, opts)
            except Exception as e:        # a failing config is reported; the others go on
                progress.stage(f"{ref.name} {ray_type}: travlab {name} FAILED: {e}")
                rows.append({**common, "ray_type": ray_type, "config": name, "flags": cfg.flags(),
                             "rays": n_rays, "error": f"{type(e).__name__}: {e}",
                             "mrays_per_s": None,
                             "mitsuba_mrays_per_s": n_rays / (mi_ms * 1e3) if mi_ms > 0 else None,
                             "hit_agreement": None, "triangle_agreement": None,
                             "max_rel_t_error": None})
                continue
            agree = Agreement()
            for h, m in zip(hits, mi_np):
                if any_hit:
                    agree.add_any(h["hit"], m["hit"])
                else:
                    agree.add_closest(h["hit"], h["tri"], h["t"], m["hit"], m["tri"], m["t"])
            rows.append({
                **common, "ray_type": ray_type, "config": name, "flags": cfg.flags(),
                "rays": n_rays,
                "mrays_per_s": n_rays / (ms * 1e3) if ms > 0 else None,
                "mitsuba_mrays_per_s": n_rays / (mi_ms * 1e3) if mi_ms > 0 else None,
                "kernel_ms": ms, "mitsuba_kernel_ms": mi_ms if opts.mitsuba else None,
                "hit_agreement": agree.hit_agreement if opts.mitsuba else None,
                "triangle_agreement": None if any_hit or not opts.mitsuba else agree.triangle_agreement,
                "max_rel_t_error": None if any_hit or not opts.mitsuba else agree.max_rel_t_error,
                "hits": int(sum(h["hit"].sum() for h in hits)),
                "mitsuba_hits": agree.mitsuba_hits if opts.mitsuba else None,
                "ao_radius": ao_radius if ray_type == "ao" else None,
                "batches": len(batches), "sorted": opts.sort and ray_type != "primary",
                "bytes_per_triangle": accel.bytes_per_triangle(),
                "layout_bytes": accel.bytes,
                "wide_bvh": accel.wide.stats() if cfg.layout == "cwbvh8" else None,
                "stats": counters,
            })
    return rows
