"""Variants of the cwbvh8 kernel and of its tree, side by side on one device and the same
rays, with bvh2's best configuration and Mitsuba as references: what each design choice
buys. Mitsuba and every variant are timed in turn, ``--rounds`` rounds, so that drift on
a shared machine reaches all alike. Also saves the generated code of each variant's AO
kernel (PTX or LLVM IR) and, on CUDA where ptxas is installed, its register count, spills
and SASS instruction mix.

``cwbvh8 float`` is the uncompressed 8-wide node (Embree's BVH8 has one): the same tree,
slots and header, its child boxes as float32 planes (192 bytes a node more, read as twelve
float4 packet loads) instead of the quantised bytes, so the box test needs no decode.

results/cuda/cwbvh8_variants.json was made when the repository's node step was the
magic-number decode: its "cwbvh8 convert" rows are today's ``cwbvh8`` (the conversion
form, which won there) and its "cwbvh8" rows today's ``cwbvh8 magic``.

    python tools/cwbvh8_variants.py --variant cuda_ad_rgb --out DIR sibenik crytek_sponza
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import drjit as dr
import numpy as np

from travlab import plugin
from travlab.drjit_kernels.backend import backend
from travlab.drjit_kernels.layout.cwbvh8 import WIDTH
from travlab.drjit_kernels.precision import CONSERVATIVE_BOX_TESTS
from travlab.drjit_kernels.kernels.ray_box import CONSERVATIVE, vmax, vmin
from travlab.drjit_kernels.kernels.node_cwbvh8 import fetch_node_float4, fetch_wide_node
from travlab.drjit_kernels.layout.fetch import fetch4
from travlab.plugin.bench import BenchOptions, prepare_scene
from travlab.plugin.progress import BenchProgress
from travlab.plugin.report import print_table, result_document

WIDE = "baseline:layout=cwbvh8:int_minmax=true"


#: float bits of 2^23: OR-ing a byte into its low mantissa bits gives 2^23 + byte, exactly.
MAGIC_BITS = 0x4B000000
MAGIC = 8388608.0


def quantised_planes(word):
    """The four bytes of ``word`` as exact floats, each with the factor its position
    leaves in it: byte 0 and byte 1 are masked in place (byte 1 reads as 256 x its value,
    which the caller folds into its scale), bytes 2 and 3 are shifted down first. This
    avoids int-to-float conversions, which run at a fraction of the ALU rate on GPUs."""
    t = backend()
    f = lambda bits: dr.reinterpret_array(t.Float, bits | MAGIC_BITS) - MAGIC
    return (f(word & 0xFF), f(word & 0xFF00), f((word >> 16) & 0xFF), f(word >> 24))


def visit_magic(nodes, nodeIdx, ray, octinv, hitT, cfg, stats: bool = False):
    """drjit_kernels.kernels.node_cwbvh8.visit_wide_node as it was with the magic-number byte
    decode and SWAR meta decode (measured slower on the H100: see the module docstring).

    Given the ray origin ``o`` the box test is conservative, as ray_box's for the
    watertight test: each child plane ``p + q * scale`` is formed in float32 (it still
    encloses the real box, rounding being monotonic), its slab distance is
    ``(plane - o) * idir``, and the far end is widened by CONSERVATIVE."""
    t = backend()
    UInt32, Int32 = t.UInt32, t.Int32
    idir, tmin, int_minmax = ray.idir, ray.tmin, cfg.int_minmax
    o = ray.o if cfg.triangle_test in CONSERVATIVE_BOX_TESTS else None
    n0, scale, adj_idir, adj_orig, imask, childBase, triBase, meta, nearw, farw = \
        fetch_wide_node(nodes, nodeIdx, idir, ray.ood)
    adj_idir_hi = [adj_idir[a] * (1.0 / 256.0) for a in range(3)]   # for byte 1, read x256
    near = [[quantised_planes(nearw[a][h]) for h in range(2)] for a in range(3)]
    far = [[quantised_planes(farw[a][h]) for h in range(2)] for a in range(3)]

    if int_minmax:
        i = lambda x: dr.reinterpret_array(Int32, x)
        lower, upper = i(tmin), i(hitT)
    else:
        i = lambda x: x
        lower, upper = tmin, hitT
    # Four children at a time (SWAR): inner children get bit 24 + (slot ^ octinv), leaf
    # children their triangles' unary mask at their offset.
    octinv4 = octinv * 0x01010101
    bitIndex4, childBits4 = [], []
    for h in range(2):
        m4 = meta[h]
        inner4 = (m4 & (m4 << 1)) & 0x10101010
        bitIndex4.append((m4 ^ (octinv4 & ((inner4 >> 4) * 0xFF))) & 0x1F1F1F1F)
        childBits4.append((m4 >> 5) & 0x07070707)

    hitmask = dr.zeros(UInt32, dr.width(nodeIdx))
    leafHits = dr.zeros(UInt32, dr.width(nodeIdx)) if stats else None
    for c in range(WIDTH):
        h, j = c // 4, c % 4
        if o is None:
            a_idir = [adj_idir_hi[a] if j == 1 else adj_idir[a] for a in range(3)]
            slab = lambda q, a: dr.fma(q, a_idir[a], adj_orig[a])
        else:
            a_scale = [scale[a] * (1.0 / 256.0) if j == 1 else scale[a] for a in range(3)]
            slab = lambda q, a: (dr.fma(q, a_scale[a], n0[a]) - o[a]) * idir[a]
        tnear = [i(slab(near[a][h][j], a)) for a in range(3)]
        tfar = [slab(far[a][h][j], a) for a in range(3)]
        if o is not None:
            tfar = [x * CONSERVATIVE for x in tfar]
        tfar = [i(x) for x in tfar]
        entry = vmax(vmax(tnear[0], tnear[1]), vmax(tnear[2], lower))
        exit_ = vmin(vmin(tfar[0], tfar[1]), vmin(tfar[2], upper))
        hit = entry <= exit_
        bitIndex = (bitIndex4[h] >> (8 * j)) & 0xFF if j < 3 else bitIndex4[h] >> 24
        childBits = (childBits4[h] >> (8 * j)) & 0xFF if j < 3 else childBits4[h] >> 24
        hitmask |= dr.select(hit, childBits << bitIndex, 0)
        if stats:
            leafHits += dr.select(hit & (childBits != 0) & (bitIndex < 24), 1, 0)
    return childBase, (hitmask & 0xFF000000) | imask, triBase, hitmask & 0x00FFFFFF, leafHits


def float_planes(accel, vertices, faces) -> np.ndarray:
    """(W * 48,) float32: each cwbvh8 node's eight child boxes uncompressed, as the wide
    tree has them (before quantisation), in the node order and slots the layout packed:
    per node lo.x[8], lo.y[8], lo.z[8], hi.x[8], hi.y[8], hi.z[8]. Every box lies inside
    its quantised one (checked)."""
    from travlab.drjit_kernels.layout.cwbvh8 import assign_slots, dequantise, node_words, pack_arrays
    wide = accel.wide
    perm = assign_slots(wide)
    order = pack_arrays(wide, vertices, faces)[4]
    take = lambda a: np.take_along_axis(a, perm[:, :, None], axis=1)[order]
    lo, hi = take(wide.child_lo), take(wide.child_hi)
    filled = np.take_along_axis(wide.child_kind, perm, axis=1)[order] > 0
    words = node_words(accel)
    if len(words) != len(lo):
        raise ValueError(f"float_planes: the packed layout has {len(words)} nodes, its wide tree {len(lo)} "
                         "(a two-level BVH, with instances, is not supported)")
    p = words[:, 0:3].view(np.float32)
    e = np.stack([(words[:, 3] >> (8 * a)) & 0xFF for a in range(3)], axis=1).astype(np.uint8)
    q = words[:, 8:20].copy().view(np.uint8).reshape(-1, 2, 3, 8).transpose(0, 1, 3, 2)
    qlo, qhi = dequantise(p, e, q[:, 0], q[:, 1])
    if not ((qlo <= lo) & (hi <= qhi))[filled].all():
        raise AssertionError("float_planes: the slots do not match the packed nodes")
    lo, hi = np.where(filled[:, :, None], lo, 0.0), np.where(filled[:, :, None], hi, 0.0)
    return np.concatenate([lo.transpose(0, 2, 1), hi.transpose(0, 2, 1)], axis=1).astype(np.float32).reshape(-1)


def float_visit(planes):
    """A node step reading the child boxes from ``planes`` (float_planes: twelve float4
    packet loads per node) and only the header (two float4) from the cwbvh8 node: the
    uncompressed 8-wide node of Embree's BVH8 against the 80-byte quantised one."""
    def visit(nodes, nodeIdx, ray, octinv, hitT, cfg, stats: bool = False):
        t = backend()
        u = lambda x: dr.reinterpret_array(t.UInt32, x)
        n0, n1 = fetch_node_float4(nodes, nodeIdx, 0), fetch_node_float4(nodes, nodeIdx, 1)
        imask, childBase, triBase, meta = u(n0.w) >> 24, u(n1.x), u(n1.y), (u(n1.z), u(n1.w))
        q = [dr.gather(t.Array4f, planes, nodeIdx * 12 + k) for k in range(12)]
        idir = ray.idir
        o = ray.o if cfg.triangle_test in CONSERVATIVE_BOX_TESTS else None
        if o is None:
            slab = lambda b, a: dr.fma(b, idir[a], -ray.ood[a])
        else:
            slab = lambda b, a: (b - o[a]) * idir[a]
        near, far = [], []
        for a in range(3):
            neg = idir[a] < 0.0
            lo, hi = (q[2 * a], q[2 * a + 1]), (q[6 + 2 * a], q[6 + 2 * a + 1])
            near.append([dr.select(neg, hi[h], lo[h]) for h in range(2)])
            far.append([dr.select(neg, lo[h], hi[h]) for h in range(2)])
        i = (lambda x: dr.reinterpret_array(t.Int32, x)) if cfg.int_minmax else (lambda x: x)
        lower, upper = i(ray.tmin), i(hitT)
        hitmask = dr.zeros(t.UInt32, dr.width(nodeIdx))
        leafHits = dr.zeros(t.UInt32, dr.width(nodeIdx)) if stats else None
        for c in range(WIDTH):
            h, k = c // 4, c % 4
            tnear = [i(slab(near[a][h][k], a)) for a in range(3)]
            tfar = [slab(far[a][h][k], a) for a in range(3)]
            if o is not None:
                tfar = [x * CONSERVATIVE for x in tfar]
            tfar = [i(x) for x in tfar]
            hit = vmax(vmax(tnear[0], tnear[1]), vmax(tnear[2], lower)) <= \
                vmin(vmin(tfar[0], tfar[1]), vmin(tfar[2], upper))
            m = (meta[h] >> (8 * k)) & 0xFF
            inner = (m & 0x18) == 0x18
            bitIndex = dr.select(inner, m ^ octinv, m) & 0x1F
            hitmask |= dr.select(hit, (m >> 5) << bitIndex, 0)
            if stats:
                leafHits += dr.select(hit & ~inner & (m != 0), 1, 0)
        return childBase, (hitmask & 0xFF000000) | imask, triBase, hitmask & 0x00FFFFFF, leafHits
    return visit


