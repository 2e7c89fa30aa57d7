"""The traversal kernel against brute force over all triangles (float64), on random
scenes and hostile rays, for closest and any hit."""

import itertools

import numpy as np
import pytest

from travlab import drjit_kernels as dk
from checks import rays, soup
from oracle import EDGE, brute_force, unexplained_mismatches


def _configs():
    """Every implemented value of every flag, in a broad sample of combinations."""
    out = []
    for loop, postpone, test, imm, persistent in itertools.product(
            ("while_while", "if_if"), (0, 1, 2), ("woop", "moller_trumbore", "watertight"),
            (False, True), (False, True)):
        if loop == "if_if" and postpone:
            continue
        out.append(dk.TraversalConfig(loop=loop, postpone=postpone, triangle_test=test,
                                      int_minmax=imm, persistent=persistent))
    # the fetch paths, on a sample of the rest
    for i, (node, tri) in enumerate((("texture", "gather"), ("gather", "texture"), ("texture", "texture"),
                                     ("words", "words"), ("words", "texture"))):
        for base in out[i::7]:
            out.append(base.replace(node_fetch=node, triangle_fetch=tri))
    # the compressed 8-wide layout: every flag that applies to it
    wide = [c.replace(layout="cwbvh8") for c in out if c.postpone == 0 and c.node_fetch == "gather"
            and c.triangle_fetch == "gather"]
    for i, (node, tri) in enumerate((("texture", "gather"), ("gather", "texture"), ("texture", "texture"),
                                     ("words", "gather"), ("gather", "words"))):
        wide += [c.replace(node_fetch=node, triangle_fetch=tri) for c in wide[i:24:5]]
    # the stack's top in registers, on a sample of those
    wide += [c.replace(stack_top=1 + i % 4) for i, c in enumerate(wide[::3])]
    # the any-hit child orders, on a sample of both layouts
    orders = [c.replace(any_hit_order=("slot", "farthest")[i % 2]) for i, c in enumerate(out[::9] + wide[::7])]
    return out + wide + orders


ALL_CONFIGS = _configs()
CONFIGS = [dk.TraversalConfig(), dk.TraversalConfig(int_minmax=True),
           dk.TraversalConfig(loop="if_if", triangle_test="watertight", persistent=True),
           dk.TraversalConfig(postpone=2, triangle_test="moller_trumbore", int_minmax=True,
                              node_fetch="texture"),
           dk.TraversalConfig(postpone=1, persistent=True, triangle_fetch="texture"),
           dk.TraversalConfig(layout="cwbvh8", int_minmax=True),
           dk.TraversalConfig(layout="cwbvh8", loop="if_if", triangle_test="watertight", persistent=True),
           dk.TraversalConfig(layout="cwbvh8", int_minmax=True, stack_top=3),
           # auto's without a tuning result: LLVM's, CUDA's
           dk.TraversalConfig(layout="cwbvh8", int_minmax=True, stack_top=3, any_hit_order="farthest"),
           dk.TraversalConfig(loop="if_if", int_minmax=True, any_hit_order="farthest")]
LAYOUTS = ("bvh2", "cwbvh8")
#: CONFIGS as parameters: the first, the first cwbvh8 ones and auto's in the quick loop, the rest slow.
QUICK = (0, 5, 7, 8, 9)
CONFIG_PARAMS = [pytest.param(c, marks=() if i in QUICK else pytest.mark.slow, id=f"cfg{i}")
                 for i, c in enumerate(CONFIGS)]


def check(v, f, o, d, tmin, tmax, cfg):
    bvh = dk.build(v, f, cache=False)
    acc = dk.pack(bvh, layout=cfg.layout)
    h = dk.trace(acc, dk.Rays.from_numpy(o, d, tmin, tmax), cfg).numpy()
    bad = unexplained_mismatches(o, d, tmin, tmax, v, f, h["hit"], h["tri"], h["t"])
    assert len(bad) == 0, f"{len(bad)} rays differ from brute force, e.g. ray {bad[:5]}"
    a = dk.trace(acc, dk.Rays.from_numpy(o, d, tmin, tmax), cfg, any_hit=True).numpy()
    bt, bi, bm = brute_force(o, d, tmin, tmax, v, f)
    differ = np.flatnonzero(a["hit"] != (bi >= 0))
    # an any-hit answer may differ only where the closest kernel found a near-edge crossing
    assert all(bm[k] < EDGE or h["hit"][k] == a["hit"][k] for k in differ), differ[:5]
    assert np.array_equal(a["hit"], h["hit"]), "any hit and closest hit disagree on occlusion"
    return h, bi


