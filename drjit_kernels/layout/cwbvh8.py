"""Layout ``cwbvh8``: the compressed 8-wide BVH of Ylitie, Karras & Laine (HPG 2017).

A node is 80 bytes, five float4 (20 words; words 3..19 hold integer bits):

    w0..w2   p: the node box's minimum corner (float32)
    w3       e.x | e.y << 8 | e.z << 16 | imask << 24
    w4       childBase: index of the node's first inner child
    w5       triBase: index of the node's first triangle
    w6, w7   meta[0..7], one byte per child slot
    w8..w19  qlo.x, qlo.y, qlo.z, qhi.x, qhi.y, qhi.z: 8 bytes each (two words)

Child ``i``'s box is ``p + q[i] * 2^(e - 127)`` per axis, ``e`` a biased float exponent, so
the scale is a power of two and quantising is exact arithmetic. Quantisation rounds
outwards: a quantised box always contains the real one.

``meta`` is 0 for an empty slot, ``0b001 << 5 | (24 + i)`` for an inner child in slot
``i`` (``imask`` bit ``i`` set), and ``unary(count) << 5 | offset`` for a leaf child of
``count`` <= 3 triangles at ``triBase + offset`` (offset < 24). A node's inner children
are stored consecutively in slot order from ``childBase``; its leaves' triangles
consecutively from ``triBase``. Slots are assigned by octant: slot ``s`` holds the child
a ray whose direction has the signs of ``s`` (bit 2: x < 0, bit 1: y, bit 0: z) meets
first, so visiting slots in the order ``s ^ octant`` is close to front to back.

In device memory the node array is split in two: first every node's words 0..15 (64 bytes a
node, cache-line aligned), then every node's words 16..19 (16 bytes), so that the kernels
fetch a node with one 64-byte packet load and one 16-byte one per lane instead of five
16-byte ones (``node_words`` gives the (W, 20) words back).

Triangles are Woop records (3 float4, as bvh2, no terminators) and raw vertex records in
parallel arrays (NaN for degenerate triangles, as bvh2's: woop.triangle_records);
``tri_index`` maps a triangle to the input id.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import numpy as np

from ..backend import aligned_zeros, backend, upload
from ..build.bvh import BVH
from ..build.collapse_wide import LEAF, INNER, WideBVH, collapse_to_wide
from .fetch import FetchSources
from ..memory import check_pack_memory, cwbvh8_bytes
from ..parallel import over_rows
from .instances import bvh_woop_ratio, instance_records, levels, two_level_depth
from .woop import analytic_records, primitive_records

WIDTH = 8
MAX_LEAF = 3
#: wide nodes per chunk of the slot assignment (on the cores: parallel.over_rows).
SLOT_CHUNK = 1 << 14
#: words (float4 = 4 words) per node.
NODE_WORDS = 20
#: the node group that starts a traversal: the root as the only "inner child hit".
ROOT_GROUP = 0x80000000


@dataclass
class Cwbvh8(FetchSources):
    """Device buffers of the cwbvh8 layout, plus what the host needs to know about them."""
    nodes: object          # Float: words 0..15 of every node, then words 16..19 of every node
    tris: object           # Float, 12 per triangle: Woop records
    verts: object          # Float, 12 per triangle: raw vertex records
    tri_index: object      # UInt32, one per triangle
    n_nodes: int
    n_slots: int           # float4 slots of the triangle arrays (3 per triangle)
    n_triangles: int
    depth: int
    stack_size: int
    backend: str
    bvh: BVH
    wide: WideBVH          # the 8-wide tree it was packed from
    layout: str = "cwbvh8"
    index_stride: int = 3  # float4 slots per tri_index entry
    _textures: dict = None
    node_step: object = None   # the kernels' node visit; None: the layout's own
    origin: tuple = (0.0, 0.0, 0.0)   # the frame origin (build/frame.py): rays are shifted by it
    woop_ratio: float = 0.0    # frame.woop_error_ratio of the triangles
    prims: object = None       # Float, 16 per analytic primitive (woop.analytic_records), or None
    instances: object = None   # Float, 16 per instance (instances.instance_records), or None

    def sources(self, cfg):
        """FetchSources.sources, the nodes as WideNodes (the split node array)."""
        nodes, tris, verts = super().sources(cfg)
        return WideNodes(nodes, 4 * self.n_nodes), tris, verts

    @property
    def bytes(self) -> dict:
        """Device memory one kernel reads: nodes, one triangle array, the triangle map."""
        return {"nodes": 80 * self.n_nodes, "triangles": 16 * self.n_slots,
                "tri_index": 4 * (self.n_slots // 3)}

    def bytes_per_triangle(self) -> float:
        return sum(self.bytes.values()) / max(self.n_triangles, 1)


class WideNodes:
    """The node buffer as a kernel reads it (a Float, or a TextureBuffer / WordBuffer for
    node_fetch = texture / words) and ``tail``, the float4 index where the nodes' words
    16..19 begin. A plain class, as TextureBuffer; ``tail`` enters the kernels as an opaque
    value, so that scenes of other sizes compile no new kernel."""
    __slots__ = ("buf", "tail")

    def __init__(self, buf, n_float4: int):
        self.buf, self.tail = buf, dr.opaque(backend().UInt32, n_float4)


def split_nodes(nodes: np.ndarray) -> np.ndarray:
    """(W, 20) node words -> the device order: words 0..15 of every node, then 16..19, then
    zeros to a multiple of 16 words (Dr.Jit's 16-word packet gather needs one)."""
    nodes = nodes.reshape(-1, 20)
    out = aligned_zeros(-(-nodes.size // 16) * 16, nodes.dtype)
    out[:16 * len(nodes)] = nodes[:, :16].reshape(-1)
    out[16 * len(nodes):nodes.size] = nodes[:, 16:].reshape(-1)
    return out


def node_words(accel) -> np.ndarray:
    """(W, 20) uint32: the packed nodes' words in node order (split_nodes undone)."""
    flat = np.array(accel.nodes).view(np.uint32)
    n = accel.n_nodes
    return np.concatenate([flat[:16 * n].reshape(n, 16), flat[16 * n:20 * n].reshape(n, 4)], axis=1)


def octant_signs() -> np.ndarray:
    """(8, 3): the direction signs of slot s (bit 2 of s: x < 0, bit 1: y, bit 0: z)."""
    s = np.arange(WIDTH)
    return np.stack([np.where(s & 4, -1.0, 1.0), np.where(s & 2, -1.0, 1.0),
                     np.where(s & 1, -1.0, 1.0)], axis=1)


def assign_slots(wide: WideBVH) -> np.ndarray:
    """(W, 8) permutation: slot s of node w holds child ``perm[w, s]`` of the WideBVH.

    The paper's greedy assignment: repeatedly take the (child, slot) pair of lowest cost
    ``dot(child centroid - node centroid, slot direction)``; empty slots take the rest.
    Nodes are independent: row chunks on the cores.
    """
    W = len(wide.child_kind)
    perm = np.full((W, WIDTH), -1, np.int64)
    signs = octant_signs()

    def rows(part):
        filled = wide.child_kind[part] > 0
        centre = 0.5 * (wide.child_lo[part].astype(np.float64) + wide.child_hi[part])
        node_centre = 0.5 * (wide.lo[part].astype(np.float64) + wide.hi[part])
        cost = np.einsum("wcx,sx->wcs", centre - node_centre[:, None, :], signs)
        cost[~filled] = np.inf
        p = perm[part]
        n = len(p)
        r_all = np.arange(n)
        flat = cost.reshape(n, -1)
        for _ in range(WIDTH):
            pair = flat.argmin(axis=1)
            ok = np.isfinite(flat[r_all, pair])
            r, c, s = r_all[ok], pair[ok] // WIDTH, pair[ok] % WIDTH
            p[r, s] = c
            cost[r, c, :] = np.inf                  # the child and the slot are taken
            cost[r, :, s] = np.inf
        # Empty children fill the free slots, in ascending order both.
        used = np.zeros((n, WIDTH), bool)
        placed = p >= 0
        used[np.nonzero(placed)[0], p[placed]] = True
        unused = np.argsort(used, axis=1, kind="stable")
        free = np.argsort(placed, axis=1, kind="stable")
        n_free = (~placed).sum(axis=1)
        for k in range(WIDTH):
            r = np.flatnonzero(n_free > k)
            p[r, free[r, k]] = unused[r, k]

    over_rows(W, SLOT_CHUNK, rows)
    return perm


def quantise(node_lo: np.ndarray, child_lo: np.ndarray, child_hi: np.ndarray, filled: np.ndarray):
    """(p, e, qlo, qhi): origin (W,3) float32, biased exponents (W,3) uint8 and outward-
    rounded child boxes (W,8,3) uint8, with p + q * 2^(e-127) enclosing every filled child."""
    p = np.where(np.isfinite(node_lo), node_lo, 0.0).astype(np.float32) + np.float32(0.0)
    big = np.where(filled[:, :, None], child_hi.astype(np.float64), -np.inf).max(axis=1)
    extent = np.maximum(big - p, 0.0)
    with np.errstate(divide="ignore"):
        k = np.ceil(np.log2(extent / 255.0))
    # 2^-100 at the least: the kernel scales by 2^-8 more and must stay clear of denormals.
    k = np.clip(np.where(np.isfinite(k), k, -100), -100, 127).astype(np.int64)
    # float64 rounding of the log may leave 255 * 2^k a hair short: step up where it is.
    k = np.where(255.0 * np.exp2(k) < extent, k + 1, k)
    if (k > 127).any():
        raise ValueError("the scene extent is too large for cwbvh8's 8-bit child boxes "
                         "(a node spans more than 255 * 2^127)")
    scale = np.exp2(k)[:, None, :]
    lo = np.floor((child_lo.astype(np.float64) - p[:, None, :]) / scale)
    hi = np.ceil((child_hi.astype(np.float64) - p[:, None, :]) / scale)
    qlo = np.clip(lo, 0, 255).astype(np.uint8)
    qhi = np.clip(hi, 0, 255).astype(np.uint8)
    qlo[~filled] = 0
    qhi[~filled] = 0
    return p, (k + 127).astype(np.uint8), qlo, qhi


def dequantise(p, e, qlo, qhi):
    """Child boxes (W,8,3) as float32 ``p + q * scale``, as the kernel sees them."""
    scale = np.exp2(e.astype(np.int64) - 127).astype(np.float32)[:, None, :]
    return (p[:, None, :] + qlo.astype(np.float32) * scale,
            p[:, None, :] + qhi.astype(np.float32) * scale)


def _unary(count):
    return (1 << count) - 1


def pack_arrays(wide: WideBVH, vertices: np.ndarray, faces: np.ndarray, analytic=None,
                analytic_offset: int = 0):
    """The cwbvh8 arrays in numpy: nodes (W,20) words (float32 view), Woop tris (3T,4),
    raw verts (3T,4), tri_index (T,) uint32 and the node order (new index -> wide node)."""
    perm = assign_slots(wide)
    W = len(perm)
    take = lambda a: np.take_along_axis(a, perm.reshape(W, WIDTH, *([1] * (a.ndim - 2))), axis=1)
    kind, child = take(wide.child_kind), take(wide.child_node)
    clo, chi = take(wide.child_lo), take(wide.child_hi)
    lfirst, lcount = take(wide.leaf_first), take(wide.leaf_count)
    inner, leaf = kind == INNER, kind == LEAF

    # Breadth-first order: a node's inner children get consecutive indices in slot order.
    order = np.zeros(W, np.int64)
    new_index = np.full(W, -1, np.int64)
    new_index[0] = 0
    frontier, filled_to = np.array([0], np.int64), 1
    while len(frontier):
        kids = child[frontier][inner[frontier]]
        new_index[kids] = filled_to + np.arange(len(kids))
        order[filled_to:filled_to + len(kids)] = kids
        filled_to += len(kids)
        frontier = kids
    if filled_to != W:
        raise ValueError(f"the wide BVH has {W - filled_to} node(s) not reachable from the root")
    kind, child, clo, chi = kind[order], child[order], clo[order], chi[order]
    lfirst, lcount, inner, leaf = lfirst[order], lcount[order], inner[order], leaf[order]

    n_inner = inner.sum(axis=1)
    child_base = np.cumsum(n_inner) - n_inner + 1
    refs = np.where(leaf, lcount, 0)
    tri_base = np.cumsum(refs.sum(axis=1)) - refs.sum(axis=1)
    offset = np.cumsum(refs, axis=1) - refs
    if (refs.sum(axis=1) > 24).any():
        raise ValueError("a cwbvh8 node holds more than 24 triangles")

    slot = np.arange(WIDTH)[None, :]
    meta = np.where(inner, (1 << 5) | (24 + slot),
                    np.where(leaf, (_unary(lcount) << 5) | offset, 0)).astype(np.uint8)
    imask = (inner.astype(np.uint32) << slot.astype(np.uint32)).sum(axis=1).astype(np.uint32)
    p, e, qlo, qhi = quantise(wide.lo[order], clo, chi, kind > 0)

    words = aligned_zeros((W, NODE_WORDS), np.uint32)
    words[:, 0:3] = p.view(np.uint32)
    words[:, 3] = e[:, 0] | (e[:, 1].astype(np.uint32) << 8) | (e[:, 2].astype(np.uint32) << 16) | (imask << 24)
    words[:, 4] = child_base
    words[:, 5] = tri_base
    words[:, 6:8] = np.ascontiguousarray(meta).view(np.uint32)
    for a, q in enumerate((qlo, qhi)):
        for axis in range(3):
            col = 8 + 6 * a + 2 * axis
            words[:, col:col + 2] = np.ascontiguousarray(q[:, :, axis]).view(np.uint32)

    # Triangles in node order, each node's leaves in slot order.
    leaf_w, leaf_s = np.nonzero(leaf)
    cnt = lcount[leaf_w, leaf_s].astype(np.int64)
    rank = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    ref = np.repeat(lfirst[leaf_w, leaf_s].astype(np.int64), cnt) + rank
    dest = np.repeat(tri_base[leaf_w] + offset[leaf_w, leaf_s], cnt) + rank
    T = int(refs.sum())
    tri_index = aligned_zeros(max(T, 1), np.uint32)
    tri_index[dest] = wide.leaf_prims[ref]
    prim = tri_index[:T].astype(np.int64)
    tris = aligned_zeros((max(T, 1), 3, 4), np.float32)
    verts = aligned_zeros((max(T, 1), 3, 4), np.float32)
    if T:
        primitive_records(vertices, faces, analytic, prim, analytic_offset, out=(tris[:T], verts[:T]))
    return words.view(np.float32), tris.reshape(-1, 4), verts.reshape(-1, 4), tri_index, order


def pack_cwbvh8(bvh: BVH, vertices: np.ndarray, faces: np.ndarray, stack_size: int = 64,
                wide: WideBVH | None = None) -> Cwbvh8:
    """Collapse ``bvh`` to 8 wide (SAH-optimal, Ylitie et al. Sec. 3.1) and upload it.
    ``vertices`` are the input's (world) coordinates; the records are in the BVH's frame. A
    two-level BVH (instances) puts its top level first and every group's tree after it in
    the same buffers (childBase and triBase offset by where each tree starts).

    Raises ValueError when the wide tree is deeper than a ``stack_size`` stack can hold
    (each wide level pushes at most one node group; entering an instance three entries),
    and memory.InsufficientMemoryError when the memory the pack needs is not available.
    """
    check_pack_memory(*cwbvh8_bytes(bvh), f"packing a BVH of {len(bvh.prim_index):,} triangle "
                      f"references in the cwbvh8 layout")
    trees = levels(bvh, vertices, faces)
    if wide is None:
        wide = collapse_to_wide(bvh, width=WIDTH, max_leaf=MAX_LEAF, vertices=vertices, faces=faces)
    wides = [wide] + [collapse_to_wide(tree, width=WIDTH, max_leaf=MAX_LEAF) for tree, *_ in trees[1:]]
    depth = two_level_depth([w.depth for w in wides], entering=3)
    if depth > stack_size - 1:
        raise ValueError(f"the 8-wide BVH has depth {depth}, too deep for a traversal stack "
                         f"of {stack_size} entries (needs stack_size >= {depth + 1})")
    parts, n_nodes, n_tris, roots, records = [], 0, 0, [], []
    for (tree, v, f, a), w in zip(trees, wides):
        nodes, tris, verts, tri_index, _ = pack_arrays(w, v, f, a, sum(len(r) // 4 for r in records))
        T = len(tri_index) if len(w.leaf_prims) else 0
        words = nodes.view(np.uint32)
        words[:, 4] += n_nodes
        words[:, 5] += n_tris
        roots.append(n_nodes)
        parts.append((nodes, tris[:3 * T], verts[:3 * T], tri_index[:T]))
        n_nodes, n_tris = n_nodes + len(nodes), n_tris + T
        if a is not None:
            records.append(analytic_records(a))
    nodes, tris, verts, tri_index = (parts[0] if len(parts) == 1 else
                                     [np.concatenate([p[k] for p in parts]) for k in range(4)])
    if not len(tri_index):
        tris, verts, tri_index = np.zeros((3, 4), np.float32), np.zeros((3, 4), np.float32), np.zeros(1, np.uint32)
    t = backend()
    inst = instance_records(bvh, roots[1:]) if bvh.instances is not None else None
    return Cwbvh8(nodes=upload(split_nodes(nodes), t.Float, fresh=True), tris=upload(tris, t.Float, fresh=True),
                  verts=upload(verts, t.Float, fresh=True), tri_index=upload(tri_index, t.UInt32, fresh=True),
                  n_nodes=len(nodes), n_slots=len(tris), n_triangles=int(bvh.n_triangles),
                  depth=depth, stack_size=stack_size, backend=t.name, bvh=bvh, wide=wides[0],
                  origin=tuple(bvh.origin), woop_ratio=bvh_woop_ratio(bvh, vertices, faces),
                  prims=upload(np.concatenate(records), t.Float) if records else None,
                  instances=upload(inst, t.Float) if inst is not None else None)
