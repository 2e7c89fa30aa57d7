"""The scene pipeline that bench, tune, render and the integrator share:

    mi.Scene ─ scene_triangles → TriangleSoup ─ dk.build → BVH ─ dk.pack(layout) → accel
             ─ camera rays (primary_rays) ─ hits → secondary rays (AO | diffuse)

``prepared_scene`` makes the first three once per scene object and options (kept for a
few scenes, least recently used dropped first; the BVH also sits in dk.build's disk
cache); ``PreparedScene.accel`` packs each layout once. The two intersectors that trace
its rays (travlab's kernels and Mitsuba's) are in intersectors.py.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from time import perf_counter

import mitsuba as mi
import numpy as np

from travlab import drjit_kernels as dk
from travlab.drjit_kernels.rays.secondary import secondary_rays
from travlab.drjit_kernels.rays.device import secondary_rays_device
from travlab.drjit_kernels.trace import check_accel

from .scene_triangles import finite_box, scene_triangles

#: scenes whose triangles and packed BVHs stay cached.
MAX_CACHED_SCENES = 4


@dataclass
class PreparedScene:
    """A scene's triangles, its box, BVH and packed layouts."""
    scene: object
    soup: object
    box: tuple                              # (lo, hi) float64 of the finite vertices
    bvh: object = None
    build_seconds: float = 0.0              # the build's own time (also for a cached tree)
    accels: dict = field(default_factory=dict)

    @property
    def diagonal(self) -> float:
        return float(np.linalg.norm(self.box[1] - self.box[0]))

    def triangle_normals(self, ids, unit: bool = False) -> np.ndarray:
        """(N, 3) float64 geometric normals (v1 - v0) x (v2 - v0) of triangles ``ids``, unit
        length with ``unit``: made for the hits asked about, not for every triangle of a scene
        that may have tens of millions."""
        f = np.asarray(self.soup.faces)[np.asarray(ids, np.int64)].astype(np.int64)
        v0, v1, v2 = (np.asarray(self.soup.vertices)[f[:, k]].astype(np.float64) for k in range(3))
        n = np.cross(v1 - v0, v2 - v0) if len(f) else np.zeros((0, 3))
        if unit:
            with np.errstate(invalid="ignore"):
                n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        return n

    def accel(self, cfg):
        """The BVH packed for ``cfg`` (its layout and stack size), packed once."""
        key = (cfg.layout, cfg.stack_size)
        if key not in self.accels:
            self.accels[key] = dk.pack(self.bvh, layout=cfg.layout, stack_size=cfg.stack_size)
        check_accel(self.accels[key], cfg)
        return self.accels[key]

    def hit_normals(self, ids, points, unit: bool = False) -> np.ndarray:
        """(N, 3) float64 geometric normals at hit ``points`` on primitives ``ids``: a
        triangle's (triangle_normals, unit length with ``unit``), an analytic primitive's at
        the point (unit)."""
        ids = np.asarray(ids, np.int64)
        points = np.asarray(points, np.float64)
        m, top = self.soup.n_triangles, self.soup.n_primitives
        tri, ana, inst = ids < m, (ids >= m) & (ids < top), ids >= top
        out = np.empty((len(ids), 3))
        out[tri] = self.triangle_normals(ids[tri], unit)
        if ana.any():
            out[ana] = self.soup.analytic.normals(ids[ana] - m, points[ana])
        if inst.any():
            out[inst] = self.soup.instances.normals(ids[inst], points[inst], top, unit)
        return out

    def secondary_rays(self, points, tri, view_dirs, keys, per_hit: int):
        """(origins, directions, hit index) of ``per_hit`` AO/diffuse rays from each hit at
        ``points`` on primitives ``tri`` seen along ``view_dirs``; ``keys`` seed each hit's
        rotation (drjit_kernels.rays.secondary)."""
        return secondary_rays(points, self.hit_normals(tri, points), view_dirs, keys, per_hit, *self.box)

    def secondary_rays_device(self, points, tri, view_dirs, keys, per_hit: int):
        """secondary_rays, generated on the device (drjit_kernels.rays.device: the same rays)."""
        return secondary_rays_device(points, self.hit_normals(tri, points), view_dirs, keys, per_hit, *self.box)


_SCENES: OrderedDict = OrderedDict()


def _fingerprint(scene) -> tuple:
    """Identifies a live scene and its geometry cheaply: object id, shapes, their sizes, bounds.

    mi.Scene cannot be weakly referenced; the id alone could be reused by a later scene.
    """
    bbox = scene.bbox()
    return (id(scene), mi.variant(),
            tuple(sorted((s.id(), type(s).__name__, int(s.primitive_count())) for s in scene.shapes())),
            tuple(bbox.min), tuple(bbox.max))


def prepared_scene(scene, *, builder: str = "sah", skip_unsupported: bool = False,
                   drop_nonfinite: bool = False, progress=None) -> PreparedScene:
    """The PreparedScene of ``scene`` (an mi.Scene), cached per scene object and options.

    ``progress(stage, done, total)`` is told about the BVH build."""
    key = (_fingerprint(scene), builder, skip_unsupported, drop_nonfinite)
    if key in _SCENES:
        _SCENES.move_to_end(key)
        return _SCENES[key]
    soup = scene_triangles(scene, skip_unsupported=skip_unsupported, drop_nonfinite=drop_nonfinite)
    corners = soup.vertices
    for extra in (soup.analytic, soup.instances):
        if extra is not None and len(extra):
            corners = np.concatenate([corners, extra.boxes().reshape(-1, 3).astype(np.float32)])
    data = PreparedScene(scene=scene, soup=soup, box=finite_box(corners))
    label = f"building BVH ({builder}, {soup.n_primitives + soup.n_instanced:,} primitives)"
    cb = (lambda done, total: progress(label, done, total)) if progress else None
    t0 = perf_counter()
    data.bvh = dk.build(soup.vertices, soup.faces, builder=builder, progress=cb,
                        drop_nonfinite=drop_nonfinite, analytic=soup.analytic, instances=soup.instances)
    data.build_seconds = data.bvh.build_seconds if data.bvh.cached else perf_counter() - t0
    _SCENES[key] = data
    while len(_SCENES) > MAX_CACHED_SCENES:
        _SCENES.popitem(last=False)
    return data


def clear_cache():
    """Forget every prepared scene (their BVHs stay in dk.build's disk cache)."""
    _SCENES.clear()
