"""The subpackages' old top-level names, ``plugin``, ``scenes`` and ``drjit_kernels``, as
aliases of ``travlab.plugin`` etc.: the same module objects (one registry of scenes, one
backend), with a DeprecationWarning on first use.

An import hook at the front of ``sys.meta_path`` answers for those names only when the
package Python would otherwise import is travlab's own folder (a checkout on sys.path) or
when there is none: another installed package called ``plugin`` or ``scenes`` is left alone.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys
import warnings

OLD_NAMES = ("plugin", "scenes", "drjit_kernels")
_warned: set = set()


def _ours(spec, roots) -> bool:
    """Whether ``spec`` (of an old top-level name) is one of travlab's own folders."""
    locations = getattr(spec, "submodule_search_locations", None) or []
    own = {os.path.realpath(os.path.join(r, spec.name)) for r in roots}
    return any(os.path.realpath(p) in own for p in locations)


class _AliasFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def __init__(self, roots):
        self.roots = list(roots)

    def find_spec(self, fullname, path=None, target=None):
        top = fullname.partition(".")[0]
        if top not in OLD_NAMES:
            return None
        if fullname == top:
            rest = [f for f in sys.meta_path if f is not self]
            other = None
            for finder in rest:
                find = getattr(finder, "find_spec", None)
                other = find(fullname, None) if find else None
                if other is not None:
                    break
            if other is not None and not _ours(other, self.roots):
                return None                      # a package of that name that is not travlab's
        elif not _aliased(top):
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        return alias(spec.name)

    def exec_module(self, module):
        pass


def alias(name: str):
    """travlab's module for the old name ``name`` (warning once per top-level name)."""
    top = name.partition(".")[0]
    if top not in _warned:
        _warned.add(top)
        warnings.warn(f"'import {top}' is deprecated: use 'from travlab import {top}' "
                      f"(or 'import travlab.{top}')", DeprecationWarning, stacklevel=_caller_level())
    return importlib.import_module("travlab." + name)


def _aliased(top) -> bool:
    module = sys.modules.get(top)
    return module is not None and getattr(module, "__name__", "") == "travlab." + top


def _caller_level() -> int:
    """The stack level of the first frame outside the import machinery (for the warning)."""
    frame, level = sys._getframe(1), 1
    while frame is not None and (frame.f_code.co_filename.startswith("<frozen") or
                                 frame.f_code.co_filename == __file__ or
                                 frame.f_code.co_filename.endswith("_travlab_compat.py")):
        frame, level = frame.f_back, level + 1
    return level


def install(roots) -> None:
    """Put the alias hook in front of sys.meta_path (once)."""
    if not any(isinstance(f, _AliasFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _AliasFinder(roots))


def redirect(old_name: str, package_file: str):
    """Called by a subpackage's ``__init__`` when it is being imported under its old
    top-level name without travlab (a checkout on sys.path): import travlab from the same
    checkout and return the real module, which takes the old name's place."""
    if "travlab" not in sys.modules:
        src = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(package_file))), "src", "travlab")
        if os.path.isfile(os.path.join(src, "__init__.py")):
            spec = importlib.util.spec_from_file_location(
                "travlab", os.path.join(src, "__init__.py"), submodule_search_locations=[src])
            module = importlib.util.module_from_spec(spec)
            sys.modules["travlab"] = module
            try:
                spec.loader.exec_module(module)
            except BaseException:
                del sys.modules["travlab"]
                raise
        else:
            importlib.import_module("travlab")
    warnings.warn(f"'import {old_name}' is deprecated: use 'from travlab import {old_name}'",
                  DeprecationWarning, stacklevel=3)
    return importlib.import_module("travlab." + old_name)
