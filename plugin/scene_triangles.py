"""Mitsuba scene -> TriangleSoup: world-space triangles, the analytic shapes (sphere, disk,
cylinder) as leaf primitives, the shapegroups and their instances, and the map from
Mitsuba's (shape, primitive) or (instance, shape index, primitive) to travlab's global
primitive id (triangles 0..M-1, then the analytic shapes, then each instance's primitives:
build/instances.py)."""

from __future__ import annotations

import os
import re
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
    instances: object = None          # drjit_kernels Instances (ids from n_primitives on), or None
    instance_tables: tuple = None     # (first id, first child) per instance registry id, child offsets

    @property
    def n_triangles(self) -> int:
        return int(self.faces.shape[0])

    @property
    def n_primitives(self) -> int:
        """Triangles plus analytic shapes (the top level's: instances' come after)."""
        return self.n_triangles + (len(self.analytic) if self.analytic is not None else 0)

    @property
    def n_instanced(self) -> int:
        """Primitives inside instances (each instance counts its group's)."""
        return int(self.instances.sizes().sum()) if self.instances is not None else 0

    def global_ids(self, shape_ptr, prim_index, instance_ptr=None, shape_index=None):
        """Global primitive ids of Mitsuba hits (``pi.shape``, ``pi.prim_index``; in a scene
        with instances also ``pi.instance`` and ``pi.shape_index``, the child of its group)."""
        sid = dr.reinterpret_array(mi.UInt32, shape_ptr)
        ids = dr.gather(mi.UInt32, self.id_table, sid, sid < dr.width(self.id_table)) + prim_index
        if self.instance_tables is None or instance_ptr is None:
            return ids
        first, child0, offsets = self.instance_tables
        iid = dr.reinterpret_array(mi.UInt32, instance_ptr)
        inside = (iid != 0) & (iid < dr.width(first))
        child = dr.gather(mi.UInt32, child0, iid, inside) + shape_index
        inst_ids = dr.gather(mi.UInt32, first, iid, inside) + dr.gather(mi.UInt32, offsets, child, inside)
        return dr.select(inside, inst_ids + prim_index, ids)


def finite_box(vertices: np.ndarray):
    """(lo, hi) float64 of the finite vertices (the unit box when there are none)."""
    v = np.asarray(vertices, np.float64)
    v = v[np.isfinite(v).all(axis=1)]
    return (v.min(0), v.max(0)) if len(v) else (np.zeros(3), np.ones(3))


def _shape_name(shape) -> str:
    kind = shape.class_name() if hasattr(shape, "class_name") else type(shape).__name__
    return f"{kind} '{shape.id()}'"


FLOAT32_EXACT = 1 << 24
"""Integers up to 2^24 are exact in float32; above it, only multiples of 2, 4, ..."""


def rounded_face_indices(faces: np.ndarray, vertex_count: int) -> int:
    """How many triangles of a mesh with more than 2^24 vertices refer to a vertex above 2^24,
    when every such reference is a float32 value and none of them odd: the signature of
    Mitsuba 3's PLY loader reading signed ('int') vertex indices through float32, which
    rounds index 16,777,217 to 16,777,216 and so on. 0 otherwise (a real mesh that large
    refers to its odd vertices too)."""
    if vertex_count <= FLOAT32_EXACT or not len(faces):
        return 0
    high = faces >= FLOAT32_EXACT
    refs = faces[high]
    if len(refs) < 16 or np.any(refs & 1) or np.any(refs.astype(np.float32).astype(np.uint64) != refs):
        return 0
    return int(np.count_nonzero(high.any(axis=1)))


def _check_indices(shape, faces: np.ndarray, vertex_count: int, where: str = "") -> None:
    bad = rounded_face_indices(faces, vertex_count)
    if bad:
        raise SceneError(
            f"{where}{_shape_name(shape)}: {bad:,} of its {len(faces):,} triangles refer to vertices above "
            f"16,777,216 only by even, float32-rounded indices ({vertex_count:,} vertices): Mitsuba's PLY "
            "loader reads signed ('int') vertex indices through float32, so these triangles are not the "
            "file's, for Mitsuba and travlab alike. Write the PLY with unsigned vertex indices ('property "
            "list uchar uint vertex_indices'; travlab.scenes.procedural.write_ply does) or split the mesh into "
            "parts of at most 16,777,216 vertices.")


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


