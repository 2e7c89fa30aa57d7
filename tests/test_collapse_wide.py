"""Binary -> 8-wide BVH collapse (Ylitie et al. 2017): tree invariants, references, boxes, the DP
cost against the rebuilt tree, brute force and a naive collapse, awkward inputs, benchmark scenes."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from travlab import drjit_kernels as dk
from travlab.drjit_kernels.build.bvh import BVH
from travlab.drjit_kernels.build.sah import surface_area
from travlab.drjit_kernels.build.collapse_wide import EMPTY, INNER, LEAF, WideBVH, collapse_to_wide
from checks import random_soup


def check_wide(wide: WideBVH, bvh: BVH, width=8, max_leaf=3, node_cost=1.0, prim_cost=1.0):
    """Assert the invariants of ``wide`` collapsed from ``bvh`` over bvh.vertices/faces."""
    n = wide.n_nodes
    assert n >= 1
    for name, shape, dtype in (("lo", (n, 3), np.float32), ("hi", (n, 3), np.float32),
                               ("child_kind", (n, 8), np.int8), ("child_node", (n, 8), np.int32),
                               ("child_lo", (n, 8, 3), np.float32), ("child_hi", (n, 8, 3), np.float32),
                               ("leaf_first", (n, 8), np.int32), ("leaf_count", (n, 8), np.int32)):
        a = getattr(wide, name)
        assert a.shape == shape and a.dtype == dtype, name
    assert wide.leaf_prims.dtype == np.uint32 and wide.n_triangles == bvh.n_triangles
    assert wide.source_sah_cost == bvh.sah_cost

    kind = wide.child_kind
    filled = kind != EMPTY
    assert np.isin(kind, (EMPTY, INNER, LEAF)).all()
    assert (filled[:, 1:] <= filled[:, :-1]).all(), "an empty slot before a filled one"
    assert not filled[:, width:].any()
    assert (wide.child_lo[~filled] == 0).all() and (wide.child_hi[~filled] == 0).all()
    assert (wide.child_node[kind != INNER] == -1).all()
    assert (wide.leaf_count[kind != LEAF] == 0).all() and (wide.leaf_first[kind != LEAF] == 0).all()

    # A tree rooted at 0: each other node is the child of exactly one slot, all reached from the root.
    inner = wide.child_node[kind == INNER]
    assert np.array_equal(np.sort(inner), np.arange(1, n))
    depth = np.full(n, -1)
    depth[0], frontier = 0, np.zeros(1, np.int64)
    while frontier.size:
        children = wide.child_node[frontier][kind[frontier] == INNER]
        assert (depth[children] == -1).all()
        depth[children] = np.repeat(depth[frontier], (kind[frontier] == INNER).sum(axis=1))
        depth[children] += 1
        frontier = children
    assert (depth >= 0).all() and wide.depth == depth.max()

    # Boxes: an inner child's box is its node's box; every child box lies in its node's box.
    rows, cols = np.nonzero(kind == INNER)
    assert np.array_equal(wide.child_lo[rows, cols], wide.lo[wide.child_node[rows, cols]])
    assert np.array_equal(wide.child_hi[rows, cols], wide.hi[wide.child_node[rows, cols]])
    rows, cols = np.nonzero(filled)
    assert (wide.child_lo[rows, cols] >= wide.lo[rows]).all() and (wide.child_hi[rows, cols] <= wide.hi[rows]).all()
    assert (wide.child_lo[rows, cols] <= wide.child_hi[rows, cols]).all()
    assert np.array_equal(wide.lo[0], bvh.lo[0]) and np.array_equal(wide.hi[0], bvh.hi[0])

    # Leaf children: 1..max_leaf distinct triangles, ranges tiling leaf_prims, <= 24 per node.
    rows, cols = np.nonzero(kind == LEAF)
    counts, firsts = wide.leaf_count[rows, cols], wide.leaf_first[rows, cols]
    assert ((counts >= 1) & (counts <= max_leaf)).all()
    assert (wide.leaf_count.sum(axis=1) <= 24).all()
    order = np.argsort(firsts, kind="stable")
    assert np.array_equal(firsts[order], np.cumsum(counts[order]) - counts[order])
    assert counts.sum() == wide.leaf_prims.shape[0]
    owner = np.repeat(np.arange(rows.size)[order], counts[order])
    prims = wide.leaf_prims.astype(np.int64)
    assert np.unique(np.stack([owner, prims]), axis=1).shape[1] == prims.size, "a triangle twice in a leaf"

    # References: those of the binary tree (as a multiset when it has no duplicates).
    binary = bvh.prim_index
    assert np.array_equal(np.unique(prims), np.unique(binary))
    if np.unique(binary).size == binary.size:
        assert np.array_equal(np.sort(prims), np.sort(binary))
    else:
        assert prims.size <= binary.size

    if prims.size:
        corners = (bvh.vertices - np.asarray(bvh.origin, np.float32))[bvh.faces[prims]]   # the BVH's frame
        tlo, thi = corners.min(axis=1), corners.max(axis=1)
        blo, bhi = wide.child_lo[rows, cols][owner], wide.child_hi[rows, cols][owner]
        if bvh.builder == "sbvh":
            assert (tlo <= bhi).all() and (thi >= blo).all(), "a leaf child's box misses a triangle"
        else:
            assert (blo <= tlo).all() and (bhi >= thi).all(), "a leaf child's box does not enclose a triangle"

    assert wide.sah_cost == pytest.approx(wide_sah(wide, node_cost, prim_cost), rel=1e-10)
    return depth


def wide_sah(wide: WideBVH, node_cost=1.0, prim_cost=1.0) -> float:
    """The docstring's SAH cost, recomputed from the wide tree."""
    root = surface_area(wide.lo[0], wide.hi[0])
    scale = 1.0 / root if root > 0 else None
    nodes = surface_area(wide.lo, wide.hi)
    leaves = surface_area(wide.child_lo, wide.child_hi) * wide.leaf_count
    if scale is None:
        return float(wide.n_nodes * node_cost + wide.leaf_count.sum() * prim_cost)
    return float((nodes.sum() * node_cost + leaves.sum() * prim_cost) * scale)