@pytest.mark.parametrize("cfg", ALL_CONFIGS, ids=lambda c: f"{c.layout}-{c.loop}-p{c.postpone}-{c.triangle_test}"
                         f"-imm{int(c.int_minmax)}-pers{int(c.persistent)}-{c.node_fetch}-{c.triangle_fetch}"
                         f"-top{c.stack_top}-{c.any_hit_order}")
@pytest.mark.slow
def test_every_flag_combination(cfg):
    v, f = soup(5)
    o, d = rays(5, 2000, v)
    check(v, f, o, d, 0.0, np.inf, cfg)


@pytest.mark.parametrize("seed,cfg", [pytest.param(seed, p.values[0], marks=p.marks if seed == 0 else
                                                   pytest.mark.slow, id=f"{seed}-{p.id}")
                                      for seed in range(3) for p in CONFIG_PARAMS])
def test_random_scene_closest_and_any(seed, cfg):
    v, f = soup(seed)
    o, d = rays(seed, 3000, v)
    h, bi = check(v, f, o, d, 0.0, np.inf, cfg)
    assert (bi >= 0).sum() > 300   # the test exercises hits, not just misses


@pytest.mark.parametrize("cfg", CONFIG_PARAMS)
def test_tmin_tmax_limits(cfg):
    v, f = soup(7)
    o, d = rays(7, 3000, v)
    rng = np.random.default_rng(3)
    tmin = rng.uniform(0, 1.0, len(o)).astype(np.float32)
    tmax = (tmin + rng.uniform(0, 2.0, len(o))).astype(np.float32)
    check(v, f, o, d, tmin, tmax, cfg)


@pytest.mark.parametrize("cfg", CONFIG_PARAMS)
def test_degenerate_and_coplanar_triangles(cfg):
    v, f = soup(11, m=500, degenerate=40, coplanar=60)
    o, d = rays(11, 3000, v)
    check(v, f, o, d, 0.0, np.inf, cfg)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_single_triangle_and_lone_leaf(layout):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    f = np.array([[0, 1, 2]], np.uint32)
    o = np.array([[0.2, 0.2, 1], [0.8, 0.8, 1], [0.2, 0.2, -1]], np.float32)
    d = np.array([[0, 0, -1], [0, 0, -1], [0, 0, 1]], np.float32)
    h = dk.trace(dk.pack(dk.build(v, f, cache=False), layout=layout), dk.Rays.from_numpy(o, d),
                 f"baseline:layout={layout}").numpy()
    assert h["hit"].tolist() == [True, False, True]
    assert h["tri"][0] == 0 and abs(h["t"][0] - 1) < 1e-6
    # Mitsuba's barycentrics: p = (1-u-v) v0 + u v1 + v v2
    assert abs(h["u"][0] - 0.2) < 1e-6 and abs(h["v"][0] - 0.2) < 1e-6


@pytest.mark.parametrize("layout", LAYOUTS)
def test_empty_scene_all_misses(layout):
    v = np.zeros((0, 3), np.float32)
    f = np.zeros((0, 3), np.uint32)
    o, d = rays(1, 100, np.zeros((1, 3), np.float32))
    for any_hit in (False, True):
        h = dk.trace(dk.pack(dk.build(v, f, cache=False), layout=layout), dk.Rays.from_numpy(o, d),
                     f"baseline:layout={layout}", any_hit=any_hit).numpy()
        assert not h["hit"].any()
        assert (h["tri"] == dk.NO_HIT).all()


