"""Stored tuning results: the best TraversalConfig measured by ``travlab tune`` per
backend and device, which the ``auto`` preset uses, and per ray type the flags that beat it
on that ray type alone (packets for camera rays on the CPU).

Stored in ``$TRAVLAB_CACHE/tuning.json`` (default ``~/.cache/travlab/tuning.json``), one
entry per "backend | device name": ``flags``, and ``per_ray_type`` {ray type: flags laid
over them}. Without an entry, ``auto`` is the documented default for the backend
(DEFAULT_AUTO, DEFAULT_AUTO_PER_RAY_TYPE).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from .backend import backend
from .device import device_name

#: ``auto`` without a tuning result, per backend. LLVM: the 8-wide layout with integer
#: min/max, 1.3-2.1x bvh2's fastest preset in results/llvm/cwbvh8.json (fewer traversal
#: steps, each a few packet gathers whatever its width), with the stack's top three entries
#: in registers: AO 1.07-1.09x, diffuse 1.14-1.17x, per-ray camera rays 1.00-1.05x on an AVX2
#: EPYC (results/llvm/stack_top.json), where each local-memory push is a scatter. CUDA: what
#: ``travlab tune`` found on an H100 (results/cuda/tune.json), still the fastest at the full protocol in
#: results/cuda/cwbvh8_variants.json: bvh2, the if-if loop with integer min/max. Both: any-hit
#: rays take the farthest hit child first, which finds an occluder after fewer nodes (AO rays:
#: results/llvm/any_hit_order_flag.json, results/cuda/any_hit_order_flag.json).
DEFAULT_AUTO = {
    "llvm": {"layout": "cwbvh8", "int_minmax": True, "stack_top": 3, "any_hit_order": "farthest"},
    "cuda": {"loop": "if_if", "int_minmax": True, "any_hit_order": "farthest"},
}


#: the ray types ``auto`` may be resolved for (the benchmark's and the integrator's).
RAY_TYPES = ("primary", "ao", "diffuse")

#: ``auto``'s flags for one ray type, laid over DEFAULT_AUTO. LLVM camera rays: packets on the
#: 8-wide layout, 1.2-1.4x its per-ray kernel on both benchmark scenes on every CPU measured
#: (results/llvm/isa_avx2_trees.json, AVX2; packets_camera.json and isa_avx2.json, AVX-512), of
#: 8 rays with the node's planes decoded once a packet (packet_planes), ahead of packets of 4
#: without on Sapphire Rapids, on Zen 5 and on Zen 5 held to AVX2 (results/llvm/
#: packet_planes_isa_spr.json, packet_planes_isa_znver5.json), its children tested in a loop
#: (child_loop: half the code, results/llvm/child_loop_isa_znver5.json); AO and diffuse rays lose with
#: packets (0.5-0.9x) and stay per ray. CUDA: per-ray traversal beats packets on every ray type
#: (results/cuda/packets.json).
DEFAULT_AUTO_PER_RAY_TYPE = {
    "llvm": {"primary": {"packet": 8, "packet_planes": True, "child_loop": True}},
    "cuda": {},
}


def tuning_file() -> Path:
    root = os.environ.get("TRAVLAB_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "travlab") / "tuning.json"


def device_key(backend_name: str | None = None) -> str:
    name = backend_name or backend().name
    return f"{name} | {device_name(name)}"


def load_all() -> dict:
    path = tuning_file()
    try:
        data = json.loads(path.read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def auto_flags(backend_name: str | None = None, ray_type: str | None = None) -> tuple[dict, str]:
    """(flags, source) of the ``auto`` preset on this backend and device; for a
    ``ray_type`` (one of RAY_TYPES), with that ray type's flags laid over them."""
    if ray_type is not None and ray_type not in RAY_TYPES:
        raise ValueError(f"auto: unknown ray type {ray_type!r}; valid ray types: {', '.join(RAY_TYPES)}")
    name = backend_name or backend().name
    entry = load_all().get(device_key(name))
    if isinstance(entry, dict) and isinstance(entry.get("flags"), dict):
        flags, source = dict(entry["flags"]), f"tuned ({tuning_file()})"
        per_ray = entry.get("per_ray_type") if isinstance(entry.get("per_ray_type"), dict) else {}
    else:
        flags, source = dict(DEFAULT_AUTO[name]), "default"
        per_ray = DEFAULT_AUTO_PER_RAY_TYPE[name]
    extra = per_ray.get(ray_type) if ray_type is not None else None
    if isinstance(extra, dict):
        flags.update(extra)
    return flags, source


def store(flags: dict, result: dict, backend_name: str | None = None, per_ray_type: dict | None = None) -> Path:
    """Record ``flags`` as the tuned configuration of this backend and device, and
    ``per_ray_type`` {ray type: flags laid over them} (atomic write)."""
    path = tuning_file()
    data = load_all()
    data[device_key(backend_name)] = {"flags": flags, "per_ray_type": per_ray_type or {}, **result}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tuning.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=1)
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(tmp, 0o666 & ~mask)
    os.replace(tmp, path)
    return path
