"""BVH builder tests: tree invariants, awkward inputs, SAH quality, determinism, cache, validation."""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from travlab.drjit_kernels.build import cache as build_cache
from travlab.drjit_kernels.build import build
from travlab.drjit_kernels.build.binned import build_sah
from travlab.drjit_kernels.build.bvh import BVH, sah_cost
from checks import check_tree, random_mesh, random_soup

ARRAYS = ("lo", "hi", "left", "right", "first", "count", "prim_index")


def median_split_bvh(vertices, faces, max_leaf_size=8):
    """The oracle: object-median splits on the widest centroid axis, leaves of <= max_leaf_size."""
    corners = vertices[faces.astype(np.int64)]
    tlo, thi = corners.min(axis=1), corners.max(axis=1)
    centroid = (tlo + thi) / 2
    lo, hi, left, right, first, count, prims = [], [], [], [], [], [], []

    def node(ids):
        i = len(lo)
        lo.append(tlo[ids].min(axis=0)); hi.append(thi[ids].max(axis=0))
        left.append(-1); right.append(-1); first.append(0); count.append(0)
        if len(ids) <= max_leaf_size:
            first[i], count[i] = len(prims), len(ids)
            prims.extend(ids)
            return i
        c = centroid[ids]
        axis = np.argmax(c.max(axis=0) - c.min(axis=0))
        ids = ids[np.argsort(c[:, axis], kind="stable")]
        left[i] = node(ids[:len(ids) // 2])
        right[i] = node(ids[len(ids) // 2:])
        return i

    node(np.arange(len(faces)))
    bvh = BVH(lo=np.array(lo, np.float32), hi=np.array(hi, np.float32), left=np.array(left, np.int32),
              right=np.array(right, np.int32), first=np.array(first, np.int32), count=np.array(count, np.int32),
              prim_index=np.array(prims, np.uint32), n_triangles=len(faces))
    bvh.sah_cost = sah_cost(bvh)
    return bvh


# --- tree invariants ---------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 9, 100, 3000])
def test_random_soup_is_valid(n):
    v, f = random_soup(n, seed=n)
    bvh = build_sah(v, f)
    check_tree(bvh, v, f)
    assert bvh.builder == "sah" and not bvh.cached and bvh.build_seconds > 0
    assert bvh.options == dict(max_leaf_size=8, bins=32, max_depth=63, node_cost=1.0, triangle_cost=1.0,
                               optimize="none")


def test_shared_vertex_mesh_is_valid():
    v, f = random_mesh(500, 4000, seed=3)
    check_tree(build_sah(v, f), v, f)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n_vertices=st.integers(1, 60), n_faces=st.integers(0, 300), seed=st.integers(0, 2 ** 32 - 1),
       grid=st.sampled_from([None, 1, 2, 4]), max_leaf_size=st.integers(1, 8), bins=st.integers(2, 40),
       node_cost=st.sampled_from([0.0, 1.0, 3.0]), triangle_cost=st.sampled_from([0.5, 1.0, 2.0]),
       max_depth=st.sampled_from([0, 1, 2, 3, 4, 5, 6, 64]))
def test_random_meshes_are_valid(n_vertices, n_faces, seed, grid, max_leaf_size, bins, node_cost, triangle_cost,
                                 max_depth):
    v, f = random_mesh(n_vertices, n_faces, seed, grid)
    options = dict(max_leaf_size=max_leaf_size, bins=bins, node_cost=node_cost, triangle_cost=triangle_cost,
                   max_depth=max_depth)
    if n_faces > max_leaf_size * 2 ** max_depth:
        with pytest.raises(ValueError, match="max_depth"):
            build_sah(v, f, **options)
        return
    check_tree(build_sah(v, f, **options), v, f, max_leaf_size=max_leaf_size, max_depth=max_depth)


@pytest.mark.parametrize("max_leaf_size", [1, 2, 8])
def test_leaf_size_limit(max_leaf_size):
    v, f = random_soup(500, seed=4, size=2.0)  # large overlapping triangles: SAH would like big leaves
    bvh = build_sah(v, f, max_leaf_size=max_leaf_size)
    check_tree(bvh, v, f, max_leaf_size=max_leaf_size)


def test_one_triangle_per_leaf_when_costless_to_split():
    v, f = random_soup(200, seed=5)
    bvh = build_sah(v, f, node_cost=0.0)
    check_tree(bvh, v, f)
    assert (bvh.count[bvh.left < 0] == 1).all()


# --- awkward input ---------------------------------------------------------------------------


def test_degenerate_triangles():
    v, f = random_soup(300, seed=6)
    f = f.copy()
    f[::3, 1] = f[::3, 0]                      # repeated vertex
    f[1::3, :] = f[1::3, :1]                   # a point
    line = np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2]], np.float32) * 0.1
    v = np.concatenate([v, line])
    f = np.concatenate([f, [[len(v) - 3, len(v) - 2, len(v) - 1]]]).astype(np.uint32)  # collinear
    bvh = build_sah(v, f)
    check_tree(bvh, v, f)


