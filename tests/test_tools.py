"""The measurement tools' own kernels and coverage: tools/cwbvh8_variants.py's uncompressed
8-wide node hits what the quantised node and brute force hit (its numbers go into result
files), tools/kernel_fingerprint.py covers the packet kernels, tools/kernel_hashes.py's hashes are
stable, tools/compaction_bound.py counts what packets pay, tools/block_size_bench.py keeps
the hits at every block size, and tools/jit_profile.py sorts instructions and finds the kernel."""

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


@pytest.mark.parametrize("offset", [0.0, pytest.param(1e4, marks=pytest.mark.slow)])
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


def test_kernel_fingerprint_covers_packets_the_stack_top_word_fetches_packet_planes_and_child_loop():
    configs = list(tool("kernel_fingerprint").combos())
    assert {(c.layout, c.stack_top) for c in configs} == {("bvh2", 0), ("cwbvh8", 0), ("cwbvh8", 3)}
    assert {c.any_hit_order for c in configs if c.packet > 1} == {"nearest", "slot", "farthest"}
    packets = {(c.layout, c.packet) for c in configs if c.packet > 1}
    assert packets == {(layout, k) for layout in ("bvh2", "cwbvh8") for k in (4, 8, 16)}
    assert all(c.loop == "while_while" and not c.persistent and not c.postpone for c in configs if c.packet > 1)
    assert len({c for c in configs}) == len(configs)
    words = {(c.layout, c.packet) for c in configs if "words" in (c.node_fetch, c.triangle_fetch)}
    assert words == {(layout, k) for layout in ("bvh2", "cwbvh8") for k in (1, 4, 8, 16)}
    planes = {(c.layout, c.packet, c.any_hit_order, c.stack_top, c.int_minmax, c.triangle_test, c.child_loop)
              for c in configs if c.packet_planes}
    assert planes == {("cwbvh8", k, order, top, mm, test, loop) for k in (4, 8, 16)
                      for order in ("nearest", "slot", "farthest") for top in (0, 3) for mm in (False, True)
                      for test in ("woop", "moller_trumbore", "watertight") for loop in (False, True)}


def test_restrict_llvm_names_the_valid_instruction_sets():
    from travlab.drjit_kernels.cpu_target import restrict_llvm
    with pytest.raises(ValueError, match="avx9.*native, avx2"):
        restrict_llvm("avx9")


@pytest.mark.slow
def test_isa_bench_holds_both_sides_to_avx2_and_keeps_the_hits(tmp_path):
    """tools/isa_bench.py at 8 lanes: the run reports Dr.Jit's AVX2 target and Embree's
    max_isa=avx2, and the kernels (per ray and packets, both layouts) hit what Mitsuba hits."""
    import shutil
    from travlab.drjit_kernels.cpu_target import host_isa
    if host_isa() not in ("avx512", "avx2"):
        pytest.skip(f"this CPU has no AVX2 (its widest: {host_isa()})")
    if not (shutil.which("cc") or shutil.which("gcc")):
        pytest.skip("no C compiler for tools/embree_config.c")
    out = tmp_path / "isa.json"
    configs = "baseline,baseline:layout=cwbvh8,baseline:packet=4,baseline:layout=cwbvh8:packet=8"
    assert tool("isa_bench").main(["--isas", "avx2", "--rounds", "1", "--out", str(out), "--",
                                   "hall", "--res", "48x32", "--spp2", "1", "--configs", configs]) == 0
    import json
    doc = json.loads(out.read_text())
    assert doc["targets"]["avx2"]["vector_width"] == 8 and doc["targets"]["avx2"]["isa"] == "avx2"
    assert doc["targets"]["avx2"]["embree"] == "max_isa=avx2"
    runs = doc["rounds"]["avx2"][0]["runs"]
    assert len(runs) == 4 * 3
    for run in runs:
        assert run["hit_agreement"] == 1.0, run
        assert run["stats"].get("simd_width", 8) == 8, run["stats"]      # SIMD efficiency over 8 lanes
        assert run["triangle_agreement"] is None or run["triangle_agreement"] >= 0.9999, run


