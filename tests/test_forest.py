"""The built-in "forest" (scenes/forest.py): its size parameter is the flattened scene's
triangle count, reached from few unique triangles; Mitsuba loads it as instances of
shapegroups, and travlab traces it as a two-level scene with Mitsuba's hits."""

from __future__ import annotations

import json

import numpy as np
import pytest

from travlab.scenes import forest, procedural
from travlab.scenes.search import resolve
from checks import check_bench_agreement

SMALL = 2_000_000

pytestmark = pytest.mark.usefixtures("forget_scenes")


@pytest.mark.parametrize("target", [SMALL, 120_000_000])
def test_size_is_the_instanced_triangle_count(target):
    f = forest.build_forest(target)
    assert 0.97 * target <= f.instanced_triangles <= 1.03 * target
    assert f.unique_triangles < 2_000_000 and f.unique_triangles * 100 < f.instanced_triangles
    assert 0.97 * (forest.TREES + forest.BUSHES + forest.ROCKS) <= len(f.instances) <= forest.TREES + forest.BUSHES + forest.ROCKS
    eye = np.array(f.camera_origin[:2])
    assert min(np.linalg.norm(m[:2, 3] - eye) for _, m in f.instances) > forest.CLEARING   # a clear view
    for v, faces in [f.terrain, *f.groups.values()]:
        assert faces.max() < len(v) and np.isfinite(v).all()
        p = v.astype(np.float64)[faces]
        assert (np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1) > 0).all()


def test_the_default_is_heavily_instanced():
    info = procedural.BUILTINS["forest"]
    f = forest.build_forest(info.default_triangles)
    assert f.instanced_triangles > 100_000_000 and f.unique_triangles < 2_000_000


def test_generation_is_deterministic_and_complete(tmp_path):
    one = procedural.generate("forest", SMALL, cache_dir=tmp_path / "one")
    two = procedural.generate("forest", SMALL, cache_dir=tmp_path / "two")
    files = sorted(p.relative_to(one.xml_path.parent) for p in one.xml_path.parent.rglob("*") if p.is_file())
    assert [str(p) for p in files] == ["meshes/broadleaf.ply", "meshes/bush.ply", "meshes/conifer.ply",
                                        "meshes/poplar.ply", "meshes/rock.ply", "meshes/terrain.ply",
                                        "scene.json", "scene.xml"]
    for rel in files:
        assert (one.xml_path.parent / rel).read_bytes() == (two.xml_path.parent / rel).read_bytes(), rel
    facts = json.loads((one.xml_path.parent / "scene.json").read_text())
    assert facts["triangles"] == one.triangles and 4850 <= facts["instances"] <= 5000
    assert facts["unique_triangles"] * 100 < facts["triangles"]


def test_mitsuba_loads_it_as_instances():
    from travlab import plugin
    mi = pytest.importorskip("mitsuba")
    plugin.use_variant("llvm_ad_rgb")
    ref = resolve("forest:2M")
    scene = mi.load_file(str(ref.xml_path))
    kinds = [s.class_name() for s in scene.shapes()]
    n = json.loads((ref.xml_path.parent / "scene.json").read_text())["instances"]
    assert kinds.count("Instance") == n and len(kinds) == n + 1
    from travlab.plugin.scene_triangles import scene_triangles
    soup = scene_triangles(scene)
    assert soup.n_triangles + soup.n_instanced == ref.triangles
    assert len(soup.instances.groups) == 5


@pytest.mark.slow
def test_bench_agrees_with_mitsuba_on_the_forest():
    from travlab.plugin.bench import BenchOptions, bench_scene
    from travlab import plugin
    plugin.use_variant("llvm_ad_rgb")
    rows = bench_scene(resolve("forest:2M"), BenchOptions(spp2=4, warmup=0, repeats=1, resolution=(160, 120),
                                                          configs=("baseline", "baseline:layout=cwbvh8")))
    check_bench_agreement(rows, ("baseline", "baseline:layout=cwbvh8"), min_hits=5000)
    assert all(row["instances"] >= 4850 and row["triangles"] + row["instanced_primitives"] >= 0.97 * SMALL
               for row in rows)
