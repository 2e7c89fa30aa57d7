"""Mitsuba scene -> TriangleSoup: world-space triangles, the analytic shapes (sphere, disk,
cylinder) as leaf primitives, and the map from Mitsuba's (shape, primitive) to travlab's
global primitive id (triangles 0..M-1, then the analytic shapes)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np


class SceneError(ValueError):
    """A scene travlab cannot use as asked (file, shape or option named in the message)."""


#: Mitsuba shape plugins (class names) traced as analytic leaf primitives.
ANALYTIC = {"Sphere": "sphere", "Disk": "disk", "Cylinder": "cylinder"}


@dataclass
class TriangleSoup:
    vertices: np.ndarray              # (V, 3) float32, world space
    faces: np.ndarray                 # (M, 3) uint32 into vertices
    shapes: list                      # per shape: (name, first primitive id, primitive count)
    id_table: object                  # mi.UInt32: shape registry id -> its first global primitive id
    skipped: list = field(default_factory=list)   # names of unsupported shapes left out
    nonfinite: list = field(default_factory=list) # shapes with NaN/inf triangles (dropped from the tree)
    scene: object = None              # the mi.Scene Mitsuba's intersector should trace
    analytic: object = None           # drjit_kernels AnalyticPrims (ids from n_triangles on), or None

    @property
    def n_triangles(self) -> int:
        return int(self.faces.shape[0])

    @property
    def n_primitives(self) -> int:
        """Triangles plus analytic shapes."""
        return self.n_triangles + (len(self.analytic) if self.analytic is not None else 0)

    def global_ids(self, shape_ptr, prim_index):
        """Global triangle ids of Mitsuba hits (``pi.shape``, ``pi.prim_index``)."""
        sid = dr.reinterpret_array(mi.UInt32, shape_ptr)
        return dr.gather(mi.UInt32, self.id_table, sid) + prim_index


def finite_box(vertices: np.ndarray):
    """(lo, hi) float64 of the finite vertices (the unit box when there are none)."""
    v = np.asarray(vertices, np.float64)
    v = v[np.isfinite(v).all(axis=1)]
    return (v.min(0), v.max(0)) if len(v) else (np.zeros(3), np.ones(3))


def _shape_name(shape) -> str:
    kind = shape.class_name() if hasattr(shape, "class_name") else type(shape).__name__
    return f"{kind} '{shape.id()}'"


def load_scene(path, **params) -> mi.Scene:
    """mi.load_file with errors that name the file."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise SceneError(f"scene file not found: {path}")
    try:
        return mi.load_file(path, **params)
    except Exception as e:  # Mitsuba reports XML and plugin errors as RuntimeError
        raise SceneError(f"could not load scene {path}: {e}") from None


def _analytic_to_world(shape) -> np.ndarray:
    """(3, 4) world = L object + T of a Mitsuba sphere, disk or cylinder (its full transform:
    Mitsuba folds a sphere's center/radius and a cylinder's p0/p1/radius into it). A sphere
    stays round in Mitsuba whatever its transform, with radius |M e_x|: so here."""
    m = np.array(mi.traverse(shape)["to_world"].matrix, np.float64).reshape(4, 4)[:3]
    if shape.class_name() == "Sphere":
        radius = np.linalg.norm(m[:, 0])
        u, _, vt = np.linalg.svd(m[:, :3])
        m[:, :3] = (u @ vt) * radius            # the nearest rotation, times the radius
    return m


