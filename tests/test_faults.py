"""Fault tests (issue 7): processes racing on one BVH cache entry, a stale entry, and the
memory checks before build and pack (forced with TRAVLAB_MEMORY_LIMIT)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pytest

from travlab import drjit_kernels as dk
from travlab.drjit_kernels import memory
from travlab.drjit_kernels.build import cache as build_cache
from travlab.drjit_kernels.build import BUILDERS, resolve_options
from travlab.drjit_kernels.layout.bvh2 import pack_arrays

REPO = Path(__file__).resolve().parents[1]
ARRAYS = ("lo", "hi", "left", "right", "first", "count", "prim_index")


def soup(n, seed=0, size=0.05):
    rng = np.random.default_rng(seed)
    v = (rng.random((n, 1, 3)) + (rng.random((n, 3, 3)) - 0.5) * size).astype(np.float32).reshape(-1, 3)
    return v, np.arange(3 * n, dtype=np.uint32).reshape(-1, 3)


def digest(bvh) -> str:
    import hashlib
    h = hashlib.blake2b(digest_size=16)
    for name in ARRAYS:
        h.update(np.ascontiguousarray(getattr(bvh, name)).tobytes())
    return h.hexdigest()


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAVLAB_CACHE", str(tmp_path / "bvh"))
    return tmp_path / "bvh"


# --- the cache ---------------------------------------------------------------------------------


WRITER = textwrap.dedent("""
    import json, sys, time, warnings
    from pathlib import Path
    import numpy as np
    sys.path.insert(0, sys.argv[1])
    warnings.simplefilter("error")                 # a warning about an unusable file fails
    from travlab.drjit_kernels.build import cache as build_cache
    from travlab.drjit_kernels.build import build, resolve_options, validate_mesh
    from test_faults import digest, soup
    go, me = Path(sys.argv[2]), Path(sys.argv[3])
    v, f = soup(20000, seed=7)
    me.touch()
    while not go.exists():
        time.sleep(0.005)
    bvh = build(v, f)                              # all build at once and store
    key = build_cache.cache_key(*validate_mesh(v, f), "sah", resolve_options("sah", {}))
    loads = 0
    for _ in range(15):                            # then store and load while the others do
        build_cache.store(key, bvh)
        again = build_cache.load(key)
        assert again is not None and digest(again) == digest(bvh)
        loads += 1
    print(json.dumps({"digest": digest(bvh), "cached": bvh.cached, "loads": loads}))
