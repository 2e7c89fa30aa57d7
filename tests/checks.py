"""What several test modules share: the random meshes and rays they test on, and the
checks of a built tree's invariants (exact for object-split builders; for SBVH, whose
leaves hold clipped and duplicated references, the invariants that still hold)."""

from __future__ import annotations

import numpy as np
import pytest

from travlab.drjit_kernels.build.analytic import SPHERE, AnalyticPrims
from travlab.drjit_kernels.build.bvh import sah_cost


def random_soup(n, seed=0, size=0.05):
    """n independent small triangles scattered in the unit cube."""
    rng = np.random.default_rng(seed)
    centres = rng.random((n, 1, 3))
    v = (centres + (rng.random((n, 3, 3)) - 0.5) * size).astype(np.float32).reshape(-1, 3)
    return v, np.arange(3 * n, dtype=np.uint32).reshape(-1, 3)


def random_mesh(n_vertices, n_faces, seed=0, grid=None):
    """Faces over shared vertices; with ``grid`` coordinates snap to few values (many degenerates)."""
    rng = np.random.default_rng(seed)
    v = rng.random((n_vertices, 3))
    if grid:
        v = np.round(v * grid) / grid
    return v.astype(np.float32), rng.integers(0, n_vertices, (n_faces, 3)).astype(np.uint32)


def soup(seed, m=400, spread=0.2, degenerate=0, coplanar=0):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-1, 1, (m, 1, 3))
    tri = c + rng.normal(0, spread, (m, 3, 3))
    if degenerate:   # zero-area: repeated vertex, collinear, a point
        tri[:degenerate, 1] = tri[:degenerate, 0]
        tri[degenerate:2 * degenerate, 2] = 0.5 * (tri[degenerate:2 * degenerate, 0] + tri[degenerate:2 * degenerate, 1])
    if coplanar:     # exact duplicates and triangles sharing a plane
        tri[-coplanar:] = tri[:coplanar]
    v = tri.reshape(-1, 3).astype(np.float32)
    return v, np.arange(len(v), dtype=np.uint32).reshape(-1, 3)


def rays(seed, n, v):
    rng = np.random.default_rng(seed + 1000)
    o = rng.uniform(-1.6, 1.6, (n, 3)).astype(np.float32)
    # a quarter of the origins inside the geometry's boxes: on or near triangles
    k = n // 4
    o[:k] = v[rng.integers(0, len(v), k)] + rng.normal(0, 0.01, (k, 3))
    d = rng.normal(size=(n, 3)).astype(np.float32)
    # axis-parallel rays, with -0.0 components
    a = n // 8
    d[k:k + a] = 0.0
    d[k:k + a, rng.integers(0, 3, a)] = rng.choice([-1.0, 1.0], a)
    d[k:k + a] *= np.where(rng.random((a, 3)) < 0.5, -1.0, 1.0).astype(np.float32)   # -0.0
    return o, d


def node_depths(bvh):
    depth = np.zeros(bvh.n_nodes, np.int64)
    for i in np.flatnonzero(bvh.left >= 0):  # children always have larger ids than their parent
        depth[bvh.left[i]] = depth[bvh.right[i]] = depth[i] + 1
    return depth


def leaf_owners(bvh, inner, leaves):
    """Assert that the leaves' ranges tile prim_index and that each inner box is the union of
    its children's; returns the leaf that owns each entry of prim_index."""
    order = np.argsort(bvh.first[leaves], kind="stable")
    firsts, counts = bvh.first[leaves][order], bvh.count[leaves][order]
    assert firsts[0] == 0 and np.array_equal(firsts[1:], np.cumsum(counts)[:-1])
    assert counts.sum() == len(bvh.prim_index)
    l, r = bvh.left[inner], bvh.right[inner]
    assert np.array_equal(bvh.lo[inner], np.minimum(bvh.lo[l], bvh.lo[r]))
    assert np.array_equal(bvh.hi[inner], np.maximum(bvh.hi[l], bvh.hi[r]))
    return np.repeat(leaves[order], counts)


def owned_bounds(n, owner, corners):
    """(lo, hi) (n, 3) float32 per node: the bounds of the triangles (corners (k, 3, 3)) it
    owns (inf, -inf where it owns none)."""
    lo = np.full((n, 3), np.inf, np.float32)
    hi = np.full((n, 3), -np.inf, np.float32)
    np.minimum.at(lo, owner, corners.min(axis=1))
    np.maximum.at(hi, owner, corners.max(axis=1))
    return lo, hi


