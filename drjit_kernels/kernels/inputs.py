"""What a traversal kernel reads of a packed BVH for its configuration, the same for every
loop and layout."""

from __future__ import annotations

from typing import NamedTuple

from .triangle import record_buffer


class KernelInputs(NamedTuple):
    nodes: object        # the node buffer: Float, WordBuffer or TextureBuffer (node_fetch), in WideNodes for cwbvh8
    buf: object          # the primitive records the triangle test reads (Woop rows or vertices)
    visit: object        # the node visit: the layout's own unless the accel carries another
    prims: object        # analytic records; None: triangles only, and the triangle-only kernel
    instances: object    # instance records; None: one level, and the one-level kernel


def kernel_inputs(accel, cfg, layout_visit) -> KernelInputs:
    nodes, tris, verts = accel.sources(cfg)
    return KernelInputs(nodes, record_buffer(cfg, tris, verts), accel.node_step or layout_visit,
                        accel.prims, accel.instances)
