"""Hostile input (issue 7): random small scenes with duplicate, zero-area, equal-centroid
and non-finite triangles at scales 1e-6 to 1e6, and rays with every awkward value, through
build + pack + trace against the float64 oracle (tests/oracle.py's Crossings: what
"agree" means is in its docstring); watertight closed meshes hit through shared edges and
vertices; degenerate trees at the builders' depth limit.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from travlab import drjit_kernels as dk
from travlab.drjit_kernels.trace import resolve_test
from oracle import Crossings, any_hit_failures, closest_hit_failures

N_RAYS = 1024     # fixed, so that every example reuses the same compiled kernels
LOOPS = ("while_while", "if_if")
TESTS = ("woop", "moller_trumbore", "watertight")
CONFIGS = [dk.TraversalConfig(loop=loop, triangle_test=test) for loop in LOOPS for test in TESTS] + [
    dk.TraversalConfig(postpone=2, int_minmax=True),                       # the kepler kernel
    dk.TraversalConfig(loop="if_if", persistent=True, int_minmax=True, triangle_test="watertight"),
    dk.TraversalConfig(loop="if_if", int_minmax=True, any_hit_order="farthest")]            # CUDA's auto
#: the compressed 8-wide layout, with every triangle test and both of its loops
WIDE_CONFIGS = [
    dk.TraversalConfig(layout="cwbvh8"),
    dk.TraversalConfig(layout="cwbvh8", loop="if_if", int_minmax=True, triangle_test="moller_trumbore"),
    dk.TraversalConfig(layout="cwbvh8", persistent=True, int_minmax=True, triangle_test="watertight"),
    dk.TraversalConfig(layout="cwbvh8", loop="if_if", triangle_test="watertight"),
    dk.TraversalConfig(layout="cwbvh8", int_minmax=True, stack_top=3),
    dk.TraversalConfig(layout="cwbvh8", int_minmax=True, stack_top=3, any_hit_order="farthest"),   # LLVM's auto
    dk.TraversalConfig(layout="cwbvh8", loop="if_if", any_hit_order="slot"),
    # LLVM's auto for camera rays, and its packets with the planes decoded once a packet
    dk.TraversalConfig(layout="cwbvh8", int_minmax=True, stack_top=3, any_hit_order="farthest", packet=4),
    dk.TraversalConfig(layout="cwbvh8", int_minmax=True, stack_top=3, packet=8, packet_planes=True),
    dk.TraversalConfig(layout="cwbvh8", int_minmax=True, stack_top=3, any_hit_order="farthest", packet=8,
                       packet_planes=True, child_loop=True)]


def configs_for(accel):
    return WIDE_CONFIGS if accel.layout == "cwbvh8" else CONFIGS


def both_layouts(bvh):
    """The tree packed in each layout."""
    return [dk.pack(bvh), dk.pack(bvh, layout="cwbvh8")]
F32 = np.float32


def _name(cfg):
    return (f"{cfg.layout}/{cfg.loop}/{cfg.triangle_test}/p{cfg.postpone}/imm{int(cfg.int_minmax)}"
            f"/pers{int(cfg.persistent)}/top{cfg.stack_top}")


# --- scenes --------------------------------------------------------------------------------------


def equal_centroid_triangles(rng, n):
    """n triangles whose boxes are exactly [-e, e] for random e: every box centroid is 0."""
    e = rng.uniform(0.05, 1.0, (n, 3)).astype(F32)
    w = lambda: rng.uniform(-1, 1, n).astype(F32)
    tri = np.empty((n, 3, 3), F32)
    tri[:, 0] = np.stack([-e[:, 0], -e[:, 1], e[:, 2] * w()], 1)
    tri[:, 1] = np.stack([e[:, 0], e[:, 1] * w(), -e[:, 2]], 1)
    tri[:, 2] = np.stack([e[:, 0] * w(), e[:, 1], e[:, 2]], 1)
    return tri


def make_scene(kind, n, seed, scale, duplicates, degenerate, nonfinite, offset=0.0):
    """(vertices, faces) of a random scene of size ``scale``, ``offset`` sizes from the origin."""
    rng = np.random.default_rng(seed)
    if kind == "soup":
        tri = rng.uniform(-1, 1, (n, 1, 3)) + rng.normal(0, 0.3, (n, 3, 3))
    elif kind == "grid":         # coordinates on a 1/4 grid: axis-aligned, coplanar, shared edges
        tri = np.round(rng.uniform(-1, 1, (n, 1, 3)) * 4 + rng.integers(-2, 3, (n, 3, 3))) / 4
    elif kind == "centroids":
        tri = equal_centroid_triangles(rng, n)
    else:                        # "mesh": faces over shared vertices
        pts = rng.uniform(-1, 1, (max(3, n // 2 + 3), 3))
        idx = np.array([rng.choice(len(pts), 3, replace=False) for _ in range(n)])
        tri = pts[idx]
    v = ((np.asarray(tri, F32) + F32(offset)) * F32(scale)).reshape(-1, 3)
    f = np.arange(len(v), dtype=np.int64).reshape(-1, 3)
    extra = []
    for k in range(duplicates):          # the same triangle again, as is or re-wound
        face = f[rng.integers(len(f))]
        extra.append(face if k % 2 == 0 else face[[1, 2, 0]] if k % 4 == 1 else face[::-1])
    for k in range(degenerate):          # zero area: repeated vertex, a point, collinear on an axis
        a, b, _ = f[rng.integers(len(f))]
        if k % 3 == 0:
            extra.append([a, a, b])
        elif k % 3 == 1:
            extra.append([b, b, b])
        else:
            p = v[a].copy()
            line = np.stack([p, p, p])
            line[:, k % 3 - 2] += np.array([0.0, 0.25, 1.0], F32) * F32(scale)
            v = np.concatenate([v, line.astype(F32)])
            extra.append([len(v) - 3, len(v) - 2, len(v) - 1])
    for k in range(nonfinite):           # a NaN or infinite coordinate
        bad = v[f[rng.integers(len(f))]].copy()
        bad[k % 3, (k // 3) % 3] = (np.nan, np.inf, -np.inf)[k % 3]
        v = np.concatenate([v, bad])
        extra.append([len(v) - 3, len(v) - 2, len(v) - 1])
    if extra:
        f = np.concatenate([f, np.asarray(extra, np.int64)])
        f = f[rng.permutation(len(f))]
    return v.astype(F32), f.astype(np.uint32)


# --- rays ----------------------------------------------------------------------------------------


def surface_points(rng, v, f, k):
    """k float32 points on finite triangles: a vertex, a point on an edge or an interior point."""
    good = np.flatnonzero(np.isfinite(v[f]).all(axis=(1, 2)))
    if len(good) == 0:
        return rng.uniform(-1, 1, (k, 3)).astype(F32)
    tri = v[f[rng.choice(good, k)]].astype(np.float64)
    w = rng.dirichlet([1, 1, 1], k)
    kind = rng.integers(0, 3, k)
    w[kind == 0] = np.eye(3)[rng.integers(0, 3, (kind == 0).sum())]
    edge = kind == 1
    w[edge, rng.integers(0, 3, edge.sum())] = 0.0
    w /= w.sum(1, keepdims=True)
    return np.einsum("kj,kjc->kc", w, tri).astype(F32)


def hostile_rays(rng, v, f):
    """N_RAYS rays (o, d, tmin, tmax), float32, in blocks: random; aimed at vertices, edges and
    interiors (direction = target - origin, times a power of two from 2^-40 to 2^40);
    axis-parallel through such points, the other components +-0.0; aimed with one exactly
    zero (+-0.0) component; starting on the surface with tmin in {0, -0.0, -1, -inf, tiny};
    tmin/tmax windows around the target; invalid ones (NaN/inf, zero direction, empty
    interval, NaN bounds)."""
    finite = v[np.isfinite(v).all(1)]
    lo, hi = (finite.min(0), finite.max(0)) if len(finite) else (np.full(3, -1, F32), np.ones(3, F32))
    centre, ext = (lo + hi) / 2, max(float((hi - lo).max()), 1e-30)
    around = lambda k: (centre + rng.uniform(-1.5, 1.5, (k, 3)) * ext).astype(F32)
    pow2 = lambda k: np.ldexp(1.0, rng.integers(-40, 41, k)).astype(F32)[:, None]
    o, d = around(N_RAYS), rng.normal(size=(N_RAYS, 3)).astype(F32)
    tmin, tmax = np.zeros(N_RAYS, F32), np.full(N_RAYS, np.inf, F32)
    blocks = np.cumsum([0, 160, 224, 96, 96, 128, 96, 224])
    assert blocks[-1] == N_RAYS
    B = [slice(a, b) for a, b in zip(blocks[:-1], blocks[1:])]

    def aim(s, scaled=True):
        k = s.stop - s.start
        target = surface_points(rng, v, f, k)
        d[s] = target - o[s]
        if scaled:
            d[s] *= pow2(k)
        return target

    o[B[0]][rng.random(160) < 0.2, 0] = -0.0           # -0.0 origins (canonical: +0.0)
    aim(B[1])
    k = 96                                             # axis-parallel, exactly through the targets
    target = surface_points(rng, v, f, k)
    axis = rng.integers(0, 3, k)
    sign = rng.choice([-1.0, 1.0], k).astype(F32)
    o[B[2]] = target
    o[B[2]][np.arange(k), axis] += sign * F32(ext) * F32(1.5)
    d[B[2]] = np.where(rng.random((k, 3)) < 0.5, F32(-0.0), F32(0.0))
    d[B[2]][np.arange(k), axis] = -sign
    target = aim(B[3], scaled=False)                   # one component exactly +-0.0
    axis = rng.integers(0, 3, k)
    o[B[3]][np.arange(k), axis] = target[np.arange(k), axis]
    d[B[3]] = target - o[B[3]]
    d[B[3]][np.arange(k), axis] = np.where(rng.random(k) < 0.5, F32(-0.0), F32(0.0))
    o[B[4]] = surface_points(rng, v, f, 128)           # origins on the surface
    tmin[B[4]] = rng.choice(np.array([0.0, -0.0, -1.0, -np.inf, 1e-7], F32), 128)
    aim(B[5], scaled=False)                            # windows around t = 1 (the target)
    tmin[B[5]] = rng.choice(np.array([0.0, 0.5, 1.0, 0.999, 1.5], F32), 96)
    tmax[B[5]] = rng.choice(np.array([np.inf, 2.0, 1.0, 1.001, 0.5, 3.4e38], F32), 96)
    aim(B[6])                                          # invalid, one hostile value each
    s = B[6].start
    for i in range(224):
        r, which = s + i, i % 14
        c = rng.integers(0, 3)
        if which < 3:
            o[r, c] = (np.nan, np.inf, -np.inf)[which]
        elif which < 6:
            d[r, c] = (np.nan, np.inf, -np.inf)[which - 3]
        elif which == 6:
            d[r] = 0.0
        elif which == 7:
            d[r] = -0.0
        elif which == 8:
            tmin[r], tmax[r] = 2.0, 1.0                # tmin > tmax
        elif which == 9:
            tmin[r] = tmax[r] = 0.5                    # empty interval
        elif which == 10:
            tmin[r] = np.nan
        elif which == 11:
            tmax[r] = np.nan
        elif which == 12:
            tmax[r] = rng.choice(np.array([0.0, -0.0, -np.inf], F32))
        else:
            tmin[r] = np.inf
    return o, d, tmin, tmax


# --- the property test ---------------------------------------------------------------------------


def explain(x, r, j, h, what):
    return (f"{what}: ray {r}: o={x.o[r].tolist()} d={x.d[r].tolist()} tmin={x.tmin[r]} tmax={x.tmax[r]}; "
            f"kernel hit={bool(h['hit'][r])} tri={int(h['tri'][r])} t={float(h['t'][r])!r}; robust crossings "
            f"{[(int(k), float(x.t[r, k])) for k in np.flatnonzero(x.robust[r])]}"
            + (f"; triangle {j}: t64={x.t[r, j]!r} dt={x.dt[r, j]:.3g} margin={x.margin[r, j]:.3g} "
               f"db={x.db[r, j]:.3g} grazing={bool(x.grazing[r, j])}" if 0 <= j < len(x.f) else ""))


def check_against_oracle(v, f, o, d, tmin, tmax, accel, configs=None):
    """Every config's closest and any hits against the float64 crossings, each under the
    stated bound of the triangle test that ran (in the accel's frame); returns the
    crossings of the last one."""
    rays = dk.Rays.from_numpy(o, d, tmin, tmax)
    oracles = {}
    for cfg in configs or configs_for(accel):
        test = resolve_test(cfg, accel).triangle_test
        if test not in oracles:
            oracles[test] = Crossings(o, d, tmin, tmax, v, f, test=test, origin=accel.origin)
        x = oracles[test]
        h = dk.trace(accel, rays, cfg).numpy()
        for reason, idx in closest_hit_failures(x, h["hit"], h["tri"], h["t"], h["u"], h["v"]).items():
            r = idx[0]
            j = int(h["tri"][r]) if h["hit"][r] else -1
            pytest.fail(f"{_name(cfg)} closest hit, {len(idx)} rays " + explain(x, r, j, h, reason))
        a = dk.trace(accel, rays, cfg, any_hit=True).numpy()
        for reason, idx in any_hit_failures(x, a["hit"]).items():
            pytest.fail(f"{_name(cfg)} any hit, {len(idx)} rays " + explain(x, idx[0], -1, a, reason))
    return x


scenes = st.fixed_dictionaries({
    "kind": st.sampled_from(["soup", "grid", "centroids", "mesh"]),
    "n": st.integers(1, 40),
    "seed": st.integers(0, 2 ** 31),
    "scale": st.sampled_from([1e-6, 1.0, 1e6]),
    "offset": st.sampled_from([0.0, 0.0, 1000.0]),
    "duplicates": st.integers(0, 6),
    "degenerate": st.integers(0, 4),
    "nonfinite": st.integers(0, 3),
    "builder": st.sampled_from(["sah", "sweep", "sbvh"]),
    "max_leaf_size": st.sampled_from([1, 2, 8]),
})


@settings(deadline=None, derandomize=True, max_examples=80,
          suppress_health_check=[HealthCheck.too_slow])
@given(scene=scenes)
@example(scene=dict(kind="soup", n=1, seed=1, scale=1.0, duplicates=0, degenerate=0, nonfinite=0,
                    builder="sah", max_leaf_size=8))                     # a single triangle
@example(scene=dict(kind="centroids", n=40, seed=2, scale=1e6, duplicates=6, degenerate=0, nonfinite=0,
                    builder="sweep", max_leaf_size=1))
@example(scene=dict(kind="grid", n=30, seed=3, scale=1e-6, duplicates=4, degenerate=4, nonfinite=3,
                    builder="sbvh", max_leaf_size=2))
@pytest.mark.slow
def test_hostile_scenes_and_rays_agree_with_float64(scene):
    v, f = make_scene(scene["kind"], scene["n"], scene["seed"], scene["scale"], scene["duplicates"],
                      scene["degenerate"], scene["nonfinite"], scene.get("offset", 0.0))
    o, d, tmin, tmax = hostile_rays(np.random.default_rng(scene["seed"] + 1), v, f)
    bvh = dk.build(v, f, builder=scene["builder"], max_leaf_size=scene["max_leaf_size"], cache=False,
                   drop_nonfinite=True)
    finite = np.isfinite(v[f.astype(np.int64)]).all(axis=(1, 2))
    assert bvh.excluded == int((~finite).sum())
    for accel in both_layouts(bvh):
        x = check_against_oracle(v, f, o, d, tmin, tmax, accel)
    assert (~x.valid).sum() >= 224                     # the invalid block stays invalid
    if (x.hittable & (x.sin > 0.05)).any():
        assert x.robust.any(axis=1).sum() >= 16        # the test exercises real hits


# --- far from the origin (issue 13) --------------------------------------------------------------------


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.diag(r))


def far_scene(rng, n, size, offset, rotate, slivers, kind, spread=1.0):
    """(vertices, faces): n triangles about ``size`` across in a cluster ``spread`` times a
    few sizes wide, ``offset`` from the world origin (along a random direction, or one axis),
    optionally rotated; ``slivers`` of them lie exactly in an axis plane (flat leaf boxes) or
    a few float32 steps out of one."""
    if kind == "mesh":        # a bumpy grid of shared vertices
        k = max(2, int(np.sqrt(n / 2)) + 1)
        g = np.stack(np.meshgrid(np.arange(k), np.arange(k), indexing="ij"), -1).reshape(-1, 2) * size
        pts = np.concatenate([g, rng.normal(0, 0.3 * size, (len(g), 1))], 1)
        quads = [(i * k + j, (i + 1) * k + j, i * k + j + 1, (i + 1) * k + j + 1)
                 for i in range(k - 1) for j in range(k - 1)]
        faces = np.array([f for a, b, c, e in quads for f in ((a, b, c), (c, b, e))])[:n]
        tri = pts[faces]
    else:
        extent = spread * size * max(1.0, n ** (1 / 3))
        tri = rng.uniform(-extent, extent, (n, 1, 3)) + rng.normal(0, size / 2, (n, 3, 3))
    m = min(slivers, len(tri))
    if m:
        axis = rng.integers(0, 3, m)
        plane = tri[np.arange(m), 0, axis]
        tri[np.arange(m), :, axis] = plane[:, None]
    if rotate:
        tri = tri @ random_rotation(rng).T
    direction = rng.normal(size=3) if rng.random() < 0.5 else np.eye(3)[rng.integers(0, 3)]
    direction /= np.linalg.norm(direction)
    v = (tri + offset * direction).astype(F32).reshape(-1, 3)
    if m and not rotate:       # a few float32 steps out of the plane, for some of the slivers
        steps = rng.integers(1, 4, (m, 3)) * (rng.random((m, 3)) < 0.5)
        flat = v.reshape(-1, 3, 3)[:m]
        ax = axis[:, None].repeat(3, 1)
        vals = flat[np.arange(m)[:, None], np.arange(3)[None], ax]
        flat[np.arange(m)[:, None], np.arange(3)[None], ax] = np.nextafter(
            vals, np.where(steps > 0, np.inf, vals)).astype(F32)
    return v, np.arange(len(v), dtype=np.uint32).reshape(-1, 3)


def near_surface_rays(rng, v, f, o, d):
    """Overwrite rays (o, d) in place with short ones: from 1% to 100% of a triangle's size
    off its plane (and as far sideways), aimed at a point well inside it, as secondary rays
    leave a surface towards a small neighbour."""
    tri = v[f.astype(np.int64)].astype(np.float64)
    k = len(o)
    pick = tri[rng.integers(0, len(tri), k)]
    w = rng.dirichlet([4, 4, 4], k)
    target = np.einsum("kj,kjc->kc", w, pick)
    n = np.cross(pick[:, 1] - pick[:, 0], pick[:, 2] - pick[:, 0])
    size = np.linalg.norm(pick[:, 1] - pick[:, 0], axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n /= np.linalg.norm(n, axis=1, keepdims=True)
    n = np.nan_to_num(n)
    away = np.exp(rng.uniform(np.log(0.01), 0.0, (k, 1))) * size
    start = target + away * (n * rng.choice([-1.0, 1.0], (k, 1)) + rng.normal(0, 0.5, (k, 3)))
    o[:] = start.astype(F32)
    d[:] = (target - o).astype(F32)


far_scenes = st.fixed_dictionaries({
    "n": st.integers(1, 40),
    "seed": st.integers(0, 2 ** 31),
    "size": st.sampled_from([1e-2, 1e-1, 1.0, 1e2]),
    "offset": st.sampled_from([1e2, 1e3, 1e4, 1e5, 1e6]),
    "rotate": st.booleans(),
    "slivers": st.integers(0, 10),
    "kind": st.sampled_from(["soup", "mesh"]),
    "spread": st.sampled_from([1.0, 1.0, 1e3, 1e5]),
    "builder": st.sampled_from(["sah", "sbvh"]),
})


@settings(deadline=None, derandomize=True, max_examples=60,
          suppress_health_check=[HealthCheck.too_slow])
@given(scene=far_scenes)
@example(scene=dict(n=40, seed=5, size=1e-1, offset=1e5, rotate=True, slivers=0, kind="soup",
                    spread=1.0, builder="sah"))     # issue 13's georeferenced city
@example(scene=dict(n=30, seed=6, size=1e-2, offset=1e6, rotate=False, slivers=10, kind="mesh",
                    spread=1.0, builder="sbvh"))
@example(scene=dict(n=40, seed=7, size=1e-2, offset=1e2, rotate=False, slivers=10, kind="soup",
                    spread=1e5, builder="sah"))     # tiny axis-plane triangles in a huge sparse scene
@pytest.mark.slow
def test_far_from_the_origin_every_test_within_its_bound(scene):
    rng = np.random.default_rng(scene["seed"])
    v, f = far_scene(rng, scene["n"], scene["size"], scene["offset"], scene["rotate"], scene["slivers"],
                     scene["kind"], scene.get("spread", 1.0))
    o, d, tmin, tmax = hostile_rays(np.random.default_rng(scene["seed"] + 1), v, f)
    near_surface_rays(np.random.default_rng(scene["seed"] + 2), v, f, o[:128], d[:128])
    bvh = dk.build(v, f, builder=scene["builder"], cache=False)
    explicit = [dk.TraversalConfig(layout=layout, loop=loop, triangle_test=test)
                for layout in ("bvh2", "cwbvh8") for loop in LOOPS for test in TESTS]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)       # woop beyond its bound: warned, still checked
        for accel in both_layouts(bvh):
            x = check_against_oracle(v, f, o, d, tmin, tmax, accel,
                                     [c for c in explicit if c.layout == accel.layout]
                                     + [dk.TraversalConfig(layout=accel.layout, int_minmax=True)])
    # Where the triangles span at least 1000 float32 steps of their position, the test
    # exercises real hits (smaller ones are rounded to slivers or points by the input itself).
    if scene["size"] >= 1000 * scene["offset"] * 2.0 ** -23 and (x.hittable & (x.sin > 0.05)).any():
        assert x.robust.any(axis=1).sum() >= 16


@pytest.mark.parametrize("layout", ["bvh2", "cwbvh8"])
def test_small_axis_plane_triangles_in_a_large_scene(layout):
    """Issue 13's flat boxes: right triangles 0.01 across, each in an axis plane (two edges on
    its box's faces), spread over 1e4 (too wide for a frame shift); short rays aimed 1e-4 and
    1e-3 inside those edges. Every test must find every crossing its bound says it must: the
    vertex tests traverse with the conservative box test (the fast one's error, 1e4 * 2^-24,
    is 3% of a triangle: it culled a third of these crossings)."""
    rng = np.random.default_rng(1)
    n, size, k = 200, 0.01, N_RAYS
    centres = rng.uniform(-5e3, 5e3, (n, 3))
    axis = rng.integers(0, 3, n)
    tri = np.repeat(centres[:, None], 3, axis=1)
    tri[np.arange(n), 1, (axis + 1) % 3] += size
    tri[np.arange(n), 2, (axis + 2) % 3] += size
    v = tri.astype(F32).reshape(-1, 3)
    f = np.arange(len(v), dtype=np.uint32).reshape(-1, 3)
    j = rng.integers(0, n, k)
    t = v.reshape(-1, 3, 3)[j].astype(np.float64)
    b1, b2 = rng.choice([1e-4, 1e-3, 0.3], k), rng.uniform(1e-4, 0.5, k)
    swap = rng.random(k) < 0.5
    b1, b2 = np.where(swap, b2, b1), np.where(swap, b1, b2)
    p = t[:, 0] + b1[:, None] * (t[:, 1] - t[:, 0]) + b2[:, None] * (t[:, 2] - t[:, 0])
    normal = np.eye(3)[axis[j]] * rng.choice([-1.0, 1.0], (k, 1))
    o = (p + normal * 0.5 * size + rng.normal(0, 0.3 * size, (k, 3))).astype(F32)
    d = (p - o).astype(F32)
    bvh = dk.build(v, f, cache=False)
    assert bvh.origin == (0.0, 0.0, 0.0)
    accel = dk.pack(bvh, layout=layout)
    configs = [dk.TraversalConfig(layout=layout, loop=loop, triangle_test=test, int_minmax=imm)
               for loop in LOOPS for test in ("moller_trumbore", "watertight") for imm in (False, True)]
    configs += [dk.TraversalConfig(layout=layout, triangle_test="moller_trumbore", persistent=True)]
    x = check_against_oracle(v, f, o, d, np.zeros(k, F32), np.full(k, np.inf, F32), accel, configs)
    assert x.robust.any(axis=1).sum() > 0.9 * k


# --- watertight: closed meshes and shared edges ----------------------------------------------------


def closed_mesh(kind):
    """(vertices float64, faces) of a closed convex mesh around the origin, inradius >= 0.5."""
    if kind == "tetra":
        v = np.array([(1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)], float) * 1.8
        f = [(0, 1, 2), (0, 3, 1), (0, 2, 3), (1, 3, 2)]
    elif kind == "cube":     # axis-aligned faces, each split along a diagonal
        v = np.array([(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        f = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
             (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    else:                    # "sphere": an octahedron, each face split in 4, on the unit sphere
        v = [np.eye(3)[k] * sign for k in range(3) for sign in (1, -1)]    # +x -x +y -y +z -z
        f, mids = [], {}

        def mid(i, j):
            if (i, j) not in mids:
                v.append((v[i] + v[j]) / np.linalg.norm(v[i] + v[j]))
                mids[(i, j)] = mids[(j, i)] = len(v) - 1
            return mids[(i, j)]
        for a in (0, 1):
            for b in (2, 3):
                for c in (4, 5):
                    ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
                    f += [(a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca)]
        v = np.array(v)
    return v, np.array(f, np.uint32)


def rotation(rng):
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def edge_and_vertex_rays(rng, v, f, n, origins):
    """n rays from ``origins(k)`` aimed at vertices and at points of shared edges (away from
    their ends), with the faces each must hit one of."""
    edges = sorted({tuple(sorted((int(a), int(b)))) for tri in f for a, b in zip(tri, np.roll(tri, -1))})
    o = origins(n)
    target = np.empty((n, 3), F32)
    adjacent = []
    for i in range(n):
        if i % 3 == 0:
            k = rng.integers(len(v))
            target[i] = v[k]
            adjacent.append({j for j, tri in enumerate(f) if k in tri})
        else:
            a, b = edges[rng.integers(len(edges))]
            s = rng.uniform(0.05, 0.95)
            target[i] = (v[a].astype(np.float64) * (1 - s) + v[b].astype(np.float64) * s).astype(F32)
            adjacent.append({j for j, tri in enumerate(f) if a in tri and b in tri})
    return o, target - o, adjacent


def check_no_leaks(v, f, o, d, adjacent, accel, where):
    """Watertight kernels hit every ray, on an adjacent face at a possible t; the other tests
    may leak, but any hit they report must be right."""
    x = Crossings(o, d, 0.0, np.inf, v, f)
    rays = dk.Rays.from_numpy(o, d)
    for cfg in configs_for(accel):
        h = dk.trace(accel, rays, cfg).numpy()
        a = dk.trace(accel, rays, cfg, any_hit=True).numpy()
        hit = np.flatnonzero(h["hit"])
        wrong = [r for r in hit if int(h["tri"][r]) not in adjacent[r]]
        wrong += list(hit[~x.possible(hit, h["tri"][hit].astype(np.int64), h["t"][hit])])
        assert not wrong, f"{where} {_name(cfg)}: ray {wrong[0]} hit a face it cannot " + \
            explain(x, wrong[0], int(h["tri"][wrong[0]]), h, "wrong face")
        assert np.array_equal(a["hit"], h["hit"]) or cfg.triangle_test != "watertight", _name(cfg)
        if cfg.triangle_test == "watertight":
            leaks = np.flatnonzero(~h["hit"])
            assert len(leaks) == 0, f"{where} {_name(cfg)}: {len(leaks)} rays leak, e.g. " + \
                explain(x, leaks[0], -1, h, "leak")


@settings(deadline=None, derandomize=True, max_examples=24)
@given(kind=st.sampled_from(["tetra", "cube", "sphere"]), seed=st.integers(0, 2 ** 31),
       scale=st.sampled_from([1e-6, 1.0, 1e6]), offset=st.sampled_from([0.0, 3.0]),
       rotate=st.booleans(), max_leaf_size=st.sampled_from([1, 8]))
@pytest.mark.slow
def test_watertight_closed_meshes_do_not_leak_through_edges_or_vertices(kind, seed, scale, offset, rotate,
                                                                         max_leaf_size):
    rng = np.random.default_rng(seed)
    base, f = closed_mesh(kind)
    R = rotation(rng) if rotate else np.eye(3)
    centre = np.array([offset, -offset, offset * 0.5])
    v = ((base @ R.T + centre) * scale).astype(F32)
    inside = lambda k: (((rng.uniform(-0.25, 0.25, (k, 3)) @ R.T) + centre) * scale).astype(F32)
    o, d, adjacent = edge_and_vertex_rays(rng, v, f, N_RAYS, inside)
    for accel in both_layouts(dk.build(v, f, max_leaf_size=max_leaf_size, cache=False)):
        check_no_leaks(v, f, o, d, adjacent, accel, f"{kind} scale {scale:g} offset {offset} {accel.layout}")


@pytest.mark.slow
def test_watertight_axis_parallel_rays_through_cube_edges_and_diagonals():
    """Exact rays with +-0.0 components, from inside a cube: along an axis through a diagonal
    of the face they leave by (the edge its two triangles share, or across both), along a face
    diagonal through a cube edge, and along a space diagonal through a corner."""
    base, f = closed_mesh("cube")
    faces = [set(tri.tolist()) for tri in f]
    rng = np.random.default_rng(9)
    o, d, adjacent = np.empty((N_RAYS, 3)), np.empty((N_RAYS, 3)), []
    for i in range(N_RAYS):
        a, b = rng.uniform(-0.9, 0.9, 2)
        k = int(rng.integers(3))
        s = rng.choice([-1.0, 1.0], 3)
        zero = rng.choice([-0.0, 0.0])
        if i % 3 == 0:
            o[i], d[i] = np.roll([0.0, a, s[1] * a], k), np.roll([s[0], zero, zero], k)
            face = {c for c, p in enumerate(base) if p[k] == s[0]}
            adjacent.append({j for j, tri in enumerate(faces) if tri <= face})
        elif i % 3 == 1:
            o[i], d[i] = np.roll([a, s[1] * a, b], k), np.roll([s[0], s[0] * s[1], zero], k)
            edge = {c for c, p in enumerate(base) if p[k] == s[0] and p[(k + 1) % 3] == s[0] * s[1]}
            adjacent.append({j for j, tri in enumerate(faces) if edge <= tri})
        else:
            o[i], d[i] = [a, s[1] * a, s[2] * a], [s[0], s[0] * s[1], s[0] * s[2]]
            corner = {c for c, p in enumerate(base) if (p == d[i]).all()}
            adjacent.append({j for j, tri in enumerate(faces) if corner <= tri})
    for scale in (1e-6, 1.0, 1e6):
        v = (base * scale).astype(F32)
        for leaf in (1, 8):
            for accel in both_layouts(dk.build(v, f, max_leaf_size=leaf, cache=False)):
                check_no_leaks(v, f, (o * scale).astype(F32), d.astype(F32), adjacent, accel,
                               f"cube scale {scale:g} leaf {leaf} {accel.layout}")


def plane_grid(n=4):
    """An n x n grid of unit quads in z = 0, each split into two triangles (shared edges,
    interior vertices of valence 6); (vertices, faces, interior vertex ids, interior edges)."""
    ids = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    v = np.array([(i, j, 0.0) for i in range(n + 1) for j in range(n + 1)], float)
    f = []
    for i in range(n):
        for j in range(n):
            a, b, c, e = ids[i, j], ids[i + 1, j], ids[i + 1, j + 1], ids[i, j + 1]
            f += [(a, b, c), (a, c, e)]
    f = np.array(f, np.uint32)
    inner = [int(ids[i, j]) for i in range(1, n) for j in range(1, n)]
    count = {}
    for tri in f:
        for a, b in zip(tri, np.roll(tri, -1)):
            key = tuple(sorted((int(a), int(b))))
            count[key] = count.get(key, 0) + 1
    return v, f, inner, [e for e, c in count.items() if c == 2]


@pytest.mark.slow
@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e6])
def test_watertight_plane_grid_from_above(scale):
    """Rays from above onto interior vertices and shared edges of a planar grid, oblique and
    straight down (d = (+-0, +-0, -1)), with one- and eight-triangle leaves."""
    v64, f, inner, edges = plane_grid()
    v = (v64 * scale).astype(F32)
    rng = np.random.default_rng(int(scale > 1) + 2 * int(scale < 1))
    n = N_RAYS
    target, adjacent = np.empty((n, 3), F32), []
    for i in range(n):
        if i % 2:
            k = inner[rng.integers(len(inner))]
            target[i] = v[k]
            adjacent.append({j for j, tri in enumerate(f) if k in tri})
        else:
            a, b = edges[rng.integers(len(edges))]
            s = rng.uniform(0.05, 0.95)
            target[i] = (v[a].astype(np.float64) * (1 - s) + v[b].astype(np.float64) * s).astype(F32)
            adjacent.append({j for j, tri in enumerate(f) if a in tri and b in tri})
    o = (target + np.array([0, 0, 2.0 * scale], F32)).astype(F32)
    d = np.zeros((n, 3), F32)
    d[:, :2] = np.where(rng.random((n, 2)) < 0.5, F32(-0.0), F32(0.0))
    d[:, 2] = -1.0
    oblique = np.arange(n) % 4 >= 2
    o[oblique] = (target[oblique] + rng.uniform(-3, 3, (oblique.sum(), 3)).astype(F32) * F32(scale)).astype(F32)
    o[oblique, 2] = F32(2.0 * scale)
    d[oblique] = target[oblique] - o[oblique]
    for leaf in (1, 8):
        for accel in both_layouts(dk.build(v, f, max_leaf_size=leaf, cache=False)):
            check_no_leaks(v, f, o, d, adjacent, accel, f"grid scale {scale:g} leaf {leaf} {accel.layout}")


# --- trees at the limits ---------------------------------------------------------------------------


def check_large_mesh(v, f, o, d, accel, configs, chunk=65536):
    """Closest and any hits on a mesh too big for one Crossings: the robust bound is taken
    over triangle chunks, each reported hit is checked against its own triangle."""
    bound = np.full(len(o), np.inf)
    for s in range(0, len(f), chunk):
        bound = np.minimum(bound, Crossings(o, d, 0.0, np.inf, v, f[s:s + chunk], exact=False, near=False).closest_bound)
    rays = dk.Rays.from_numpy(o, d)
    for cfg in configs:
        h = dk.trace(accel, rays, cfg).numpy()
        a = dk.trace(accel, rays, cfg, any_hit=True).numpy()
        assert (h["hit"] | ~np.isfinite(bound)).all() and (a["hit"] | ~np.isfinite(bound)).all(), _name(cfg)
        hit = np.flatnonzero(h["hit"])
        x = Crossings(o[hit], d[hit], 0.0, np.inf, v, f[h["tri"][hit]], exact=False)
        k = np.arange(len(hit))
        assert x.possible(k, k, h["t"][hit]).all() and (h["t"][hit] <= bound[hit]).all(), _name(cfg)
    return bound


@pytest.mark.slow
def test_a_million_triangles_with_one_centroid():
    """2^20 triangles whose boxes all have centroid 0: the builder cannot split by position; it
    must still terminate with bounded leaves and depth, and the kernels find the closest hit."""
    n = 1 << 20
    rng = np.random.default_rng(11)
    v = equal_centroid_triangles(rng, n).reshape(-1, 3)
    f = np.arange(3 * n, dtype=np.uint32).reshape(-1, 3)
    bvh = dk.build(v, f, cache=False)
    assert bvh.count.max() <= 8 and bvh.depth <= 2 * int(np.log2(n / 8)) and bvh.excluded == 0
    o = rng.normal(size=(8, 3)).astype(F32) * F32(3)
    d = (rng.normal(size=(8, 3)) * 0.2 - o).astype(F32)
    bound = check_large_mesh(v, f, o, d, dk.pack(bvh), [dk.TraversalConfig(),
                             dk.TraversalConfig(loop="if_if", triangle_test="watertight")])
    assert np.isfinite(bound).sum() >= 6


@pytest.mark.slow
@pytest.mark.parametrize("builder", ["sweep", "sbvh"])
def test_equal_centroids_with_every_builder(builder):
    n = 20000
    rng = np.random.default_rng(12)
    v = equal_centroid_triangles(rng, n).reshape(-1, 3)
    f = np.arange(3 * n, dtype=np.uint32).reshape(-1, 3)
    bvh = dk.build(v, f, builder=builder, cache=False)
    assert bvh.count.max() <= 8 and bvh.depth <= 63
    o = rng.normal(size=(32, 3)).astype(F32) * F32(3)
    d = (rng.normal(size=(32, 3)) * 0.2 - o).astype(F32)
    check_large_mesh(v, f, o, d, dk.pack(bvh), [dk.TraversalConfig(triangle_test="moller_trumbore")])


def geometric_scene(m=150):
    """Triangles at x = 2^-k, k < m (down to float32 denormals and zero): SAH peels them off
    one at a time, so the sweep and SBVH trees reach any depth limit."""
    x = (2.0 ** -np.arange(m)).astype(F32)
    v = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1).repeat(3, 0)
    v[1::3, 1] = F32(1e-3) * x
    v[2::3, 2] = F32(1e-3) * x
    return v, np.arange(len(v), dtype=np.uint32).reshape(-1, 3)


@pytest.mark.slow
@pytest.mark.parametrize("builder", ["sah", "sweep", "sbvh"])
def test_default_trees_fit_the_default_stack_and_deeper_ones_fail_at_pack(builder):
    """Every tree the builders make with default options packs with the default 64-entry stack;
    a deeper one (max_depth=64) is an error at pack time naming the stack it needs, and traces
    correctly with that stack."""
    v, f = geometric_scene()
    o, d, tmin, tmax = hostile_rays(np.random.default_rng(13), v, f)
    bvh = dk.build(v, f, builder=builder, cache=False)
    assert bvh.depth <= 63
    check_against_oracle(v, f, o, d, tmin, tmax, dk.pack(bvh), CONFIGS[:1])
    deep = dk.build(v, f, builder=builder, max_depth=64, cache=False)
    if deep.depth < 64:
        assert builder == "sah"
        return
    with pytest.raises(ValueError, match=r"depth 64.*stack_size >= 65"):
        dk.pack(deep)
    accel = dk.pack(deep, stack_size=65)
    with pytest.raises(ValueError, match="stack_size >= 65"):
        dk.trace(accel, dk.Rays.from_numpy(o, d), dk.TraversalConfig())
    check_against_oracle(v, f, o, d, tmin, tmax, accel, [dk.TraversalConfig(stack_size=65)])


def test_direction_length_extremes():
    """A direction is used at any length, scaled t with it; one whose squared length
    underflows float32 (|d| below about 4e-23) counts as zero: a miss. The longest one,
    3e30, keeps the hit's t (3e-31) a normal float: denormal t may be flushed to zero once
    Mitsuba has set up the backend (flush-to-zero), which is then a miss (t > tmin fails)."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], F32)
    f = np.array([[0, 1, 2]], np.uint32)
    accel = dk.pack(dk.build(v, f, cache=False))
    scales = np.array([1e-30, 1e-24, 1e-22, 1e-12, 1.0, 1e12, 1e30, 3e30], F32)
    o = np.tile(np.array([0.2, 0.3, 1.0], F32), (len(scales), 1))
    d = (np.array([0.01, 0.02, -1.0], F32) * scales[:, None]).astype(F32)
    for cfg in CONFIGS:
        h = dk.trace(accel, dk.Rays.from_numpy(o, d), cfg).numpy()
        assert h["hit"].tolist() == [False, False] + [True] * 6, _name(cfg)
        assert np.allclose(h["t"][2:] * scales[2:], 1.0, rtol=1e-6), _name(cfg)
        assert dk.trace(accel, dk.Rays.from_numpy(o, d), cfg, any_hit=True).numpy()["hit"].tolist() == \
            [False, False] + [True] * 6
