"""Scenes of Mitsuba's analytic shape plugins (sphere, disk, cylinder), alone and mixed with
meshes and an emitting sphere, through the benchmark pipeline: travlab's kernels find the
same hits and the same primitives as Mitsuba's intersector on primary, AO and diffuse rays,
with both layouts and every triangle test."""

from __future__ import annotations

import numpy as np
import pytest

mi = pytest.importorskip("mitsuba")

from travlab import plugin  # noqa: E402
from travlab.plugin.bench import BenchOptions, bench_scene  # noqa: E402
from travlab.scenes.search import SceneRef  # noqa: E402
from checks import ROOM_XML, check_bench_agreement, check_same_image, integrator_images, write_test_scene  # noqa: E402

plugin.use_variant("llvm_ad_rgb")

CONFIGS = ("baseline", "baseline:triangle_test=moller_trumbore", "baseline:layout=cwbvh8:int_minmax=true",
           "baseline:layout=cwbvh8:triangle_test=watertight:loop=if_if", "kepler:persistent=true")


def _shape_xml(rng, kind, i):
    c = rng.uniform(-3, 3, 3)
    if kind == "sphere":
        return (f'<shape type="sphere" id="s{i}"><point name="center" x="{c[0]}" y="{c[1]}" z="{c[2]}"/>'
                f'<float name="radius" value="{rng.uniform(0.1, 0.6)}"/></shape>')
    if kind == "cylinder":
        p1 = c + rng.normal(0, 1, 3)
        return (f'<shape type="cylinder" id="c{i}"><point name="p0" x="{c[0]}" y="{c[1]}" z="{c[2]}"/>'
                f'<point name="p1" x="{p1[0]}" y="{p1[1]}" z="{p1[2]}"/>'
                f'<float name="radius" value="{rng.uniform(0.05, 0.4)}"/></shape>')
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)     # Mitsuba's <rotate> does not normalise its axis (it would shear)
    return (f'<shape type="disk" id="d{i}"><transform name="to_world">'
            f'<scale x="{rng.uniform(0.2, 0.8)}" y="{rng.uniform(0.2, 0.8)}" z="1"/>'
            f'<rotate x="{ax[0]}" y="{ax[1]}" z="{ax[2]}" angle="{rng.uniform(0, 180)}"/>'
            f'<translate x="{c[0]}" y="{c[1]}" z="{c[2]}"/></transform></shape>')


def write_scene(path, kinds, n, seed, meshes):
    rng = np.random.default_rng(seed)
    shapes = [_shape_xml(rng, kinds[i % len(kinds)], i) for i in range(n)]
    if meshes:      # a room around them, a cube, and an emitting sphere
        shapes += [ROOM_XML, '<shape type="cube" id="box"><transform name="to_world"><scale value="0.7"/>'
                             '<translate x="1" y="-2" z="1"/></transform></shape>']
    return write_test_scene(path, "\n".join(shapes))


@pytest.mark.slow
@pytest.mark.parametrize("kinds, meshes", [(("sphere",), False), (("disk",), False), (("cylinder",), False),
                                           (("sphere", "disk", "cylinder"), True)],
                         ids=["spheres", "disks", "cylinders", "mixed"])
def test_agreement_with_mitsuba(tmp_path, kinds, meshes):
    path = write_scene(tmp_path / "scene.xml", kinds, 150, len(kinds) + meshes, meshes)
    ref = SceneRef(name="-".join(kinds), xml_path=path, ao_radius=1.0, triangles=None, source="test")
    rows = bench_scene(ref, BenchOptions(spp2=4, warmup=0, repeats=1, configs=CONFIGS, stats=False))
    check_bench_agreement(rows, CONFIGS)
    assert all(row["analytic_primitives"] == 150 + (1 if meshes else 0) for row in rows)


@pytest.mark.parametrize("rays", ["primary", "ao", "diffuse"])
def test_integrator_renders_analytic_shapes_as_mitsuba(tmp_path, rays):
    """The traversal integrator on a scene of spheres, disks, cylinders and meshes: the same
    image with travlab's kernels as with Mitsuba's intersector on the same rays."""
    path = write_scene(tmp_path / "scene.xml", ("sphere", "disk", "cylinder"), 30, 7, True)
    ours, ref = integrator_images(mi.load_file(str(path)), rays)
    check_same_image(ours, ref, rays)