def check_tree(bvh, vertices, faces, max_leaf_size=8, max_depth=64):
    """Assert every structural invariant of a built BVH over this mesh."""
    n = bvh.n_nodes
    assert bvh.lo.shape == bvh.hi.shape == (n, 3) and bvh.lo.dtype == bvh.hi.dtype == np.float32
    for name in ("left", "right", "first", "count"):
        assert getattr(bvh, name).shape == (n,) and getattr(bvh, name).dtype == np.int32
    assert bvh.prim_index.dtype == np.uint32
    assert np.isfinite(bvh.lo).all() and np.isfinite(bvh.hi).all()
    assert (bvh.lo <= bvh.hi).all()

    v = np.asarray(vertices, np.float32) - np.asarray(bvh.origin, np.float32)   # the BVH's frame
    f = np.asarray(faces, np.int64)
    finite = np.isfinite(v).all(axis=1)[f].all(axis=1) if len(f) else np.zeros(0, bool)
    assert bvh.n_triangles == len(f)
    assert bvh.excluded == int((~finite).sum())
    # Every kept triangle exactly once, no excluded one.
    assert np.array_equal(np.sort(bvh.prim_index), np.flatnonzero(finite))

    inner = bvh.left >= 0
    leaves = np.flatnonzero(~inner)
    assert (bvh.right[inner] >= 0).all() and (bvh.right[~inner] == -1).all()
    assert (bvh.count[inner] == 0).all() and (bvh.first[inner] == 0).all()
    assert (bvh.count[leaves] <= max_leaf_size).all()
    if finite.any():
        assert (bvh.count[leaves] >= 1).all()
    # A tree rooted at 0: each other node is the child of exactly one node with a smaller id.
    children = np.concatenate([bvh.left[inner], bvh.right[inner]])
    parents = np.concatenate([np.flatnonzero(inner)] * 2)
    assert np.array_equal(np.sort(children), np.arange(1, n))
    assert (children > parents).all()
    # Leaf ranges tile prim_index; inner boxes are the union of their children's.
    owner = leaf_owners(bvh, inner, leaves)
    # Leaf boxes: the exact vertex bounds of their triangles.
    if len(bvh.prim_index):
        llo, lhi = owned_bounds(n, owner, v[f[bvh.prim_index]])
        assert np.array_equal(llo[leaves], bvh.lo[leaves])
        assert np.array_equal(lhi[leaves], bvh.hi[leaves])
    else:
        assert n == 1 and (bvh.lo == 0).all() and (bvh.hi == 0).all()

    depth = node_depths(bvh)
    assert bvh.depth == depth.max() <= max_depth
    assert np.isfinite(bvh.sah_cost)
    assert bvh.sah_cost == pytest.approx(sah_cost(bvh, bvh.options.get("node_cost", 1.0),
                                                  bvh.options.get("triangle_cost", 1.0)))


def check_clipped_tree(bvh, vertices, faces, max_leaf_size=8, max_depth=64):
    """Invariants of a tree whose leaves may hold clipped (duplicated) references.

    Each finite triangle is referenced at least once, no excluded one; inner
    boxes are the union of their children (so boxes nest); a leaf box lies
    within the union of its triangles' boxes and meets each of them.
    """
    n = bvh.n_nodes
    assert bvh.lo.dtype == bvh.hi.dtype == np.float32 and bvh.prim_index.dtype == np.uint32
    assert np.isfinite(bvh.lo).all() and np.isfinite(bvh.hi).all() and (bvh.lo <= bvh.hi).all()
    v = np.asarray(vertices, np.float32) - np.asarray(bvh.origin, np.float32)   # the BVH's frame
    f = np.asarray(faces, np.int64)
    finite = np.isfinite(v).all(axis=1)[f].all(axis=1) if len(f) else np.zeros(0, bool)
    assert bvh.n_triangles == len(f) and bvh.excluded == int((~finite).sum())
    assert np.array_equal(np.unique(bvh.prim_index), np.flatnonzero(finite))

    inner = bvh.left >= 0
    leaves = np.flatnonzero(~inner)
    assert (bvh.right[inner] == bvh.left[inner] + 1).all() and (bvh.count[inner] == 0).all()
    assert (bvh.count[leaves] <= max_leaf_size).all()
    if finite.any():
        assert (bvh.count[leaves] >= 1).all()
    children = np.concatenate([bvh.left[inner], bvh.right[inner]])
    assert np.array_equal(np.sort(children), np.arange(1, n))
    owner = leaf_owners(bvh, inner, leaves)
    if len(bvh.prim_index):
        corners = v[f[bvh.prim_index]]
        tlo, thi = corners.min(axis=1), corners.max(axis=1)
        assert (tlo <= bvh.hi[owner]).all() and (thi >= bvh.lo[owner]).all(), "a leaf box misses a triangle"
        ulo, uhi = owned_bounds(n, owner, corners)
        assert (bvh.lo[leaves] >= ulo[leaves]).all() and (bvh.hi[leaves] <= uhi[leaves]).all()
    assert bvh.depth == node_depths(bvh).max() <= max_depth
    assert bvh.sah_cost == pytest.approx(sah_cost(bvh))


