"""``travlab tune``: search the flag space on the current backend and device and store the
best configuration for the ``auto`` preset.

Coordinate descent from ``baseline``: for each flag in turn, every value it can take with
the others fixed is timed on the given scenes and ray types, and the fastest is kept when it
beats the current configuration, timed in the same step, by more than 1%; passes repeat until
nothing changes. The score is the geometric mean of MRays/s over all
(scene, ray type) pairs, so no single ray type dominates. Then, per ray type, every packet
size on top of that configuration is timed on that ray type alone, and one that beats the
configuration's own by more than 1% in the same step is stored for that ray type
(tuning.py's ``per_ray_type``): on the CPU camera rays gain from packets that AO and
diffuse rays lose with.
"""

from __future__ import annotations

import math

from travlab.drjit_kernels.config import CHOICES, TUNABLE, TraversalConfig
from travlab.drjit_kernels.tuning import store

from .bench import bench_scene


def _spec(flags: dict) -> str:
    return "baseline" + "".join(f":{k}={str(v).lower()}" for k, v in sorted(flags.items())
                                if v != getattr(TraversalConfig(), k))


def score(rows, spec) -> float:
    rates = [r["mrays_per_s"] for r in rows if r["config"] == spec and r["mrays_per_s"]]
    return math.exp(sum(math.log(x) for x in rates) / len(rates)) if rates else 0.0


#: flags a packet kernel needs at their defaults (TraversalConfig: packets are while-while loops).
PACKET_NEEDS = ("loop", "postpone", "persistent")


def _candidates(best: dict, flag: str) -> list:
    """(spec, flags) of ``best`` with each value of ``flag`` that forms a valid configuration;
    a packet size that ``best``'s loop flags exclude comes with those flags at their defaults
    (so that a per-ray if-if best still has its packets tried)."""
    out = []
    for value in CHOICES[flag]:
        trials = [{**best, flag: value}]
        if flag == "packet":
            trials.append({k: v for k, v in trials[0].items() if k not in PACKET_NEEDS})
        for trial in trials:
            try:
                TraversalConfig(**trial)
            except ValueError:
                continue
            out.append((_spec(trial), trial))
            break
    return out


def tune(refs, opts, progress=None, passes: int = 2, log=print):
    """(best flags, best score, every measured row)."""
    best = {}
    all_rows = []
    best_score = None
    for _ in range(passes):
        changed = False
        for flag in TUNABLE:
            candidates = _candidates(best, flag)
            specs = list(dict.fromkeys(spec for spec, _ in candidates))
            opts.configs = tuple(specs)
            rows = [r for ref in refs for r in bench_scene(ref, opts, progress)]
            all_rows.extend(rows)
            scored = sorted(((score(rows, spec), spec, trial) for spec, trial in candidates),
                            key=lambda x: -x[0])
            log(f"{flag}: " + ", ".join(f"{flag}={str(trial[flag]).lower()} {s:.2f}"
                                        for s, _, trial in scored))
            # Against the current best as measured in this same step (scores of different
            # steps are different runs): switch only for a 1% gain.
            top_score, top_spec, top = scored[0]
            current = score(rows, _spec(best))
            if top_spec != _spec(best) and top_score > current * 1.01:
                best, changed = {k: v for k, v in top.items() if v != getattr(TraversalConfig(), k)}, True
                best_score = top_score
            else:
                best_score = current
        if not changed:
            break
    return best, best_score, all_rows


def tune_per_ray_type(refs, opts, best: dict, progress=None, log=print):
    """({ray type: flags laid over ``best``}, the rows measured): the packet size that beats
    ``best``'s own on one ray type alone by more than 1%, timed in one step."""
    candidates = _candidates(best, "packet")
    if len(candidates) < 2:
        return {}, []
    opts.configs = tuple(dict.fromkeys(spec for spec, _ in candidates))
    rows = [r for ref in refs for r in bench_scene(ref, opts, progress)]
    current = _spec(best)
    per_ray_type = {}
    for ray_type in opts.ray_types:
        mine = [r for r in rows if r["ray_type"] == ray_type]
        scored = sorted(((score(mine, spec), spec, trial) for spec, trial in candidates), key=lambda x: -x[0])
        log(f"{ray_type} rays, packet: " + ", ".join(f"packet={trial['packet']} {s:.2f}" for s, _, trial in scored))
        top_score, top_spec, top = scored[0]
        if top_spec != current and top_score > score(mine, current) * 1.01:
            per_ray_type[ray_type] = {"packet": top["packet"],
                                      **{k: getattr(TraversalConfig(), k) for k in PACKET_NEEDS
                                         if k in best and k not in top}}
    rows += tune_packet_kernel_flags(refs, opts, best, per_ray_type, progress, log)
    return per_ray_type, rows


#: the flags of the 8-wide packet kernels alone, each timed on and off in this order where the
#: ray type's kernel reads it (child_loop only where packet_planes won).
PACKET_KERNEL_FLAGS = ("packet_planes", "child_loop")


def tune_packet_kernel_flags(refs, opts, best: dict, per_ray_type: dict, progress=None, log=print):
    """The rows of timing packet_planes, then child_loop, on each ray type that traces 8-wide
    packets (they have no effect on other kernels), with and without, one step each; sets each
    in ``per_ray_type`` where it wins by more than 1%."""
    rows, ray_types = [], opts.ray_types
    try:
        for ray_type in ray_types:
            for name in PACKET_KERNEL_FLAGS:
                flags = {**best, **per_ray_type.get(ray_type, {})}
                trial = TraversalConfig(**flags)
                if trial.replace(**{name: True}) == trial:
                    continue
                pair = [_spec(flags), _spec({**flags, name: True})]
                opts.configs, opts.ray_types = tuple(pair), (ray_type,)
                mine = [r for ref in refs for r in bench_scene(ref, opts, progress)]
                rows += mine
                off, on = (score(mine, spec) for spec in pair)
                log(f"{ray_type} rays, {name}: false {off:.2f}, true {on:.2f}")
                if on > off * 1.01:
                    per_ray_type[ray_type] = {**per_ray_type.get(ray_type, {}), name: True}
    finally:
        opts.ray_types = ray_types
    return rows


def run_tune(refs, opts, variant, progress=None, log=print):
    """(flags, score, rows, stored file, per-ray-type flags) of a full tuning run."""
    best, best_score, rows = tune(refs, opts, progress, log=log)
    per_ray_type, more = tune_per_ray_type(refs, opts, best, progress, log=log)
    flags = TraversalConfig(**best).flags()
    path = store(flags, {"score_mrays_per_s_geomean": best_score, "variant": variant,
                         "scenes": [r.name for r in refs], "ray_types": list(opts.ray_types),
                         "resolution": list(opts.resolution) if opts.resolution else None,
                         "spp2": opts.spp2}, per_ray_type=per_ray_type)
    return flags, best_score, rows + more, path, per_ray_type
