"""Layout ``bvh2``: the 2012 kernels' ``Compact2`` node and Woop triangle arrays.

A node is 64 bytes, four float4 holding its two CHILD boxes:

    [0] = (c0.lo.x, c0.hi.x, c0.lo.y, c0.hi.y)
    [1] = (c1.lo.x, c1.hi.x, c1.lo.y, c1.hi.y)
    [2] = (c0.lo.z, c0.hi.z, c1.lo.z, c1.hi.z)
    [3] = (child0, child1, 0, 0)            as int32 bits

A child >= 0 is an inner node, given as its float4 index (node * 4). A negative child is
``~triAddr``, an implicit leaf: its triangles are the Woop records (3 float4) starting at
float4 ``triAddr`` of the triangle array, ended by a terminator float4 whose x is -0.0.
``tri_index[slot]`` maps the first float4 of a record back to the input triangle id.
A parallel array ``verts`` holds the raw vertices (v0, v1, v2 as float4) in the same
slots, for the triangle tests that work on vertices (Möller–Trumbore, watertight); a
degenerate triangle's are NaN, so that no test hits it (woop.triangle_records).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..backend import aligned_zeros, backend, upload
from ..build.bvh import BVH
from .fetch import FetchSources
from ..memory import bvh2_bytes, check_pack_memory
from .instances import INSTANCE_EXIT, bvh_woop_ratio, instance_records, levels, two_level_depth
from .woop import TERMINATOR_BITS, analytic_records, primitive_records


@dataclass
class Bvh2(FetchSources):
    """Device buffers of the bvh2 layout, plus what the host needs to know about them."""
    nodes: object          # Float, 16 per node
    tris: object           # Float, 4 per float4 slot: Woop records
    verts: object          # Float, 4 per float4 slot: raw vertex records
    tri_index: object      # UInt32, one per float4 slot (terminators: 0xFFFFFFFF)
    n_nodes: int
    n_slots: int
    n_triangles: int
    depth: int
    stack_size: int
    backend: str
    bvh: BVH
    layout: str = "bvh2"
    index_stride: int = 1  # float4 slots per tri_index entry
    _textures: dict = None
    node_step: object = None   # the kernels' node visit; None: the layout's own
    origin: tuple = (0.0, 0.0, 0.0)   # the frame origin (build/frame.py): rays are shifted by it
    woop_ratio: float = 0.0    # frame.woop_error_ratio of the triangles
    prims: object = None       # Float, 16 per analytic primitive (woop.analytic_records), or None
    instances: object = None   # Float, 16 per instance (instances.instance_records), or None

    @property
    def bytes(self) -> dict:
        """Device memory one kernel reads: nodes, one triangle array, the slot map."""
        return {"nodes": 64 * self.n_nodes, "triangles": 16 * self.n_slots,
                "tri_index": 4 * self.n_slots}

    def bytes_per_triangle(self) -> float:
        return sum(self.bytes.values()) / max(self.n_triangles, 1)


def pack_arrays(bvh: BVH, vertices: np.ndarray, faces: np.ndarray, analytic=None, analytic_offset: int = 0):
    """The bvh2 arrays in numpy: nodes (K,16) float32, Woop tris (S,4) float32, raw verts
    (S,4) float32 and tri_index (S,) uint32 (``analytic``: the analytic primitives, in the
    coordinates of ``vertices``)."""
    is_inner = bvh.left >= 0
    leaf = ~is_inner
    # Float4 slots of each leaf: 3 per triangle plus the terminator.
    slots = np.where(leaf, 3 * bvh.count + 1, 0).astype(np.int64)
    slot_start = np.cumsum(slots) - slots
    n_slots = int(slots.sum())

    if bvh.n_nodes == 1 or not is_inner[0]:
        # A lone leaf root: give it an inner parent whose second child is an empty leaf.
        node_ids = np.array([0], np.int64)
        child0 = np.array([0]); child1 = np.array([-1])
    else:
        node_ids = np.flatnonzero(is_inner)
        child0, child1 = bvh.left[node_ids].astype(np.int64), bvh.right[node_ids].astype(np.int64)
    rank = np.full(bvh.n_nodes, -1, np.int64)
    rank[node_ids] = np.arange(len(node_ids))

    tris = aligned_zeros((n_slots + 1, 4), np.float32)    # the extra last slot: the empty leaf
    tri_index = aligned_zeros(n_slots + 1, np.uint32)
    tri_index[:] = 0xFFFFFFFF
    ends = np.concatenate([slot_start[leaf] + 3 * bvh.count[leaf], [n_slots]])
    tris.view(np.uint32)[ends, 0] = TERMINATOR_BITS
    verts = aligned_zeros(tris.shape, np.float32)
    verts[...] = tris

    # Triangle records, leaf by leaf, in prim_index order.
    leaves = np.flatnonzero(leaf & (bvh.count > 0))
    cnt = bvh.count[leaves].astype(np.int64)
    ref_leaf = np.repeat(np.arange(len(leaves)), cnt)
    ref_rank = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    ref = bvh.first[leaves][ref_leaf].astype(np.int64) + ref_rank
    prim = bvh.prim_index[ref].astype(np.int64)
    rec = slot_start[leaves][ref_leaf] + 3 * ref_rank
    w, raw = primitive_records(vertices, faces, analytic, prim, analytic_offset)
    for k in range(3):
        tris[rec + k] = w[:, k]
        verts[rec + k] = raw[:, k]
    tri_index[rec] = prim.astype(np.uint32)

    def code(c):
        inner = (c >= 0) & is_inner[np.maximum(c, 0)]
        empty = c < 0
        return np.where(empty, ~n_slots,
                        np.where(inner, 4 * rank[np.maximum(c, 0)], ~slot_start[np.maximum(c, 0)]))

    def box(c):
        lo = np.where((c >= 0)[:, None], bvh.lo[np.maximum(c, 0)], bvh.lo[0][None, :])
        hi = np.where((c >= 0)[:, None], bvh.hi[np.maximum(c, 0)], bvh.lo[0][None, :])
        return lo.astype(np.float32) + np.float32(0.0), hi.astype(np.float32) + np.float32(0.0)

    lo0, hi0 = box(child0)
    lo1, hi1 = box(child1)
    nodes = aligned_zeros((len(node_ids), 16), np.float32)
    nodes[:, 0:4] = np.stack([lo0[:, 0], hi0[:, 0], lo0[:, 1], hi0[:, 1]], axis=1)
    nodes[:, 4:8] = np.stack([lo1[:, 0], hi1[:, 0], lo1[:, 1], hi1[:, 1]], axis=1)
    nodes[:, 8:12] = np.stack([lo0[:, 2], hi0[:, 2], lo1[:, 2], hi1[:, 2]], axis=1)
    nodes.view(np.int32)[:, 12] = code(child0).astype(np.int32)
    nodes.view(np.int32)[:, 13] = code(child1).astype(np.int32)
    return nodes, tris, verts, tri_index


def pack_bvh2(bvh: BVH, vertices: np.ndarray, faces: np.ndarray, stack_size: int = 64) -> Bvh2:
    """Upload ``bvh`` in the bvh2 layout to the active backend; ``vertices`` are the input's
    (world) coordinates, the records are in the BVH's frame. A two-level BVH (instances) puts
    its top level first and every group's tree after it in the same buffers.

    Raises ValueError when the tree is deeper than a ``stack_size`` stack can hold
    (entry 0 holds the sentinel, and each inner node on a path pushes at most one entry;
    entering an instance pushes two), and memory.InsufficientMemoryError when the host or
    device memory the pack needs is not available.
    """
    depth = two_level_depth([bvh.depth] + [b.depth for b in bvh.blas or []], entering=2)
    if depth > stack_size - 1:
        raise ValueError(f"the BVH has depth {depth}, too deep for a traversal stack of "
                         f"{stack_size} entries (needs stack_size >= {depth + 1})")
    check_pack_memory(*bvh2_bytes(bvh), f"packing a BVH of {len(bvh.prim_index):,} triangle "
                      f"references in the bvh2 layout")
    parts, node_rows, slot_rows, roots, records = [], 0, 0, [], []
    for tree, v, f, a in levels(bvh, vertices, faces):
        nodes, tris, verts, tri_index = pack_arrays(tree, v, f, a, sum(len(r) // 4 for r in records))
        code = nodes.view(np.int32)[:, 12:14]
        code[:] = np.where(code >= 0, code + 4 * node_rows, ~(~code + slot_rows))
        roots.append(4 * node_rows)
        parts.append((nodes, tris, verts, tri_index))
        node_rows, slot_rows = node_rows + len(nodes), slot_rows + len(tris)
        if a is not None:
            records.append(analytic_records(a))
    nodes, tris, verts, tri_index = (parts[0] if len(parts) == 1 else
                                     [np.concatenate([p[k] for p in parts]) for k in range(4)])
    if 4 * node_rows >= INSTANCE_EXIT:
        raise ValueError(f"{node_rows:,} nodes do not fit the bvh2 addresses (below {INSTANCE_EXIT // 4:,})")
    t = backend()
    inst = instance_records(bvh, roots[1:]) if bvh.instances is not None else None
    return Bvh2(nodes=upload(nodes, t.Float, fresh=True), tris=upload(tris, t.Float, fresh=True),
                verts=upload(verts, t.Float, fresh=True), tri_index=upload(tri_index, t.UInt32, fresh=True),
                n_nodes=len(nodes), n_slots=len(tris), n_triangles=int(bvh.n_triangles), depth=depth,
                stack_size=stack_size, backend=t.name, bvh=bvh, origin=tuple(bvh.origin),
                woop_ratio=bvh_woop_ratio(bvh, vertices, faces),
                prims=upload(np.concatenate(records), t.Float) if records else None,
                instances=upload(inst, t.Float) if inst is not None else None)
