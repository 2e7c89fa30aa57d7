"""``@syntax``: Dr.Jit's ``@dr.syntax`` for the kernels of this package.

``dr.syntax`` refuses functions whose module name starts with "drjit" (a guard against
decorators applied inside Dr.Jit itself), which this package's name trips. This applies
exactly ``dr.syntax`` with the function's module name masked during the transform.

Frozen dataclass arguments (the TraversalConfig) reach the kernel as a ``Frozen`` view.
Dr.Jit takes every dataclass read inside a loop or conditional apart and rebuilds it with
setattr, which a frozen one refuses; a plain object passes through unchanged.
"""

from __future__ import annotations

import dataclasses
import functools

import drjit as dr


class Frozen:
    """Read-only attribute view of a frozen dataclass, opaque to Dr.Jit's state tracking."""
    __slots__ = ("_of",)

    def __init__(self, of):
        object.__setattr__(self, "_of", of)

    def __getattr__(self, name):
        return getattr(self._of, name)

    def __setattr__(self, name, value):
        raise AttributeError(f"{type(self._of).__name__} is read-only in a kernel")

    def __repr__(self):
        return f"Frozen({self._of!r})"


def _opaque(x):
    if dataclasses.is_dataclass(x) and not isinstance(x, type) and x.__dataclass_params__.frozen:
        return Frozen(x)
    return x


def syntax(f):
    module = f.__module__
    f.__module__ = "travlab." + module
    try:
        g = dr.syntax(f)
    finally:
        f.__module__ = module

    @functools.wraps(f)
    def kernel(*args, **kwargs):
        return g(*map(_opaque, args), **{k: _opaque(v) for k, v in kwargs.items()})
    return kernel