def test_compaction_bound_counts_what_a_packet_pays():
    """A packet pays its slowest ray's iterations for every lane; a cut relaunches the rays
    still running in full packets."""
    bound = tool("compaction_bound")
    it = np.array([1, 1, 1, 9, 2, 2, 2, 2], np.int64)
    assert bound.packet_slots(it, 4) == 4 * 9 + 4 * 2
    assert bound.packet_slots(it, 3) == 3 * 1 + 3 * 9 + 3 * 2        # a last, partial packet pays in full
    total, carried = bound.with_cuts(it, (2,), 4)
    # up to 2 iterations for everyone (4 * 2 + 4 * 2), then the one ray left with 7 more
    assert total == 16 + 4 * 7 and carried == [1 / 8]
    total, carried = bound.with_cuts(it, (2, 5), 4)
    assert total == 16 + 4 * 3 + 4 * 4 and carried == [1 / 8, 1 / 8]


@pytest.mark.slow
def test_kernel_hashes_of_one_tree_twice_are_identical(tmp_path):
    """The hashes are Dr.Jit's of the kernels' IR, the same from one process to the next;
    a flag that changes a kernel changes its hash."""
    hashes = tool("kernel_hashes")
    root = TOOLS.parent
    out = tmp_path / "h.txt"
    assert hashes.main(["--trees", str(root), str(root), "--configs", "baseline:layout=cwbvh8,baseline",
                        "--labels", "a,b", "--out", str(out)]) == 0
    text = out.read_text()
    assert "IDENTICAL" in text.splitlines()[0] and str(root) not in text
    lines = [line for line in text.splitlines() if line.startswith("baseline:layout=cwbvh8 ")]
    assert len(lines) == 8 and all(len(line.split()) == 6 for line in lines)
    plain = hashes.hashes(root, "llvm_ad_rgb", ["baseline:layout=cwbvh8", "baseline:layout=cwbvh8:stack_top=2"])
    assert plain[0].split()[3:] != plain[4].split()[3:]                # closest, plain: another trace kernel


def test_block_size_bench_times_both_sides_at_each_block_size(tmp_path):
    """tools/block_size_bench.py: one row per config and block size, the same hits at every
    block size and as Mitsuba's, Dr.Jit's block size restored afterwards; a block size that
    is not a power of two is refused."""
    import json
    bench = tool("block_size_bench")
    get, _ = bench.block_size_api()
    before = get()
    out = tmp_path / "bs.json"
    assert bench.main(["hall", "--res", "48x32", "--rays", "primary,ao", "--spp2", "1", "--configs", "auto,baseline",
                       "--block-sizes", "0,16", "--rounds", "1", "--repeats", "1", "--out", str(out)]) == 0
    assert get() == before
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == 2 * 2 * 2 and {r["block_size"] for r in rows} == {before, 16}
    for ray_type in ("primary", "ao"):
        hits = {(r["hits"], r["mitsuba_hits"]) for r in rows if r["ray_type"] == ray_type}
        assert len(hits) == 1 and hits.pop()[0] > 0
    assert all(r["ratio_to_mitsuba_default"] > 0 for r in rows)
    with pytest.raises(SystemExit, match="power of two"):
        bench.main(["hall", "--block-sizes", "0,100"])


