"""The work at an inner node: fetch it, test both child boxes, and order the children
(the 2012 kernels' node loop body, without the stack update, which the kernels do)."""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from ..layout.fetch import fetch4
from .ray_box import intersect_children


def visit_node(nodes, nodeAddr, idir, ood, tmin, hitT, int_minmax: bool, active=True, o=None):
    """(near, far, both, neither): the child to go to next, the one to push when both are
    hit, and which of the two cases holds. Given the ray origin ``o`` the box test is
    conservative (ray_box)."""
    Int32, UInt32 = backend().Int32, backend().UInt32
    addr = UInt32(nodeAddr)
    n0 = fetch4(nodes, addr, active)
    n1 = fetch4(nodes, addr + 1, active)
    n2 = fetch4(nodes, addr + 2, active)
    n3 = fetch4(nodes, addr + 3, active)
    c0min, c0max, c1min, c1max = intersect_children(n0, n1, n2, idir, ood, tmin, hitT, int_minmax, o)
    traverseChild0 = c0max >= c0min
    traverseChild1 = c1max >= c1min
    child0 = dr.reinterpret_array(Int32, n3.x)
    child1 = dr.reinterpret_array(Int32, n3.y)
    both = traverseChild0 & traverseChild1
    swap = both & (c1min < c0min)
    near = dr.select(traverseChild0 & ~swap, child0, child1)
    far = dr.select(swap, child0, child1)
    return near, far, both, ~traverseChild0 & ~traverseChild1
