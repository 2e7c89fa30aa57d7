"""Every BVH builder (sah, sweep, sbvh, the device builders with triangle splitting and treelet
restructuring): valid trees, brute-force hits, SAH ordering, splits of awkward triangles, determinism,
options and cache, and agreement with Mitsuba on a benchmark scene."""

from __future__ import annotations

import re

import numpy as np
import pytest

from travlab import drjit_kernels as dk
from travlab.drjit_kernels.build import cache as build_cache
from travlab.drjit_kernels.build import BUILDER_NAMES as ALL_NAMES, BUILDERS, resolve_options, split_builder
from oracle import unexplained_mismatches
from checks import check_any, check_clipped_tree, check_tree, random_mesh, random_soup, rays, soup

BUILDER_NAMES = ("sah", "sweep", "sbvh", "lbvh", "ploc", "lbvh+treelet", "ploc+treelet", "ploc+split",
                 "lbvh+split+treelet", "sah+treelet", "sbvh+treelet", "dsbvh", "dsbvh+treelet")
DEVICE_BUILDERS = ("lbvh", "ploc", "lbvh+treelet", "ploc+treelet", "ploc+split", "lbvh+split+treelet", "dsbvh",
                   "dsbvh+treelet")
SAH_TOLERANCE = 1.02


def quick_first(values, keep: int = 1):
    """``values`` as pytest params, those after the first ``keep`` marked slow: the quick loop
    (-m "not slow") runs a few cases of a test, the full run all."""
    return [pytest.param(v, marks=pytest.mark.slow) if i >= keep else v for i, v in enumerate(values)]


def combined(builders):
    """Builders with a suffix (their bases run in the quick loop) as params marked slow."""
    return [pytest.param(b, marks=pytest.mark.slow) if "+" in b else b for b in builders]


def with_huge_triangles(v, f, k=4, span=3.0):
    """The soup plus k triangles spanning the whole scene, diagonally."""
    rng = np.random.default_rng(17)
    big = rng.uniform(-span, span, (k, 3, 3)).astype(np.float32)
    return np.concatenate([v, big.reshape(-1, 3)]), np.arange(len(v) + 3 * k, dtype=np.uint32).reshape(-1, 3)


# --- tree invariants ---------------------------------------------------------------------------


@pytest.mark.parametrize("builder", BUILDER_NAMES)
@pytest.mark.parametrize("n", quick_first([1, 2, 3, 9, 300, 3000], keep=5))
def test_random_soup_is_valid(builder, n):
    v, f = random_soup(n, seed=n)
    bvh = dk.build(v, f, builder=builder, cache=False)
    check_any(builder, bvh, v, f)
    base, options = split_builder(builder)
    assert bvh.builder == base and bvh.build_seconds > 0
    assert bvh.options == resolve_options(base, options)


@pytest.mark.slow
@pytest.mark.parametrize("builder", BUILDER_NAMES)
@pytest.mark.parametrize("grid", [None, 2, 8])
def test_shared_vertex_meshes_with_degenerates(builder, grid):
    v, f = random_mesh(300, 3000, seed=3, grid=grid)   # grid: snapped vertices, many zero-area triangles
    check_any(builder, dk.build(v, f, builder=builder, cache=False), v, f)


@pytest.mark.parametrize("builder", combined(("sweep", "sbvh") + DEVICE_BUILDERS))
def test_awkward_inputs(builder):
    cases = []
    v = np.zeros((3, 3), np.float32)
    cases.append((v, np.zeros((50, 3), np.uint32)))                       # 50 coincident points
    t = np.linspace(0, 1, 3 * 200, dtype=np.float32)
    cases.append((np.stack([t, t, t], axis=1), np.arange(600, dtype=np.uint32).reshape(-1, 3)))  # collinear
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    cases.append((tri, np.zeros((500, 3), np.uint32) + np.arange(3, dtype=np.uint32)))          # identical
    cases.append((np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)))                     # empty
    v, f = random_soup(200, seed=7)
    v = v.copy()
    v[5] = [np.nan, 0, 0]
    v[30, 1] = np.inf
    cases.append((v, f))                                                                          # non-finite
    for scale in (1e-30, 1e30):
        vs, fs = random_soup(300, seed=8)
        cases.append(((vs * np.float32(scale)).astype(np.float32), fs))                          # extreme scales
    for v, f in cases:
        check_any(builder, dk.build(v, f, builder=builder, cache=False, drop_nonfinite=True), v, f)


