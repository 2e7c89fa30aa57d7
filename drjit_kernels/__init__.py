"""drjit_kernels: the Aila–Laine traversal kernels as Dr.Jit-traced code (no Mitsuba here).

    bvh   = build(vertices, faces, builder="sah")
    accel = pack(bvh, layout="bvh2")
    hits  = trace(accel, rays, config, any_hit=False)

Stage packages: ``build`` (builders, the neutral tree, wide collapse, cache), ``layout``
(device layouts and their fetch paths), ``kernels`` (traversal loops, node steps,
primitive tests, lane state), ``rays`` (ray buffers, Morton orders, secondary rays).
"""

if __name__ == "drjit_kernels":       # its deprecated top-level name, imported without travlab
    import os as _os
    import runpy as _runpy
    import sys as _sys
    _compat = _os.path.join(_os.path.dirname(_os.path.abspath(__file__)), "..", "src", "travlab", "_compat.py")
    _sys.modules[__name__] = _runpy.run_path(_compat)["redirect"](__name__, __file__)
else:
    from .backend import backend, set_backend
    from .build.bvh import BVH, sah_cost
    from .config import FIELDS, PRESETS, TraversalConfig, resolve_config
    from .layout import LAYOUTS, pack
    from .layout.bvh2 import Bvh2, pack_bvh2
    from .layout.cwbvh8 import Cwbvh8, pack_cwbvh8
    from .rays import NO_HIT, Hits, Rays
    from .trace import trace
    from .build import build     # after the imports above: the name is the function, not the package

    __all__ = ["backend", "set_backend", "BVH", "sah_cost", "FIELDS", "PRESETS", "TraversalConfig",
               "resolve_config", "LAYOUTS", "pack", "Bvh2", "pack_bvh2", "Cwbvh8", "pack_cwbvh8", "NO_HIT",
               "Hits", "Rays", "trace", "build"]