@pytest.mark.parametrize("ins, cls", [
    ("vfmadd231ps %zmm1,%zmm2,%zmm3", "fma"),
    ("vfmadd213ps 0x40(%rsp),%zmm2,%zmm3", "fma"),          # a reload folded into the FMA
    ("vmovaps %zmm3,0x2180(%rsp)", "spill_store"),
    ("vmovdqa64 0x80(%rsp),%zmm7", "spill_load"),
    ("kmovw %k1,0x10(%rsp)", "spill_store"),
    ("vmovups (%rax,%rcx,4),%ymm0", "load"),
    ("vbroadcastss 0x10(%rdi),%zmm4", "load"),
    ("vmaskmovps %ymm1,%ymm2,(%rax)", "store"),
    ("vpgatherdd (%rax,%zmm1,4),%zmm2{%k1}", "gather"),
    ("vpminsd %zmm1,%zmm2,%zmm3", "minmax"),
    ("vcmpltps %zmm1,%zmm2,%k1", "compare_mask"),
    ("kortestw %k1,%k1", "compare_mask"),
    ("vblendvps %ymm8,%ymm1,%ymm10,%ymm6", "blend_select"),
    ("vcvtdq2ps %zmm1,%zmm2", "convert"),
    ("vpshufb %zmm0,%zmm9,%zmm11", "shuffle"),
    ("vpextrq $0x1,%xmm1,%rax", "vector_gpr"),
    ("vpsrld $0x18,%zmm6,%zmm6", "int_logic_shift"),
    ("vmulps %zmm1,%zmm2,%zmm3", "float_arith"),
    ("vmovaps %zmm1,%zmm2", "reg_move"),
    ("xor %eax,%eax", "scalar"),
    ("jne 0x7f00", "branch"),
])
def test_jit_profile_classifies_instructions(ins, cls):
    """tools/jit_profile.py's instruction classes, on AT&T syntax as objdump writes it."""
    mnemonic, _, operands = ins.partition(" ")
    assert tool("jit_profile").classify(mnemonic, operands) == cls


@pytest.mark.slow
def test_jit_profile_samples_the_trace_kernel(tmp_path):
    """tools/jit_profile.py on a small scene: most samples land in the JIT kernels, the trace
    kernel is found with its stack frame, the threads' utilisation is a fraction, and a --raw
    capture analysed again gives the same classes."""
    import json
    import shutil
    if not (shutil.which("cc") or shutil.which("gcc")) or not shutil.which("objdump"):
        pytest.skip("no C compiler or objdump for tools/jit_profile.py")
    prof = tool("jit_profile")
    out, raw, again = tmp_path / "p.json", tmp_path / "raw.json", tmp_path / "again.json"
    assert prof.main(["hall", "--res", "256x192", "--configs", "baseline:layout=cwbvh8:packet=4", "--seconds", "1",
                      "--raw", str(raw), "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["intersector"] for r in rows] == ["mitsuba", "baseline:layout=cwbvh8:packet=4"]
    mine = rows[1]
    assert mine["samples"] > 20 and mine["where"].get("jit kernels", 0) > 0.1, mine["where"]
    assert any(k.startswith("libembree") for k in rows[0]["where"]), rows[0]["where"]
    kernel = mine["trace_kernel"]
    assert kernel["instructions"] > 200 and kernel["stack_frame_bytes"] > 0, kernel
    assert 0 < mine["thread_utilisation"] <= 1.2 and abs(sum(mine["jit_classes"].values()) - 1) < 1e-3
    assert prof.main(["--from-raw", str(raw), "--out", str(again)]) == 0
    assert [r["jit_classes"] for r in json.loads(again.read_text())["rows"]] == [r["jit_classes"] for r in rows]


def test_coherence_probe_times_each_ray_set_against_embree(tmp_path):
    """tools/coherence_probe.py on a small scene: each ray set has a row per config with both
    intersectors' rates and the same hits as Mitsuba, and one ray repeated gives every ray that
    ray's path (the counters of a single ray, the same for packets and per ray)."""
    import json
    out = tmp_path / "c.json"
    assert tool("coherence_probe").main(["hall:30k", "--res", "64x48", "--configs", "auto,auto:packet=1",
                                         "--rounds", "1", "--repeats", "1", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["rays"], r["config"]) for r in rows] == [(s, c) for s in ("image", "tile repeated", "one ray repeated")
                                                        for c in ("auto", "auto:packet=1")]
    assert all(r["mrays_per_s"] > 0 and r["mitsuba_mrays_per_s"] > 0 and r["hit_agreement"] == 1.0 for r in rows)
    one = [r for r in rows if r["rays"] == "one ray repeated"]
    assert one[0]["inner_nodes_per_ray"] == one[1]["inner_nodes_per_ray"] > 0