@pytest.mark.parametrize("builder", ("sweep", "sbvh"))
@pytest.mark.parametrize("max_depth", [3, 4, 6])
def test_depth_limit(builder, max_depth):
    v, f = random_soup(8 * 2 ** max_depth, seed=max_depth)
    bvh = dk.build(v, f, builder=builder, max_depth=max_depth, cache=False)
    check_any(builder, bvh, v, f, max_depth=max_depth)
    with pytest.raises(ValueError, match="max_depth"):
        dk.build(*random_soup(8 * 2 ** max_depth + 1, seed=1), builder=builder, max_depth=max_depth, cache=False)


@pytest.mark.parametrize("builder", combined(DEVICE_BUILDERS))
def test_device_builders_refuse_trees_deeper_than_max_depth(builder):
    v, f = random_soup(3000, seed=5)
    bvh = dk.build(v, f, builder=builder, cache=False)
    check_any(builder, bvh, v, f, max_depth=bvh.depth)
    with pytest.raises(ValueError, match=f"{bvh.depth} levels deep, more than max_depth={bvh.depth - 1}"):
        dk.build(v, f, builder=builder, max_depth=bvh.depth - 1, cache=False)


@pytest.mark.parametrize("builder", DEVICE_BUILDERS)
@pytest.mark.parametrize("max_leaf_size", quick_first([1, 2, 5]))
def test_leaf_size_limit_device(builder, max_leaf_size):
    v, f = random_soup(2000, seed=6, size=0.3)    # large overlapping triangles: the SAH wants big leaves
    bvh = dk.build(v, f, builder=builder, max_leaf_size=max_leaf_size, cache=False)
    check_any(builder, bvh, v, f, max_leaf_size=max_leaf_size)
    assert bvh.count.max() == max_leaf_size if max_leaf_size <= 2 else bvh.count.max() > 2


def _size_literals(kernels, n: int) -> set:
    """The integer literals in ``kernels``' IR that equal a count derived from ``n`` triangles."""
    sizes = {n - 1, n, n + 1, 2 * n - 2, 2 * n - 1, 2 * n, 3 * n - 3, 3 * n - 1, 3 * n}
    found = set()
    for k in kernels:
        found |= {int(x) for x in re.findall(r"\bi(?:32|64) (-?\d+)\b", k["ir"].getvalue())} & sizes
    return found


def _fresh_size(rng) -> int:
    """A triangle count in [1500, 3000) none of whose derived counts is near a power of two
    (which a kernel may hold as a constant for other reasons)."""
    while True:
        n = int(rng.integers(1500, 3000))
        if all(min(abs(m - (1 << b)) for b in range(10, 15)) > 4 for m in (n, 2 * n, 3 * n)):
            return n


@pytest.mark.parametrize("builder", ("ploc", "dsbvh+treelet") + tuple(combined(("lbvh+treelet", "ploc+split"))))
def test_a_new_scene_compiles_no_kernel_with_its_size(builder):
    """The device builders pass the counts that change with the scene and the iteration as
    opaque values: no kernel that builds a second scene holds a count of its triangles as a
    literal, and the second scene compiles at most a few kernels the first did not (a count
    per iteration as a literal would compile one for every level). Not none: Dr.Jit
    specialises a kernel where one of its arrays has a single entry (a level of one node)
    and fuses differently where a code path differs, which scenes do at different levels
    (0-5 new kernels measured on an empty kernel cache). Fresh sizes each run, so that Dr.Jit's
    disk cache of an earlier run cannot hide a new kernel."""
    import drjit as dr
    rng = np.random.default_rng()
    n1 = _fresh_size(rng)
    n2 = _fresh_size(rng)
    while n2 == n1:
        n2 = _fresh_size(rng)
    dk.build(*with_huge_triangles(*random_soup(n1, seed=1)), builder=builder, cache=False)
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        v, f = with_huge_triangles(*random_soup(n2, seed=2))
        dk.build(v, f, builder=builder, cache=False)
        kernels = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    assert not _size_literals(kernels, len(f)), f"kernels hold counts of {len(f)} triangles as literals"
    compiled = [k for k in kernels if not k["cache_hit"]]
    assert len(compiled) <= 8, f"{len(compiled)} kernels compiled for a scene of {n2} triangles after one of {n1}"