AUTO2 = "baseline:loop=if_if:int_minmax=true"
#: (name, config spec, node step (None: the layout's own; "float": float_visit), binary-tree
#: build options, collapse options)
VARIANTS = [
    ("bvh2 auto", AUTO2, None, None, None),
    ("cwbvh8", WIDE, None, None, None),
    ("cwbvh8 float", WIDE, "float", None, None),
    ("cwbvh8 magic", WIDE, visit_magic, None, None),
    ("cwbvh8 if_if", WIDE + ":loop=if_if", None, None, None),
    ("cwbvh8 persistent", WIDE + ":persistent=true", None, None, None),
    ("cwbvh8 leaf1", WIDE, None, {"max_leaf_size": 1}, None),
    ("cwbvh8 prim0.3", WIDE, None, None, {"prim_cost": 0.3}),
    ("bvh2 auto sbvh", AUTO2, None, {"builder": "sbvh"}, None),
    ("cwbvh8 sbvh", WIDE, None, {"builder": "sbvh"}, None),
    # the 2009 paper's per-ray vs packet question in the generated code (issue 14)
    ("bvh2 baseline", "baseline", None, None, None),
    ("bvh2 packet=4", "baseline:packet=4", None, None, None),
    ("bvh2 packet=8", "baseline:packet=8", None, None, None),
    ("cwbvh8 packet=4", WIDE + ":packet=4", None, None, None),
]


