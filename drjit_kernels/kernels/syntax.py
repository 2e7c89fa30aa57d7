"""``@syntax``: Dr.Jit's ``@dr.syntax`` for the kernels of this package.

``dr.syntax`` refuses functions whose module name starts with "drjit" (a guard against
decorators applied inside Dr.Jit itself), which this package's name trips. This applies
exactly ``dr.syntax`` with the function's module name masked during the transform.
"""

from __future__ import annotations

import drjit as dr


def syntax(f):
    module = f.__module__
    f.__module__ = "travlab." + module
    try:
        g = dr.syntax(f)
    finally:
        f.__module__ = module
    g.__module__ = module
    g.__doc__ = f.__doc__
    g.__qualname__ = f.__qualname__
    return g
