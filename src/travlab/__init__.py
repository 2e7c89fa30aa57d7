"""travlab: Aila & Laine's GPU BVH traversal kernels re-created in Dr.Jit, measured against
Mitsuba 3's own intersector on the same rays.

    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    import travlab                      # registers the integrator "traversal"
    from travlab import drjit_kernels as dk, scenes

``travlab.drjit_kernels`` is the engine (build, layout, kernels, rays), ``travlab.plugin``
the Mitsuba side (scenes to triangles, the two intersectors, the benchmark, the integrator,
the command line), ``travlab.scenes`` the scene search and the built-in scenes. In a checkout
they are the repository's folders ``drjit_kernels/``, ``plugin/`` and ``scenes/``; installed,
they live under ``travlab/`` and nothing else goes to the top level. Their old top-level names
(``import plugin``, ``import drjit_kernels``, ``import scenes``) still work, with a
DeprecationWarning, as the same modules (``_compat.py``).
"""

from __future__ import annotations

import os as _os

from . import _compat

#: in a checkout, the repository root holds the subpackages' folders.
_ROOT = _os.path.dirname(_os.path.dirname(_os.path.dirname(_os.path.abspath(__file__))))
if _os.path.isfile(_os.path.join(_ROOT, "pyproject.toml")) and _os.path.isdir(_os.path.join(_ROOT, "plugin")):
    if _ROOT not in __path__:
        __path__.append(_ROOT)
_compat.install(__path__)

from . import drjit_kernels, scenes  # noqa: E402
from . import plugin  # noqa: E402  (registers the integrator when a variant is set)

__all__ = ["drjit_kernels", "plugin", "scenes"]
