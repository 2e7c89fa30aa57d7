"""Stored tuning results: the best TraversalConfig measured by ``travlab tune`` per
backend and device, which the ``auto`` preset uses.

Stored in ``$TRAVLAB_CACHE/tuning.json`` (default ``~/.cache/travlab/tuning.json``), one
entry per "backend | device name". Without an entry, ``auto`` is the documented default
for the backend (DEFAULT_AUTO).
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
#: steps, each a few packet gathers whatever its width). CUDA: what ``travlab tune`` found on
#: an H100 (results/cuda/tune.json), still the fastest at the full protocol in
#: results/cuda/cwbvh8_variants.json: bvh2, the if-if loop with integer min/max.
DEFAULT_AUTO = {
    "llvm": {"layout": "cwbvh8", "int_minmax": True},
    "cuda": {"loop": "if_if", "int_minmax": True},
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


def auto_flags(backend_name: str | None = None) -> tuple[dict, str]:
    """(flags, source) of the ``auto`` preset on this backend and device."""
    name = backend_name or backend().name
    entry = load_all().get(device_key(name))
    if isinstance(entry, dict) and isinstance(entry.get("flags"), dict):
        return dict(entry["flags"]), f"tuned ({tuning_file()})"
    return dict(DEFAULT_AUTO[name]), "default"


def store(flags: dict, result: dict, backend_name: str | None = None) -> Path:
    """Record ``flags`` as the tuned configuration of this backend and device (atomic write)."""
    path = tuning_file()
    data = load_all()
    data[device_key(backend_name)] = {"flags": flags, **result}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tuning.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=1)
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(tmp, 0o666 & ~mask)
    os.replace(tmp, path)
    return path
