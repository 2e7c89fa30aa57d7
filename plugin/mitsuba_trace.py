"""The same rays through Mitsuba's own intersector (Embree on LLVM, OptiX on CUDA)."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from travlab.drjit_kernels import Rays


def mitsuba_ray(rays: Rays) -> mi.Ray3f:
    """The rays as mi.Ray3f. (``mi.Ray3f(o, d, x)`` would take x as the TIME, silently.)"""
    return mi.Ray3f(mi.Ray3f(mi.Point3f(rays.o), mi.Vector3f(rays.d)), mi.Float(rays.tmax))


def mitsuba_closest(scene: mi.Scene, rays: Rays, coherent: bool = False, instanced: bool = False):
    """(t, shape pointer, prim index, valid, instance pointer, shape index) of
    ``ray_intersect_preliminary``, in one kernel; the last two (which instance, and which
    child of its group) only with ``instanced``, else None."""
    pi = scene.ray_intersect_preliminary(mitsuba_ray(rays), coherent=coherent)
    valid = pi.is_valid()
    sid = dr.reinterpret_array(mi.UInt32, pi.shape)
    if not instanced:
        dr.eval(pi.t, sid, pi.prim_index, valid)
        return pi.t, pi.shape, pi.prim_index, valid, None, None
    iid = dr.reinterpret_array(mi.UInt32, pi.instance)
    dr.eval(pi.t, sid, pi.prim_index, valid, iid, pi.shape_index)
    return pi.t, pi.shape, pi.prim_index, valid, pi.instance, pi.shape_index


def mitsuba_any(scene: mi.Scene, rays: Rays, coherent: bool = False):
    """Occlusion (``ray_test``) of every ray, in one kernel."""
    occluded = scene.ray_test(mitsuba_ray(rays), coherent=coherent)
    dr.eval(occluded)
    return occluded
