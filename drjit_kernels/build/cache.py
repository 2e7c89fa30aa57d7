"""Disk cache of built BVHs: one checksummed ``.npz`` per (mesh, builder, options).

Files live in ``$TRAVLAB_CACHE`` or ``~/.cache/travlab/bvh``. A file is written
to a temporary name in the same directory and then renamed into place, so a
reader never sees half a file; a file that is truncated, corrupt or does not
match its key is reported, removed and treated as a miss, so the caller simply
rebuilds. Processes that build the same scene at once each write their own
temporary (a unique ``mkstemp`` name) and the last rename wins: every version is
complete and equal, and an unusable file is only removed while it is still the one
that was read, never a good one renamed over it meanwhile.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
from pathlib import Path
from time import perf_counter

import numpy as np

from .bvh import BVH

BUILDER_VERSION = 2
"""Bump whenever a builder's output changes, so that stale entries are never hit."""

_ARRAYS = ("lo", "hi", "left", "right", "first", "count", "prim_index")
_FIELDS = ("n_triangles", "builder", "options", "sah_cost", "depth", "build_seconds", "excluded", "origin")


def cache_dir() -> Path:
    """The cache directory: ``$TRAVLAB_CACHE`` if set, else ``~/.cache/travlab/bvh``."""
    env = os.environ.get("TRAVLAB_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "travlab" / "bvh"


def _hash_array(h, a: np.ndarray) -> None:
    a = np.ascontiguousarray(a)
    h.update(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.reshape(-1).view(np.uint8))


def cache_key(vertices, faces, builder: str, options: dict, analytic=None, instances=None) -> str:
    """blake2b of the mesh bytes and shapes, the analytic primitives, the builder, its sorted
    options and BUILDER_VERSION."""
    h = hashlib.blake2b(digest_size=20)
    _hash_array(h, np.asarray(vertices))
    _hash_array(h, np.asarray(faces))
    if analytic is not None:
        h.update(analytic.digest().encode())
    if instances is not None:
        h.update(b"instances" + instances.digest().encode())
    h.update(json.dumps([builder, sorted(options.items()), BUILDER_VERSION], default=repr).encode())
    return h.hexdigest()


def _checksum(arrays: dict, meta: str) -> str:
    h = hashlib.blake2b(digest_size=20)
    h.update(meta.encode())
    for name in _ARRAYS:
        h.update(name.encode())
        _hash_array(h, arrays[name])
    return h.hexdigest()


def _path(key: str) -> Path:
    return cache_dir() / f"{key}.npz"


def store(key: str, bvh: BVH) -> Path:
    """Write ``bvh`` under ``key`` atomically (temporary file, then ``os.replace``)."""
    directory = cache_dir()
    directory.mkdir(parents=True, exist_ok=True)
    arrays = {name: np.ascontiguousarray(getattr(bvh, name)) for name in _ARRAYS}
    meta = json.dumps({"key": key, "version": BUILDER_VERSION,
                       **{name: getattr(bvh, name) for name in _FIELDS}}, sort_keys=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{key}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, meta=np.array(meta), checksum=np.array(_checksum(arrays, meta)), **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, _path(key))
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return _path(key)


def _remove_if_same(path: Path, opened: os.stat_result) -> None:
    """Remove ``path`` unless another process has meanwhile renamed a new file onto it."""
    try:
        now = os.stat(path)
        if (now.st_ino, now.st_dev) == (opened.st_ino, opened.st_dev):
            path.unlink()
    except OSError:
        pass


def load(key: str) -> BVH | None:
    """The BVH stored under ``key``, or None if there is none or the file is unusable.

    An unusable file (truncated, corrupt, checksum or key mismatch) gives a
    warning naming it and is removed. A loaded BVH has ``cached=True`` and
    ``load_seconds`` set to the load time (``build_seconds`` stays the original build's).
    """
    path = _path(key)
    t0 = perf_counter()
    try:
        fh = open(path, "rb")
    except OSError:
        return None
    try:
        opened = os.fstat(fh.fileno())
        with np.load(fh, allow_pickle=False) as z:
            arrays = {name: z[name] for name in _ARRAYS}
            meta_text, checksum = str(z["meta"][()]), str(z["checksum"][()])
        if _checksum(arrays, meta_text) != checksum:
            raise ValueError("checksum mismatch")
        meta = json.loads(meta_text)
        if meta.get("key") != key or meta.get("version") != BUILDER_VERSION:
            raise ValueError("written for another key or builder version")
        bvh = BVH(**arrays, **{name: meta[name] for name in _FIELDS})
    except Exception as exc:
        warnings.warn(f"travlab BVH cache file {path} is unusable ({type(exc).__name__}: {exc}); "
                      f"removing it, the BVH will be rebuilt", RuntimeWarning, stacklevel=2)
        _remove_if_same(path, opened)
        return None
    finally:
        fh.close()
    bvh.cached = True
    bvh.origin = tuple(bvh.origin)
    bvh.load_seconds = perf_counter() - t0
    return bvh
