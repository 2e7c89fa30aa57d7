"""bvh2's traversal step: the stack of node addresses, and the work at an inner node
(fetch it, test both child boxes, order the children: the 2012 kernels' node-loop body
without the stack update, which the loops do with push/pop)."""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from ..layout.fetch import fetch16
from ..precision import CONSERVATIVE_BOX_TESTS
from .lane_state import ENTRYPOINT_SENTINEL
from .ray_box import intersect_children
from .syntax import syntax


def new_stack(cfg):
    """A lane's stack of node addresses (local memory)."""
    return dr.alloc_local(backend().Int32, cfg.stack_size)


def start(ray, stack):
    """(nodeAddr, stackPtr) of a lane at the root of ``ray``, the sentinel at the bottom
    of its stack; an invalid ray starts at the sentinel, i.e. finished."""
    t = backend()
    stackPtr = dr.zeros(t.UInt32, dr.width(ray.valid))
    stack[stackPtr] = dr.full(t.Int32, ENTRYPOINT_SENTINEL, dr.width(ray.valid))
    return dr.select(ray.valid, t.Int32(0), ENTRYPOINT_SENTINEL), stackPtr


def push(stack, stackPtr, addr):
    """stackPtr after pushing ``addr``."""
    stackPtr += 1
    stack[stackPtr] = addr
    return stackPtr


def pop(stack, stackPtr):
    """(nodeAddr, stackPtr): the top entry, and the pointer below it."""
    return stack[stackPtr], stackPtr - 1


def visit_node(nodes, nodeAddr, ray, hitT, cfg, active=True, order="nearest"):
    """(near, far, both, neither): the child to go to next, the one to push when both are
    hit, and which of the two cases holds. ``order`` (TraversalConfig.any_hit_order, for an
    any-hit ray, whose first hit ends it wherever it lies): the nearer child first, the
    first slot, or the farther one. The tests on vertices traverse with the conservative box
    test (ray_box; precision.CONSERVATIVE_BOX_TESTS)."""
    Int32, UInt32 = backend().Int32, backend().UInt32
    addr = UInt32(nodeAddr)
    n0, n1, n2, n3 = fetch16(nodes, addr, active)
    o = ray.o if cfg.triangle_test in CONSERVATIVE_BOX_TESTS else None
    c0min, c0max, c1min, c1max = intersect_children(n0, n1, n2, ray.idir, ray.ood, ray.tmin, hitT,
                                                    cfg.int_minmax, o)
    traverseChild0 = c0max >= c0min
    traverseChild1 = c1max >= c1min
    child0 = dr.reinterpret_array(Int32, n3.x)
    child1 = dr.reinterpret_array(Int32, n3.y)
    both = traverseChild0 & traverseChild1
    if order == "slot":
        return dr.select(traverseChild0, child0, child1), child1, both, ~traverseChild0 & ~traverseChild1
    swap = both & ((c1min > c0min) if order == "farthest" else (c1min < c0min))
    near = dr.select(traverseChild0 & ~swap, child0, child1)
    far = dr.select(swap, child0, child1)
    return near, far, both, ~traverseChild0 & ~traverseChild1


@syntax
def descend(visit, nodes, stack, stackPtr, nodeAddr, ray, hitT, cfg, order="nearest"):
    """(nodeAddr, stackPtr) after visiting inner node ``nodeAddr``: on to the hit child that
    ``order`` puts first (visit_node) with the other one pushed, or the top of the stack
    when neither is hit."""
    if order == "nearest":      # a node_step written without ``order`` still serves closest hit
        near, far, both, neither = visit(nodes, nodeAddr, ray, hitT, cfg)
    else:
        near, far, both, neither = visit(nodes, nodeAddr, ray, hitT, cfg, order=order)
    if neither:
        nodeAddr, stackPtr = pop(stack, stackPtr)
    else:
        nodeAddr = near
        if both:
            stackPtr = push(stack, stackPtr, far)
    return nodeAddr, stackPtr
