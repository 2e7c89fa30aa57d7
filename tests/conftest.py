"""Test set-up: a repo-local cache for generated scenes and BVHs, and the benchmark-scene lookup.

Runs at import, before any test module imports travlab code:
- TRAVLAB_CACHE defaults to .pytest_cache/travlab in the repository (ignored by git), so test runs
  never write to ~/.cache and reruns reuse slow BVH builds;
- ../shared/scenes (the benchmark scenes beside the repository) joins TRAVLAB_SCENES.
Tests that need a benchmark scene take the `shared_scene` fixture: it skips when the scene is
absent, but fails when TRAVLAB_REQUIRE_SCENES=1 (as in CI), so CI cannot pass by skipping.
"""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_SCENES = REPO.parent / "shared" / "scenes"

os.environ.setdefault("TRAVLAB_CACHE", str(REPO / ".pytest_cache" / "travlab"))


def _add_shared_scenes() -> None:
    if not SHARED_SCENES.is_dir():
        return
    shared = SHARED_SCENES.resolve()
    current = [p for p in os.environ.get("TRAVLAB_SCENES", "").split(os.pathsep) if p]
    if not any(Path(p).expanduser().resolve() == shared for p in current):
        os.environ["TRAVLAB_SCENES"] = os.pathsep.join([str(shared), *current])


_add_shared_scenes()


def require_scenes() -> bool:
    """True when TRAVLAB_REQUIRE_SCENES asks for missing benchmark scenes to fail the run."""
    return os.environ.get("TRAVLAB_REQUIRE_SCENES", "").strip().lower() in ("1", "true", "yes", "on")


def find_shared_scene(name: str):
    """The SceneRef of benchmark scene NAME from $TRAVLAB_SCENES; skips (or fails, if required) when absent."""
    from travlab.scenes.search import find_scene, scene_dirs

    ref = find_scene(name)
    if ref is not None:
        return ref
    dirs = ", ".join(str(d) for d in scene_dirs()) or "none ($TRAVLAB_SCENES is empty)"
    msg = (f"needs benchmark scene {name!r}: no {name}/scene.xml in the scene directories ({dirs}); "
           f"to run it, set TRAVLAB_SCENES to a folder that holds {name}/scene.xml")
    if require_scenes():
        pytest.fail(f"{msg} (TRAVLAB_REQUIRE_SCENES=1)", pytrace=False)
    pytest.skip(msg)


@pytest.fixture(scope="session")
def shared_scene():
    """Callable NAME -> SceneRef for benchmark scenes (see find_shared_scene)."""
    return find_shared_scene


@pytest.fixture
def forget_scenes():
    """Drop the prepared scenes after a test of large instanced scenes: a live Mitsuba
    scene's shapes stay in Dr.Jit's registry, and every later symbolic call on shapes
    (Mitsuba's ray_intersect in other tests) would trace a callable for each of its
    thousands of instances."""
    yield
    import gc
    from travlab.plugin import bench
    bench.clear_cache()
    gc.collect()


def pytest_collection_modifyitems(config, items):
    """Tests that take the shared_scene fixture are marked needs_scenes."""
    for item in items:
        if "shared_scene" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.needs_scenes)
