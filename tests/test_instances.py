"""Instancing (build/instances.py): two-level scenes of groups under rotations, anisotropic
scales, shears and mirrors, near and far from the origin, with empty groups and top-level
primitives beside them, against a float64 oracle in each instance's own space; both layouts,
every triangle test and loop, closest and any hit; and the one-level kernels unchanged."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import drjit as dr
from travlab import drjit_kernels as dk
from travlab.drjit_kernels.build.instances import Group, Instances
from travlab.drjit_kernels.trace import resolve_test

from checks import random_prims, random_soup
from oracle import NO_HIT, AnalyticOracle, Crossings, closest_hit_failures

F32 = np.float32
CONFIGS = [dk.TraversalConfig(layout=layout, loop=loop, triangle_test=test)
           for layout in ("bvh2", "cwbvh8") for loop in ("while_while", "if_if")
           for test in ("woop", "moller_trumbore", "watertight")]
CONFIGS += [dk.TraversalConfig(persistent=True, int_minmax=True),
            dk.TraversalConfig(layout="cwbvh8", loop="if_if", persistent=True, int_minmax=True,
                               triangle_test="watertight"),
            # the any-hit child orders, which an instance's frame changes for cwbvh8 (octant)
            dk.TraversalConfig(loop="if_if", int_minmax=True, any_hit_order="farthest"),
            dk.TraversalConfig(layout="cwbvh8", int_minmax=True, stack_top=3, any_hit_order="farthest"),
            dk.TraversalConfig(layout="cwbvh8", any_hit_order="slot")]


def random_transforms(rng, n, offset, spread, shear=True):
    """(n, 3, 4) world = L object + T: a rotation (a mirror one time in four), an anisotropic
    scale of 0.2..5, a shear, and a translation within ``spread`` of ``offset``."""
    m = np.zeros((n, 3, 4))
    for i in range(n):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.diag(r))
        if rng.random() < 0.25:
            q[:, 0] *= -1
        lin = q * np.exp(rng.uniform(np.log(0.2), np.log(5.0), 3))[None, :]
        if shear and rng.random() < 0.5:
            lin = lin @ (np.eye(3) + np.triu(rng.normal(0, 0.5, (3, 3)), 1))
        m[i, :, :3] = lin
        m[i, :, 3] = offset + rng.uniform(-spread, spread, 3)
    return m


def random_scene(rng, n_instances, offset, empty_group=True, top=True):
    """(vertices, faces, Instances): groups of 1..120 triangles about the origin, instanced
    ``n_instances`` times, and (``top``) a few triangles at the top level."""
    groups = []
    for k, n in enumerate((120, 40, 1)):
        v, f = random_soup(n, seed=int(rng.integers(1 << 30)), size=0.4)
        groups.append(Group((v * 2 - 1).astype(F32), f.astype(np.uint32), name=f"g{k}"))
    if empty_group:
        groups.append(Group(np.zeros((0, 3), F32), np.zeros((0, 3), np.uint32), name="empty"))
    shows = rng.integers(0, len(groups), n_instances)
    shows[0] = 0
    inst = Instances(groups, shows, random_transforms(rng, n_instances, offset, 4.0))
    if top:
        v, f = random_soup(20, seed=int(rng.integers(1 << 30)), size=0.5)
        v = (v * 8 - 4 + offset).astype(F32)
    else:
        v, f = np.zeros((0, 3), F32), np.zeros((0, 3), np.uint32)
    return v, f.astype(np.uint32), inst


def world_triangles(v, f, inst):
    vf, ff, tids, _, _ = inst.flattened(len(f))
    return np.concatenate([np.asarray(v, np.float64), vf]), np.concatenate([f.astype(np.int64), ff + len(v)]), tids


def scene_rays(rng, v, f, inst, n=1536):
    """Random rays through the scene's box, rays aimed at triangles' interiors (half of them
    inside instances), and windows of tmin/tmax around the target."""
    V, F, _ = world_triangles(v, f, inst)
    lo, hi = V.min(0), V.max(0)
    c, ext = (lo + hi) / 2, float((hi - lo).max())
    o = c + rng.uniform(-0.7, 0.7, (n, 3)) * ext
    d = rng.normal(size=(n, 3))
    aim = np.arange(n // 4, n)
    w = rng.dirichlet([1, 1, 1], len(aim))
    target = np.einsum("nk,nkj->nj", w, V[F[rng.integers(0, len(F), len(aim))]])
    d[aim] = target - o[aim]
    tmin, tmax = np.zeros(n), np.full(n, np.inf)
    win = aim[-n // 8:]
    tmin[win] = rng.choice([0.0, 0.5, 0.999], len(win))
    tmax[win] = rng.choice([np.inf, 1.0, 1.001, 2.0], len(win))
    return o.astype(F32), d.astype(F32), tmin.astype(F32), tmax.astype(F32)


class LevelOracle:
    """The float64 oracle of a two-level scene: one Crossings per level, each in its own
    space (an instance's rays mapped into it in float64; its error model scaled by the
    condition number of the instance's map, the error a float32 map adds to the ray)."""

    def __init__(self, o, d, tmin, tmax, bvh, accel, test):
        inst = bvh.instances
        self.levels = []          # (Crossings, global ids of its triangles)
        if len(bvh.faces):
            self.levels.append((Crossings(o, d, tmin, tmax, bvh.vertices, bvh.faces, test=test,
                                          origin=accel.origin), np.arange(len(bvh.faces))))
        o64, d64 = np.asarray(o, np.float64), np.asarray(d, np.float64)
        for i, (g, base) in enumerate(zip(inst.group, inst.bases(bvh.n_primitives))):
            grp = inst.groups[g]
            if not len(grp.faces):
                continue
            L, T = inst.to_world[i, :, :3], inst.to_world[i, :, 3]
            inv = np.linalg.inv(L)
            oi, di = (o64 - T) @ inv.T, d64 @ inv.T
            x = Crossings(oi, di, tmin, tmax, grp.vertices, grp.faces, test=test,
                          origin=bvh.blas[g].origin, pos_factor=np.linalg.cond(L))
            self.levels.append((x, base + np.arange(len(grp.faces))))
        self.bound = np.min([x.closest_bound for x, _ in self.levels], axis=0)
        self.valid = self.levels[0][0].valid
        self.any_near = np.any([x.any_near for x, _ in self.levels], axis=0)

    def closest_failures(self, hit, tri, t, u, v):
        hit, tri = np.asarray(hit, bool), np.asarray(tri, np.int64)
        out = {"missed": np.flatnonzero(self.valid & ~hit & np.isfinite(self.bound)).tolist()}
        claimed = np.zeros(len(hit), bool)
        for x, ids in self.levels:
            mine = hit & (tri >= ids[0]) & (tri <= ids[-1])
            claimed |= mine
            x.closest_bound = self.bound
            local = np.where(mine, tri - ids[0], NO_HIT)
            bad = closest_hit_failures(x, mine, local, np.where(mine, t, np.inf), u, v)
            bad.pop("missed", None)
            bad.pop("invalid_hit", None)
            for k, rs in bad.items():
                out.setdefault(k, []).extend(rs)
        out["not_a_hit"] = out.get("not_a_hit", []) + np.flatnonzero(hit & ~claimed).tolist()
        out["invalid_hit"] = np.flatnonzero(~self.valid & hit).tolist()
        return {k: v for k, v in out.items() if len(v)}

    def any_failures(self, hit):
        hit = np.asarray(hit, bool)
        out = {"missed": np.flatnonzero(self.valid & ~hit & np.isfinite(self.bound)),
               "no_crossing": np.flatnonzero(hit & ~self.any_near)}
        return {k: v.tolist() for k, v in out.items() if len(v)}


def check(v, f, inst, o, d, tmin, tmax, configs=CONFIGS, builder="sah"):
    bvh = dk.build(v, f, builder=builder, instances=inst, cache=False)
    rays = dk.Rays.from_numpy(o, d, tmin, tmax)
    accels, oracles = {}, {}
    for cfg in configs:
        if cfg.layout not in accels:
            accels[cfg.layout] = dk.pack(bvh, layout=cfg.layout)
        accel = accels[cfg.layout]
        test = resolve_test(cfg, accel).triangle_test
        if test not in oracles:
            oracles[test] = LevelOracle(o, d, tmin, tmax, bvh, accel, test)
        x = oracles[test]
        h = dk.trace(accel, rays, cfg).numpy()
        bad = x.closest_failures(h["hit"], h["tri"], h["t"], h["u"], h["v"])
        assert not bad, (cfg, {k: (len(r), r[:3]) for k, r in bad.items()})
        a = dk.trace(accel, rays, cfg, any_hit=True).numpy()
        bad = x.any_failures(a["hit"])
        assert not bad, (cfg, "any hit", {k: (len(r), r[:3]) for k, r in bad.items()})
    return bvh, oracles


scenes = st.fixed_dictionaries({
    "instances": st.integers(1, 40),
    "seed": st.integers(0, 2 ** 31),
    "offset": st.sampled_from([0.0, 0.0, 1e3, 1e5]),
    "builder": st.sampled_from(["sah", "sweep", "sbvh", "lbvh", "ploc", "lbvh+treelet", "ploc+treelet"]),
    "top": st.booleans(),
})


@settings(deadline=None, derandomize=True, max_examples=12, suppress_health_check=[HealthCheck.too_slow])
@given(scene=scenes)
@example(scene=dict(instances=1, seed=1, offset=0.0, builder="sah", top=False))
@example(scene=dict(instances=40, seed=2, offset=1e5, builder="sbvh", top=True))
@example(scene=dict(instances=30, seed=3, offset=1e3, builder="ploc+treelet", top=True))
@example(scene=dict(instances=12, seed=4, offset=0.0, builder="lbvh", top=False))
@pytest.mark.slow
def test_random_instanced_scenes_agree_with_float64(scene):
    rng = np.random.default_rng(scene["seed"])
    v, f, inst = random_scene(rng, scene["instances"], scene["offset"], top=scene["top"])
    o, d, tmin, tmax = scene_rays(rng, v, f, inst)
    _, oracles = check(v, f, inst, o, d, tmin, tmax, builder=scene["builder"])
    if scene["offset"] == 0.0:
        assert max(np.isfinite(x.bound).sum() for x in oracles.values()) >= 300   # real hits


def test_overlapping_instances_of_one_group_and_an_empty_one():
    """Many instances of one group stacked almost on top of each other (the top level's
    boxes overlap everywhere; the closest hit is in any of them), beside instances of an
    empty group and a one-triangle group; counters and persistent lanes included."""
    rng = np.random.default_rng(11)
    v, f = random_soup(60, seed=4, size=0.5)
    groups = [Group(v.astype(F32), f.astype(np.uint32)), Group(np.zeros((0, 3), F32), np.zeros((0, 3), np.uint32)),
              Group(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], F32), np.array([[0, 1, 2]], np.uint32))]
    m = random_transforms(rng, 30, 0.0, 0.05, shear=False)
    inst = Instances(groups, np.r_[np.zeros(24, int), np.ones(3, int), np.full(3, 2)], m)
    e = (np.zeros((0, 3), F32), np.zeros((0, 3), np.uint32))
    o, d, tmin, tmax = scene_rays(rng, *e, inst, n=1024)
    configs = [dk.TraversalConfig(layout=layout, loop=loop, persistent=p)
               for layout in ("bvh2", "cwbvh8") for loop in ("while_while", "if_if") for p in (False, True)]
    bvh, _ = check(*e, inst, o, d, tmin, tmax, configs=configs)
    assert len(bvh.blas) == 3 and bvh.instances is not None and len(bvh.instances) == 27   # the empty ones left out
    rays = dk.Rays.from_numpy(o, d, tmin, tmax)
    for layout in ("bvh2", "cwbvh8"):
        accel = dk.pack(bvh, layout=layout)
        plain = dk.trace(accel, rays, dk.TraversalConfig(layout=layout)).numpy()
        counted = dk.trace(accel, rays, dk.TraversalConfig(layout=layout), stats=True)
        assert np.array_equal(counted.numpy()["tri"], plain["tri"])
        tests = np.array(counted.stats["triangle_tests"])
        assert tests[plain["hit"]].min() >= 1 and tests.sum() > 0