@pytest.mark.parametrize("layout", LAYOUTS)
def test_invalid_rays_miss(layout):
    v, f = soup(2, m=50)
    acc = dk.pack(dk.build(v, f, cache=False), layout=layout)
    nan = np.float32(np.nan)
    o = np.array([[0, 0, 0], [nan, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]], np.float32)
    d = np.array([[1, 0, 0], [1, 0, 0], [0, 0, 0], [np.inf, 0, 0], [0, 1, 0]], np.float32)
    tmin = np.array([0, 0, 0, 0, 5], np.float32)
    tmax = np.array([np.nan, np.inf, np.inf, np.inf, 1], np.float32)   # NaN tmax; tmin > tmax
    h = dk.trace(acc, dk.Rays.from_numpy(o, d, tmin, tmax), f"baseline:layout={layout}").numpy()
    assert not h["hit"].any()


def test_canonical_rays_validity_is_their_interval():
    """The packet kernels read a ray's validity as tmax > tmin (persistent.load_ray): canonical
    rays must say the same as their valid mask on every kind of invalid ray."""
    from travlab.drjit_kernels.trace import canonical_rays
    nan, inf = np.float32(np.nan), np.float32(np.inf)
    o = np.array([[0, 0, 0], [nan, 0, 0], [inf, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0],
                  [0, 0, 0], [1e30, -1e30, 0]], np.float32)
    d = np.array([[1, 0, 0], [1, 0, 0], [1, 0, 0], [0, 0, 0], [nan, 1, 0], [-inf, 0, 0], [0, 1, 0], [0, 1, 0],
                  [0, 1, 0], [0, 0, -1]], np.float32)
    tmin = np.array([0, 0, 0, 0, 0, 0, nan, 5, -3, 0], np.float32)
    tmax = np.array([inf, 1, 1, 1, 1, 1, 1, 5, nan, 1e-30], np.float32)
    _, _, cmin, cmax, valid = canonical_rays(dk.Rays.from_numpy(o, d, tmin, tmax))
    valid = np.array(valid)
    assert valid.tolist() == [True, False, False, False, False, False, False, False, False, True]
    assert ((np.array(cmax) > np.array(cmin)) == valid).all()


def test_shape_errors():
    with pytest.raises(ValueError, match="shape"):
        dk.Rays.from_numpy(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="directions"):
        dk.Rays.from_numpy(np.zeros((4, 3)), np.zeros((5, 3)))


def test_stack_too_small_is_an_error_at_pack_time():
    v, f = soup(4, m=2000)
    bvh = dk.build(v, f, cache=False)
    with pytest.raises(ValueError, match="stack"):
        dk.pack(bvh, stack_size=bvh.depth)
    wide = dk.pack(bvh, layout="cwbvh8")
    with pytest.raises(ValueError, match="stack"):
        dk.pack(bvh, layout="cwbvh8", stack_size=wide.depth)


def test_layout_mismatch_and_inapplicable_flags_are_errors():
    v, f = soup(4, m=50)
    acc = dk.pack(dk.build(v, f, cache=False), layout="cwbvh8")
    o, d = rays(4, 16, v)
    with pytest.raises(ValueError, match="layout"):
        dk.trace(acc, dk.Rays.from_numpy(o, d), "baseline")
    with pytest.raises(ValueError, match="postpone"):
        dk.TraversalConfig(layout="cwbvh8", postpone=1)
    with pytest.raises(ValueError, match="layout"):
        dk.TraversalConfig(layout="bvh4")


def _kernel_ir(acc, rays, cfg, stats=False, any_hit=False):
    import drjit as dr
    from travlab.drjit_kernels.trace import launch, prepare_rays
    p = prepare_rays(rays)
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        dr.kernel_history()
        launch(acc, p, cfg, any_hit, stats)
        h = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    assert len(h) == 1, "launch() must be exactly one kernel"
    return h[0]["ir"].getvalue() if hasattr(h[0]["ir"], "getvalue") else str(h[0]["ir"])


def test_each_flag_changes_the_kernel_and_stats_are_free_when_off():
    v, f = soup(3, m=100)
    o, d = rays(3, 256, v)
    acc = dk.pack(dk.build(v, f, cache=False))
    r = dk.Rays.from_numpy(o, d)
    base = dk.TraversalConfig()
    ir = _kernel_ir(acc, r, base)
    for change in ({"loop": "if_if"}, {"postpone": 1}, {"postpone": 2}, {"int_minmax": True},
                   {"triangle_test": "moller_trumbore"}, {"triangle_test": "watertight"},
                   {"stack_size": 32}, {"persistent": True}, {"node_fetch": "texture"},
                   {"triangle_fetch": "texture"}, {"node_fetch": "words"}, {"triangle_fetch": "words"}):
        assert _kernel_ir(acc, r, base.replace(**change)) != ir, change
    assert _kernel_ir(acc, r, base, stats=True) != ir
    assert _kernel_ir(acc, r, base) == ir