def test_size_literals_are_found():
    """The literal search above finds a count held as a literal (here a kernel made with one)."""
    import drjit as dr
    from travlab.drjit_kernels.backend import backend
    t = backend()
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        x = dr.arange(t.UInt32, 10) + t.UInt32(2295)
        dr.eval(x)
        kernels = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    assert _size_literals(kernels, 2296) == {2295} and not _size_literals(kernels, 2400)


@pytest.mark.parametrize("max_leaf_size", [1, 3])
def test_leaf_size_limit_sbvh(max_leaf_size):
    v, f = with_huge_triangles(*random_soup(400, seed=4, size=0.3))
    bvh = dk.build(v, f, builder="sbvh", max_leaf_size=max_leaf_size, cache=False)
    check_clipped_tree(bvh, v, f, max_leaf_size=max_leaf_size)


# --- hits identical to brute force ---------------------------------------------------------------


@pytest.mark.parametrize("builder", combined(BUILDER_NAMES))
@pytest.mark.parametrize("scene", ["huge"] + quick_first(["soup", "degenerate"], keep=0))
def test_hits_match_brute_force(builder, scene):
    if scene == "soup":
        v, f = soup(21)
    elif scene == "degenerate":
        v, f = soup(22, m=500, degenerate=40, coplanar=60)
    else:
        v, f = with_huge_triangles(*soup(23, m=600, spread=0.05), k=6, span=1.5)
    o, d = rays(21, 3000, v)
    bvh = dk.build(v, f, builder=builder, cache=False)
    h = dk.trace(dk.pack(bvh), dk.Rays.from_numpy(o, d)).numpy()
    bad = unexplained_mismatches(o, d, 0.0, np.inf, v, f, h["hit"], h["tri"], h["t"])
    assert len(bad) == 0, f"{builder}: {len(bad)} rays differ from brute force, e.g. {bad[:5]}"
    assert h["hit"].sum() > 300
    if builder in ("sbvh", "ploc+split", "lbvh+split+treelet", "dsbvh", "dsbvh+treelet") and scene == "huge":
        assert bvh.stats()["duplication"] > 1.0


@pytest.mark.parametrize("builder", ("sbvh", "dsbvh"))
def test_huge_triangles_are_split_and_duplicated(builder):
    v, f = random_soup(2000, seed=9, size=0.02)
    v, f = with_huge_triangles(2 * v - 1, f, k=4, span=1.0)   # four triangles across 2000 small ones
    bvh = dk.build(v, f, builder=builder, cache=False)
    check_clipped_tree(bvh, v, f)
    big = np.arange(len(f) - 4, len(f))
    refs = np.bincount(bvh.prim_index.astype(np.int64), minlength=len(f))
    assert (refs[big] > 1).all(), refs[big]
    sweep = dk.build(v, f, builder="sweep", cache=False)
    assert bvh.sah_cost < 0.97 * sweep.sah_cost
    assert bvh.stats()["duplication"] == pytest.approx(len(bvh.prim_index) / len(f))