def check_clipped_references(wide: WideBVH, bvh: BVH):
    """Each binary reference (triangle t in leaf L) lies in a wide leaf child of t whose box holds L's box.

    Valid when no binary leaf was split (all hold <= max_leaf references): then
    every binary leaf is, or lies below, the binary node of one leaf child.
    """
    rows, cols = np.nonzero(wide.child_kind == LEAF)
    counts = wide.leaf_count[rows, cols]
    w_tri = wide.leaf_prims.astype(np.int64)
    w_lo = np.repeat(wide.child_lo[rows, cols], counts, axis=0)
    w_hi = np.repeat(wide.child_hi[rows, cols], counts, axis=0)
    order = np.argsort(w_tri, kind="stable")
    w_tri, w_lo, w_hi = w_tri[order], w_lo[order], w_hi[order]

    leaves = np.flatnonzero(bvh.left < 0)
    b_tri = bvh.prim_index.astype(np.int64)
    order = np.argsort(bvh.first[leaves], kind="stable")
    b_leaf = np.repeat(leaves[order], bvh.count[leaves][order])
    start, end = np.searchsorted(w_tri, b_tri, "left"), np.searchsorted(w_tri, b_tri, "right")
    found = np.zeros(b_tri.size, bool)
    for j in range(int((end - start).max())):
        k = np.minimum(start + j, w_tri.size - 1)
        ok = (start + j < end)
        ok &= (w_lo[k] <= bvh.lo[b_leaf]).all(axis=1) & (w_hi[k] >= bvh.hi[b_leaf]).all(axis=1)
        found |= ok
    assert found.all(), f"{(~found).sum()} binary references not covered by a wide leaf child"