def test_all_triangles_degenerate_and_coincident():
    v = np.zeros((3, 3), np.float32)
    f = np.zeros((50, 3), np.uint32)
    bvh = build_sah(v, f)
    check_tree(bvh, v, f)
    assert bvh.sah_cost == pytest.approx(1 + 50)  # zero root area: the flat fallback of sah_cost


def test_identical_triangles_terminate():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    f = np.zeros((1000, 3), np.uint32) + np.array([0, 1, 2], np.uint32)
    bvh = build_sah(v, f)
    check_tree(bvh, v, f)
    assert bvh.count.max() == 8 and bvh.depth <= 8


def test_collinear_scene_terminates():
    t = np.linspace(0, 1, 3 * 400, dtype=np.float32)
    v = np.stack([t, t, t], axis=1)
    f = np.arange(len(v), dtype=np.uint32).reshape(-1, 3)
    check_tree(build_sah(v, f), v, f)


def test_zero_triangles():
    for v in (np.zeros((0, 3), np.float32), np.ones((4, 3), np.float32)):
        f = np.zeros((0, 3), np.uint32)
        bvh = build_sah(v, f)
        check_tree(bvh, v, f)
        assert bvh.n_nodes == 1 and bvh.count[0] == 0 and bvh.left[0] == -1 and bvh.excluded == 0
        assert len(bvh.prim_index) == 0 and bvh.depth == 0 and np.isfinite(bvh.sah_cost)


def test_non_finite_vertices_are_excluded():
    v, f = random_soup(200, seed=7)
    v = v.copy()
    v[5] = [np.nan, 0, 0]
    v[30, 1] = np.inf
    v[31, 2] = -np.inf
    bvh = build_sah(v, f)
    check_tree(bvh, v, f)
    assert bvh.excluded == 2  # vertices 30 and 31 share triangle 10
    assert not np.isin([1, 10], bvh.prim_index).any()


def test_non_finite_vertices_are_an_error_unless_dropped(cache_dir):
    v, f = random_soup(40, seed=3)
    v = v.copy()
    v[7, 2] = np.nan
    v[20, 0] = -np.inf
    with pytest.raises(ValueError, match=r"2 of 40 triangles have NaN or infinite vertex coordinates "
                                         r"\(the first: triangle 2\); pass drop_nonfinite=True"):
        build(v, f)
    assert build(v, f, drop_nonfinite=True).excluded == 2


def test_all_excluded_gives_empty_root():
    v = np.full((6, 3), np.nan, np.float32)
    f = np.arange(6, dtype=np.uint32).reshape(2, 3)
    bvh = build_sah(v, f)
    check_tree(bvh, v, f)
    assert bvh.excluded == 2 and bvh.n_nodes == 1 and bvh.count[0] == 0


@pytest.mark.parametrize("scale", [1e-30, 1e-8, 1e12, 1e30])
def test_extreme_scales(scale):
    v, f = random_soup(500, seed=8)
    v = (v * np.float32(scale)).astype(np.float32)
    bvh = build_sah(v, f)
    check_tree(bvh, v, f)
    reference = build_sah(random_soup(500, seed=8)[0], f)
    assert bvh.sah_cost == pytest.approx(reference.sah_cost, rel=0.05)


# --- depth limit -------------------------------------------------------------------------------


@pytest.mark.parametrize("max_depth", [0, 1, 3, 7])
def test_depth_limit(max_depth):
    v, f = random_soup(8 * 2 ** max_depth, seed=9)
    bvh = build_sah(v, f, max_depth=max_depth)
    check_tree(bvh, v, f, max_depth=max_depth)


def test_depth_limit_with_unbalanced_sah():
    # Geometric spacing makes SAH peel off one triangle at a time; a tight limit must still hold.
    x = (2.0 ** -np.arange(300)).astype(np.float32)
    v = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1).repeat(3, 0)
    v[1::3, 1] = 1e-3 * x
    v[2::3, 2] = 1e-3 * x
    f = np.arange(len(v), dtype=np.uint32).reshape(-1, 3)
    free = build_sah(v, f)
    bvh = build_sah(v, f, max_depth=9)
    check_tree(bvh, v, f, max_depth=9)
    assert free.depth > 9


def test_too_many_triangles_for_depth():
    v, f = random_soup(8 * 2 ** 3 + 1, seed=10)
    with pytest.raises(ValueError, match="max_depth"):
        build_sah(v, f, max_depth=3)


