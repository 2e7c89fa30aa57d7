"""Entering and leaving an instance (layout/instances.py): the ray moved into the group
tree's frame with the instance's record, the tree's root as the next node; the world ray
kept beside it to go back to when the traversal pops INSTANCE_EXIT. t, tmin and hitT stay
valid in both spaces (the map is affine and the direction is not normalised)."""

from __future__ import annotations

import drjit as dr

from ..backend import backend
from .lane_state import RayState
from .persistent import ray_constants


def instance_record(instances, index):
    """(rows, T, root, base) of instance ``index`` (UInt32)."""
    t = backend()
    r0, r1, r2, r3 = (dr.gather(t.Array4f, instances, 4 * index + k) for k in range(4))
    rows = [t.Array3f(r.x, r.y, r.z) for r in (r0, r1, r2)]
    words = dr.reinterpret_array(t.Array4u, r3)
    return rows, t.Array3f(r0.w, r1.w, r2.w), words.x, words.y


def to_instance(rows, T, o, d):
    """(o', d') = (L^-1 (o - T), L^-1 d)."""
    t = backend()
    q = o - T
    return (t.Array3f(*(dr.dot(row, q) for row in rows)), t.Array3f(*(dr.dot(row, d) for row in rows)))


def enter_instance(instances, index, world, cfg):
    """(root, ray): the group tree's root address and the world ray in the group's frame."""
    rows, T, root, _ = instance_record(instances, index)
    o, d = to_instance(rows, T, world.o, world.d)
    ray = RayState(**dict(zip(RayState.DRJIT_STRUCT, ray_constants(o, d, world.tmin, world.tmax,
                                                                    world.valid, cfg.triangle_test))))
    return backend().Int32(root), ray