def test_instanced_analytic_primitives_agree_with_float64():
    """Spheres, disks and cylinders inside instances (anisotropic, sheared, mirrored): the
    analytic oracle on the world primitives they become."""
    rng = np.random.default_rng(21)
    prims = random_prims(rng, 12, 0.0, 1.0, True)
    inst = Instances([Group(np.zeros((0, 3), F32), np.zeros((0, 3), np.uint32), prims)], np.zeros(6, int),
                     random_transforms(rng, 6, 0.0, 6.0))
    _, _, _, world, pids = inst.flattened(0)
    lo, hi = world.boxes()[:, :3].min(0), world.boxes()[:, 3:].max(0)
    n = 1024
    o = (lo + hi) / 2 + rng.uniform(-0.8, 0.8, (n, 3)) * (hi - lo)
    k = rng.integers(0, len(world), n)
    d = world.translation[k] + rng.normal(0, 0.3, (n, 3)) - o
    o, d = o.astype(F32), d.astype(F32)
    x = AnalyticOracle(world, o, d, 0.0, np.inf)
    bvh = dk.build(np.zeros((0, 3), F32), np.zeros((0, 3), np.uint32), instances=inst, cache=False)
    rays = dk.Rays.from_numpy(o, d)
    for cfg in CONFIGS:
        h = dk.trace(dk.pack(bvh, layout=cfg.layout), rays, cfg).numpy()
        k = np.where(h["hit"], np.searchsorted(pids, h["tri"]), 0)
        bad = x.failures(h["hit"], np.where(h["hit"], k, -1), h["t"])
        assert not bad, (cfg, {key: (len(r), r[:3]) for key, r in bad.items()})
    assert np.isfinite(x.closest_bound).sum() >= 300


