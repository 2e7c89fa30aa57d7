"""Scene search (paths, folders, names, manifests, errors) and the built-in procedural hall."""

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from travlab import scenes
from travlab.scenes import procedural
from travlab.scenes.search import SceneError, find_scene, list_scenes, parse_size, resolve

MINI_XML = '<scene version="3.0.0"><shape type="sphere"/></scene>\n'


def _scene_folder(root, name):
    (root / name).mkdir(parents=True)
    xml = root / name / "scene.xml"
    xml.write_text(MINI_XML)
    return xml


@pytest.fixture
def scene_dirs(tmp_path, monkeypatch):
    """Two scene directories on $TRAVLAB_SCENES: a/ with a manifest (alpha, shared), b/ without (beta, shared)."""
    a, b = tmp_path / "a", tmp_path / "b"
    _scene_folder(a, "alpha")
    _scene_folder(a, "shared")
    _scene_folder(b, "beta")
    _scene_folder(b, "shared")
    manifest = {
        "_about": "test manifest",
        "alpha": {"triangles": 1234, "ao_radius": 2.5, "up": "y", "kind": "test"},
        "shared": {"triangles": 1, "ao_radius": 1.0},
    }
    (a / "scenes.json").write_text(json.dumps(manifest))
    monkeypatch.setenv("TRAVLAB_SCENES", f"{a}{os.pathsep}{b}")
    return a, b


@pytest.fixture
def mitsuba_variant():
    """Set a Mitsuba variant for one test and put the previous one back (other tests rely on theirs)."""
    import mitsuba as mi

    previous = mi.variant()

    def use(name):
        mi.set_variant(name)
        return mi

    yield use
    if previous is not None and mi.variant() != previous:
        mi.set_variant(previous)


# ---------------------------------------------------------------------------------------------
# search


def test_resolve_xml_file(tmp_path):
    xml = tmp_path / "my_scene.xml"
    xml.write_text(MINI_XML)
    ref = resolve(str(xml))
    assert ref.xml_path == xml.resolve()
    assert ref.name == "my_scene"
    assert ref.source == "path"
    assert ref.ao_radius is None and ref.triangles is None


def test_resolve_directory(tmp_path):
    xml = _scene_folder(tmp_path, "room")
    ref = resolve(str(tmp_path / "room"))
    assert ref.xml_path == xml.resolve()
    assert ref.name == "room"
    with pytest.raises(SceneError, match="without a scene.xml"):
        resolve(str(tmp_path))


def test_resolve_bad_paths(tmp_path):
    ply = tmp_path / "mesh.ply"
    ply.write_bytes(b"ply\n")
    with pytest.raises(SceneError, match=r"\.xml"):
        resolve(str(ply))
    with pytest.raises(SceneError, match="does not exist"):
        resolve(str(tmp_path / "missing.xml"))
    with pytest.raises(SceneError, match="empty"):
        resolve("  ")


def test_resolve_names_from_travlab_scenes(scene_dirs):
    a, b = scene_dirs
    alpha = resolve("alpha")
    assert alpha.xml_path == a / "alpha" / "scene.xml"
    assert (alpha.source, alpha.ao_radius, alpha.triangles, alpha.up) == ("TRAVLAB_SCENES", 2.5, 1234, "y")
    beta = resolve("beta")
    assert beta.xml_path == b / "beta" / "scene.xml"
    assert beta.ao_radius is None and beta.triangles is None
    assert resolve("shared").xml_path == a / "shared" / "scene.xml"  # first directory wins
    assert find_scene("nothing") is None


def test_path_inside_a_scenes_directory_uses_its_manifest(scene_dirs):
    a, _ = scene_dirs
    ref = resolve(str(a / "alpha" / "scene.xml"))
    assert (ref.source, ref.name, ref.ao_radius, ref.triangles) == ("path", "alpha", 2.5, 1234)


def test_list_scenes_builtins_first_each_name_once(scene_dirs):
    names = [r.name for r in list_scenes(generate=False)]
    assert names[0] == scenes.DEFAULT_SCENE == "hall"
    assert names == ["hall", "forest", "alpha", "shared", "beta"]


def test_unknown_name_lists_known_scenes_and_where_it_looked(scene_dirs):
    a, b = scene_dirs
    with pytest.raises(SceneError) as err:
        resolve("no_such_scene")
    msg = str(err.value)
    assert isinstance(err.value, ValueError)
    for word in ("no_such_scene", "hall", "alpha", "beta", str(a), str(b)):
        assert word in msg