def test_each_flag_changes_the_cwbvh8_kernel():
    v, f = soup(3, m=100)
    o, d = rays(3, 256, v)
    acc = dk.pack(dk.build(v, f, cache=False), layout="cwbvh8")
    r = dk.Rays.from_numpy(o, d)
    base = dk.TraversalConfig(layout="cwbvh8")
    ir = _kernel_ir(acc, r, base)
    for change in ({"loop": "if_if"}, {"int_minmax": True}, {"triangle_test": "moller_trumbore"},
                   {"triangle_test": "watertight"}, {"stack_size": 32}, {"persistent": True},
                   {"node_fetch": "texture"}, {"triangle_fetch": "texture"}, {"node_fetch": "words"},
                   {"triangle_fetch": "words"}, {"stack_top": 1}, {"stack_top": 3}):
        assert _kernel_ir(acc, r, base.replace(**change)) != ir, change


@pytest.mark.parametrize("layout", LAYOUTS)
def test_any_hit_order_changes_the_any_hit_kernel_only(layout):
    """Each any_hit_order is its own any-hit kernel; the closest-hit kernel never sees it."""
    v, f = soup(3, m=100)
    o, d = rays(3, 256, v)
    acc = dk.pack(dk.build(v, f, cache=False), layout=layout)
    r = dk.Rays.from_numpy(o, d)
    base = dk.TraversalConfig(layout=layout)
    orders = ("nearest", "slot", "farthest")
    any_ir = {x: _kernel_ir(acc, r, base.replace(any_hit_order=x), any_hit=True) for x in orders}
    assert len(set(any_ir.values())) == 3
    closest = {_kernel_ir(acc, r, base.replace(any_hit_order=x)) for x in orders}
    assert len(closest) == 1


@pytest.mark.parametrize("cfg", CONFIGS[:3] + CONFIGS[-3:])
def test_stats_counters(cfg):
    v, f = soup(8)
    o, d = rays(8, 2000, v)
    acc = dk.pack(dk.build(v, f, cache=False), layout=cfg.layout)
    plain = dk.trace(acc, dk.Rays.from_numpy(o, d), cfg).numpy()
    h = dk.trace(acc, dk.Rays.from_numpy(o, d), cfg, stats=True)
    s = {k: np.array(x) for k, x in h.stats.items()}
    hit = np.array(h.hit)
    assert np.array_equal(hit, plain["hit"]) and np.array_equal(np.array(h.tri), plain["tri"])
    assert (s["inner_nodes"] >= 1).all()                 # every valid ray visits the root
    assert (s["triangle_tests"][hit] >= 1).all() and (s["leaves"][hit] >= 1).all()
    assert (s["triangle_tests"] <= 8 * s["leaves"]).all()  # leaves hold at most 8 triangles
    assert (s["iterations"] >= s["inner_nodes"]).all()
    assert s["inner_nodes"].max() < acc.n_nodes + 1


@pytest.mark.parametrize("n", [10, 1000, 3000])
def test_texture_memory_is_aligned(n):
    """A texture's texels start on a 64-byte boundary: Dr.Jit keeps the numpy memory in
    place on LLVM and compiles the texel lookup as one packet gather only when it is
    aligned (numpy's own 16-byte alignment gave scalar gathers in some runs, and kernels
    up to 2x slower: results/llvm/texture_aligned_ab.json)."""
    from travlab.drjit_kernels.layout.fetch import texture_buffer
    buf = texture_buffer(np.random.default_rng(n).random((n, 4)).astype(np.float32))
    texels = np.frombuffer(buf.texture.tensor().array.memview(), np.uint8)
    assert texels.ctypes.data % 64 == 0
    assert np.array_equal(texels.view(np.float32).reshape(-1, 4)[:n],
                          np.random.default_rng(n).random((n, 4)).astype(np.float32))
