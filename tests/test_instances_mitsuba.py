"""Scenes of Mitsuba shapegroups and instances (meshes and analytic shapes in the groups,
instances under scales, rotations, shears and mirrors, beside top-level meshes and an
emitting sphere) through the benchmark pipeline and the integrator: travlab's two-level
kernels find the same hits and primitives as Mitsuba's intersector (Embree's instancing)."""

from __future__ import annotations

import numpy as np
import pytest

mi = pytest.importorskip("mitsuba")

from travlab import plugin  # noqa: E402
from travlab.plugin.bench import BenchOptions, bench_scene  # noqa: E402
from travlab.scenes.search import SceneRef  # noqa: E402
from checks import ROOM_XML, check_bench_agreement, check_same_image, integrator_images, write_test_scene  # noqa: E402

plugin.use_variant("llvm_ad_rgb")

pytestmark = pytest.mark.usefixtures("forget_scenes")

CONFIGS = ("baseline", "baseline:triangle_test=moller_trumbore", "baseline:layout=cwbvh8:int_minmax=true",
           "baseline:layout=cwbvh8:triangle_test=watertight:loop=if_if", "baseline:loop=if_if:persistent=true")

GROUPS = """
    <shape type="shapegroup" id="tree">
        <shape type="cube"><transform name="to_world"><scale x="0.08" y="0.5" z="0.08"/></transform></shape>
        <shape type="sphere"><point name="center" x="0" y="0.8" z="0"/><float name="radius" value="0.4"/></shape>
        <shape type="cylinder"><point name="p0" x="0.3" y="0" z="0"/><point name="p1" x="0.3" y="0.6" z="0"/>
            <float name="radius" value="0.05"/></shape>
    </shape>
    <shape type="shapegroup" id="sign">
        <shape type="rectangle"><transform name="to_world"><scale x="0.3" y="0.2" z="1"/></transform></shape>
        <shape type="disk"><transform name="to_world"><scale value="0.15"/><translate z="0.01"/></transform></shape>
    </shape>
    <shape type="shapegroup" id="nothing"/>"""


def _instance(rng, i):
    group = ("tree", "tree", "sign", "nothing")[i % 4]
    c = rng.uniform(-3.5, 3.5, 3)
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    s = rng.uniform(0.5, 1.5, 3) * np.where(rng.random(3) < 0.1, -1, 1)        # a mirror now and then
    shear = ""
    if i % 5 == 0:
        k = rng.uniform(-0.4, 0.4)
        shear = f'<matrix value="1 {k} 0 0  0 1 0 0  0 0 1 0  0 0 0 1"/>'
    return (f'<shape type="instance" id="i{i}"><ref id="{group}"/><transform name="to_world">{shear}'
            f'<scale x="{s[0]}" y="{s[1]}" z="{s[2]}"/><rotate x="{ax[0]}" y="{ax[1]}" z="{ax[2]}" '
            f'angle="{rng.uniform(0, 360)}"/><translate x="{c[0]}" y="{c[1]}" z="{c[2]}"/></transform></shape>')


def write_scene(path, n, seed):
    rng = np.random.default_rng(seed)
    instances = "\n".join(_instance(rng, i) for i in range(n))
    return write_test_scene(path, "\n".join([GROUPS, instances, ROOM_XML]))


@pytest.mark.slow
def test_agreement_with_mitsuba_on_instanced_scenes(tmp_path):
    path = write_scene(tmp_path / "scene.xml", 120, 3)
    ref = SceneRef(name="instances", xml_path=path, ao_radius=1.0, triangles=None, source="test")
    rows = bench_scene(ref, BenchOptions(spp2=4, warmup=0, repeats=1, configs=CONFIGS, stats=False))
    check_bench_agreement(rows, CONFIGS)
    assert all(row["instances"] == 120 and row["instanced_primitives"] == 60 * 14 + 30 * 3 for row in rows)


@pytest.mark.parametrize("rays", ["primary", "ao", "diffuse"])
def test_integrator_renders_instances_as_mitsuba(tmp_path, rays):
    """The traversal integrator on an instanced scene: the same pixels hit, primitives and
    shading with travlab's kernels as with Mitsuba's intersector on the same rays."""
    ours, ref = integrator_images(mi.load_file(str(write_scene(tmp_path / "scene.xml", 24, 5))), rays)
    check_same_image(ours, ref, rays)
    assert (ours[..., 4] >= 13).mean() > 0.05               # a fair share of the pixels show instances