def _children(obj) -> list:
    """(name, object) of the child objects a Mitsuba object's traverse() reports, in its
    order (the callback class needs the variant, so it is made here)."""
    class Objects(mi.TraversalCallback):
        def __init__(self):
            super().__init__()
            self.objects = []

        def put(self, name, value, flags, *rest):
            if isinstance(value, mi.Object):
                self.objects.append((name, value))

    cb = Objects()
    obj.traverse(cb)
    return cb.objects


def _registry_id(shape) -> int:
    return int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape))[0])


def _group_name(instance) -> str:
    """The id of the shapegroup an instance shows (Mitsuba exposes it only in the
    instance's description)."""
    m = re.search(r'shapegroup\s*=\s*ShapeGroup\[\s*name\s*=\s*"([^"]*)"', str(instance))
    if m is None:
        raise SceneError(f"could not find the shapegroup of {_shape_name(instance)} in Mitsuba's description "
                         f"of it: {str(instance)[:200]!r}")
    return m.group(1)


def _affine(matrix, what) -> np.ndarray:
    m = np.array(matrix, np.float64).reshape(4, 4)
    if not np.allclose(m[3], [0, 0, 0, 1]) or not np.isfinite(m).all():
        raise SceneError(f"{what}: to_world must be a finite affine transform, got {m.tolist()}")
    return m[:3]


def _group(group):
    """(drjit_kernels Group, child offsets, unsupported children) of a Mitsuba shapegroup:
    its meshes' triangles then its analytic shapes, each child's first id in the group in
    Mitsuba's child order (``pi.shape_index``)."""
    from travlab.drjit_kernels.build.analytic import KINDS, AnalyticPrims
    from travlab.drjit_kernels.build.instances import Group

    kids = [o for _, o in _children(group) if isinstance(o, mi.Shape)]
    meshes = [k for k in kids if k.is_mesh()]
    analytic = [k for k in kids if not k.is_mesh() and k.class_name() in ANALYTIC]
    others = [k for k in kids if not k.is_mesh() and k.class_name() not in ANALYTIC]
    first, verts, faces, nv, nt = {}, [], [], 0, 0
    for m in meshes:
        v = np.array(m.vertex_positions_buffer(), dtype=np.float32).reshape(-1, 3)
        f = np.array(m.faces_buffer(), dtype=np.uint32).reshape(-1, 3)
        _check_indices(m, f, len(v), f"shapegroup '{group.id()}': ")
        if len(f) and not np.isfinite(v[f.astype(np.int64)]).all():
            raise SceneError(f"shapegroup '{group.id()}': {_shape_name(m)} has triangles with NaN or infinite "
                             "vertex coordinates")
        first[id(m)] = nt
        verts.append(v)
        faces.append(f + np.uint32(nv))
        nv, nt = nv + len(v), nt + len(f)
    for k, a in enumerate(analytic):
        first[id(a)] = nt + k
    prims = None
    if analytic:
        prims = AnalyticPrims([KINDS[ANALYTIC[a.class_name()]] for a in analytic],
                              np.stack([_analytic_to_world(a) for a in analytic]))
    offsets = [first.get(id(k), 0xFFFFFFFF) for k in kids]
    g = Group(np.concatenate(verts) if verts else np.zeros((0, 3), np.float32),
              np.concatenate(faces) if faces else np.zeros((0, 3), np.uint32), prims, group.id())
    return g, offsets, others


def _instances(scene, instances, skip_unsupported):
    """(Instances or None, their (Mitsuba instance, group index, to_world) rows, the instances
    skipped, each group's child offsets, the Mitsuba groups kept) of ``scene``'s instances."""
    from travlab.drjit_kernels.build.instances import Instances

    if not instances:
        return None, None, [], [], {}
    groups = {o.id(): o for _, o in _children(scene) if isinstance(o, mi.Shape) and o.class_name() == "ShapeGroupPlugin"}
    order, made, skipped, group_offsets = {}, [], [], []
    rows = []
    for inst in instances:
        name = _group_name(inst)
        if name not in groups:
            raise SceneError(f"{_shape_name(inst)} shows shapegroup '{name}', which the scene does not list")
        if name not in order:
            g, offsets, others = _group(groups[name])
            if others and not skip_unsupported:
                raise SceneError(f"shapegroup '{name}' has {len(others)} shape(s) travlab cannot trace "
                                 f"({', '.join(_shape_name(o) for o in others[:5])}); pass skip_unsupported=True "
                                 "(--skip-unsupported) to leave out the instances of that group")
            order[name] = (len(made), offsets, bool(others))
            made.append(g)
            group_offsets.append(offsets)
        index, offsets, bad = order[name]
        if bad:
            skipped.append(inst)
            continue
        rows.append((inst, index, _affine(mi.traverse(inst)["to_world"].matrix, _shape_name(inst))))
    if not rows:
        return None, None, skipped, [], {}
    inst = Instances(made, [r[1] for r in rows], np.stack([r[2] for r in rows]), [r[0].id() for r in rows])
    kept = {name: groups[name] for name, (_, _, bad) in order.items() if not bad}
    return inst, rows, skipped, group_offsets, kept