def brute_force_sah(bvh: BVH, width=8, max_leaf=3) -> float:
    """Least SAH cost over all collapses, by enumerating every cut of <= width binary nodes (small trees)."""
    area = surface_area(bvh.lo, bvh.hi)
    area = area / area[0] if area[0] > 0 else np.ones_like(area)

    @functools.lru_cache(None)
    def prims(n):
        if bvh.left[n] < 0:
            return frozenset(bvh.prim_index[bvh.first[n]:bvh.first[n] + bvh.count[n]].tolist())
        return prims(int(bvh.left[n])) | prims(int(bvh.right[n]))

    @functools.lru_cache(None)
    def cuts(n):
        out = [(n,)]
        if bvh.left[n] >= 0:
            out += [a + b for a in cuts(int(bvh.left[n])) for b in cuts(int(bvh.right[n]))
                    if len(a) + len(b) <= width]
        return out

    @functools.lru_cache(None)
    def internal(n):
        l, r = int(bvh.left[n]), int(bvh.right[n])
        return area[n] + min(sum(best(c) for c in a + b)
                             for a in cuts(l) for b in cuts(r) if len(a) + len(b) <= width)

    @functools.lru_cache(None)
    def best(n):
        options = [area[n] * len(prims(n))] if len(prims(n)) <= max_leaf else []
        return min(options + ([internal(n)] if bvh.left[n] >= 0 else []))

    return float(internal(0)) if bvh.left[0] >= 0 else 1.0 + best(0)


def naive_sah(bvh: BVH) -> float:
    """SAH cost of the collapse that keeps every third binary level (all leaves must hold <= 3 triangles)."""
    area = surface_area(bvh.lo, bvh.hi) / surface_area(bvh.lo[0], bvh.hi[0])
    cost, stack = 0.0, [0]
    while stack:
        n = stack.pop()
        cost += area[n]
        frontier = [n]
        for _ in range(3):
            frontier = [c for m in frontier for c in ((bvh.left[m], bvh.right[m]) if bvh.left[m] >= 0 else (m,))]
        for c in frontier:
            if bvh.left[c] >= 0:
                stack.append(c)
            else:
                cost += area[c] * bvh.count[c]
    return float(cost)


def built(vertices, faces, builder="sah", **options):
    return dk.build(vertices, faces, builder=builder, cache=False, **options)


def huge_soup(n, seed=0):
    """A random soup plus a few triangles spanning it, so SBVH splits and duplicates references."""
    v, f = random_soup(n, seed=seed, size=0.1)
    big = np.random.default_rng(seed + 1).uniform(-1.0, 2.0, (4, 3, 3)).astype(np.float32)
    v = np.concatenate([v, big.reshape(-1, 3)])
    return v, np.arange(len(v), dtype=np.uint32).reshape(-1, 3)


# --- random meshes ----------------------------------------------------------------------------------


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(1, 60), seed=st.integers(0, 2 ** 16), builder=st.sampled_from(("sah", "sweep", "sbvh")),
       max_leaf_size=st.integers(1, 8), width=st.sampled_from((2, 4, 8)), huge=st.booleans())
