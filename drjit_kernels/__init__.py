"""drjit_kernels: the Aila–Laine traversal kernels as Dr.Jit-traced code (no Mitsuba here).

    bvh   = build(vertices, faces, builder="sah")
    accel = pack(bvh, vertices, faces, layout="bvh2")
    hits  = trace(accel, rays, config, any_hit=False)
"""

import numpy as np

from .backend import backend, set_backend
from .build import build as _build
from .bvh import BVH, sah_cost
from .config import FIELDS, PRESETS, TraversalConfig, resolve_config
from .layout_bvh2 import Bvh2, pack_bvh2
from .layout_cwbvh8 import Cwbvh8, pack_cwbvh8
from .rays import NO_HIT, Hits, Rays
from .trace import trace

LAYOUTS = {"bvh2": pack_bvh2, "cwbvh8": pack_cwbvh8}


def pack(bvh: BVH, layout: str = "bvh2", stack_size: int = 64, vertices=None, faces=None):
    """Device buffers of ``bvh`` in ``layout`` on the active backend.

    The triangles are those the BVH was built over, unless given explicitly.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; valid layouts: {', '.join(LAYOUTS)}")
    vertices = bvh.vertices if vertices is None else vertices
    faces = bvh.faces if faces is None else faces
    if vertices is None or faces is None:
        raise ValueError("pack() needs the BVH's triangles: build it with drjit_kernels.build, "
                         "or pass vertices= and faces=")
    return LAYOUTS[layout](bvh, vertices, faces, stack_size=stack_size)


def build(vertices, faces, builder: str = "sah", **options) -> BVH:
    """Build a BVH over triangles (numpy (N,3) float32 vertices, (M,3) uint32 faces)."""
    bvh = _build(vertices, faces, builder=builder, **options)
    bvh.vertices = np.asarray(vertices, np.float32)
    bvh.faces = np.asarray(faces, np.uint32)
    return bvh
