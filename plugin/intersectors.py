"""The two intersectors, one interface: travlab's kernels and Mitsuba's own (Embree on
LLVM, OptiX on CUDA), on the same ray buffers of a PreparedScene.

    prepare(rays)                 what the intersector needs before its trace (untimed)
    launch(prepared, any_hit)     the trace itself, evaluated: what the benchmark times
    hits(prepared, raw, any_hit)  numpy {"hit", "t", "tri"} (global triangle ids, NO_HIT on
                                  a miss); with any_hit only "hit" is meaningful
    trace(rays, any_hit)          the three in a row
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from travlab import drjit_kernels as dk
from travlab.drjit_kernels import NO_HIT
from travlab.drjit_kernels.kernels.lane_state import COUNTERS
from travlab.drjit_kernels.trace import finish_hits, launch, prepare_rays, resolve_test

from .mitsuba_trace import mitsuba_any, mitsuba_closest


class Intersector:
    name = ""

    def prepare(self, rays):
        return rays

    def launch(self, prepared, any_hit: bool):
        raise NotImplementedError

    def hits(self, prepared, raw, any_hit: bool) -> dict:
        raise NotImplementedError

    def trace(self, rays, any_hit: bool = False) -> dict:
        prepared = self.prepare(rays)
        return self.hits(prepared, self.launch(prepared, any_hit), any_hit)


class TravlabIntersector(Intersector):
    """travlab's kernel of configuration ``cfg`` on the scene's BVH packed for it."""
    name = "travlab"

    def __init__(self, scene, cfg):
        self.scene, self.cfg = scene, cfg
        self.accel = scene.accel(cfg)
        #: a scene without triangles: every ray misses, no kernel runs (and no work is counted).
        self.empty = scene.soup.n_primitives + scene.soup.n_instanced == 0
        #: the triangle test that runs (``auto`` resolved for this scene).
        self.triangle_test = resolve_test(cfg, self.accel).triangle_test

    def prepare(self, rays):
        return prepare_rays(rays, self.accel.origin)

    def launch(self, prepared, any_hit: bool, stats: bool = False):
        if self.empty:
            t = dk.backend()
            n = dr.width(prepared[3])
            counters = {k: dr.zeros(t.UInt32, n) for k in COUNTERS} if stats else None
            return dr.full(t.Float, dr.inf, n), dr.full(t.Int32, -1, n), counters, None
        return launch(self.accel, prepared, self.cfg, any_hit, stats)

    def hits(self, prepared, raw, any_hit: bool) -> dict:
        return finish_hits(self.accel, prepared[0], prepared[1], raw[0], raw[1], raw[3]).numpy()

    def counters(self, prepared, any_hit: bool) -> dict:
        """Per-ray work counters (Dr.Jit UInt32 arrays) from a launch with them compiled in."""
        return self.launch(prepared, any_hit, stats=True)[2]


class MitsubaIntersector(Intersector):
    """Mitsuba's ray_intersect_preliminary / ray_test on the scene Mitsuba traces (the
    input scene, or its triangle meshes alone where shapes were skipped); ``coherent``
    is Mitsuba's hint for camera rays."""
    name = "mitsuba"

    def __init__(self, scene, coherent: bool = False):
        self.scene, self.coherent = scene, coherent

    def launch(self, rays, any_hit: bool):
        if any_hit:
            return mitsuba_any(self.scene.soup.scene, rays, self.coherent)
        return mitsuba_closest(self.scene.soup.scene, rays, self.coherent,
                               instanced=self.scene.soup.instances is not None)

    def hits(self, rays, raw, any_hit: bool) -> dict:
        if any_hit:
            return {"hit": np.array(raw)}
        t, shape, prim_index, valid, instance, shape_index = raw
        soup = self.scene.soup
        if soup.n_primitives or soup.n_instanced:
            tri = np.array(dr.select(valid, soup.global_ids(shape, prim_index, instance, shape_index), NO_HIT))
        else:
            tri = np.full(dr.width(valid), NO_HIT, np.uint32)
        hit = np.array(valid)
        return {"hit": hit, "tri": tri, "t": np.where(hit, np.array(t), np.float32(np.inf))}
