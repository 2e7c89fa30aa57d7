"""Packet traversal (kernels/packet.py, kernels/packet_cwbvh8.py, TraversalConfig.packet): per-ray
hits equal to float64 brute force and to the per-ray kernel, closest and any hit, on both layouts,
with invalid rays and partial packets mixed in; the configurations it refuses, with the reason."""

from __future__ import annotations

import numpy as np
import pytest

from travlab import drjit_kernels as dk
from travlab.drjit_kernels.build.analytic import SPHERE, AnalyticPrims

from checks import rays, soup
from oracle import unexplained_mismatches


def scene(kind):
    if kind == "soup":
        return soup(31)
    if kind == "degenerate":
        return soup(32, m=500, degenerate=40, coplanar=60)
    v, f = soup(33, m=600, spread=0.05)
    return (v + np.float32(1e4)).astype(np.float32), f            # far from the origin


def _kind_K():
    """Every scene at every K; in the quick loop packets of 4 only (the wider ones are the
    slowest cases), in the full run all."""
    for kind in ("soup", "degenerate", "far"):
        for K in (4, 8, 16):
            slow = K > 4
            yield pytest.param(kind, K, marks=pytest.mark.slow if slow else ())


#: the packet kernels: each layout's, and the 8-wide one with its planes decoded once a packet,
#: its children unrolled and in a loop.
PACKET_KERNELS = ["bvh2", "cwbvh8", "cwbvh8:packet_planes=true", "cwbvh8:packet_planes=true:child_loop=true"]


@pytest.mark.parametrize("kind,K", list(_kind_K()))
@pytest.mark.parametrize("test", ["woop", "moller_trumbore", "watertight"])
@pytest.mark.parametrize("kernel", PACKET_KERNELS)
def test_packets_hit_what_brute_force_hits(K, kind, test, kernel):
    layout, _, extra = kernel.partition(":")
    v, f = scene(kind)
    o, d = rays(K + 100, 2003, v)                     # 2003 rays: the last packet is partial
    d[::97] = 0.0                                     # invalid rays inside packets
    o[5::101] = np.nan
    d[200:264] *= np.array([-1.0, 1.0, -1.0], np.float32)   # packets whose rays' octants differ
    bvh = dk.build(v, f, cache=False)
    acc = dk.pack(bvh, layout)
    r = dk.Rays.from_numpy(o, d)
    base = f"baseline:layout={layout}:triangle_test={test}"
    cfg = f"{base}:packet={K}" + (f":{extra}" if extra else "")
    h = dk.trace(acc, r, cfg).numpy()
    bad = unexplained_mismatches(o, d, 0.0, np.inf, v, f, h["hit"], h["tri"], h["t"])
    assert len(bad) == 0, f"{len(bad)} rays differ from brute force, e.g. {bad[:5]}"
    per_ray = dk.trace(acc, r, base).numpy()
    assert np.array_equal(h["hit"], per_ray["hit"]) and np.array_equal(h["t"], per_ray["t"])
    assert np.array_equal(h["tri"], per_ray["tri"])
    assert h["hit"].sum() > 50 and not h["hit"][::97].any()
    a = dk.trace(acc, r, cfg, any_hit=True).numpy()
    assert np.array_equal(a["hit"], per_ray["hit"])
    with_t = dk.Rays.from_numpy(o, d, 0.0, np.where(per_ray["hit"], per_ray["t"] * 0.999, 1.0))
    shadow = dk.trace(acc, with_t, cfg, any_hit=True).numpy()
    assert not shadow["hit"][per_ray["hit"]].any()    # tmax before the closest hit: occluded by nothing


@pytest.mark.parametrize("layout", ["bvh2", "cwbvh8"])
def test_packet_counters(layout):
    v, f = soup(34)
    o, d = rays(34, 1600, v)
    acc = dk.pack(dk.build(v, f, cache=False), layout)
    h = dk.trace(acc, dk.Rays.from_numpy(o, d), f"baseline:layout={layout}:packet=8", stats=True)
    s = {k: np.array(x) for k, x in h.stats.items()}
    assert set(s) == {"inner_nodes", "leaves", "triangle_tests", "iterations", "packet_rays"}
    # Each ray is charged its packet's work: equal within a packet, at least a ray's own.
    assert (s["inner_nodes"].reshape(-1, 8) == s["inner_nodes"].reshape(-1, 8)[:, :1]).all()
    one = dk.trace(acc, dk.Rays.from_numpy(o, d), f"baseline:layout={layout}", stats=True)
    assert (s["inner_nodes"] >= np.array(one.stats["inner_nodes"])).all()
    share = s["packet_rays"].reshape(-1, 8)[:, 0] / (8 * s["inner_nodes"].reshape(-1, 8)[:, 0])
    assert 0.0 < share.min() and share.max() <= 1.0


def test_child_loop_counts_what_the_unrolled_children_count():
    """child_loop changes the form of the packet_planes kernels, not their work: every counter
    of every ray as the unrolled kernel's, closest and any hit."""
    v, f = soup(36)
    o, d = rays(36, 1600, v)
    d[200:264] *= np.array([-1.0, 1.0, -1.0], np.float32)   # packets whose rays' octants differ
    acc = dk.pack(dk.build(v, f, cache=False), "cwbvh8")
    base = "baseline:layout=cwbvh8:packet=8:packet_planes=true:int_minmax=true"
    for any_hit in (False, True):
        a, b = (dk.trace(acc, dk.Rays.from_numpy(o, d), spec, any_hit=any_hit, stats=True)
                for spec in (base, base + ":child_loop=true"))
        assert np.array_equal(a.numpy()["t"], b.numpy()["t"]) and np.array_equal(a.numpy()["tri"], b.numpy()["tri"])
        for k in a.stats:
            assert np.array_equal(np.array(a.stats[k]), np.array(b.stats[k])), (k, any_hit)
        assert np.array(a.stats["packet_rays"]).sum() > 0