def test_dsbvh_keeps_to_its_reference_budget():
    """Many huge triangles, which spatial splits duplicate into every node they cross: the
    budget stops the splits, and the tree is still valid and hits what brute force hits."""
    v, f = random_soup(3000, seed=10, size=0.05)
    v, f = with_huge_triangles(2 * v - 1, f, k=30, span=1.0)   # 30 triangles across everything
    free = dk.build(v, f, builder="dsbvh", cache=False)
    assert free.stats()["duplication"] > 1.3
    for budget in (1.0, 1.1):
        bvh = dk.build(v, f, builder="dsbvh", max_duplication=budget, cache=False)
        check_clipped_tree(bvh, v, f)
        assert len(bvh.prim_index) <= budget * len(f)
        o, d = rays(11, 2000, v)
        h = dk.trace(dk.pack(bvh), dk.Rays.from_numpy(o, d)).numpy()
        assert len(unexplained_mismatches(o, d, 0.0, np.inf, v, f, h["hit"], h["tri"], h["t"])) == 0
    with pytest.raises(ValueError, match="max_duplication >= 1"):
        dk.build(v, f, builder="dsbvh", max_duplication=0.5, cache=False)


# --- SAH quality ---------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(3))
def test_sah_ordering_on_random_scenes(seed):
    v, f = random_soup(4000, seed=seed, size=0.08)
    cost = {b: dk.build(v, f, builder=b, cache=False).sah_cost for b in BUILDER_NAMES}
    assert cost["sweep"] <= cost["sah"] * SAH_TOLERANCE, cost
    assert cost["sbvh"] <= cost["sweep"] * SAH_TOLERANCE, cost


def scene_soup(ref):
    from travlab import plugin
    plugin.use_variant("llvm_ad_rgb")
    from travlab.plugin.scene_triangles import scene_triangles
    return scene_triangles(str(ref.xml_path))


@pytest.mark.slow
def test_sah_ordering_on_sibenik(shared_scene):
    s = scene_soup(shared_scene("sibenik"))
    bvhs = {b: dk.build(s.vertices, s.faces, builder=b) for b in BUILDER_NAMES}
    cost = {b: bvh.sah_cost for b, bvh in bvhs.items()}
    assert cost["sweep"] <= cost["sah"] * SAH_TOLERANCE, cost
    assert cost["sbvh"] <= cost["sweep"] * SAH_TOLERANCE, cost
    assert cost["sbvh"] < 0.9 * cost["sah"], cost
    # The device builders: PLOC within 10% of binned SAH; restructured, below binned SAH and
    # within 8% of the SBVH, whose spatial splits pay on sibenik's large triangles (measured:
    # 7.3% above; 1.2% below on crytek_sponza); LBVH's Morton-code splits cost most, and
    # restructuring recovers that.
    assert cost["ploc"] <= 1.1 * cost["sah"], cost
    assert cost["ploc+treelet"] < cost["sah"] and cost["ploc+treelet"] <= 1.08 * cost["sbvh"], cost
    assert cost["lbvh+treelet"] < 0.7 * cost["lbvh"], cost
    # Restructuring the top-down trees (retree.py) lowers their cost too.
    assert cost["sah+treelet"] < 0.97 * cost["sah"] and cost["sbvh+treelet"] < cost["sbvh"], cost
    # The device SBVH: within 3% of the host's (binned against full-sweep object splits;
    # measured 2.0% above), and restructured below it (measured 5.4% below).
    assert cost["dsbvh"] <= 1.03 * cost["sbvh"] and cost["dsbvh+treelet"] < 0.97 * cost["sbvh"], cost
    stats = bvhs["sbvh"].stats()
    assert 1.0 < stats["duplication"] < 2.0 and stats["depth"] <= 64 and stats["max_leaf_size"] <= 8


@pytest.mark.parametrize("builder", ("lbvh", "ploc", "sah", "sweep", "sbvh"))
@pytest.mark.parametrize("seed", quick_first(range(3)))
def test_treelet_restructuring_never_raises_the_sah_cost(builder, seed):
    v, f = with_huge_triangles(*random_soup(4000, seed=seed, size=0.05 * (seed + 1)))
    plain = dk.build(v, f, builder=builder, cache=False)
    better = dk.build(v, f, builder=builder, optimize="treelet", cache=False)
    check_any(builder, better, v, f)
    assert better.options["optimize"] == "treelet" and better.builder == builder
    assert better.sah_cost <= plain.sah_cost * (1 + 1e-5)
    assert better.sah_cost < plain.sah_cost * 0.99
    with pytest.raises(ValueError, match="optimize='nope' is not one of none, treelet"):
        dk.build(v, f, builder=builder, optimize="nope", cache=False)