def kernel_ir(inter, rays) -> str:
    """The generated code (PTX on CUDA, LLVM IR on LLVM) of ``inter``'s any-hit traversal kernel:
    the largest of the launch's kernels."""
    p = inter.prepare(rays)
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        dr.kernel_history()
        inter.launch(p, True)
        h = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    text = [k["ir"].getvalue() if hasattr(k["ir"], "getvalue") else str(k["ir"]) for k in h]
    return max(text, key=len)                        # the traversal, not a copy launched after it


def ptx_report(ptx_path: Path) -> dict:
    ptxas = shutil.which("ptxas") or next((str(p) for p in Path("/usr/local").glob("cuda*/bin/ptxas")), None)
    if not ptxas:
        return {"ptxas": None}
    cubin = ptx_path.with_suffix(".cubin")
    r = subprocess.run([ptxas, "-arch=sm_90", "-v", "-o", str(cubin), str(ptx_path)],
                       capture_output=True, text=True)
    info = {"ptxas_log": (r.stdout + r.stderr)[-2000:]}
    m = re.search(r"Used (\d+) registers", r.stderr + r.stdout)
    info["registers"] = int(m.group(1)) if m else None
    m = re.search(r"(\d+) bytes spill stores, (\d+) bytes spill loads", r.stderr + r.stdout)
    info["spill_bytes"] = [int(m.group(1)), int(m.group(2))] if m else None
    cuobjdump = shutil.which("cuobjdump") or (str(Path(ptxas).with_name("cuobjdump")))
    if cubin.exists() and Path(cuobjdump).exists():
        sass = subprocess.run([cuobjdump, "-sass", str(cubin)], capture_output=True, text=True).stdout
        ops = collections.Counter(re.findall(r"/\*[0-9a-f]{4}\*/\s+(?:@!?U?P\w+\s+)?([A-Z0-9_]+)", sass))
        info["sass_instructions"] = sum(ops.values())
        info["sass_top"] = dict(ops.most_common(25))
    return info