def scene_triangles(scene, skip_unsupported: bool = False, drop_nonfinite: bool = False) -> TriangleSoup:
    """Every mesh shape of ``scene`` (an mi.Scene or an XML path) as one triangle soup, and its
    spheres, disks and cylinders as analytic primitives (``TriangleSoup.analytic``).

    Other shapes (instances, curves, SDF grids, ellipsoids) raise SceneError naming them,
    unless ``skip_unsupported``, in which case they are left out here AND from the scene
    Mitsuba traces for comparison. Triangles with NaN or infinite vertex coordinates raise
    SceneError naming the shapes and how many, unless ``drop_nonfinite``: they stay in the
    soup and the BVH build leaves them out (drjit_kernels.build(drop_nonfinite=True));
    Mitsuba keeps them, and neither intersector can hit them.
    """
    from drjit_kernels.build.analytic import KINDS, AnalyticPrims

    if not isinstance(scene, mi.Scene):
        scene = load_scene(scene)
    meshes, analytic, others = [], [], []
    for shape in scene.shapes():
        if shape.is_mesh():
            meshes.append(shape)
        elif shape.class_name() in ANALYTIC:
            analytic.append(shape)
        else:
            others.append(shape)
    if others and not skip_unsupported:
        names = ", ".join(_shape_name(s) for s in others[:5]) + (" ..." if len(others) > 5 else "")
        raise SceneError(f"the scene has {len(others)} shape(s) travlab cannot trace ({names}); travlab "
                         "traces triangle meshes, spheres, disks and cylinders (README, Scene input). Pass "
                         "skip_unsupported=True (--skip-unsupported) to leave them out of both "
                         "intersectors.")
    meshes.sort(key=lambda s: s.id())
    analytic.sort(key=lambda s: s.id())
    verts, faces, shapes = [], [], []
    max_id = 0
    ids = []
    v_base = t_base = 0
    nonfinite = []
    for m in meshes:
        v = np.array(m.vertex_positions_buffer(), dtype=np.float32).reshape(-1, 3)
        f = np.array(m.faces_buffer(), dtype=np.uint32).reshape(-1, 3)
        bad = int(np.count_nonzero(~np.isfinite(v).all(axis=1)[f.astype(np.int64)].all(axis=1))) if len(f) else 0
        if bad:
            nonfinite.append(f"{_shape_name(m)} ({bad:,} of {len(f):,})")
        sid = int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(m))[0])
        ids.append((sid, t_base))
        max_id = max(max_id, sid)
        shapes.append((m.id(), t_base, len(f)))
        verts.append(v)
        faces.append(f + np.uint32(v_base))
        v_base += len(v)
        t_base += len(f)
    if nonfinite and not drop_nonfinite:
        raise SceneError(f"triangles with NaN or infinite vertex coordinates in {len(nonfinite)} "
                         f"shape(s): {', '.join(nonfinite[:5])}{' ...' if len(nonfinite) > 5 else ''}. "
                         "Pass drop_nonfinite=True (--drop-nonfinite) to leave them out of "
                         "travlab's tree (they cannot be hit).")
    prims = None
    if analytic:
        for k, a in enumerate(analytic):
            sid = int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(a))[0])
            ids.append((sid, t_base + k))
            max_id = max(max_id, sid)
            shapes.append((a.id(), t_base + k, 1))
        prims = AnalyticPrims([KINDS[ANALYTIC[a.class_name()]] for a in analytic],
                              np.stack([_analytic_to_world(a) for a in analytic]))
        bad = [_shape_name(a) for a, box in zip(analytic, prims.boxes()) if not np.isfinite(box).all()]
        if bad:
            raise SceneError(f"analytic shape(s) with a non-finite transform: {', '.join(bad[:5])}")
    table = np.full(max_id + 1, 0xFFFFFFFF, np.uint32)
    for sid, base in ids:
        table[sid] = base
    if others:
        kept = {f"shape_{i}": m for i, m in enumerate(meshes + analytic)}
        trace_scene = mi.load_dict({"type": "scene", **kept})
        # Registry ids belong to the shape objects, so the table stays valid.
    else:
        trace_scene = scene
    return TriangleSoup(
        vertices=np.concatenate(verts) if verts else np.zeros((0, 3), np.float32),
        faces=np.concatenate(faces) if faces else np.zeros((0, 3), np.uint32),
        shapes=shapes, id_table=mi.UInt32(table), skipped=[_shape_name(s) for s in others],
        nonfinite=nonfinite, scene=trace_scene, analytic=prims)
