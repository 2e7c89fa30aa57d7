"""The built-in procedural scenes and the scene search: `resolve("hall")`, `resolve("sibenik")`, `list_scenes()`."""

if __name__ == "scenes":       # its deprecated top-level name, imported without travlab
    import os as _os
    import runpy as _runpy
    import sys as _sys
    _compat = _os.path.join(_os.path.dirname(_os.path.abspath(__file__)), "..", "src", "travlab", "_compat.py")
    _sys.modules[__name__] = _runpy.run_path(_compat)["redirect"](__name__, __file__)
else:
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
