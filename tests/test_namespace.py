"""One top-level name, ``travlab``: ``import travlab`` registers the integrator and gives the
subpackages; the old top-level names still work, with a DeprecationWarning, as the very same
modules (in a checkout, after ``import travlab``, and through the hook an installed wheel's
``travlab-compat.pth`` loads), and never shadow another package of that name."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run(code: str, cwd, path=()):
    """Run ``code`` in a fresh interpreter in ``cwd`` with ``path`` first on sys.path."""
    prelude = "import sys\n" + "".join(f"sys.path.insert(0, {str(p)!r})\n" for p in reversed(path))
    out = subprocess.run([sys.executable, "-W", "always::DeprecationWarning", "-c", prelude + textwrap.dedent(code)],
                         cwd=cwd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout, out.stderr


def test_import_travlab_registers_the_integrator_and_gives_the_subpackages(tmp_path):
    stdout, stderr = run("""
        import mitsuba as mi
        mi.set_variant("llvm_ad_rgb")
        import travlab
        from travlab import drjit_kernels as dk, plugin, scenes
        from travlab.plugin.bench import BenchOptions
        print(mi.load_dict({"type": "traversal"}).class_name(), dk.__name__, scenes.resolve("hall").name)
    """, tmp_path)
    assert stdout.split() == ["SamplingIntegrator", "travlab.drjit_kernels", "hall"]
    assert "DeprecationWarning" not in stderr


def test_old_names_in_a_checkout_are_the_same_modules_with_a_warning():
    stdout, stderr = run("""
        import plugin                                    # before travlab: the checkout's folder
        from plugin.bench import BenchOptions
        import drjit_kernels as dk, scenes
        import travlab
        import travlab.plugin.bench as bench
        assert plugin is travlab.plugin and dk is travlab.drjit_kernels and scenes is travlab.scenes
        assert BenchOptions is bench.BenchOptions
        assert not [m for m in sys.modules if m.startswith(("plugin.", "scenes.", "drjit_kernels."))
                    and sys.modules[m].__name__ == m], "a second copy of a module was loaded"
        print("ok")
    """, REPO, [REPO])
    assert stdout.strip() == "ok"
    for name in ("plugin", "drjit_kernels", "scenes"):
        assert f"'import {name}' is deprecated" in stderr, stderr


def test_the_installed_hook_answers_for_old_names_outside_a_checkout(tmp_path):
    """What travlab-compat.pth does at start-up in an installed environment: the hook at the
    end of sys.meta_path, then a bare ``import plugin`` from anywhere."""
    stdout, stderr = run("""
        import _travlab_compat
        import mitsuba as mi
        mi.set_variant("llvm_ad_rgb")
        import plugin
        from scenes.search import resolve
        import travlab
        assert plugin is travlab.plugin and resolve is travlab.scenes.search.resolve
        print(mi.load_dict({"type": "traversal"}).class_name())
    """, tmp_path, [REPO / "src"])
    assert stdout.strip() == "SamplingIntegrator"
    assert "'import plugin' is deprecated" in stderr


def test_another_package_of_an_old_name_is_not_shadowed(tmp_path):
    (tmp_path / "other" / "plugin").mkdir(parents=True)
    (tmp_path / "other" / "plugin" / "__init__.py").write_text("WHO = 'someone else'\n")
    stdout, _ = run("""
        import _travlab_compat, travlab
        import plugin
        print(plugin.WHO, travlab.plugin.__name__)
    """, tmp_path, [tmp_path / "other", REPO / "src"])
    assert stdout.strip() == "someone else travlab.plugin"


def test_the_wheel_holds_travlab_and_the_hook_only():
    """pyproject.toml maps the repository's folders under travlab: nothing else goes to the
    top level of site-packages but the underscore-named hook and its .pth."""
    import tomllib
    cfg = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert {p.split(".")[0] for p in cfg["packages"]} == {"travlab"}
    assert cfg["py-modules"] == ["_travlab_compat"]
    assert cfg["package-dir"]["travlab.plugin"] == "plugin"
    assert (REPO / "src" / "travlab-compat.pth").read_text().strip() == "import _travlab_compat"
