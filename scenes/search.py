"""Scene lookup: turn what a user typed (a path, a built-in name, a folder name) into a SceneRef.

Order: anything that looks like a path is a path; then the built-ins ("hall", "hall:50000",
"hall:2M"); then NAME/scene.xml in the directories of $TRAVLAB_SCENES, first match wins as on
$PATH; last, a folder NAME/ with a scene.xml in the working directory. Each scenes directory may
hold a scenes.json manifest (name -> triangles, ao_radius, up, kind) like the benchmark set's.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

from . import procedural

DEFAULT_SCENE = "hall"
MANIFEST = "scenes.json"


class SceneError(ValueError):
    """A scene spec that names no scene (or a bad one); the message says what was tried."""


@dataclass(frozen=True)
class SceneRef:
    """A resolved scene: where its XML is and what is known about it (None where unknown)."""

    name: str
    xml_path: Path
    ao_radius: float | None = None
    triangles: int | None = None
    source: str = "path"  # "builtin" | "path" | "TRAVLAB_SCENES"
    up: str | None = None
    kind: str | None = None


def scene_dirs(value: str | None = None) -> list[Path]:
    """The directories of $TRAVLAB_SCENES (or of the given colon-separated value), empty entries dropped."""
    raw = os.environ.get("TRAVLAB_SCENES", "") if value is None else value
    return [Path(p).expanduser() for p in raw.split(os.pathsep) if p]


def resolve(spec: str, dirs: list[Path | str] | None = None) -> SceneRef:
    """Resolve a scene spec; dirs defaults to scene_dirs(). Raises SceneError with the known names."""
    spec = str(spec).strip()
    if not spec:
        raise SceneError("empty scene name")
    if _looks_like_path(spec):
        return _from_path(Path(spec).expanduser())
    builtin = _builtin(spec)
    if builtin is not None:
        return builtin
    dirs = scene_dirs() if dirs is None else [Path(d) for d in dirs]
    found = find_scene(spec, dirs)
    if found is not None:
        return found
    if (Path(spec) / "scene.xml").is_file():
        return _from_path(Path(spec))
    known = ", ".join(ref.name for ref in list_scenes(dirs, generate=False)) or "(none)"
    where = ", ".join(str(d) for d in dirs) if dirs else "nowhere: $TRAVLAB_SCENES is not set"
    raise SceneError(
        f"unknown scene {spec!r}. Known scenes: {known}. Looked for built-ins, then for "
        f"{spec}/scene.xml in the $TRAVLAB_SCENES directories ({where}) and in the working directory. "
        "A path to a Mitsuba XML file (ending in .xml) or to a folder holding scene.xml works too."
    )


def find_scene(name: str, dirs: list[Path | str] | None = None) -> SceneRef | None:
    """The first NAME/scene.xml in dirs (default: $TRAVLAB_SCENES), or None."""
    for d in scene_dirs() if dirs is None else map(Path, dirs):
        xml = d / name / "scene.xml"
        if xml.is_file():
            return _ref(name, xml, "TRAVLAB_SCENES", _manifest(d).get(name, {}))
    return None


def list_scenes(dirs: list[Path | str] | None = None, generate: bool = True) -> list[SceneRef]:
    """All known scenes: the built-ins at default size first, then each $TRAVLAB_SCENES folder once.

    With generate=True the built-ins are generated (or taken from the cache) so that their
    xml_path exists and their triangle count is exact; otherwise they point where they will be.
    """
    refs = [_builtin(name) if generate else _builtin_placeholder(name) for name in procedural.BUILTINS]
    seen = {r.name for r in refs}
    for d in scene_dirs() if dirs is None else map(Path, dirs):
        if not d.is_dir():
            continue
        for sub in sorted(p for p in d.iterdir() if (p / "scene.xml").is_file()):
            if sub.name not in seen:
                seen.add(sub.name)
                refs.append(_ref(sub.name, sub / "scene.xml", "TRAVLAB_SCENES", _manifest(d).get(sub.name, {})))
    return refs


def parse_size(text: str) -> int:
    """'50000', '50_000', '50k', '2M' -> an int triangle count."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([kKmM]?)\s*", text.replace("_", ""))
    if not m:
        raise SceneError(f"bad triangle count {text!r}: expected e.g. 50000, 50k or 2M")
    value = float(m.group(1)) * {"": 1, "k": 1e3, "m": 1e6}[m.group(2).lower()]
    return int(round(value))


def _looks_like_path(spec: str) -> bool:
    return "/" in spec or spec.endswith(".xml") or spec.startswith(("~", "."))


def _builtin(spec: str) -> SceneRef | None:
    name, _, size = spec.partition(":")
    if name not in procedural.BUILTINS:
        return None
    info = procedural.BUILTINS[name]
    target = parse_size(size) if size else info.default_triangles
    if not info.min_triangles <= target <= info.max_triangles:
        raise SceneError(
            f"{spec!r}: built-in {name!r} takes {info.min_triangles} to {info.max_triangles} triangles"
        )
    g = procedural.generate(name, target)
    label = name if target == info.default_triangles else f"{name}:{target}"
    return SceneRef(label, g.xml_path, g.ao_radius, g.triangles, "builtin", g.up, info.kind)


def _builtin_placeholder(name: str) -> SceneRef:
    info = procedural.BUILTINS[name]
    folder = procedural.cache_root() / f"{name}-{info.default_triangles}-v{procedural.GENERATOR_VERSION}"
    return SceneRef(name, folder / "scene.xml", info.ao_radius, None, "builtin", info.up, info.kind)


def _from_path(path: Path) -> SceneRef:
    if not path.exists():
        raise SceneError(f"scene path {path} does not exist")
    if path.is_dir():
        xml = path / "scene.xml"
        if not xml.is_file():
            raise SceneError(f"{path} is a directory without a scene.xml")
    else:
        xml = path
        if xml.suffix.lower() != ".xml":
            raise SceneError(f"{path} is not a Mitsuba scene: expected a .xml file or a folder holding scene.xml")
    xml = xml.resolve()
    name = xml.parent.name if xml.name == "scene.xml" else xml.stem
    facts = _sidecar(xml.parent)
    if not facts and xml.name == "scene.xml":
        facts = _manifest(xml.parent.parent).get(xml.parent.name, {})
    return _ref(name, xml, "path", facts)


def _ref(name: str, xml: Path, source: str, facts: dict) -> SceneRef:
    ao = facts.get("ao_radius")
    tris = facts.get("triangles")
    return SceneRef(
        name, Path(xml), None if ao is None else float(ao), None if tris is None else int(tris), source,
        facts.get("up"), facts.get("kind"),
    )


def _manifest(directory: Path) -> dict:
    """name -> facts from directory/scenes.json; {} if there is none. A broken manifest is an error."""
    path = directory / MANIFEST
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except ValueError as e:
        raise SceneError(f"{path}: not valid JSON ({e})") from None
    return {k: v for k, v in data.items() if not k.startswith("_") and isinstance(v, dict)}


def _sidecar(folder: Path) -> dict:
    """Facts that the generator writes beside a built-in's scene.xml (scene.json)."""
    path = folder / "scene.json"
    try:
        data = json.loads(path.read_text()) if path.is_file() else {}
    except ValueError:
        return {}
    return data if isinstance(data, dict) else {}