def test_ids_u_v_and_t_of_a_known_instance():
    """One triangle under a scale of 2, a rotation and a translation: the hit's t is the
    world one, its id the instance's first id, and (u, v) the triangle's barycentrics."""
    tri = Group(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], F32), np.array([[0, 1, 2]], np.uint32))
    m = np.zeros((2, 3, 4))
    m[0, :, :3] = np.diag([2.0, 2.0, 2.0])
    m[0, :, 3] = [10, 0, 0]
    m[1, :, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]        # 90 degrees about z
    m[1, :, 3] = [0, 0, 5]
    inst = Instances([tri], [0, 0], m)
    v, f = np.array([[-1, -1, -3], [1, -1, -3], [0, 1, -3]], F32), np.array([[0, 1, 2]], np.uint32)
    bvh = dk.build(v, f, instances=inst, cache=False)
    o = np.array([[10.5, 0.5, 1], [-0.25, 0.5, 6], [0, 0, 0]], F32)
    d = np.array([[0, 0, -1], [0, 0, -1], [0, 0, -1]], F32)
    for layout in ("bvh2", "cwbvh8"):
        h = dk.trace(dk.pack(bvh, layout=layout), dk.Rays.from_numpy(o, d), dk.TraversalConfig(layout=layout)).numpy()
        assert h["hit"].all()
        assert h["tri"].tolist() == [1, 2, 0]
        np.testing.assert_allclose(h["t"], [1, 1, 3], rtol=1e-6)
        np.testing.assert_allclose([h["u"][0], h["v"][0]], [0.25, 0.25], atol=1e-6)
        np.testing.assert_allclose([h["u"][1], h["v"][1]], [0.5, 0.25], atol=1e-6)