def variant_scene(data, build_options, collapse_options):
    """``data`` (a PreparedScene) with the tree of ``build_options`` and the 8-wide
    collapse of ``collapse_options``, packed anew; ``data`` itself where both are None."""
    import dataclasses
    from travlab import drjit_kernels as dk
    if not build_options and not collapse_options:
        return data
    soup = data.soup
    bvh = dk.build(soup.vertices, soup.faces, **build_options) if build_options else data.bvh
    out = dataclasses.replace(data, bvh=bvh, accels={})
    if collapse_options:
        from travlab.drjit_kernels.build.collapse_wide import collapse_to_wide
        from travlab.drjit_kernels.layout.cwbvh8 import pack_cwbvh8
        wide = collapse_to_wide(bvh, vertices=soup.vertices, faces=soup.faces, **collapse_options)
        out.accels[("cwbvh8", 64)] = pack_cwbvh8(bvh, soup.vertices, soup.faces, wide=wide)
    return out


def variant_intersector(data, spec, node_step):
    """travlab's intersector of ``spec`` on ``data``, its node step replaced by ``node_step``."""
    import dataclasses
    from travlab.drjit_kernels.backend import upload
    from travlab.drjit_kernels.config import parse_config_spec
    from travlab.plugin.intersectors import TravlabIntersector
    inter = TravlabIntersector(data, parse_config_spec(spec))
    if node_step == "float":
        planes = upload(float_planes(inter.accel, data.soup.vertices, data.soup.faces), backend().Float)
        node_step = float_visit(planes)
    if node_step is not None:
        inter.accel = dataclasses.replace(inter.accel, node_step=node_step)
    return inter


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--out", required=True)
    ap.add_argument("--res", default=None)
    ap.add_argument("--spp2", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=3, help="Mitsuba and every variant timed in turn, N rounds")
    ap.add_argument("--only", default=None, help="comma-separated variant names")
    args = ap.parse_args(argv)
    variant = plugin.use_variant(args.variant)
    from travlab.plugin.bench import Timing, _row, work_counters
    from travlab.plugin.intersectors import MitsubaIntersector
    from rich.console import Console
    from travlab.scenes.search import resolve
    out = Path(args.out)
    (out / "ptx").mkdir(parents=True, exist_ok=True)
    cuda = variant.startswith("cuda")
    res = tuple(int(x) for x in args.res.split("x")) if args.res else None
    chosen = [v for v in VARIANTS if not args.only or v[0] in args.only.split(",")]
    console = Console(width=160)
    rows, started = [], __import__("datetime").datetime.now(__import__("datetime").timezone.utc)
    opts = BenchOptions(configs=tuple(v[1] for v in chosen), resolution=res, spp2=args.spp2,
                        warmup=2 if cuda else 1, repeats=10 if cuda else 3, rounds=args.rounds)
    with BenchProgress(console) as progress:
        for ref in map(resolve, args.scenes):
            setup = prepare_scene(ref, opts, progress)
            data = setup.data
            scenes = [variant_scene(data, b, c) for _, _, _, b, c in chosen]
            inters = [variant_intersector(d, spec, step) for d, (_, spec, step, _, _) in zip(scenes, chosen)]
            common = {"scene": ref.name, "triangles": data.soup.n_triangles, "builder": opts.builder,
                      "resolution": list(setup.resolution)}
            for ray_type in opts.ray_types:
                batches, any_hit = setup.sets[ray_type], ray_type == "ao"
                n_rays = sum(len(b) for b in batches)
                timings = [Timing(MitsubaIntersector(data, coherent=ray_type == "primary"), batches, any_hit, opts)]
                timings += [Timing(i, batches, any_hit, opts) for i in inters]
                for _ in range(args.rounds):
                    for (name, *_), tm in zip([("Mitsuba",)] + chosen, timings):
                        progress.stage(f"{ref.name} {ray_type}: {name} ({n_rays:,} rays)")
                        tm.round()
                mi_ms, mi_hits = timings[0].result()
                for (name, spec, step, b, c), inter, tm, d in zip(chosen, inters, timings[1:], scenes):
                    ms, hits = tm.result()
                    row = _row(common, ray_type, spec, inter.cfg, inter, batches, hits, mi_hits, ms, mi_ms,
                               n_rays, work_counters(inter, batches, any_hit), any_hit, setup.ao_radius, opts)
                    row.update(variant_name=name, tree=d.bvh.stats(), collapse_options=c,
                               config=f"{name} = {spec}")
                    if ray_type == "ao" and ref.name == args.scenes[0]:
                        ptx = out / "ptx" / f"{name.replace(' ', '_')}.ptx"
                        ptx.write_text(kernel_ir(inter, batches[0]))
                        row["ptx"] = ptx_report(ptx) if cuda else None
                    rows.append(row)
    doc = result_document(rows, variant, opts, started)
    doc["variants"] = [v[0] for v in chosen]
    print_table(console, doc)
    for r in rows:
        if r.get("ptx"):
            p = r["ptx"]
            console.print(f"{r['variant_name']}: registers {p.get('registers')}, spills {p.get('spill_bytes')}, "
                          f"SASS {p.get('sass_instructions')}, top {list((p.get('sass_top') or {}).items())[:12]}",
                          highlight=False)
    (out / "cwbvh8_variants.json").write_text(json.dumps(doc, indent=1))
    console.print(f"wrote {out / 'cwbvh8_variants.json'}")


if __name__ == "__main__":
    sys.exit(main())
