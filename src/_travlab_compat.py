"""Imported by travlab-compat.pth at interpreter start (so it cannot live inside travlab,
whose import loads Mitsuba): the deprecated top-level names ``plugin``, ``scenes`` and
``drjit_kernels`` answer as aliases of travlab's subpackages when no other package of that
name exists (the hook sits at the end of sys.meta_path). It imports nothing of travlab until
one of those names is imported."""

import importlib
import importlib.abc
import importlib.util
import sys

OLD_NAMES = ("plugin", "scenes", "drjit_kernels")


class _LateAlias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, fullname, path=None, target=None):
        if fullname in OLD_NAMES:
            return importlib.util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):
        import travlab._compat                      # installs the front hook for the submodules
        return travlab._compat.alias(spec.name)

    def exec_module(self, module):
        pass


if not any(type(f).__name__ == "_LateAlias" for f in sys.meta_path):
    sys.meta_path.append(_LateAlias())
