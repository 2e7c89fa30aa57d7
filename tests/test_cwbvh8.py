"""The cwbvh8 layout: its packed arrays decoded independently in numpy (every triangle
reachable, quantised boxes enclosing the real ones, octant slot order), and its memory
footprint against bvh2. The kernel itself is checked in test_kernel.py (brute force) and
test_mitsuba_agreement.py (Mitsuba)."""

import numpy as np
import pytest

from travlab import drjit_kernels as dk
from travlab.drjit_kernels.layout.cwbvh8 import dequantise, octant_signs, pack_arrays

from checks import soup


def decode(words: np.ndarray):
    """The packed node words (W, 20) uint32 as numpy fields."""
    w = words.view(np.uint32)
    p = w[:, 0:3].view(np.float32)
    e = np.stack([(w[:, 3] >> (8 * a)) & 0xFF for a in range(3)], axis=1).astype(np.uint8)
    imask = w[:, 3] >> 24
    meta = np.ascontiguousarray(w[:, 6:8]).view(np.uint8)
    q = [np.ascontiguousarray(w[:, 8 + 2 * k: 10 + 2 * k]).view(np.uint8) for k in range(6)]
    qlo = np.stack(q[0:3], axis=2)
    qhi = np.stack(q[3:6], axis=2)
    return p, e, imask, w[:, 4], w[:, 5], meta, qlo, qhi


def walk(words, tri_index):
    """(reachable triangle ids, visits per node, (node, slot, child node) of inner children)."""
    p, e, imask, child_base, tri_base, meta, qlo, qhi = decode(words)
    visits = np.zeros(len(words), int)
    tris, inner = [], []
    stack = [0]
    while stack:
        n = stack.pop()
        visits[n] += 1
        for s in range(8):
            m = int(meta[n, s])
            if m == 0:
                continue
            if (m & 0x18) == 0x18:
                assert m & 0x1F == 24 + s and m >> 5 == 1 and imask[n] >> s & 1
                child = int(child_base[n]) + bin(int(imask[n]) & ((1 << s) - 1)).count("1")
                inner.append((n, s, child))
                stack.append(child)
            else:
                count = bin(m >> 5).count("1")
                assert m >> 5 == (1 << count) - 1 and 1 <= count <= 3 and not imask[n] >> s & 1
                first = int(tri_base[n]) + (m & 0x1F)
                tris.extend(tri_index[first:first + count].tolist())
    return tris, visits, inner


def wide_of(v, f, **build_options):
    bvh = dk.build(v, f, cache=False, **build_options)
    acc = dk.pack(bvh, layout="cwbvh8")
    return bvh, acc


def referenced(bvh):
    leaves = bvh.count > 0
    return {int(bvh.prim_index[k]) for a, c in zip(bvh.first[leaves], bvh.count[leaves])
            for k in range(a, a + c)}


@pytest.mark.parametrize("builder,seed", [("sah", 1), ("sah", 2), ("sweep", 3), ("sbvh", 4)])
def test_packed_tree_is_complete_and_conservative(builder, seed):
    v, f = soup(seed, m=1500)
    bvh, acc = wide_of(v, f, builder=builder)
    words, _, _, tri_index, order = pack_arrays(acc.wide, v, f)
    tris, visits, inner = walk(words, tri_index)
    assert set(tris) == referenced(bvh)
    assert (visits == 1).all(), "every node is reached exactly once"
    p, e, imask, *_ , meta, qlo, qhi = decode(words)
    qlo_f, qhi_f = dequantise(p, e, qlo, qhi)
    # Each inner child's real box lies inside its quantised slot box, as float32 sums.
    wide = acc.wide
    for n, s, child in inner:
        lo, hi = wide.lo[order[child]], wide.hi[order[child]]
        assert (qlo_f[n, s] <= lo).all() and (qhi_f[n, s] >= hi).all(), (n, s)
    # Each leaf child's quantised box holds its triangles' boxes (sah/sweep do not clip).
    if builder != "sbvh":
        _, _, _, child_base, tri_base, *_ = decode(words)
        for n in range(len(words)):
            for s in range(8):
                m = int(meta[n, s])
                if m == 0 or (m & 0x18) == 0x18:
                    continue
                first = int(tri_base[n]) + (m & 0x1F)
                ids = tri_index[first:first + bin(m >> 5).count("1")]
                corners = v[f[ids].reshape(-1)]
                assert (qlo_f[n, s] <= corners.min(0)).all() and (qhi_f[n, s] >= corners.max(0)).all()


def test_quantisation_is_tight():
    """Outward rounding by at most one step of 2^e per side: the 8-bit grid is used."""
    v, f = soup(5, m=2000)
    _, acc = wide_of(v, f)
    words, *_ , order = pack_arrays(acc.wide, v, f)
    p, e, _, _, _, meta, qlo, qhi = decode(words)
    filled = meta > 0
    assert (qhi[filled] >= qlo[filled]).all()
    extent = acc.wide.hi[order] - acc.wide.lo[order]
    step = np.exp2(e.astype(np.int64) - 127)
    big = extent > 1e-3
    assert (255 * step[big] >= extent[big]).all()
    assert (255 * step[big] < 2.01 * extent[big]).all()   # the smallest power of two that fits


def test_slots_follow_the_octants():
    """A ray of octant s visits slot s first. The greedy assignment's first pick, the
    (child, octant) pair of lowest cost over the whole node, must sit in that octant's slot."""
    v, f = soup(6, m=3000)
    _, acc = wide_of(v, f)
    words, *_ , order = pack_arrays(acc.wide, v, f)
    p, e, _, _, _, meta, qlo, qhi = decode(words)
    lo, hi = dequantise(p, e, qlo, qhi)
    node_centre = 0.5 * (acc.wide.lo[order] + acc.wide.hi[order])
    centre = 0.5 * (lo + hi) - node_centre[:, None, :]
    signs = octant_signs()
    full = (meta > 0).all(axis=1)
    assert full.sum() > 10
    cost = np.einsum("wsx,tx->wst", centre[full], signs)     # child in slot s, direction t
    # the pair the greedy takes first over the whole node is on the diagonal
    flat = cost.reshape(full.sum(), -1).argmin(axis=1)
    assert (flat // 8 == flat % 8).mean() > 0.95


def test_memory_per_triangle_below_bvh2(shared_scene):
    from travlab import plugin
    from travlab.plugin.scene_triangles import scene_triangles
    plugin.use_variant("llvm_ad_rgb")
    soup_ = scene_triangles(str(shared_scene("sibenik").xml_path))
    bvh = dk.build(soup_.vertices, soup_.faces)
    b2 = dk.pack(bvh, layout="bvh2")
    b8 = dk.pack(bvh, layout="cwbvh8")
    assert b8.bytes_per_triangle() < b2.bytes_per_triangle()
    assert b8.n_nodes * 80 == b8.bytes["nodes"]
    assert b8.depth < bvh.depth
