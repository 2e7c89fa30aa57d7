"""What the layouts share for instancing: the levels of a two-level BVH in the order they
are packed (the top level, then each group's tree), each in its own frame, and the instance
records the kernels read on entering an instance."""

from __future__ import annotations

import numpy as np

from ..build.frame import to_frame, woop_error_ratio

#: the stack entry that ends an instance's traversal (the ray goes back to the top level);
#: positive and never a node address (addresses stay below it) nor the entrypoint sentinel.
INSTANCE_EXIT = 0x76543211


def levels(bvh, vertices, faces):
    """[(tree, vertices, faces, analytic)] of ``bvh`` and, if it is two-level, of every
    group's tree: each level's primitives in its own frame (build/frame.py)."""
    shift = lambda a, tree: a.shifted(tree.origin) if a is not None else None
    out = [(bvh, to_frame(vertices, bvh.origin), faces, shift(bvh.analytic, bvh))]
    if bvh.instances is not None:
        for group, blas in zip(bvh.instances.groups, bvh.blas):
            out.append((blas, to_frame(group.vertices, blas.origin), group.faces, shift(group.analytic, blas)))
    return out


def bvh_woop_ratio(bvh, vertices=None, faces=None) -> float:
    """The Woop error ratio (build/frame.py) of ``bvh``'s worst level over ``vertices`` and
    ``faces`` (the BVH's own by default): what a packed accel of it holds as ``woop_ratio``.
    Kept on the BVH for those very arrays, so that both layouts and the bench row ask once."""
    vertices = bvh.vertices if vertices is None else vertices
    faces = bvh.faces if faces is None else faces
    kept = bvh.__dict__.get("_woop_ratio")
    if kept is None or kept[0] is not vertices or kept[1] is not faces:
        ratio = max(woop_error_ratio(v, f) for _, v, f, _ in levels(bvh, vertices, faces))
        kept = bvh.__dict__["_woop_ratio"] = (vertices, faces, ratio)
    return kept[2]


def two_level_depth(depths, entering: int) -> int:
    """The stack depth a traversal needs, from the packed trees' ``depths`` (the top level's
    first, then each group's): the top level's alone, or with instances the top level's plus
    the ``entering`` entries an instance pushes (the rest of its work, the exit) plus the
    deepest group's."""
    top, *groups = (int(d) for d in depths)
    return top + entering + max(groups) if groups else top


def instance_records(bvh, roots) -> np.ndarray:
    """(4I, 4) float32 records, per instance: the map from the top level's frame into its
    group tree's frame as three rows (L^-1 row k, T'_k), object = L^-1 (p - T'), and (root,
    base, 0, 0) as integer bits: the group tree's root (``roots[group]``) and the instance's
    first global primitive id."""
    inst = bvh.instances
    L, T = inst.to_world[:, :, :3], inst.to_world[:, :, 3]
    c_group = np.array([b.origin for b in bvh.blas], np.float64)[inst.group]
    t_eff = T + np.einsum("nij,nj->ni", L, c_group) - np.asarray(bvh.origin, np.float64)
    inv = np.full(L.shape, np.nan)
    ok = np.abs(np.linalg.det(L)) > 0
    inv[ok] = np.linalg.inv(L[ok])
    out = np.zeros((len(inst), 4, 4), np.float32)
    out[:, :3, :3] = inv
    out[:, :3, 3] = t_eff
    words = out.view(np.uint32)
    words[:, 3, 0] = np.asarray(roots, np.uint32)[inst.group]
    words[:, 3, 1] = inst.bases(bvh.n_primitives).astype(np.uint32)
    return out.reshape(-1, 4)
