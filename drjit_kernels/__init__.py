"""drjit_kernels: the Aila–Laine traversal kernels as Dr.Jit-traced code (no Mitsuba here).

    bvh   = build(vertices, faces, builder="sah")
    accel = pack(bvh, layout="bvh2")
    hits  = trace(accel, rays, config, any_hit=False)

Stage packages: ``build`` (builders, the neutral tree, wide collapse, cache), ``layout``
(device layouts and their fetch paths), ``kernels`` (traversal loops, node steps,
primitive tests, lane state), ``rays`` (ray buffers, Morton orders, secondary rays).
"""

from .backend import backend, set_backend
from .build.bvh import BVH, sah_cost
from .config import FIELDS, PRESETS, TraversalConfig, resolve_config
from .layout.bvh2 import Bvh2, pack_bvh2
from .layout.cwbvh8 import Cwbvh8, pack_cwbvh8
from .rays import NO_HIT, Hits, Rays
from .trace import trace
from .build import build     # after the imports above: the name is the function, not the package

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