def check_any(builder, bvh, vertices, faces, **kw):
    """check_tree, or check_clipped_tree for the builders that split triangles."""
    if builder.startswith(("sbvh", "dsbvh")) or "+split" in builder:
        check_clipped_tree(bvh, vertices, faces, **kw)
    else:
        check_tree(bvh, vertices, faces, **kw)


def check_bench_agreement(rows, configs, min_hits=1000, share=0.9999):
    """Bench rows of every config in ``configs``, none failed, each with more than
    ``min_hits`` hits and at least ``share`` of its rays agreeing with Mitsuba's on hit or
    miss, and of the rays both hit on the primitive (not for AO, which has no ids)."""
    assert {r["config"] for r in rows} == set(configs)
    for row in rows:
        assert "error" not in row, row
        assert row["hits"] > min_hits, row
        assert row["hit_agreement"] >= share, (row["config"], row["ray_type"], row["hit_agreement"])
        if row["ray_type"] != "ao":
            assert row["triangle_agreement"] >= share, (row["config"], row["ray_type"], row["triangle_agreement"])


def integrator_images(scene, rays, **props):
    """(travlab's, Mitsuba intersector's) images of the traversal integrator on ``scene``:
    the same rays traced by both."""
    import mitsuba as mi
    props = {"type": "traversal", "rays": rays, "samples": 4, "ao_radius": 1.0, **props}
    ours = np.array(mi.render(scene, integrator=mi.load_dict(props), spp=1))
    ref = np.array(mi.render(scene, integrator=mi.load_dict({**props, "reference": True}), spp=1))
    return ours, ref


def check_same_image(ours, ref, rays):
    """The same pixels hit, the same primitives (99.9%) and the same shading to Mitsuba's
    own precision: its float32 cylinders and spheres put t off by up to 5e-5 (relative),
    which moves the normals (travlab's are the float64 oracle's)."""
    assert np.array_equal(ours[..., 4] >= 0, ref[..., 4] >= 0)
    assert np.mean(ours[..., 4] == ref[..., 4]) >= 0.999
    diff = np.abs(ours[..., 0] - ref[..., 0])
    assert np.mean(diff <= 1e-4) >= 0.99 and diff.max() <= 1e-2, (rays, np.mean(diff <= 1e-4), diff.max())


def random_prims(rng, n, offset, scale, anisotropic):
    kind = rng.integers(1, 4, n)
    m = np.zeros((n, 3, 4))
    for i in range(n):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.diag(r))
        s = scale * np.exp(rng.uniform(np.log(0.05), np.log(1.0), 3))
        if not anisotropic or kind[i] == SPHERE:
            s[:] = s[0]
        lin = q * s[None, :]
        if anisotropic and kind[i] != SPHERE and rng.random() < 0.3:
            lin = lin @ (np.eye(3) + np.triu(rng.normal(0, 0.5, (3, 3)), 1))      # shear
        m[i, :, :3] = lin
        m[i, :, 3] = offset + rng.uniform(-2, 2, 3) * scale
    return AnalyticPrims(kind, m)


#: the room and the emitting sphere (Mitsuba's usual light) around the shapes of a test scene.
ROOM_XML = ('<shape type="cube" id="room"><transform name="to_world"><scale value="5"/></transform>'
            '<boolean name="flip_normals" value="true"/></shape>\n'
            '<shape type="sphere" id="lamp"><point name="center" x="0" y="4" z="0"/><float name="radius" value="0.4"/>'
            '<emitter type="area"><rgb name="radiance" value="5"/></emitter></shape>')


def write_test_scene(path, shapes: str):
    """A Mitsuba scene of ``shapes`` (XML) seen by a 128x96 camera from (4.5, 3.5, 4.5) under
    a constant sky, written to ``path``."""
    path.write_text(f"""<scene version="3.0.0">
    <sensor type="perspective"><float name="fov" value="70"/>
        <transform name="to_world"><lookat origin="4.5, 3.5, 4.5" target="0, 0, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="128"/><integer name="height" value="96"/></film>
    </sensor>
    <emitter type="constant"/>
    {shapes}
</scene>""")
    return path