def _instance_tables(inst, rows, group_offsets, first_id):
    """(first id, first child) per instance registry id and the groups' child offsets."""
    offsets, child0 = [], []
    for g in group_offsets:
        child0.append(len(offsets))
        offsets.extend(g)
    max_id = max(_registry_id(r[0]) for r in rows)
    first = np.full(max_id + 1, 0xFFFFFFFF, np.uint32)
    start = np.full(max_id + 1, 0, np.uint32)
    for (shape, group, _), base in zip(rows, inst.bases(first_id)):
        first[_registry_id(shape)] = base
        start[_registry_id(shape)] = child0[group]
    return mi.UInt32(first), mi.UInt32(start), mi.UInt32(np.asarray(offsets or [0], np.uint32))


def scene_triangles(scene, skip_unsupported: bool = False, drop_nonfinite: bool = False) -> TriangleSoup:
    """Every mesh shape of ``scene`` (an mi.Scene or an XML path) as one triangle soup, its
    spheres, disks and cylinders as analytic primitives (``TriangleSoup.analytic``), and its
    instances of shapegroups as a two-level scene (``TriangleSoup.instances``).

    Other shapes (curves, SDF grids, ellipsoids) raise SceneError naming them,
    unless ``skip_unsupported``, in which case they are left out here AND from the scene
    Mitsuba traces for comparison. Triangles with NaN or infinite vertex coordinates raise
    SceneError naming the shapes and how many, unless ``drop_nonfinite``: they stay in the
    soup and the BVH build leaves them out (drjit_kernels.build(drop_nonfinite=True));
    Mitsuba keeps them, and neither intersector can hit them.
    """
    from travlab.drjit_kernels.build.analytic import KINDS, AnalyticPrims

    if not isinstance(scene, mi.Scene):
        scene = load_scene(scene)
    meshes, analytic, instances, others = [], [], [], []
    for shape in scene.shapes():
        if shape.is_mesh():
            meshes.append(shape)
        elif shape.class_name() in ANALYTIC:
            analytic.append(shape)
        elif shape.class_name() == "Instance":
            instances.append(shape)
        else:
            others.append(shape)
    if others and not skip_unsupported:
        names = ", ".join(_shape_name(s) for s in others[:5]) + (" ..." if len(others) > 5 else "")
        raise SceneError(f"the scene has {len(others)} shape(s) travlab cannot trace ({names}); travlab "
                         "traces triangle meshes, spheres, disks, cylinders and instances of shapegroups of "
                         "them (README, Scene input). Pass "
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
        _check_indices(m, f, len(v))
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
    inst, rows, skipped_inst, group_offsets, kept_groups = _instances(scene, instances, skip_unsupported)
    tables = _instance_tables(inst, rows, group_offsets, t_base + len(analytic)) if inst is not None else None
    others = others + skipped_inst
    if others:
        kept = {f"shape_{i}": m for i, m in enumerate(meshes + analytic + [r[0] for r in rows or []])}
        kept.update({f"group_{name}": g for name, g in kept_groups.items()})
        trace_scene = mi.load_dict({"type": "scene", **kept})
        # Registry ids belong to the shape objects, so the table stays valid.
    else:
        trace_scene = scene
    return TriangleSoup(
        vertices=np.concatenate(verts) if verts else np.zeros((0, 3), np.float32),
        faces=np.concatenate(faces) if faces else np.zeros((0, 3), np.uint32),
        shapes=shapes, id_table=mi.UInt32(table), skipped=[_shape_name(s) for s in others],
        nonfinite=nonfinite, scene=trace_scene, analytic=prims, instances=inst, instance_tables=tables)