""")


@pytest.mark.slow
def test_concurrent_writers_leave_a_valid_cache_entry(cache_dir, tmp_path):
    """Three processes build the same mesh at the same moment into one cache directory, then
    store and load the entry in a loop while the others do: no reader ever sees a partial or
    invalid file, all get equal trees, and the entry left behind loads and is valid."""
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    go = tmp_path / "go"
    env = {**__import__("os").environ, "TRAVLAB_CACHE": str(cache_dir), "PYTHONPATH": str(REPO)}
    procs = [subprocess.Popen([sys.executable, str(script), str(REPO / "tests"), str(go), str(tmp_path / f"ready{i}")],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
             for i in range(3)]
    deadline = time.monotonic() + 60
    while not all((tmp_path / f"ready{i}").exists() for i in range(3)):
        assert time.monotonic() < deadline and all(p.poll() is None for p in procs), \
            [p.communicate() for p in procs if p.poll() is not None]
        time.sleep(0.01)
    go.touch()
    results = []
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
        results.append(json.loads(out.strip().splitlines()[-1]))
    assert len({r["digest"] for r in results}) == 1 and all(r["loads"] == 15 for r in results)
    v, f = soup(20000, seed=7)
    files = list(cache_dir.iterdir())
    assert [p.suffix for p in files] == [".npz"], files          # one entry, no temporaries
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = dk.build(v, f)
    assert loaded.cached and digest(loaded) == results[0]["digest"] == digest(dk.build(v, f, cache=False))


def test_entry_of_another_builder_version_is_stale(cache_dir, monkeypatch):
    v, f = soup(300, seed=8)
    dk.build(v, f)
    (path,) = cache_dir.glob("*.npz")
    key = path.stem
    monkeypatch.setattr(build_cache, "BUILDER_VERSION", build_cache.BUILDER_VERSION + 1)
    with pytest.warns(RuntimeWarning, match="builder version"):
        assert build_cache.load(key) is None
    assert not path.exists()


def test_unusable_file_is_not_removed_when_replaced_meanwhile(cache_dir, monkeypatch):
    """A reader that finds a bad file removes it only if it is still the file it read: a good
    entry another process renamed onto the name in the meantime survives."""
    v, f = soup(200, seed=9)
    good = dk.build(v, f, cache=False)
    path = build_cache.store("k", good)
    with np.load(path) as z:
        arrays = dict(z)
    arrays["lo"] = arrays["lo"] + np.float32(1)                 # readable, but fails its checksum
    with open(path, "wb") as out:
        np.savez(out, **arrays)
    real_load = np.load

    def load_then_replace(*args, **kwargs):
        z = real_load(*args, **kwargs)
        build_cache.store("k", good)                   # another process renames a good file on
        return z
    monkeypatch.setattr(build_cache.np, "load", load_then_replace)
    with pytest.warns(RuntimeWarning, match="checksum"):
        assert build_cache.load("k") is None
    monkeypatch.setattr(build_cache.np, "load", real_load)
    assert path.exists() and digest(build_cache.load("k")) == digest(good)


# --- memory ------------------------------------------------------------------------------------


@pytest.mark.parametrize("text, value", [("123", 123), ("512M", 512 << 20), ("2G", 2 << 30), ("2 GB", 2 << 30),
                                         ("1.5GiB", 3 << 29), ("64k", 64 << 10), ("1e9", 10 ** 9)])
def test_memory_limit_values(text, value):
    assert memory.parse_bytes(text) == value


def test_bad_memory_limit_is_an_error_naming_the_variable(monkeypatch):
    monkeypatch.setenv(memory.ENV, "lots")
    with pytest.raises(ValueError, match="TRAVLAB_MEMORY_LIMIT='lots'"):
        memory.host_available()


def test_measured_memory_is_known(monkeypatch):
    monkeypatch.delenv(memory.ENV, raising=False)
    avail, source = memory.host_available()
    assert avail > 0 and source
    assert memory.device_available("llvm") == (avail, source) or memory.device_available("llvm")[0] > 0
    monkeypatch.setenv(memory.ENV, "off")
    assert memory.host_available() == (None, "off")
    memory.check_build_memory(10 ** 12, "sbvh")                  # off: no check


def test_build_stops_before_a_build_that_does_not_fit(cache_dir, monkeypatch):
    v, f = soup(2000, seed=10)
    monkeypatch.setenv(memory.ENV, "1M")
    with pytest.raises(memory.InsufficientMemoryError) as e:
        dk.build(v, f)
    assert isinstance(e.value, MemoryError) and e.value.where == "host" and e.value.available == 1 << 20
    message = str(e.value)
    for part in ("building a BVH over 2,000 triangles", "'sah' builder", "1.0 MiB is available",
                 "TRAVLAB_MEMORY_LIMIT=1M", "smaller scene"):
        assert part in message
    assert not cache_dir.exists() or not list(cache_dir.iterdir())
    monkeypatch.delenv(memory.ENV)
    dk.build(v, f)                                               # now cached
    monkeypatch.setenv(memory.ENV, "1M")
    assert dk.build(v, f).cached                                 # a cache hit needs no check


def test_memory_error_suggests_a_builder_that_fits(monkeypatch):
    n = 10 ** 6
    limit = (memory.build_bytes(n, "sweep") + memory.build_bytes(n, "sah")) // 2
    monkeypatch.setenv(memory.ENV, str(limit))
    with pytest.raises(memory.InsufficientMemoryError,
                       match=r"another builder: 'lbvh' \(about [0-9.]+ MiB\), 'sweep' \(about [0-9.]+ MiB\)"):
        memory.check_build_memory(n, "sbvh")
    memory.check_build_memory(n, "sweep")
    memory.check_build_memory(n, "lbvh")
    monkeypatch.setenv(memory.ENV, str(memory.build_bytes(n, "lbvh")))
    with pytest.raises(memory.InsufficientMemoryError, match="'ploc' builder needs about"):
        memory.check_build_memory(n, "ploc")


def test_pack_stops_before_an_upload_that_does_not_fit(monkeypatch):
    v, f = soup(2000, seed=11)
    bvh = dk.build(v, f, cache=False)
    host, device = memory.bvh2_bytes(bvh)
    monkeypatch.setenv(memory.ENV, str(host))                    # LLVM: both live on the host
    with pytest.raises(memory.InsufficientMemoryError,
                       match=r"packing a BVH of 2,000 triangle references in the bvh2 layout"):
        dk.pack(bvh)
    monkeypatch.setenv(memory.ENV, str(host + device))
    accel = dk.pack(bvh)
    assert sum(accel.bytes.values()) + 16 * accel.n_slots == device   # the estimate is exact


def test_device_check_counts_what_dr_jit_keeps_cached_as_free(monkeypatch):
    """On CUDA a short device figure is measured again after Dr.Jit's cache is handed back
    (a second 20M-triangle build was refused while 42 GiB sat in that cache); what is still
    short after that is refused, with the figure measured after the release."""
    monkeypatch.delenv(memory.ENV, raising=False)
    released = []
    monkeypatch.setattr(memory, "release_cached_device_memory", lambda: released.append(1))
    monkeypatch.setattr(memory, "_cuda_free", lambda: (30 << 30) + (20 << 30) * len(released))
    n = 20_000_000
    assert memory.device_build_bytes(n, "dsbvh")[1] > 30 << 30
    monkeypatch.setattr(memory, "host_available", lambda: (1 << 40, "test"))
    memory.check_build_memory(n, "dsbvh", backend="cuda")
    assert released == [1]
    with pytest.raises(memory.InsufficientMemoryError, match=r"only 70\.0 GiB is available"):
        memory.check_build_memory(2 * n, "dsbvh", backend="cuda")
    assert released == [1, 1]


def test_releasing_cached_memory_runs_on_llvm():
    memory.release_cached_device_memory()


def test_trace_memory_check(monkeypatch):
    monkeypatch.setenv(memory.ENV, "100M")
    memory.check_trace_memory(10 ** 5)
    with pytest.raises(memory.InsufficientMemoryError, match=r"tracing 10,000,000 rays.*smaller --res"):
        memory.check_trace_memory(10 ** 7)
    with pytest.raises(memory.InsufficientMemoryError):
        memory.check_trace_memory(10 ** 5, extra_bytes=100 << 20)


def test_trace_and_cwbvh8_pack_are_checked_where_they_happen(monkeypatch):
    v, f = soup(2000, seed=12)
    bvh = dk.build(v, f, cache=False)
    accel = dk.pack(bvh)
    host, device = memory.cwbvh8_bytes(bvh)
    monkeypatch.setenv(memory.ENV, str(host))
    with pytest.raises(memory.InsufficientMemoryError, match=r"in the cwbvh8 layout"):
        dk.pack(bvh, layout="cwbvh8")
    monkeypatch.setenv(memory.ENV, str(host + device))
    wide = dk.pack(bvh, layout="cwbvh8")
    assert sum(wide.bytes.values()) + 16 * wide.n_slots <= device   # an upper bound
    rays = dk.Rays.from_numpy(np.zeros((50_000, 3), np.float32), np.ones((50_000, 3), np.float32))
    monkeypatch.setenv(memory.ENV, "1M")
    with pytest.raises(memory.InsufficientMemoryError, match=r"tracing 50,000 rays"):
        dk.trace(accel, rays)
    monkeypatch.setenv(memory.ENV, "off")
    assert len(dk.trace(accel, rays).numpy()["hit"]) == 50_000


def _peak(fn, *args):
    tracemalloc.start()
    try:
        out = fn(*args)
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.slow
@pytest.mark.parametrize("builder, n", [("sah", 30000), ("sweep", 20000), ("sbvh", 8000)])
def test_estimates_cover_the_measured_peaks(builder, n):
    """The coefficients hold on a fresh mesh (tracemalloc peaks, as they were set)."""
    v, f = soup(n, seed=12, size=0.2)
    bvh, peak = _peak(lambda: BUILDERS[builder](v, f, **resolve_options(builder, {})))
    assert peak <= memory.build_bytes(n, builder) - memory.FIXED_BYTES + (4 << 20)
    _, pack_peak = _peak(pack_arrays, bvh, v, f)
    assert pack_peak <= memory.bvh2_bytes(bvh)[0] - memory.FIXED_BYTES


# --- output files ------------------------------------------------------------------------------


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    from travlab.plugin.atomic_file import atomic_path, write_json
    path = tmp_path / "r.json"
    write_json(path, {"runs": [1]})
    with pytest.raises(ValueError):
        write_json(path, {"runs": [float("nan")]})             # fails half-way through json.dump
    assert json.loads(path.read_text()) == {"runs": [1]}
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(tmp_path / "image.exr") as tmp:
            Path(tmp).write_bytes(b"half an image")
            raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]
