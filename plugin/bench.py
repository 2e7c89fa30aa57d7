"""The benchmark: one scene's primary, AO and diffuse rays through travlab's kernels and
Mitsuba's intersector, the same ray buffers for both, with agreement and MRays/s.

Follows the paper's protocol (DESIGN.md): Morton-ordered primary rays, N secondary rays
per primary hit in sorted batches of 2^20, AO rays of a fixed length (any hit), diffuse
rays unbounded (closest hit), trace kernels timed alone after warm-up (median of repeats).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import drjit as dr
import numpy as np

from travlab import drjit_kernels as dk
from travlab.drjit_kernels.config import parse_config_spec
from travlab.drjit_kernels.cpu_target import llvm_target
from travlab.drjit_kernels.layout.instances import bvh_woop_ratio
from travlab.drjit_kernels.memory import check_trace_memory
from travlab.drjit_kernels.rays.device import gathered_rays, sorted_batches_device
from travlab.drjit_kernels.rays.secondary import BATCH_SIZE, DEFAULT_AO_FRACTION
from travlab.drjit_kernels.tuning import RAY_TYPES

from .compare import Agreement
from .intersectors import MitsubaIntersector, TravlabIntersector
from .pipeline import clear_cache as clear_scenes, prepared_scene
from .primary_rays import film_resolution, primary_rays
from .scene_triangles import load_scene
from .timing import kernel_ms, median_ms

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
    rounds: int = 1                     # > 1: every intersector timed in turn, round after round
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


def work_units(opts: BenchOptions, scenes: int) -> float:
    """The benchmark's work, for a progress display's time estimate: per scene its set-up
    and, per ray type, each intersector's measurement, weighted by its rays (a secondary
    ray type has about ``spp2`` rays per primary ray)."""
    per_type = {"primary": 1.0, "ao": float(opts.spp2), "diffuse": float(opts.spp2)}
    measured = len(opts.configs) + (1 if opts.mitsuba else 0)
    return scenes * (SETUP_UNITS * opts.spp2 + measured * sum(per_type[r] for r in opts.ray_types))


#: a scene's set-up (load, build, rays) in work units of one primary-ray measurement per spp2.
SETUP_UNITS = 2.0


def _secondary_sets(data, prim_rays, pixels, hits, opts, ao_radius):
    """The AO and diffuse ray batches (Rays) from the primary hits."""
    hit = hits["hit"]
    o, d, _, _ = prim_rays.to_numpy()
    o, d = o[hit].astype(np.float64), d[hit].astype(np.float64)
    p = o + d * hits["t"][hit][:, None]
    so, sd, _ = data.secondary_rays_device(p, hits["tri"][hit], d, pixels[hit], opts.spp2)
    batches = sorted_batches_device(so, sd, *data.box, batch_size=opts.batch_size, sort=opts.sort)
    out = {}
    for ray_type, tmax in (("ao", ao_radius), ("diffuse", UNBOUNDED)):
        if ray_type in opts.ray_types:
            out[ray_type] = [gathered_rays(so, sd, b, 0.0, tmax) for b in batches]
    return out


class Timing:
    """Kernel-time samples of one intersector on one ray set, taken a round at a time: the
    first round runs ``opts.warmup`` untimed launches, each round ``opts.repeats`` timed ones
    (each the kernel time of its launches summed over the batches)."""

    def __init__(self, inter, batches, any_hit: bool, opts):
        self.inter, self.any_hit, self.opts = inter, any_hit, opts
        self.prepared = [inter.prepare(b) for b in batches]
        self.samples, self.raw, self.rounds = [], None, 0

    def round(self):
        warmup = self.opts.warmup if self.rounds == 0 else 0
        for rep in range(warmup + self.opts.repeats):
            total, raw = 0.0, []
            for p in self.prepared:
                out, ms = kernel_ms(self.inter.launch, p, self.any_hit)
                total += ms
                raw.append(out)
            if rep >= warmup:
                self.samples.append(total)
        self.raw, self.rounds = raw, self.rounds + 1

    def result(self):
        """(median ms over every round's samples, numpy hits per batch of the last launch)."""
        return median_ms(self.samples), [self.inter.hits(p, r, self.any_hit)
                                         for p, r in zip(self.prepared, self.raw)]


def simd_width() -> int:
    """Lanes that run in lockstep: a CUDA warp, or the LLVM target's vector width (16 with
    AVX-512, 8 with AVX2)."""
    if dk.backend().name == "cuda":
        return 32
    target = llvm_target()
    return target["vector_width"] if target else 16


def work_counters(inter, batches, any_hit: bool) -> dict:
    """Per-ray averages of the kernel's work counters over ``batches`` (one more, untimed
    launch with the counters compiled in), and the SIMD efficiency estimate."""
    sums, busy, slots, n = {}, 0.0, 0.0, 0
    width = simd_width()
    for b in batches:
        p = inter.prepare(b)
        c = inter.counters(p, any_hit)
        for k, v in c.items():
            sums[k] = sums.get(k, 0) + int(dr.sum(dr.uint64_array_t(type(v))(v))[0])
        # A lane of a packet kernel traces K rays, each charged the packet's iterations: one per lane.
        it = np.array(c["iterations"], np.float64)[::inter.cfg.packet]
        groups = it[:len(it) // width * width].reshape(-1, width)
        busy, slots = busy + groups.sum(), slots + groups.max(axis=1).sum() * width
        n += len(b)
    counters = {f"{k}_per_ray": v / max(n, 1) for k, v in sums.items()}
    if "packet_rays" in sums and sums.get("inner_nodes"):
        # Each ray carries its packet's counts, so the ratio of the sums is the packets' own.
        counters["packet_utilisation"] = sums["packet_rays"] / (inter.cfg.packet * sums["inner_nodes"])
    if not inter.cfg.persistent and slots:
        # Loop iterations of each lane over those of the slowest lane of its SIMD vector
        # (LLVM: the target's width) or warp (CUDA: 32): an estimate of the paper's SIMD efficiency.
        counters["simd_efficiency_estimate"] = busy / slots
        counters["simd_width"] = width
    return counters


@dataclass
class SceneSetup:
    """What every configuration of a scene shares: the prepared scene (triangles, tree,
    packed buffers) and the ray batches (made once per scene and options; secondary rays
    from the baseline kernel's primary hits)."""
    data: object
    ao_radius: float
    resolution: tuple
    sets: dict

    def accel_for(self, cfg):
        return self.data.accel(cfg)


_setups = {}


def clear_cache():
    """Forget the prepared scenes and ray sets (and so Mitsuba's scenes: a live scene's shapes
    stay in Dr.Jit's registry, and every symbolic call on shapes traces one callable per shape)."""
    _setups.clear()
    clear_scenes()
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
    built = []

    def on_build(label, done, total):
        if not built:
            progress.stage(f"{ref.name}: {label}", total=total)
            built.append(True)
        progress.build(done, total)
    data = prepared_scene(scene, builder=opts.builder, skip_unsupported=opts.skip_unsupported,
                          drop_nonfinite=opts.drop_nonfinite, progress=on_build)
    ao_radius = opts.ao_radius or getattr(ref, "ao_radius", None) or DEFAULT_AO_FRACTION * data.diagonal
    resolution = tuple(opts.resolution or film_resolution(scene))
    check_trace_memory(resolution[0] * resolution[1])
    prim, pixels = primary_rays(scene, opts.resolution)
    prim_hits = TravlabIntersector(data, dk.TraversalConfig()).trace(prim)
    setup = SceneSetup(data, ao_radius, resolution, {"primary": [prim]})
    if {"ao", "diffuse"} & set(opts.ray_types):
        progress.stage(f"{ref.name}: generating secondary rays")
        n_secondary = int(prim_hits["hit"].sum()) * opts.spp2
        n_types = len({"ao", "diffuse"} & set(opts.ray_types))
        check_trace_memory(min(opts.batch_size, n_secondary), stats=opts.stats,
                           extra_bytes=32 * n_secondary * n_types)
        setup.sets.update(_secondary_sets(data, prim, pixels, prim_hits, opts, ao_radius))
    _setups[key] = setup
    progress.advance(SETUP_UNITS * opts.spp2)
    return setup


def bench_scene(ref, opts: BenchOptions, progress=None, rows=None) -> list[dict]:
    """Benchmark rows (DESIGN.md's JSON schema) of one resolved scene for every ray type
    and configuration of ``opts``, appended to ``rows`` (a new list by default) as each is
    measured, so that an interrupted run keeps the ones done."""
    progress = progress or _NullProgress()
    configs = [(spec, parse_config_spec(spec, **opts.overrides)) for spec in opts.configs]
    setup = prepare_scene(ref, opts, progress)
    data, sets, ao_radius = setup.data, setup.sets, setup.ao_radius

    rows = [] if rows is None else rows
    common = {"scene": ref.name, "triangles": data.soup.n_triangles, "builder": opts.builder,
              "analytic_primitives": data.soup.n_primitives - data.soup.n_triangles,
              "instances": len(data.soup.instances) if data.soup.instances is not None else 0,
              "instanced_primitives": data.soup.n_instanced,
              "build_seconds": data.build_seconds, "bvh": data.bvh.stats(),
              "woop_error_ratio": bvh_woop_ratio(data.bvh),
              "resolution": list(setup.resolution),
              "skipped_shapes": data.soup.skipped, "nonfinite_shapes": data.soup.nonfinite}
    for ray_type in opts.ray_types:
        # ``auto`` resolves per ray type (camera rays may take packets where others do not).
        cfgs = {spec: parse_config_spec(spec, ray_type, **opts.overrides) for spec in opts.configs}
        batches = sets[ray_type]
        n_rays = sum(len(b) for b in batches)
        any_hit = ray_type == "ao"
        units = 1.0 if ray_type == "primary" else float(opts.spp2)
        mi_ms, mi_hits = 0.0, []
        timings, failed = {}, {}

        def timing(key):
            if key not in timings:
                inter = MitsubaIntersector(data, coherent=ray_type == "primary") if key is None \
                    else TravlabIntersector(data, cfgs[key])
                timings[key] = Timing(inter, batches, any_hit, opts)
            return timings[key]
        # One group after another: each intersector in all its rounds, or (rounds > 1) all of
        # them in turn each round, so that drift on a shared machine reaches all alike.
        keys = ([None] if opts.mitsuba else []) + [name for name, _ in configs]
        groups = [[k] for k in keys] if opts.rounds == 1 else [list(dict.fromkeys(keys))]
        for group in groups:
            for _ in range(opts.rounds):
                for key in group:
                    if key in failed:
                        continue
                    progress.stage(f"{ref.name} {ray_type}: " + ("Mitsuba" if key is None else f"travlab {key}")
                                   + f" ({n_rays:,} rays)")
                    try:
                        timing(key).round()
                    except Exception as e:     # a failing config is reported; the others go on
                        if key is None:
                            raise
                        failed[key] = e
                        timings.pop(key, None)
                    progress.advance(units / opts.rounds)
            for key in group:
                if key is None:
                    mi_ms, mi_hits = timings.pop(None).result()
                    continue
                cfg, e = cfgs[key], failed.get(key)
                if e is None:
                    try:
                        ours = timings[key].inter
                        ms, hits = timings.pop(key).result()
                        counters = work_counters(ours, batches, any_hit) if opts.stats else None
                    except Exception as error:
                        e = error
                if e is not None:
                    progress.stage(f"{ref.name} {ray_type}: travlab {key} FAILED: {e}")
                    rows.append({**common, "ray_type": ray_type, "config": key, "flags": cfg.flags(),
                                 "rays": n_rays, "error": f"{type(e).__name__}: {e}",
                                 "mrays_per_s": None,
                                 "mitsuba_mrays_per_s": n_rays / (mi_ms * 1e3) if mi_ms > 0 else None,
                                 "hit_agreement": None, "triangle_agreement": None,
                                 "max_rel_t_error": None})
                    continue
                rows.append(_row(common, ray_type, key, cfg, ours, batches, hits, mi_hits, ms, mi_ms,
                                 n_rays, counters, any_hit, ao_radius, opts))
    return rows


def _row(common, ray_type, name, cfg, ours, batches, hits, mi_hits, ms, mi_ms, n_rays, counters,
         any_hit, ao_radius, opts) -> dict:
    """One benchmark row (DESIGN.md's JSON schema)."""
    agree = Agreement()
    for h, m in zip(hits, mi_hits):
        if any_hit:
            agree.add_any(h["hit"], m["hit"])
        else:
            agree.add_closest(h["hit"], h["tri"], h["t"], m["hit"], m["tri"], m["t"])
    return {
        **common, "ray_type": ray_type, "config": name, "flags": cfg.flags(),
        "triangle_test_used": ours.triangle_test, "rays": n_rays,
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
        "bytes_per_triangle": ours.accel.bytes_per_triangle(),
        "layout_bytes": ours.accel.bytes,
        "wide_bvh": ours.accel.wide.stats() if cfg.layout == "cwbvh8" else None,
        "stats": counters,
    }
