"""The host side of packing: Woop records (layout/woop.py) against their definition, the
chunked path against one pass, and the aligned buffers uploads hand over without a copy."""

from __future__ import annotations

import numpy as np

from travlab import drjit_kernels as dk
from travlab.drjit_kernels.backend import aligned_zeros, upload
from travlab.drjit_kernels.layout.woop import CHUNK, triangle_records, triangle_records_of


def hostile_triangles(m: int, seed: int = 0) -> np.ndarray:
    """(m, 3, 3) float32: unit-sized triangles, with tiny, huge, far, degenerate, sliver and
    non-finite ones among them."""
    rng = np.random.default_rng(seed)
    t = rng.normal(size=(m, 3, 3)).astype(np.float32)
    k = m // 8
    t[:k] *= np.float32(1e-6)
    t[k:2 * k] *= np.float32(1e30)
    t[2 * k:3 * k] += np.float32(1e5)
    t[3 * k:4 * k, 2] = t[3 * k:4 * k, 0]                                   # two corners equal
    t[4 * k:5 * k, 1] = t[4 * k:5 * k, 0] * np.float32(1 + 1e-6)             # slivers
    t[5 * k:5 * k + 10, 1, 2] = np.nan
    t[5 * k + 10:5 * k + 20, 0, 0] = np.inf
    t[6 * k:7 * k, :, 2] = 0.0                                               # in an axis plane
    return t


def test_records_in_chunks_equal_one_pass():
    t = hostile_triangles(3 * CHUNK + 17)
    one = triangle_records_of(t[:, 0], t[:, 1], t[:, 2])
    chunked = triangle_records(t[:, 0], t[:, 1], t[:, 2])
    for a, b in zip(one, chunked):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert np.array_equal(a.view(np.uint32), b.view(np.uint32))


def test_woop_rows_map_the_triangle_to_the_unit_triangle():
    """Row 1 and row 2 give a point's (u, v) with v0 -> (1, 0), v1 -> (0, 1), v2 -> (0, 0); row 0
    its signed distance along the normal, 0 on the triangle: the definition, in float64."""
    rng = np.random.default_rng(1)
    t = (rng.normal(size=(5000, 3, 3)) * rng.uniform(0.01, 100, (5000, 1, 1))
         + rng.uniform(-1e3, 1e3, (5000, 1, 3))).astype(np.float32)
    woop, verts = triangle_records(t[:, 0], t[:, 1], t[:, 2])
    w = woop.astype(np.float64)
    p = t.astype(np.float64)
    dist = np.einsum("mi,mvi->mv", w[:, 0, :3], p) - w[:, 0, 3][:, None]
    u = np.einsum("mi,mvi->mv", w[:, 1, :3], p) + w[:, 1, 3][:, None]
    v = np.einsum("mi,mvi->mv", w[:, 2, :3], p) + w[:, 2, 3][:, None]
    # float32 rows: the error grows with the triangle's distance from the origin over its size
    size = np.linalg.norm(p[:, 0] - p[:, 2], axis=1) + np.linalg.norm(p[:, 1] - p[:, 2], axis=1)
    tol = 1e-5 * (1 + np.abs(p).max(axis=(1, 2)) / size)
    assert (np.abs(u - [1, 0, 0]) <= tol[:, None]).all()
    assert (np.abs(v - [0, 1, 0]) <= tol[:, None]).all()
    assert (np.abs(dist) <= tol[:, None]).all()
    assert np.array_equal(verts[:, :, :3], t)


def test_degenerate_and_nonfinite_triangles_get_the_never_hit_record():
    t = hostile_triangles(4000)
    woop, verts = triangle_records(t[:, 0], t[:, 1], t[:, 2])
    k = len(t) // 8
    bad = np.zeros(len(t), bool)
    bad[3 * k:4 * k] = True                       # a repeated corner: zero area
    bad[5 * k:5 * k + 20] = True                  # NaN, inf
    never = (woop[:, 0] == [0, 0, 0, 1]).all(axis=1) & (woop[:, 1:] == 0).all(axis=(1, 2))
    assert never[bad].all()
    assert np.isnan(verts[bad, :, :3]).all()
    assert not never[:k].any() and not never[6 * k:7 * k].any()   # tiny and axis-plane ones are real
    assert not np.signbit(woop[:, :, 0][woop[:, :, 0] == 0]).any()   # no -0.0: it ends a leaf


def test_aligned_buffers_go_to_the_backend_as_they_are():
    a = aligned_zeros((1000, 4), np.float32)
    assert a.ctypes.data % 64 == 0 and a.flags.c_contiguous and not a.any()
    a[:] = np.arange(4000, dtype=np.float32).reshape(1000, 4)
    fresh = upload(a, type_of_float())
    copied = upload(a[1:], type_of_float())      # unaligned: copied
    assert np.array_equal(np.array(fresh), a.reshape(-1))
    assert np.array_equal(np.array(copied), a[1:].reshape(-1))


def test_the_woop_ratio_follows_the_vertices_packed():
    """Both layouts and the bench row share one Woop error ratio per BVH, but only for the very
    arrays it was made from: packing other vertices makes it anew."""
    from checks import soup
    v, f = soup(0, m=300)
    bvh = dk.build(v, f, cache=False)
    near = dk.pack(bvh).woop_ratio
    assert dk.pack(bvh, layout="cwbvh8").woop_ratio == near
    far = dk.pack(bvh, vertices=(v + np.float32(1e5)).astype(np.float32), faces=f).woop_ratio
    assert far > 100 * near
    assert dk.pack(bvh).woop_ratio == near


def type_of_float():
    from travlab.drjit_kernels.backend import backend
    return backend().Float


def test_rows_beyond_float32_get_the_never_hit_record_without_a_warning():
    """A triangle so small that its Woop rows overflow float32 (1 / 1e-20 squared) is never hit,
    and making its record warns of nothing (the overflow is the documented case)."""
    import warnings
    rng = np.random.default_rng(2)
    t = (rng.normal(size=(100, 3, 3)) * np.float32(1e-20) + np.float32(1.0)).astype(np.float32)
    t[50:] = rng.normal(size=(50, 3, 3)).astype(np.float32) * np.float32(1e-20)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        woop, verts = triangle_records(t[:, 0], t[:, 1], t[:, 2])
    never = (woop[:, 0] == [0, 0, 0, 1]).all(axis=1) & (woop[:, 1:] == 0).all(axis=(1, 2))
    assert never[50:].all() and np.isfinite(woop).all()


def test_face_records_gather_their_own_corners_and_fill_the_buffers_given():
    """primitive_records of mesh triangles (corners gathered chunk by chunk, into ``out``) equal
    one pass over corners gathered beforehand, bit for bit, in any order of the ids."""
    from travlab.drjit_kernels.layout.woop import primitive_records
    t = hostile_triangles(2 * CHUNK + 5, seed=3)
    v = t.reshape(-1, 3)
    f = np.arange(len(v), dtype=np.uint32).reshape(-1, 3)
    prims = np.random.default_rng(4).permutation(len(f))
    ref = triangle_records_of(t[prims, 0], t[prims, 1], t[prims, 2])
    out = (aligned_zeros((len(prims), 3, 4), np.float32), aligned_zeros((len(prims), 3, 4), np.float32))
    got = primitive_records(v, f, None, prims, out=out)
    assert got[0] is out[0] and got[1] is out[1]
    for a, b in zip(ref, out):
        assert np.array_equal(a.view(np.uint32), b.view(np.uint32))