def test_one_level_scenes_keep_their_kernel():
    """Without instances there is no instance buffer, and an empty Instances builds the
    same one-level tree and kernel."""
    rng = np.random.default_rng(3)
    v = rng.random((300, 3)).astype(F32)
    f = np.arange(300, dtype=np.uint32).reshape(-1, 3)
    rays = dk.Rays.from_numpy(rng.random((512, 3)), rng.normal(size=(512, 3)))
    empty = Instances([Group(np.zeros((0, 3), F32), np.zeros((0, 3), np.uint32))], [0], [np.eye(3, 4)])
    counts = []
    for instances in (None, empty):
        bvh = dk.build(v, f, instances=instances, cache=False)
        assert bvh.instances is None and bvh.blas is None
        accel = dk.pack(bvh)
        assert accel.instances is None
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
            dr.kernel_history()
            dk.trace(accel, rays)
            counts.append(max(k["operation_count"] for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT))
    assert counts[0] == counts[1]


def test_postpone_is_refused_with_instances():
    inst = Instances([Group(np.eye(3, dtype=F32), np.array([[0, 1, 2]], np.uint32))], [0], [np.eye(3, 4)])
    accel = dk.pack(dk.build(np.zeros((0, 3), F32), np.zeros((0, 3), np.uint32), instances=inst, cache=False))
    with pytest.raises(ValueError, match="postpone=1 does not apply to a scene with instances"):
        dk.trace(accel, dk.Rays.from_numpy([[0, 0, 1]], [[0, 0, -1]]), dk.TraversalConfig(postpone=1))


def test_bad_instances_are_refused_with_a_message():
    g = Group(np.eye(3, dtype=F32), np.array([[0, 1, 2]], np.uint32))
    with pytest.raises(ValueError, match="2 groups but 1 transforms"):
        Instances([g], [0, 0], [np.eye(3, 4)])
    with pytest.raises(ValueError, match="there are 1"):
        Instances([g], [1], [np.eye(3, 4)])
    with pytest.raises(TypeError, match="instances must be"):
        dk.build(np.zeros((0, 3), F32), np.zeros((0, 3), np.uint32), instances=[g], cache=False)
