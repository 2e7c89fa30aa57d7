"""The built-in procedural scenes and the scene search: `resolve("hall")`, `resolve("sibenik")`, `list_scenes()`."""

from .procedural import BUILTINS, GENERATOR_VERSION, GeneratedScene, HallMesh, build_hall, cache_root, generate
from .search import DEFAULT_SCENE, SceneError, SceneRef, find_scene, list_scenes, parse_size, resolve, scene_dirs

from pathlib import Path as _Path

#: the self-contained example scene with a <integrator type="traversal"> (shipped with the package).
EXAMPLE = _Path(__file__).resolve().parent / "example_traversal.xml"

__all__ = [
    "EXAMPLE",
    "BUILTINS",
    "DEFAULT_SCENE",
    "GENERATOR_VERSION",
    "GeneratedScene",
    "HallMesh",
    "SceneError",
    "SceneRef",
    "build_hall",
    "cache_root",
    "find_scene",
    "generate",
    "list_scenes",
    "parse_size",
    "resolve",
    "scene_dirs",
]
