"""travlab's Mitsuba side: scenes to triangles, rays, Mitsuba's intersector, comparison,
the benchmark and the command line.

Import after ``mi.set_variant(...)``; ``use_variant()`` points the kernels at the
backend of the active variant and registers the integrator "traversal" for it (call it,
or ``register()``, again after changing the variant).
"""

from __future__ import annotations

if __name__ == "plugin":       # its deprecated top-level name, imported without travlab
    import os as _os
    import runpy as _runpy
    import sys as _sys
    _compat = _os.path.join(_os.path.dirname(_os.path.abspath(__file__)), "..", "src", "travlab", "_compat.py")
    _sys.modules[__name__] = _runpy.run_path(_compat)["redirect"](__name__, __file__)
else:
    import mitsuba as mi

    from travlab import drjit_kernels as dk

    SUPPORTED_VARIANTS = ("llvm_ad_rgb", "cuda_ad_rgb", "llvm_rgb", "cuda_rgb")


    def use_variant(variant: str | None = None) -> str:
        """Set (or keep) the Mitsuba variant and select the matching kernel backend."""
        if variant is not None:
            if variant not in mi.variants():
                raise ValueError(f"Mitsuba variant {variant!r} is not available; available: "
                                 f"{', '.join(v for v in mi.variants() if v in SUPPORTED_VARIANTS)}")
            if variant not in SUPPORTED_VARIANTS:
                raise ValueError(f"variant {variant!r} is not supported by travlab; valid: "
                                 f"{', '.join(SUPPORTED_VARIANTS)}")
            mi.set_variant(variant)
        current = mi.variant()
        if current is None:
            mi.set_variant("llvm_ad_rgb")
            current = "llvm_ad_rgb"
        dk.set_backend("cuda" if current.startswith("cuda") else "llvm", ad="_ad_" in current)
        if current in SUPPORTED_VARIANTS:
            register()
        return current


    def register() -> None:
        """Register the integrator "traversal" for the active variant; call again after
        ``mi.set_variant`` (``use_variant`` does this, and so does ``import plugin``)."""
        from .integrator import register as _register
        _register()


    if mi.variant() is not None and mi.variant() in SUPPORTED_VARIANTS:
        use_variant()
