"""Secondary rays and their 6D Morton sort on the device (drjit_kernels/rays/device.py) give
the host path's rays (secondary.py, morton.py) bit for bit, in the same order."""

from __future__ import annotations

import numpy as np
import pytest

from travlab.drjit_kernels.rays.device import gathered_rays, secondary_rays_device, sorted_batches_device
from travlab.drjit_kernels.rays.secondary import secondary_rays, sorted_batches


def hits(seed, k, offset=0.0, scale=1.0):
    """Primary hits: points, normals (some on the axes, some zero or tiny), view directions, pixels."""
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(k, 3)) * scale + offset
    n = rng.normal(size=(k, 3))
    n[: k // 10] = np.eye(3)[rng.integers(0, 3, k // 10)] * rng.choice([-1.0, 1.0], (k // 10, 1))
    n[k // 10: k // 10 + 5] = 0.0
    n[k // 10 + 5: k // 10 + 10] *= 1e-200
    v = rng.normal(size=(k, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    pix = rng.integers(0, 2 ** 32, k, dtype=np.uint64)
    return p, n, v, pix


@pytest.mark.parametrize("offset, scale", [(0.0, 1.0), (1e5, 0.1), (-3e3, 1e3), (0.0, 1e-6)])
@pytest.mark.parametrize("per_hit", [1, 3, 8])
def test_device_rays_equal_host_rays(offset, scale, per_hit):
    p, n, v, pix = hits(per_hit, 20000, offset, scale)
    lo, hi = p.min(axis=0), p.max(axis=0)
    o, d, src = secondary_rays(p, n, v, pix, per_hit, lo, hi)
    do, dd, dsrc = secondary_rays_device(p, n, v, pix, per_hit, lo, hi)
    assert np.array_equal(np.array(do).T, o) and np.array_equal(np.array(dd).T, d)
    assert np.array_equal(dsrc.numpy(), src)
    for batch, sort in ((1 << 20, True), (7001, True), (5000, False)):
        host = sorted_batches(o, d, lo, hi, batch_size=batch, sort=sort)
        dev = sorted_batches_device(do, dd, lo, hi, batch_size=batch, sort=sort)
        assert len(host) == len(dev) and all(np.array_equal(a, b.numpy()) for a, b in zip(host, dev))
    rays = gathered_rays(do, dd, dev[0], 0.0, 2.5)
    ho, hd, tmin, tmax = rays.to_numpy()
    assert np.array_equal(ho, o[host[0]]) and np.array_equal(hd, d[host[0]])
    assert (tmin == 0).all() and (tmax == np.float32(2.5)).all()


def test_keys_clamp_rays_outside_the_scene_box():
    """Origins outside the box and directions of exactly +-1 land in the end cells, as on the host."""
    p, n, v, pix = hits(5, 3000)
    o, d, _ = secondary_rays(p, n, v, pix, 2, p.min(axis=0), p.max(axis=0))
    o[:50] *= 1e3
    d[50:60] = [1.0, 0.0, 0.0]
    d[60:70] = [-1.0, 0.0, 0.0]
    lo, hi = p.min(axis=0) * 0.5, p.max(axis=0) * 0.5
    from travlab import drjit_kernels as dk
    r = dk.Rays.from_numpy(o, d)
    host = sorted_batches(o, d, lo, hi)
    dev = sorted_batches_device(r.o, r.d, lo, hi)
    assert np.array_equal(host[0], dev[0].numpy())


def test_no_hits_give_no_rays():
    o, d, src = secondary_rays_device(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), 4,
                                      np.zeros(3), np.ones(3))
    assert len(src) == 0 and sorted_batches_device(o, d, np.zeros(3), np.ones(3)) == []