@pytest.mark.slow
def test_random_meshes(n, seed, builder, max_leaf_size, width, huge):
    v, f = huge_soup(n, seed) if huge else random_soup(n, seed=seed, size=0.15)
    bvh = built(v, f, builder, max_leaf_size=max_leaf_size)
    wide = collapse_to_wide(bvh, width=width, max_leaf=min(3, 24 // width))
    check_wide(wide, bvh, width=width, max_leaf=min(3, 24 // width))
    if max_leaf_size <= 3:
        check_clipped_references(wide, bvh)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(1, 14), seed=st.integers(0, 2 ** 16), builder=st.sampled_from(("sah", "sbvh")),
       max_leaf_size=st.integers(1, 3), width=st.sampled_from((2, 3, 4, 8)))
def test_optimal_against_brute_force(n, seed, builder, max_leaf_size, width):
    bvh = built(*huge_soup(n, seed), builder, max_leaf_size=max_leaf_size)
    wide = collapse_to_wide(bvh, width=width)
    assert wide.sah_cost == pytest.approx(brute_force_sah(bvh, width), rel=1e-9)


@pytest.mark.parametrize("node_cost, prim_cost", [(1.0, 1.0), (3.0, 1.0), (1.0, 4.0), (0.0, 1.0)])
def test_costs_are_honoured(node_cost, prim_cost):
    bvh = built(*random_soup(500, seed=3), max_leaf_size=2)
    wide = collapse_to_wide(bvh, node_cost=node_cost, prim_cost=prim_cost)
    check_wide(wide, bvh, node_cost=node_cost, prim_cost=prim_cost)


def test_builder_leaves_bigger_than_max_leaf_are_split():
    v, f = random_soup(3000, seed=5, size=0.3)
    bvh = built(v, f, max_leaf_size=8)
    assert bvh.count.max() > 3
    wide = collapse_to_wide(bvh)
    check_wide(wide, bvh)
    big = np.flatnonzero(bvh.count > 3)
    assert wide.stats()["leaf_children"] >= len(big)


def test_needs_triangles_only_to_split_leaves():
    v, f = random_soup(2000, seed=6, size=0.3)
    bvh = built(v, f, max_leaf_size=8)
    assert bvh.count.max() > 3
    bvh.vertices = bvh.faces = None
    with pytest.raises(ValueError, match="vertices="):
        collapse_to_wide(bvh)
    check_wide(collapse_to_wide(bvh, vertices=v, faces=f), built(v, f, max_leaf_size=8))
    small = built(v, f, max_leaf_size=3)
    small.vertices = small.faces = None
    assert collapse_to_wide(small).n_nodes >= 1


def test_rejects_layouts_beyond_24_references():
    bvh = built(*random_soup(10))
    with pytest.raises(ValueError, match="24"):
        collapse_to_wide(bvh, max_leaf=4)
    with pytest.raises(ValueError, match="width"):
        collapse_to_wide(bvh, width=9)


def test_progress_reaches_the_total():
    calls = []
    collapse_to_wide(built(*random_soup(400, seed=8)), progress=lambda done, total: calls.append((done, total)))
    done = [d for d, _ in calls]
    assert calls and done == sorted(done) and calls[-1][0] == calls[-1][1] > 0


# --- awkward inputs ---------------------------------------------------------------------------------


def test_empty_scene():
    bvh = built(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32))
    wide = collapse_to_wide(bvh)
    assert wide.n_nodes == 1 and (wide.child_kind == EMPTY).all() and wide.leaf_prims.size == 0
    assert wide.depth == 0 and wide.sah_cost == 1.0
    s = wide.stats()
    assert s["nodes"] == 1 and s["leaf_children"] == 0 and s["triangles_per_leaf"] == 0.0


def test_all_triangles_excluded():
    v = np.full((3, 3), np.nan, np.float32)
    bvh = built(v, np.arange(3, dtype=np.uint32).reshape(1, 3), drop_nonfinite=True)
    wide = collapse_to_wide(bvh)
    assert wide.n_nodes == 1 and (wide.child_kind == EMPTY).all() and wide.n_triangles == 1


def test_one_triangle():
    bvh = built(np.eye(3, dtype=np.float32), np.array([[0, 1, 2]], np.uint32))
    wide = collapse_to_wide(bvh)
    check_wide(wide, bvh)
    assert wide.n_nodes == 1 and list(wide.child_kind[0]) == [LEAF] + [EMPTY] * 7
    assert wide.leaf_prims.tolist() == [0] and wide.depth == 0 and wide.sah_cost == pytest.approx(2.0)


def test_flat_and_point_scenes():
    point = np.zeros((3, 3), np.float32)
    bvh = built(np.tile(point, (20, 1)), np.arange(60, dtype=np.uint32).reshape(20, 3), max_leaf_size=1)
    wide = collapse_to_wide(bvh)
    check_wide(wide, bvh)
    assert wide.sah_cost == pytest.approx(wide.n_nodes + 20)
    v, f = random_soup(200, seed=9)
    v[:, 2] = 0.5
    bvh = built(v, f, max_leaf_size=1)
    check_wide(collapse_to_wide(bvh), bvh)


@pytest.mark.parametrize("n", (6, 50, 1000))
def test_identical_triangles(n):
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    v = np.tile(tri, (n, 1))
    bvh = built(v, np.arange(3 * n, dtype=np.uint32).reshape(n, 3), max_leaf_size=8)
    wide = collapse_to_wide(bvh)
    check_wide(wide, bvh)
    assert sorted(wide.leaf_prims.tolist()) == list(range(n))


def test_root_leaf_bigger_than_max_leaf():
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    bvh = built(np.tile(tri, (7, 1)), np.arange(21, dtype=np.uint32).reshape(7, 3), max_leaf_size=8)
    assert bvh.n_nodes == 1 and bvh.count[0] == 7
    wide = collapse_to_wide(bvh)
    check_wide(wide, bvh)
    assert wide.n_nodes == 1 and (wide.child_kind[0] == LEAF).sum() == 3


def hand_bvh(lo, hi, left, right, first, count, prims, vertices, faces) -> BVH:
    bvh = BVH(lo=np.asarray(lo, np.float32), hi=np.asarray(hi, np.float32), left=np.asarray(left, np.int32),
              right=np.asarray(right, np.int32), first=np.asarray(first, np.int32),
              count=np.asarray(count, np.int32), prim_index=np.asarray(prims, np.uint32),
              n_triangles=len(faces), builder="sbvh")
    bvh.vertices, bvh.faces = np.asarray(vertices, np.float32), np.asarray(faces, np.uint32)
    return bvh


def test_duplicated_reference_is_merged():
    """Triangle 0 clipped into two sibling leaves becomes one leaf child holding it once."""
    v = [[0, 0, 0], [2, 0, 0], [1, 1, 1], [5, 5, 5], [6, 5, 5], [5, 6, 5]]
    bvh = hand_bvh(lo=[[0, 0, 0], [0, 0, 0], [5, 5, 5], [0, 0, 0], [1, 0, 0]],
                   hi=[[6, 6, 5], [2, 1, 1], [6, 6, 5], [1, 1, 1], [2, 1, 1]],
                   left=[1, 3, -1, -1, -1], right=[2, 4, -1, -1, -1], first=[0, 0, 2, 0, 1],
                   count=[0, 0, 1, 1, 1], prims=[0, 0, 1], vertices=v, faces=[[0, 1, 2], [3, 4, 5]])
    wide = collapse_to_wide(bvh)
    check_wide(wide, bvh)
    assert wide.n_nodes == 1 and sorted(wide.leaf_prims.tolist()) == [0, 1]


@pytest.mark.slow
def test_deep_chain_does_not_recurse():
    """A caterpillar tree of 3000 levels: each inner node has a leaf and the rest of the chain."""
    n = 3000
    x = np.arange(n, dtype=np.float32)
    v = np.stack([np.stack([x, np.zeros(n), np.zeros(n)], 1), np.stack([x + 0.5, np.ones(n), np.zeros(n)], 1),
                  np.stack([x, np.zeros(n), np.ones(n)], 1)], 1).reshape(-1, 3).astype(np.float32)
    f = np.arange(3 * n, dtype=np.uint32).reshape(n, 3)
    inner = np.arange(n - 1)
    nodes = 2 * n - 1
    left, right = np.full(nodes, -1), np.full(nodes, -1)
    left[2 * inner], right[2 * inner] = 2 * inner + 1, 2 * inner + 2
    first, count = np.zeros(nodes, int), np.zeros(nodes, int)
    leaf_node = np.concatenate([2 * inner + 1, [nodes - 1]])
    first[leaf_node], count[leaf_node] = np.arange(n), 1
    lo = np.zeros((nodes, 3))
    hi = np.zeros((nodes, 3))
    lo[leaf_node], hi[leaf_node] = v.reshape(n, 3, 3).min(1), v.reshape(n, 3, 3).max(1)
    for i in inner[::-1]:
        lo[2 * i], hi[2 * i] = np.minimum(lo[2 * i + 1], lo[2 * i + 2]), np.maximum(hi[2 * i + 1], hi[2 * i + 2])
    bvh = hand_bvh(lo, hi, left, right, first, count, np.arange(n), v, f)
    wide = collapse_to_wide(bvh)
    check_wide(wide, bvh)
    assert wide.depth >= n // 8 - 1


# --- benchmark scenes -------------------------------------------------------------------------------


@functools.lru_cache(None)
def _scene(path):
    from travlab import plugin
    plugin.use_variant("llvm_ad_rgb")
    from travlab.plugin.scene_triangles import scene_triangles
    s = scene_triangles(path)
    return s.vertices, s.faces


def scene(shared_scene, name):
    return _scene(str(shared_scene(name).xml_path))


@pytest.mark.slow
@pytest.mark.parametrize("name", ("sibenik", "crytek_sponza"))
def test_benchmark_scene(shared_scene, name):
    shared_scene(name)
    bvh = dk.build(*scene(shared_scene, name), builder="sah")
    wide = collapse_to_wide(bvh)
    check_wide(wide, bvh)
    assert wide.seconds < 30
    s = wide.stats()
    assert 4 < s["children_per_node"] <= 8 and 1 <= s["triangles_per_leaf"] <= 3
    assert wide.sah_cost < bvh.sah_cost


def test_sibenik_beats_naive_collapse(shared_scene):
    shared_scene("sibenik")
    bvh = dk.build(*scene(shared_scene, "sibenik"), builder="sah", max_leaf_size=3)
    assert bvh.count.max() <= 3
    wide = collapse_to_wide(bvh)
    check_wide(wide, bvh)
    naive = naive_sah(bvh)
    assert wide.sah_cost <= naive * (1 + 1e-9)
    assert wide.sah_cost < 0.95 * naive


@pytest.mark.slow
def test_sibenik_sbvh(shared_scene):
    shared_scene("sibenik")
    for max_leaf_size in (3, 8):
        bvh = dk.build(*scene(shared_scene, "sibenik"), builder="sbvh", max_leaf_size=max_leaf_size)
        assert bvh.prim_index.size > bvh.n_triangles
        wide = collapse_to_wide(bvh)
        check_wide(wide, bvh)
        if max_leaf_size == 3:
            check_clipped_references(wide, bvh)


@pytest.mark.parametrize("builder", ["sah", "sbvh", "ploc"])
def test_row_chunks_on_threads_give_the_same_wide_tree_and_slots(monkeypatch, builder):
    """The cost pass and the slot assignment in chunks of 7 rows on several threads (as large
    scenes run them) give the one-chunk result bit for bit."""
    from travlab.drjit_kernels.build import collapse_wide
    from travlab.drjit_kernels.layout import cwbvh8
    v, f = random_soup(3000, seed=5)
    bvh = dk.build(v, f, builder=builder, cache=False)
    whole = collapse_to_wide(bvh)
    whole_slots = cwbvh8.assign_slots(whole)
    monkeypatch.setattr(collapse_wide, "ROW_CHUNK", 7)
    monkeypatch.setattr(cwbvh8, "SLOT_CHUNK", 7)
    monkeypatch.setattr("travlab.drjit_kernels.parallel.cores", lambda: 4)
    chunked = collapse_to_wide(bvh)
    for name in ("lo", "hi", "child_kind", "child_node", "child_lo", "child_hi", "leaf_first", "leaf_count",
                 "leaf_prims"):
        assert np.array_equal(getattr(whole, name), getattr(chunked, name)), name
    assert chunked.sah_cost == whole.sah_cost
    assert np.array_equal(cwbvh8.assign_slots(chunked), whole_slots)


def test_over_rows_covers_every_row_once():
    from travlab.drjit_kernels.parallel import over_rows
    seen = np.zeros(1000, np.int64)

    def mark(part):
        seen[part] += 1
    over_rows(1000, 33, mark)
    assert (seen == 1).all()
    over_rows(0, 33, mark)
    over_rows(10, 33, mark)
    assert (seen[:10] == 2).all() and (seen[10:] == 1).all()
