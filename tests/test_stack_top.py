"""``stack_top``: the top entries of cwbvh8's stack of node groups in registers, the rest in
local memory. The stack stays a stack across the boundary, and deep trees trace as with
everything in local memory."""

import drjit as dr
import numpy as np
import pytest

from travlab import drjit_kernels as dk
from travlab.drjit_kernels.kernels.node_cwbvh8 import new_stack, new_top, pop, push
from travlab.drjit_kernels.kernels.syntax import syntax
from test_hostile import check_against_oracle, geometric_scene, hostile_rays


@syntax
def _push_then_pop(cfg, counts):
    """Lane i pushes counts[i] entries (i, k), then pops them all; returns the popped
    (base, bits) in pop order, -1 where the lane had popped everything."""
    t = dk.backend()
    UInt32 = t.UInt32
    lanes = dr.width(counts)
    stack = new_stack(cfg)
    top = new_top(cfg, lanes)
    stackPtr = dr.zeros(UInt32, lanes)
    k = dr.zeros(UInt32, lanes)
    lane = dr.arange(UInt32, lanes)
    while k < counts:
        stackPtr, top = push(stack, stackPtr, top, lane, k)
        k += 1
    bases = []
    bits = []
    for _ in range(int(dr.max(counts)[0]) + 1):
        b = dr.full(UInt32, 0xFFFFFFFF, lanes)
        s = dr.full(UInt32, 0xFFFFFFFF, lanes)
        if stackPtr > 0:
            b, s, stackPtr, top = pop(stack, stackPtr, top)
        bases.append(b)
        bits.append(s)
    return bases, bits


@pytest.mark.parametrize("stack_top", [0, 1, 2, 3, 4])
def test_a_stack_with_registers_on_top_pops_what_it_pushed_in_reverse(stack_top):
    """Every depth from empty to past the registers and back (lanes push 0..12 entries)."""
    cfg = dk.TraversalConfig(layout="cwbvh8", stack_top=stack_top, stack_size=16)
    counts = np.arange(13, dtype=np.uint32).repeat(3)
    bases, bits = _push_then_pop(cfg, dk.backend().UInt32(counts))
    bases, bits = np.array([np.array(b) for b in bases]), np.array([np.array(s) for s in bits])
    for lane, n in enumerate(counts.tolist()):
        assert bases[:n, lane].tolist() == [lane] * n
        assert bits[:n, lane].tolist() == list(range(n - 1, -1, -1))
        assert (bases[n:, lane] == 0xFFFFFFFF).all()


@pytest.mark.parametrize("spec", ["baseline:layout=cwbvh8:stack_top=1", "baseline:layout=cwbvh8:stack_top=4",
                                  "baseline:layout=cwbvh8:stack_top=2:loop=if_if:persistent=true",
                                  "baseline:layout=cwbvh8:stack_top=3:packet=4"])
def test_deep_trees_with_registers_on_top_agree_with_float64(spec):
    """A tree that SAH builds one triangle per level (geometric_scene): the stack goes far
    deeper than any register count."""
    v, f = geometric_scene()
    o, d, tmin, tmax = hostile_rays(np.random.default_rng(7), v, f)
    bvh = dk.build(v, f, builder="sweep", cache=False)
    accel = dk.pack(bvh, layout="cwbvh8")
    assert accel.depth > 8
    check_against_oracle(v, f, o, d, tmin, tmax, accel, [dk.config.parse_config_spec(spec)])


def test_stack_top_is_for_the_wide_layout():
    with pytest.raises(ValueError, match="stack_top=2 is built for layout='cwbvh8'"):
        dk.TraversalConfig(stack_top=2)
    with pytest.raises(ValueError, match="0, 1, 2, 3, 4"):
        dk.TraversalConfig(layout="cwbvh8", stack_top=5)