def test_unknown_name_without_travlab_scenes(monkeypatch):
    monkeypatch.delenv("TRAVLAB_SCENES", raising=False)
    with pytest.raises(SceneError, match="not set"):
        resolve("no_such_scene")


def test_folder_in_working_directory(tmp_path, monkeypatch):
    monkeypatch.delenv("TRAVLAB_SCENES", raising=False)
    _scene_folder(tmp_path, "local")
    monkeypatch.chdir(tmp_path)
    assert resolve("local").xml_path == (tmp_path / "local" / "scene.xml").resolve()


def test_broken_manifest_is_an_error(scene_dirs):
    a, _ = scene_dirs
    (a / "scenes.json").write_text("{not json")
    with pytest.raises(SceneError, match="scenes.json"):
        resolve("alpha")


def test_parse_size():
    assert parse_size("50000") == 50_000
    assert parse_size("50_000") == 50_000
    assert parse_size("50k") == 50_000
    assert parse_size("1.5M") == 1_500_000
    with pytest.raises(SceneError):
        parse_size("many")


def test_builtin_size_suffix(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAVLAB_CACHE", str(tmp_path))
    ref = resolve("hall:40k")
    assert ref.name == "hall:40000" and ref.source == "builtin"
    assert ref.xml_path.is_file() and tmp_path in ref.xml_path.parents
    assert 40_000 <= ref.triangles < 41_000
    assert ref.ao_radius == procedural.BUILTINS["hall"].ao_radius
    with pytest.raises(SceneError, match="triangles"):
        resolve("hall:10")


def test_shared_scene_fixture_skips_or_fails(shared_scene, monkeypatch):
    monkeypatch.delenv("TRAVLAB_REQUIRE_SCENES", raising=False)
    with pytest.raises(pytest.skip.Exception):
        shared_scene("no_such_benchmark_scene")
    monkeypatch.setenv("TRAVLAB_REQUIRE_SCENES", "1")
    with pytest.raises(pytest.fail.Exception):
        shared_scene("no_such_benchmark_scene")


@pytest.mark.parametrize("name", ["sibenik", "crytek_sponza"])
def test_benchmark_scenes_resolve_with_manifest(shared_scene, name):
    ref = shared_scene(name)
    assert ref.xml_path.is_file()
    assert ref.ao_radius is not None and ref.ao_radius > 0
    assert ref.triangles is not None and ref.triangles > 50_000
    assert resolve(name) == ref


# ---------------------------------------------------------------------------------------------
# the procedural hall


@pytest.fixture(scope="session")
def hall():
    """The default hall, generated once into the test cache."""
    return procedural.generate("hall")


def _read_ply(path):
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    nv = int(next(line for line in header if line.startswith("element vertex")).split()[-1])
    nf = int(next(line for line in header if line.startswith("element face")).split()[-1])
    V = np.frombuffer(data, "<f4", nv * 3, end).reshape(nv, 3)
    rec = np.frombuffer(data, [("n", "u1"), ("i", "<u4", (3,))], nf, end + 12 * nv)
    assert end + 12 * nv + 13 * nf == len(data)
    return header, V, rec


@pytest.mark.slow
def test_generation_is_deterministic(tmp_path):
    first = procedural.generate("hall", cache_dir=tmp_path / "one")
    second = procedural.generate("hall", cache_dir=tmp_path / "two")
    for rel in ("scene.xml", "scene.json", "meshes/hall.ply"):
        assert (first.xml_path.parent / rel).read_bytes() == (second.xml_path.parent / rel).read_bytes(), rel


def test_default_hall_size(hall):
    info = procedural.BUILTINS["hall"]
    assert hall.triangles >= 100_000
    assert info.default_triangles <= hall.triangles <= 1.02 * info.default_triangles
    assert hall.xml_path.parent.name == f"hall-{info.default_triangles}-v{procedural.GENERATOR_VERSION}"


@pytest.mark.slow
@pytest.mark.parametrize("target", [30_000, 80_000, 400_000])
def test_size_parameter_scales_the_mesh(target):
    mesh = procedural.build_hall(target)
    assert target <= len(mesh.faces) <= 1.02 * target
    assert mesh.faces.max() < len(mesh.vertices)
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    assert np.all(hi - lo > [50, 20, 15])  # the same room at every size


def test_size_out_of_range():
    with pytest.raises(ValueError, match="triangles"):
        procedural.build_hall(1000)
    with pytest.raises(ValueError, match="built-in"):
        procedural.generate("no_such_builtin")


def test_triangles_are_not_degenerate(hall):
    _, V, rec = _read_ply(hall.xml_path.parent / "meshes" / "hall.ply")
    P = V.astype(np.float64)[rec["i"]]
    area = 0.5 * np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
    assert area.min() > 0
    assert area.max() / np.median(area) > 1e4  # large and small triangles side by side


def test_cache_reuse_and_atomic_files(hall):
    folder = hall.xml_path.parent
    stamps = {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}
    again = procedural.generate("hall")
    assert again == hall
    assert {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()} == stamps
    assert not [p for p in folder.rglob("*") if p.name.endswith(".tmp")]


def test_cache_location_follows_travlab_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAVLAB_CACHE", str(tmp_path))
    assert procedural.cache_root() == tmp_path / "scenes"
    monkeypatch.delenv("TRAVLAB_CACHE")
    assert procedural.cache_root() == Path.home() / ".cache" / "travlab" / "scenes"


def test_ply_format(hall):
    header, V, rec = _read_ply(hall.xml_path.parent / "meshes" / "hall.ply")
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    body = [line for line in header if not line.startswith("comment")]
    assert body[2:] == [
        f"element vertex {len(V)}", "property float x", "property float y", "property float z",
        f"element face {len(rec)}", "property list uchar uint vertex_indices", "end_header",
    ]
    assert len(rec) == hall.triangles
    assert np.all(rec["n"] == 3)
    assert rec["i"].min() >= 0 and rec["i"].max() < len(V)
    assert np.isfinite(V).all()


def test_metadata(hall):
    facts = json.loads((hall.xml_path.parent / "scene.json").read_text())
    assert facts["triangles"] == hall.triangles
    assert facts["ao_radius"] == hall.ao_radius == 5.0
    assert facts["up"] == hall.up == "z"
    ref = resolve("hall")
    assert (ref.xml_path, ref.triangles, ref.ao_radius, ref.up) == (hall.xml_path, hall.triangles, 5.0, "z")
    assert resolve(str(hall.xml_path)).triangles == hall.triangles  # the sidecar serves path lookups too


def test_mitsuba_loads_the_hall(hall, mitsuba_variant):
    mi = mitsuba_variant("scalar_rgb")
    scene = mi.load_file(str(hall.xml_path))
    meshes = [s for s in scene.shapes() if s.is_mesh()]
    assert len(meshes) == 1
    assert meshes[0].face_count() == hall.triangles
    bbox = scene.bbox()
    lo, hi = np.array(bbox.min), np.array(bbox.max)
    assert np.isfinite(lo).all() and np.isfinite(hi).all()
    sensor = scene.sensors()[0]
    assert tuple(sensor.film().size()) == (1024, 768)
    eye = np.array(sensor.world_transform() @ mi.Point3f(0, 0, 0))
    assert np.all(eye > lo) and np.all(eye < hi)


def test_camera_looks_into_the_interior(hall, mitsuba_variant):
    """Nearly all primary rays hit, none very close (the camera is not inside an object)."""
    mi = mitsuba_variant("llvm_ad_rgb")
    import drjit as dr

    w, h = 128, 96
    scene = mi.load_file(str(hall.xml_path), resx=w, resy=h)
    sensor = scene.sensors()[0]
    idx = dr.arange(mi.UInt32, w * h)
    pixel = mi.Point2f(mi.Float(idx % w), mi.Float(idx // w))
    ray, _ = sensor.sample_ray(0.0, 0.5, (pixel + 0.5) / mi.Point2f(w, h), mi.Point2f(0.5))
    si = scene.ray_intersect(ray)
    hit = np.array(si.is_valid())
    t = np.array(si.t)[hit]
    assert hit.mean() >= 0.98
    assert t.min() > 1.0
    assert np.median(t) > 5.0
    assert math.isfinite(t.max())


def test_hall_sizes_up_to_50m_and_the_memory_check(monkeypatch, tmp_path):
    assert procedural.BUILTINS["hall"].max_triangles == 50_000_000
    with pytest.raises(ValueError, match="takes 30000 to 50000000 triangles"):
        resolve("hall:60M")
    monkeypatch.setenv("TRAVLAB_MEMORY_LIMIT", "1G")
    from travlab.drjit_kernels.memory import InsufficientMemoryError
    with pytest.raises(InsufficientMemoryError, match="generating the hall with 50,000,000 triangles needs about"):
        procedural.generate("hall", 50_000_000, cache_dir=tmp_path)
    assert not any(tmp_path.iterdir())