# --- quality, determinism, progress -------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1])
def test_sah_beats_median_split(seed):
    v, f = random_soup(2000, seed=seed)
    sah = build_sah(v, f)
    median = median_split_bvh(v, f)
    assert sah.sah_cost < median.sah_cost


def test_clustered_scene_sah_beats_median_split():
    rng = np.random.default_rng(11)
    a, _ = random_soup(1000, seed=12, size=0.01)
    b, _ = random_soup(200, seed=13, size=0.2)
    v = np.concatenate([a * 0.1, b + 5]).astype(np.float32)
    v = v[rng.permutation(len(v) // 3).repeat(3) * 3 + np.tile([0, 1, 2], len(v) // 3)]
    f = np.arange(len(v), dtype=np.uint32).reshape(-1, 3)
    assert build_sah(v, f).sah_cost < median_split_bvh(v, f).sah_cost


def test_deterministic():
    v, f = random_mesh(2000, 5000, seed=14)
    a, b = build_sah(v, f), build_sah(v.copy(), f.copy())
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), name
    assert a.sah_cost == b.sah_cost and a.depth == b.depth


def test_progress_reports_each_level():
    v, f = random_soup(1000, seed=15)
    calls = []
    bvh = build_sah(v, f, progress=lambda done, total: calls.append((done, total)))
    assert len(calls) == bvh.depth + 1
    assert all(total == 1000 for _, total in calls)
    done = [d for d, _ in calls]
    assert done == sorted(done) and done[-1] == 1000


# --- public entry and cache --------------------------------------------------------------------------


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAVLAB_CACHE", str(tmp_path / "bvh"))
    return tmp_path / "bvh"


def test_build_matches_builder_and_caches(cache_dir):
    v, f = random_soup(500, seed=16)
    first = build(v, f)
    assert not first.cached
    files = list(cache_dir.glob("*.npz"))
    assert len(files) == 1 and not list(cache_dir.glob(".*"))  # no temporary left behind
    second = build(v, f)
    assert second.cached and second.load_seconds > 0 and first.load_seconds == 0
    assert second.build_seconds == first.build_seconds > 0     # the original build's time
    direct = build_sah(v, f)
    for name in ARRAYS:
        assert np.array_equal(getattr(first, name), getattr(second, name))
        assert np.array_equal(getattr(first, name), getattr(direct, name))
    for name in ("n_triangles", "builder", "options", "sah_cost", "depth", "excluded"):
        assert getattr(first, name) == getattr(second, name)


def test_build_without_cache_writes_nothing(cache_dir):
    v, f = random_soup(50, seed=17)
    assert not build(v, f, cache=False).cached
    assert not cache_dir.exists() or not list(cache_dir.iterdir())


def test_build_reports_progress_on_cache_hit(cache_dir):
    v, f = random_soup(50, seed=18)
    build(v, f)
    calls = []
    build(v, f, progress=lambda d, t: calls.append((d, t)))
    assert calls == [(50, 50)]


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty", "tamper"])
def test_corrupt_cache_file_is_rebuilt(cache_dir, damage):
    v, f = random_soup(300, seed=19)
    good = build(v, f)
    (path,) = cache_dir.glob("*.npz")
    data = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(data[:len(data) // 2])
    elif damage == "garbage":
        path.write_bytes(os.urandom(len(data)))
    elif damage == "empty":
        path.write_bytes(b"")
    else:  # a well-formed file whose content no longer matches its checksum
        with np.load(path) as z:
            arrays = dict(z)
        arrays["lo"] = arrays["lo"] + np.float32(1)
        with open(path, "wb") as out:
            np.savez(out, **arrays)
    with pytest.warns(RuntimeWarning, match=path.name):
        rebuilt = build(v, f)
    assert not rebuilt.cached
    for name in ARRAYS:
        assert np.array_equal(getattr(good, name), getattr(rebuilt, name))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert build(v, f).cached  # the rebuild replaced the bad file


def test_load_missing_key_is_none(cache_dir):
    assert build_cache.load("0" * 40) is None


def test_store_load_round_trip(cache_dir):
    v, f = random_soup(100, seed=20)
    bvh = build_sah(v, f)
    build_cache.store("abc", bvh)
    loaded = build_cache.load("abc")
    assert loaded.cached and loaded.options == bvh.options
    for name in ARRAYS:
        assert getattr(loaded, name).dtype == getattr(bvh, name).dtype
        assert np.array_equal(getattr(loaded, name), getattr(bvh, name))


def test_file_under_wrong_key_is_rejected(cache_dir):
    v, f = random_soup(100, seed=21)
    build_cache.store("aaaa", build_sah(v, f))
    (cache_dir / "aaaa.npz").rename(cache_dir / "bbbb.npz")
    with pytest.warns(RuntimeWarning, match="bbbb.npz"):
        assert build_cache.load("bbbb") is None
    assert not (cache_dir / "bbbb.npz").exists()


def test_default_cache_dir(monkeypatch, tmp_path):
    monkeypatch.delenv("TRAVLAB_CACHE", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert build_cache.cache_dir() == tmp_path / ".cache" / "travlab" / "bvh"


def test_cache_key_changes():
    v, f = random_soup(100, seed=22)
    opts = dict(max_leaf_size=8, bins=32)
    key = build_cache.cache_key(v, f, "sah", opts)
    assert key == build_cache.cache_key(v.copy(), f.copy(), "sah", dict(reversed(list(opts.items()))))
    v2 = v.copy()
    v2[0, 0] += 1
    f2 = f.copy()
    f2[0] = f2[0, ::-1]
    others = [build_cache.cache_key(v, f, "sah", dict(opts, max_leaf_size=4)),
              build_cache.cache_key(v, f, "sah", dict(opts, bins=16)),
              build_cache.cache_key(v, f, "other", opts),
              build_cache.cache_key(v2, f, "sah", opts),
              build_cache.cache_key(v, f2, "sah", opts),
              build_cache.cache_key(v.reshape(-1)[:297].reshape(-1, 3), f[:99], "sah", opts)]
    assert len({key, *others}) == 1 + len(others)


def test_build_options_share_cache_entry_when_equal(cache_dir):
    v, f = random_soup(100, seed=23)
    build(v, f)
    assert build(v, f, max_leaf_size=8, node_cost=1).cached
    other = build(v, f, max_leaf_size=2)
    assert not other.cached and other.options["max_leaf_size"] == 2 and other.count.max() <= 2
    assert len(list(cache_dir.glob("*.npz"))) == 2


def test_build_accepts_lists_and_other_dtypes(cache_dir):
    v, f = random_soup(20, seed=24)
    a = build(v.astype(np.float64).tolist(), f.astype(np.int64), cache=False)
    b = build(v, f, cache=False)
    for name in ARRAYS:
        assert np.array_equal(getattr(a, name), getattr(b, name))


# --- validation --------------------------------------------------------------------------------------


@pytest.mark.parametrize("vertices, faces, match", [
    (np.zeros((4, 2), np.float32), np.zeros((1, 3), np.uint32), r"vertices.*\(4, 2\).*float32"),
    (np.zeros(12, np.float32), np.zeros((1, 3), np.uint32), r"vertices.*\(12,\)"),
    (np.array([["a", "b", "c"]] * 3), np.zeros((1, 3), np.uint32), r"vertices.*<U1"),
    (np.zeros((4, 3), complex), np.zeros((1, 3), np.uint32), r"vertices.*complex"),
    (np.zeros((4, 3), np.float32), np.zeros((1, 3), np.float32), r"faces.*integer.*\(1, 3\).*float32"),
    (np.zeros((4, 3), np.float32), np.zeros((1, 4), np.int32), r"faces.*\(1, 4\)"),
    (np.zeros((4, 3), np.float32), np.array([[0, 1, 4]]), r"faces.*0\.\.3.*0\.\.4"),
    (np.zeros((4, 3), np.float32), np.array([[0, -1, 2]]), r"faces.*-1\.\.2"),
    (np.zeros((0, 3), np.float32), np.array([[0, 0, 0]]), r"faces"),
])
def test_invalid_input(vertices, faces, match):
    with pytest.raises(ValueError, match=match):
        build(vertices, faces, cache=False)


def test_unknown_builder():
    v, f = random_soup(4)
    valid = (r"dsbvh, dsbvh\+treelet, lbvh, lbvh\+split, lbvh\+split\+treelet, lbvh\+treelet, ploc, ploc\+split, "
             r"ploc\+split\+treelet, ploc\+treelet, sah, sah\+treelet, sbvh, sbvh\+treelet, sweep, "
             r"sweep\+treelet")
    with pytest.raises(ValueError, match=rf"'nope'.*valid builders: {valid}"):
        build(v, f, builder="nope", cache=False)


def test_unknown_option():
    v, f = random_soup(4)
    with pytest.raises(TypeError, match=r"leaf_size.*valid options: max_leaf_size"):
        build(v, f, leaf_size=4, cache=False)


def test_bad_builder_parameters():
    v, f = random_soup(4)
    with pytest.raises(ValueError, match="bins"):
        build_sah(v, f, bins=1)


def test_empty_faces_list(cache_dir):
    bvh = build(np.zeros((0, 3)), [], cache=False)
    assert bvh.n_nodes == 1 and bvh.count[0] == 0 and bvh.n_triangles == 0
