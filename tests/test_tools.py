"""The measurement tools' own kernels and coverage: tools/cwbvh8_variants.py's uncompressed
8-wide node hits what the quantised node and brute force hit (its numbers go into result
files), and tools/kernel_fingerprint.py covers the packet kernels."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from travlab import drjit_kernels as dk
from travlab.drjit_kernels.backend import backend, upload
from travlab.drjit_kernels.config import parse_config_spec
from travlab.drjit_kernels.trace import resolve_test

from checks import rays, soup
from oracle import Crossings, any_hit_failures, closest_hit_failures

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def tool(name):
    spec = importlib.util.spec_from_file_location(f"tools_{name}", TOOLS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("offset", [0.0, 1e4])
@pytest.mark.parametrize("test", ["auto", "watertight"])
def test_float_planes_node_hits_what_the_quantised_node_hits(offset, test):
    variants = tool("cwbvh8_variants")
    v, f = soup(41, m=700, spread=0.05 if offset else 0.2)
    v = (v + np.float32(offset)).astype(np.float32)
    o, d = rays(41, 3000, v)
    acc = dk.pack(dk.build(v, f, cache=False), "cwbvh8")
    planes = variants.float_planes(acc, v, f)
    assert planes.shape == (acc.n_nodes * 48,)
    flat = dataclasses.replace(acc, node_step=variants.float_visit(upload(planes, backend().Float)))
    r = dk.Rays.from_numpy(o, d)
    cfg = f"baseline:layout=cwbvh8:triangle_test={test}"
    h, ref = dk.trace(flat, r, cfg).numpy(), dk.trace(acc, r, cfg).numpy()
    assert np.array_equal(h["hit"], ref["hit"]) and np.array_equal(h["tri"], ref["tri"])
    assert np.array_equal(h["t"], ref["t"]) and h["hit"].sum() > 100
    used = resolve_test(parse_config_spec(cfg), acc).triangle_test
    x = Crossings(o, d, 0.0, np.inf, v, f, test=used, origin=acc.origin)
    for reason, idx in closest_hit_failures(x, h["hit"], h["tri"], h["t"]).items():
        assert len(idx) == 0, f"{used}: {len(idx)} rays {reason} against float64, e.g. {idx[:5]}"
    a = dk.trace(flat, r, cfg, any_hit=True).numpy()
    assert np.array_equal(a["hit"], ref["hit"])
    for reason, idx in any_hit_failures(x, a["hit"]).items():
        assert len(idx) == 0, f"{used} any hit: {len(idx)} rays {reason}, e.g. {idx[:5]}"


def test_float_planes_refuse_a_mismatched_layout():
    variants = tool("cwbvh8_variants")
    v, f = soup(42, m=300)
    acc = dk.pack(dk.build(v, f, cache=False), "cwbvh8")
    other_v, other_f = soup(43, m=300)
    other = dk.pack(dk.build(other_v, other_f, cache=False), "cwbvh8")
    with pytest.raises((AssertionError, ValueError), match="float_planes"):
        variants.float_planes(dataclasses.replace(acc, nodes=other.nodes), v, f)


def test_kernel_fingerprint_covers_packets():
    configs = list(tool("kernel_fingerprint").combos())
    packets = {(c.layout, c.packet) for c in configs if c.packet > 1}
    assert packets == {(layout, k) for layout in ("bvh2", "cwbvh8") for k in (4, 8, 16)}
    assert all(c.loop == "while_while" and not c.persistent and not c.postpone for c in configs if c.packet > 1)
    assert len({c for c in configs}) == len(configs)