@pytest.mark.parametrize("spec, match", [
    ("baseline:packet=3", "packet=3 is invalid; valid values: 1, 4, 8, 16"),
    ("kepler:packet=8", "packet=8 is built for loop='while_while', postpone=0"),
    ("baseline:packet=4:loop=if_if", "use packet=1 with loop='if_if'"),
    ("baseline:packet=4:loop=if_if:layout=cwbvh8", "use packet=1 with loop='if_if'"),
    ("baseline:packet=16:persistent=true", "persistent=true"),
])
def test_configurations_packets_refuse(spec, match):
    from travlab.drjit_kernels.config import parse_config_spec
    with pytest.raises(ValueError, match=match):
        parse_config_spec(spec)


def test_packets_refuse_analytic_primitives():
    v, f = soup(35, m=50)
    prims = AnalyticPrims(kind=np.array([SPHERE]), to_world=np.eye(4)[None, :3, :] * 0.1)
    acc = dk.pack(dk.build(v, f, analytic=prims, cache=False))
    o, d = rays(35, 64, v)
    with pytest.raises(ValueError, match="packet=4 traces triangle-only scenes; this one has analytic"):
        dk.trace(acc, dk.Rays.from_numpy(o, d), "baseline:packet=4")


@pytest.mark.parametrize("order", ["slot", "farthest"])
@pytest.mark.parametrize("kernel", PACKET_KERNELS)
def test_packet_any_hit_in_every_child_order(kernel, order):
    """any_hit_order in packets (the first active ray's order): occlusion as the per-ray
    kernel's closest hits say, and nothing before the closest hit."""
    layout, _, extra = kernel.partition(":")
    v, f = scene("soup")
    o, d = rays(104, 2003, v)
    d[200:264] *= np.array([-1.0, 1.0, -1.0], np.float32)   # packets whose rays' octants differ
    acc = dk.pack(dk.build(v, f, cache=False), layout)
    per_ray = dk.trace(acc, dk.Rays.from_numpy(o, d), f"baseline:layout={layout}").numpy()
    with_t = dk.Rays.from_numpy(o, d, 0.0, np.where(per_ray["hit"], per_ray["t"] * 0.999, 1.0))
    for K in (4, 8):
        cfg = f"baseline:layout={layout}:packet={K}:any_hit_order={order}" + (f":{extra}" if extra else "")
        a = dk.trace(acc, dk.Rays.from_numpy(o, d), cfg, any_hit=True).numpy()
        assert np.array_equal(a["hit"], per_ray["hit"]) and a["hit"].sum() > 50
        assert not dk.trace(acc, with_t, cfg, any_hit=True).numpy()["hit"][per_ray["hit"]].any()


@pytest.mark.parametrize("flag", ["packet_planes", "child_loop"])
def test_packet_planes_changes_the_cwbvh8_packet_kernels_only(flag):
    """packet_planes is its own 8-wide packet kernel, closest and any hit, and child_loop its
    own form of that; per-ray kernels and bvh2's packets never see either."""
    import drjit as dr

    def kernels(acc, r, cfg, any_hit):
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
            dr.kernel_history()
            dk.trace(acc, r, cfg, any_hit=any_hit)
            return [k["hash"] for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    v, f = soup(3, m=100)
    o, d = rays(3, 256, v)
    r = dk.Rays.from_numpy(o, d)
    bvh = dk.build(v, f, cache=False)
    for layout, packet, differs in (("cwbvh8", 4, True), ("cwbvh8", 1, False), ("bvh2", 4, False)):
        acc = dk.pack(bvh, layout=layout)
        base = dk.TraversalConfig(layout=layout, packet=packet, packet_planes=flag == "child_loop")
        for any_hit in (False, True):
            same = kernels(acc, r, base, any_hit) == kernels(acc, r, base.replace(**{flag: True}), any_hit)
            assert same != differs, (layout, packet, any_hit)


def test_bench_simd_efficiency_of_packets_groups_lanes_not_rays(tmp_path):
    """A packet kernel's lane traces K rays, each charged the packet's iterations: the SIMD
    efficiency estimate groups lanes (one value a packet), not K-ray runs of equal counts,
    which would read exactly 1 for packets of 16 on 8 or 16 lanes."""
    import json
    from travlab.plugin.cli import main
    out = tmp_path / "b.json"
    assert main(["bench", "hall:30k", "--res", "64x48", "--rays", "primary", "--repeats", "1", "--warmup", "0",
                 "--configs", "baseline:layout=cwbvh8:packet=16,baseline:layout=cwbvh8", "--json", str(out)]) == 0
    packets, per_ray = (r["stats"] for r in json.loads(out.read_text())["runs"])
    assert 0.3 < packets["simd_efficiency_estimate"] < 0.99
    assert 0.3 < per_ray["simd_efficiency_estimate"] < 1.0
    # The packet utilisation: the packets' own ratio of the sums (each ray carries its packet's counts).
    assert packets["packet_utilisation"] == pytest.approx(
        packets["packet_rays_per_ray"] / (16 * packets["inner_nodes_per_ray"]))
    assert 0.05 < packets["packet_utilisation"] <= 1.0 and "packet_utilisation" not in per_ray
