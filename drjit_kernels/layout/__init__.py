"""Device layouts: how a BVH and its triangles are laid out in memory for the kernels.

    bvh2     the 2012 kernels' 64-byte two-child node and Woop triangle records (bvh2.py)
    cwbvh8   the 80-byte compressed 8-wide node of Ylitie et al. 2017 (cwbvh8.py)

``pack`` uploads a BVH in one of them; each layout's kernels are in ``kernels/`` (the
table ``trace.KERNELS``).
"""

from .bvh2 import Bvh2, pack_bvh2
from .cwbvh8 import Cwbvh8, pack_cwbvh8

#: layout name -> pack function(bvh, vertices, faces, stack_size=...) -> device buffers.
LAYOUTS = {"bvh2": pack_bvh2, "cwbvh8": pack_cwbvh8}


def pack(bvh, layout: str = "bvh2", stack_size: int = 64, vertices=None, faces=None):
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


__all__ = ["LAYOUTS", "pack", "Bvh2", "Cwbvh8", "pack_bvh2", "pack_cwbvh8"]