@pytest.mark.parametrize("builder", ("lbvh", "ploc"))
def test_presplit_splits_huge_triangles_and_lowers_the_sah_cost(builder):
    v, f = random_soup(2000, seed=9, size=0.02)
    v, f = with_huge_triangles(2 * v - 1, f, k=4, span=1.0)   # four triangles across 2000 small ones
    plain = dk.build(v, f, builder=builder, cache=False)
    split = dk.build(v, f, builder=f"{builder}+split", cache=False)
    check_clipped_tree(split, v, f)
    big = np.arange(len(f) - 4, len(f))
    refs = np.bincount(split.prim_index.astype(np.int64), minlength=len(f))
    assert (refs[big] > 4).all(), refs[big]
    assert len(split.prim_index) <= int(1.3 * len(f)) + 1
    assert split.sah_cost < 0.99 * plain.sah_cost, (split.sah_cost, plain.sah_cost)
    assert split.options["presplit"] == 0.3 and split.excluded == 0
    with pytest.raises(ValueError, match="presplit >= 0"):
        dk.build(v, f, builder=builder, presplit=-1.0, cache=False)


@pytest.mark.parametrize("seed", range(4))
def test_presplit_pieces_cover_their_triangle(seed):
    """Every point of a triangle (sampled in float64) lies in one of its pieces' boxes, and each
    piece's box within the triangle's: at offsets from the origin, tiny and huge scales, in axis
    planes."""
    from travlab.drjit_kernels.build.device_prims import primitive_boxes
    from travlab.drjit_kernels.build.presplit import presplit
    rng = np.random.default_rng(seed)
    v, f = random_soup(300, seed=seed, size=0.02)
    v, f = with_huge_triangles(2 * v - 1, f, k=6, span=1.0)
    scale, offset = [(1.0, 0.0), (1e-20, 3e-19), (1e20, -1e21), (1.0, 1e4)][seed]
    v = (v * np.float32(scale) + np.float32(offset)).astype(np.float32)
    v[f[-1], 2] = v[f[-1][0], 2]                                 # one huge triangle in an axis plane
    ids, lo, hi = presplit(v, f, *primitive_boxes(v, f), 0.3)
    ids, lo, hi = ids.numpy(), lo.numpy().T.astype(np.float64), hi.numpy().T.astype(np.float64)
    corners = v[f].astype(np.float64)
    assert (lo >= corners[ids].min(axis=1)).all() and (hi <= corners[ids].max(axis=1)).all()
    assert np.array_equal(np.unique(ids), np.arange(len(f)))
    for tri in np.flatnonzero(np.bincount(ids) > 1):
        w = rng.dirichlet(np.ones(3), 4000)
        w = np.concatenate([w, np.eye(3), [[0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5]]])
        pts = w @ corners[tri]
        tol = 1e-12 * np.abs(corners[tri]).max()        # float64 rounding of the samples, not float32's
        mine = ids == tri
        inside = ((pts[:, None, :] >= lo[mine][None] - tol) & (pts[:, None, :] <= hi[mine][None] + tol)).all(axis=2)
        assert inside.any(axis=1).all(), f"triangle {tri}: {(~inside.any(axis=1)).sum()} points outside its pieces"


def test_builder_names_with_suffix():
    assert split_builder("ploc+treelet") == ("ploc", {"optimize": "treelet"})
    assert split_builder("lbvh+split+treelet") == ("lbvh", {"presplit": 0.3, "optimize": "treelet"})
    assert split_builder("sbvh+treelet") == ("sbvh", {"optimize": "treelet"})
    assert set(ALL_NAMES) == set(BUILDERS) | {f"{b}+treelet" for b in ("sah", "sweep", "sbvh", "dsbvh")} | {
        f"{b}+{s}" for b in ("lbvh", "ploc") for s in ("treelet", "split", "split+treelet")}
    for bad in ("sah+split", "ploc+", "ploc+nope", "ploc+treelet+split", "sbvh+split"):
        with pytest.raises(ValueError, match="valid builders: dsbvh, dsbvh\\+treelet, lbvh, lbvh\\+split, lbvh\\+split\\+treelet, lbvh\\+treelet, ploc"):
            split_builder(bad)


