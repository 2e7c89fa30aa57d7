"""The VMIN/VMAX analogue: integer min/max on float bit patterns decides every child box
exactly as the float slab test, for all the inputs the kernels feed it (canonical rays:
no -0.0 in origins or stored bounds, tmin >= +0; boxes within +-1e6; any direction,
including zero and -0.0 components and axis-parallel rays; hitT up to +inf)."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import drjit as dr
from travlab import drjit_kernels as dk
from travlab.drjit_kernels.kernels.ray_box import intersect_children, inverse_direction

coord = st.one_of(st.floats(-1e6, 1e6, allow_nan=False), st.sampled_from([0.0, -0.0, 1.0, -1.0]))
direction = st.one_of(st.floats(-1e3, 1e3, allow_nan=False, allow_subnormal=True),
                      st.sampled_from([0.0, -0.0, 1e-30, -1e-30, 1.0, -1.0]))
tvalue = st.one_of(st.floats(0.0, 1e7, allow_nan=False), st.sampled_from([0.0, -0.0]))
case = st.tuples(st.lists(coord, min_size=3, max_size=3),          # origin
                 st.lists(direction, min_size=3, max_size=3),      # direction
                 st.lists(coord, min_size=12, max_size=12),        # two boxes, corners in any order
                 tvalue, st.one_of(tvalue, st.just(np.inf)))       # tmin, hitT


def decisions(cases, int_minmax):
    t = dk.backend()
    o = np.array([c[0] for c in cases], np.float32) + np.float32(0.0)          # canonical: -0 -> +0
    d = np.array([c[1] for c in cases], np.float32)
    b = np.array([c[2] for c in cases], np.float32).reshape(-1, 2, 2, 3)
    lo, hi = np.minimum(b[:, :, 0], b[:, :, 1]) + np.float32(0.0), np.maximum(b[:, :, 0], b[:, :, 1]) + np.float32(0.0)
    tmin = np.array([c[3] for c in cases], np.float32)
    tmin = np.where(tmin > 0, tmin, np.float32(0.0))                            # kernel clamps to +0
    hitT = np.maximum(np.array([c[4] for c in cases], np.float32), tmin)
    n0 = t.Array4f(lo[:, 0, 0], hi[:, 0, 0], lo[:, 0, 1], hi[:, 0, 1])
    n1 = t.Array4f(lo[:, 1, 0], hi[:, 1, 0], lo[:, 1, 1], hi[:, 1, 1])
    n2 = t.Array4f(lo[:, 0, 2], hi[:, 0, 2], lo[:, 1, 2], hi[:, 1, 2])
    o3, d3 = t.Array3f(o.T), t.Array3f(d.T)
    idir = inverse_direction(d3)
    c0min, c0max, c1min, c1max = intersect_children(n0, n1, n2, idir, o3 * idir, t.Float(tmin),
                                                    t.Float(hitT), int_minmax)
    hit0, hit1 = c0max >= c0min, c1max >= c1min
    dr.eval(hit0, hit1)
    return np.array(hit0), np.array(hit1)


@pytest.mark.slow
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.large_base_example, HealthCheck.too_slow])
@given(st.lists(case, min_size=1, max_size=128))
def test_int_minmax_decides_as_float(cases):
    f0, f1 = decisions(cases, False)
    i0, i1 = decisions(cases, True)
    assert np.array_equal(f0, i0) and np.array_equal(f1, i1)


def test_int_minmax_cases_by_hand():
    box = [-1, -1, -1, 1, 1, 1] * 2
    cases = [([0, 0, 0], [1, 0, 0], box, 0.0, np.inf),           # origin inside, axis-parallel
             ([-5, 0, 0], [1, -0.0, 0.0], box, 0.0, np.inf),     # -0.0 direction components
             ([-5, 0, 0], [1, 0, 0], box, 0.0, 3.0),             # box beyond hitT
             ([-5, 0, 0], [1, 0, 0], box, 4.0, 10.0),            # touching at t = tmin (x = -1)
             ([-5, 2, 0], [1, 0, 0], box, 0.0, np.inf),          # parallel, outside the slab
             ([-1, 0, 0], [-1, 0, 0], box, 0.0, np.inf)]         # on the face, leaving
    f = decisions(cases, False)
    i = decisions(cases, True)
    assert f[0].tolist() == [True, True, False, True, False, True]
    assert np.array_equal(f[0], i[0]) and np.array_equal(f[1], i[1])
