"""Frustum culling of camera packets (kernels/packet_frustum.py, packet_cull=frustum): the same
hits as each ray's own traversal and as float64 brute force, on pinhole cameras inside and
outside hostile scenes (far from the origin, tiny and huge scales, triangles in axis planes,
axis-parallel rays, a field of view wide enough that some packets fall back to the rays' own
tests); it never keeps fewer nodes than the rays' own tests, and the configurations it refuses."""

from __future__ import annotations

import numpy as np
import pytest

from travlab import drjit_kernels as dk
from travlab.drjit_kernels.rays.morton import morton_pixel_order

from checks import soup
from oracle import unexplained_mismatches


def axis_planes(seed=40, m=400):
    """Triangles lying in the planes x = 0, y = 0 and z = 0 (zero-thickness boxes) and a soup."""
    rng = np.random.default_rng(seed)
    tri = rng.uniform(-1, 1, (m, 3, 3))
    tri[: m // 3, :, 0] = 0.0
    tri[m // 3: 2 * m // 3, :, 1] = 0.0
    tri[2 * m // 3:, :, 2] = 0.0
    v = tri.reshape(-1, 3).astype(np.float32)
    return v, np.arange(len(v), dtype=np.int32).reshape(-1, 3)


def scene(kind):
    if kind == "soup":
        return soup(51, m=2000)
    if kind == "axis_planes":
        return axis_planes()
    v, f = soup(52, m=600, spread=0.05)
    shift, scale = {"far": (1e5, 1.0), "tiny": (0.0, 1e-6), "huge": (0.0, 1e6)}[kind]
    return (v * np.float32(scale) + np.float32(shift)).astype(np.float32), f


def camera(v, eye, width=64, height=48, fov=60.0, axis_rays=False):
    """Pinhole rays from ``eye`` toward the scene's centre, in Morton pixel order; with
    ``axis_rays``, the view looks down -z so that the central rows and columns have zero
    components."""
    centre = 0.5 * (v.min(0) + v.max(0)).astype(np.float64)
    fwd = np.array([0.0, 0.0, -1.0]) if axis_rays else centre - eye
    fwd /= np.linalg.norm(fwd)
    up = np.array([0.0, 1.0, 0.0]) if abs(fwd[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    order = morton_pixel_order(width, height)
    y, x = np.divmod(order.astype(np.int64), width)
    half = np.tan(np.radians(fov) / 2)
    sx = (2 * (x + 0.5) / width - 1) * half * width / height
    sy = (1 - 2 * (y + 0.5) / height) * half
    if axis_rays:                                     # pixel centres on the axes
        sx = (2 * x / width - 1) * half * width / height
        sy = (1 - 2 * y / height) * half
    d = fwd + sx[:, None] * right + sy[:, None] * up
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d.astype(np.float32)
    if axis_rays:
        d[np.abs(sx) < 1e-12, 0] = 0.0
        d[np.abs(sy) < 1e-12, 1] = 0.0
    o = np.broadcast_to(eye.astype(np.float32), d.shape).copy()
    return o, d


def eyes(v):
    lo, hi = v.min(0).astype(np.float64), v.max(0).astype(np.float64)
    c, size = 0.5 * (lo + hi), float(np.max(hi - lo))
    return {"outside": c + np.array([0.2, 0.3, 1.3]) * size, "inside": c + np.array([0.05, -0.02, 0.01]) * size}


CASES = [(k, e, fov) for k in ("soup", "axis_planes", "far", "tiny", "huge") for e in ("outside", "inside")
         for fov in (60.0,)] + [("soup", "inside", 170.0), ("axis_planes", "inside", 120.0)]


@pytest.mark.parametrize("kind,eye,fov", CASES)
@pytest.mark.parametrize("K", [4, pytest.param(8, marks=pytest.mark.slow), pytest.param(16, marks=pytest.mark.slow)])
def test_frustum_packets_hit_what_each_ray_hits(kind, eye, fov, K):
    v, f = scene(kind)
    o, d = camera(v, eyes(v)[eye], fov=fov, axis_rays=kind == "axis_planes")
    d[7::53] = 0.0                                    # invalid rays inside packets
    bvh = dk.build(v, f, cache=False)
    acc = dk.pack(bvh, "cwbvh8")
    r = dk.Rays.from_numpy(o, d)
    base = "baseline:layout=cwbvh8"
    per_ray = dk.trace(acc, r, base).numpy()
    cfg = f"{base}:packet={K}:packet_cull=frustum"
    h = dk.trace(acc, r, cfg).numpy()
    assert per_ray["hit"].sum() > 200
    assert np.array_equal(h["hit"], per_ray["hit"])
    own = dk.trace(acc, r, f"{base}:packet={K}").numpy()
    if kind != "axis_planes":
        for ref in (own, per_ray):
            assert np.array_equal(h["t"], ref["t"]) and np.array_equal(h["tri"], ref["tri"])
    else:
        # Coplanar triangles tie to within an ulp or two. The pyramid keeps every box the
        # rays' own tests keep (in the same order), so it finds what they find or a tie a
        # rounding-ulp nearer in a zero-thickness box their t bound culled: never farther.
        assert np.all(h["t"][h["hit"]] <= own["t"][h["hit"]])
        assert np.allclose(h["t"][h["hit"]], own["t"][h["hit"]], rtol=2.0 ** -20, atol=0)
    bad = unexplained_mismatches(o, d, 0.0, np.inf, v, f, h["hit"], h["tri"], h["t"])
    assert len(bad) == 0, f"{len(bad)} rays differ from brute force, e.g. {bad[:5]}"
    a = dk.trace(acc, r, cfg, any_hit=True).numpy()
    assert np.array_equal(a["hit"], per_ray["hit"])
    tmax = np.where(per_ray["hit"], per_ray["t"] * 0.999, np.inf).astype(np.float32)
    shadow = dk.trace(acc, dk.Rays.from_numpy(o, d, 0.0, tmax), cfg, any_hit=True).numpy()
    assert not shadow["hit"][per_ray["hit"]].any()
    closest = dk.trace(acc, dk.Rays.from_numpy(o, d, 0.0, tmax), cfg).numpy()
    assert not closest["hit"][per_ray["hit"]].any()   # the far plane follows each ray's tmax


def test_frustum_keeps_at_least_the_rays_nodes_and_falls_back_where_directions_spread():
    v, f = scene("soup")
    o, d = camera(v, eyes(v)["outside"])
    acc = dk.pack(dk.build(v, f, cache=False), "cwbvh8")
    rays_cfg = "baseline:layout=cwbvh8:packet=4"
    nodes = lambda o, d, cfg: np.asarray(dk.trace(acc, dk.Rays.from_numpy(o, d), cfg, stats=True)
                                         .stats["inner_nodes"])
    own, fr = nodes(o, d, rays_cfg), nodes(o, d, rays_cfg + ":packet_cull=frustum")
    assert np.all(fr >= own) and own.sum() < fr.sum() < 1.5 * own.sum()
    d2 = d.copy()
    d2[1::4] *= np.float32(-1.0)                      # every packet spans opposite directions
    assert np.array_equal(nodes(o, d2, rays_cfg + ":packet_cull=frustum"), nodes(o, d2, rays_cfg))
    h = dk.trace(acc, dk.Rays.from_numpy(o, d2), rays_cfg + ":packet_cull=frustum").numpy()
    assert np.array_equal(h["tri"], dk.trace(acc, dk.Rays.from_numpy(o, d2), rays_cfg).numpy()["tri"])


def test_origins_that_differ_stay_in_the_pyramid():
    """Mitsuba's camera rays start on the near clip plane, and AO rays of nearby points have
    origins apart: the planes' offsets hold them (the same hits; the pyramid still culls)."""
    v, f = scene("soup")
    o, d = camera(v, eyes(v)["outside"])
    rng = np.random.default_rng(3)
    o = (o + d * rng.uniform(0, 0.05, (len(o), 1)) + rng.normal(0, 1e-3, o.shape)).astype(np.float32)
    acc = dk.pack(dk.build(v, f, cache=False), "cwbvh8")
    r = dk.Rays.from_numpy(o, d)
    own = dk.trace(acc, r, "baseline:layout=cwbvh8:packet=4", stats=True)
    fr = dk.trace(acc, r, "baseline:layout=cwbvh8:packet=4:packet_cull=frustum", stats=True)
    assert np.array_equal(own.numpy()["tri"], fr.numpy()["tri"]) and own.numpy()["hit"].sum() > 200
    a, b = (np.asarray(x.stats["inner_nodes"]).sum() for x in (own, fr))
    assert a < b < 1.5 * a


@pytest.mark.parametrize("spec", ["baseline:packet_cull=frustum", "baseline:layout=cwbvh8:packet_cull=frustum",
                                  "baseline:packet=4:packet_cull=frustum"])
def test_frustum_needs_cwbvh8_packets(spec):
    from travlab.drjit_kernels.config import parse_config_spec
    with pytest.raises(ValueError, match="packet_cull='frustum' culls the nodes of a packet"):
        parse_config_spec(spec)