# --- determinism, options, cache ----------------------------------------------------------------


@pytest.mark.parametrize("builder", combined(("sweep", "sbvh") + DEVICE_BUILDERS))
def test_deterministic(builder):
    v, f = with_huge_triangles(*random_soup(1500, seed=12, size=0.1))
    a = dk.build(v, f, builder=builder, cache=False)
    b = dk.build(v, f, builder=builder, cache=False)
    for name in ("lo", "hi", "left", "right", "first", "count", "prim_index"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_options_are_complete_and_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAVLAB_CACHE", str(tmp_path))
    assert set(ALL_NAMES) >= set(BUILDER_NAMES)
    v, f = random_soup(300, seed=13)
    for builder in ("sweep", "sbvh", "ploc"):
        first = dk.build(v, f, builder=builder)
        assert not first.cached
        assert first.options == resolve_options(builder, {}) and first.builder == builder
        again = dk.build(v, f, builder=builder)
        assert again.cached and np.array_equal(again.prim_index, first.prim_index)
        assert again.options == first.options and again.sah_cost == first.sah_cost
    sbvh = resolve_options("sbvh", {})
    assert sbvh["alpha"] == 1e-5 and sbvh["spatial_bins"] == 128 and sbvh["max_depth"] == 63
    assert len(list(tmp_path.glob("*.npz"))) == 3
    treelet = dk.build(v, f, builder="ploc+treelet")            # another option: another entry
    assert not treelet.cached and treelet.options["optimize"] == "treelet"
    assert dk.build(v, f, builder="ploc", optimize="treelet").cached
    with pytest.raises(TypeError, match="unknown option"):
        dk.build(v, f, builder="sweep", bins=16)
    with pytest.raises(ValueError, match="unknown builder"):
        dk.build(v, f, builder="nope")
    assert build_cache.cache_key(v, f, "sbvh", sbvh) != build_cache.cache_key(v, f, "sweep", sbvh)


def test_progress_reaches_the_total():
    v, f = with_huge_triangles(*random_soup(500, seed=14))
    for builder in ("sweep", "sbvh", "ploc", "ploc+split+treelet", "lbvh+treelet", "dsbvh+treelet"):
        calls = []
        bvh = dk.build(v, f, builder=builder, cache=False, progress=lambda d, t: calls.append((d, t)))
        assert calls and calls[-1][0] == calls[-1][1], (builder, calls[-3:])
        assert calls[-1][1] == len(bvh.prim_index) or "+split" in builder or "dsbvh" in builder  # before repeats drop
        assert all(d <= t for d, t in calls) and [d for d, _ in calls] == sorted(d for d, _ in calls), builder
        if builder.startswith("ploc"):
            assert len({d for d, _ in calls}) > 10, calls          # PLOC's iterations report too


# --- against Mitsuba -----------------------------------------------------------------------------


def test_sbvh_agrees_with_mitsuba_on_sibenik(shared_scene):
    pytest.importorskip("mitsuba")
    from travlab import plugin
    plugin.use_variant("llvm_ad_rgb")
    from travlab.plugin.bench import BenchOptions, bench_scene
    rows = bench_scene(shared_scene("sibenik"),
                       BenchOptions(resolution=(128, 96), spp2=2, warmup=0, repeats=1, builder="sbvh"))
    assert rows
    for row in rows:
        assert row["hit_agreement"] >= 0.9999, row
        if row["triangle_agreement"] is not None:
            assert row["triangle_agreement"] >= 0.9999, row
        assert row["bvh"]["builder"] == "sbvh" and row["bvh"]["duplication"] > 1.0


def test_builders_report_takes_builder_options():
    from travlab.plugin.builders_report import builder_spec
    assert builder_spec("ploc+split+treelet:presplit=0.05:radius=8") == \
        ("ploc+split+treelet", {"presplit": 0.05, "radius": 8})
    assert builder_spec("sah") == ("sah", {})
    with pytest.raises(ValueError, match="is not option=value"):
        builder_spec("ploc:presplit")
