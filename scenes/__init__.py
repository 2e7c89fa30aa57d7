"""The built-in procedural scenes and the scene search: `resolve("hall")`, `resolve("sibenik")`, `list_scenes()`."""

from .procedural import BUILTINS, GENERATOR_VERSION, GeneratedScene, HallMesh, build_hall, cache_root, generate
from .search import DEFAULT_SCENE, SceneError, SceneRef, find_scene, list_scenes, parse_size, resolve, scene_dirs

__all__ = [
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
