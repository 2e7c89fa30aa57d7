"""Scene -> triangles, and bad scene input: clear errors, no crash; no triangles, no hits."""

import numpy as np
import pytest

mi = pytest.importorskip("mitsuba")

from travlab import plugin  # noqa: E402
from travlab.plugin.bench import BenchOptions, bench_scene  # noqa: E402
from travlab.plugin.scene_triangles import SceneError, load_scene, scene_triangles  # noqa: E402
from travlab.scenes.search import SceneRef  # noqa: E402

plugin.use_variant("llvm_ad_rgb")

SENSOR = """<sensor type="perspective"><float name="fov" value="45"/>
  <transform name="to_world"><lookat origin="0,0,5" target="0,0,0" up="0,1,0"/></transform>
  <film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="24"/></film>
</sensor>"""


def write(tmp_path, body, name="scene.xml"):
    p = tmp_path / name
    p.write_text(f'<scene version="3.0.0">{SENSOR}{body}</scene>')
    return p


def test_mesh_shapes_and_id_table(tmp_path):
    scene = mi.load_string(f"""<scene version="3.0.0">{SENSOR}
        <shape type="cube"><transform name="to_world"><translate x="2"/></transform></shape>
        <shape type="rectangle"/></scene>""")
    soup = scene_triangles(scene)
    assert soup.n_triangles == 12 + 2
    assert soup.vertices.dtype == np.float32 and soup.faces.dtype == np.uint32
    assert soup.vertices[:, 0].max() == pytest.approx(3.0)     # world space: the cube moved
    # every Mitsuba (shape, prim) maps into [0, n) and the ranges do not overlap
    starts = sorted((first, count) for _, first, count in soup.shapes)
    assert starts[0][0] == 0 and starts[1][0] == starts[0][1]


def test_in_memory_mesh():
    m = mi.Mesh("tri", 3, 1)
    params = mi.traverse(m)
    params["vertex_positions"] = mi.Float([0, 0, 0, 1, 0, 0, 0, 1, 0])
    params["faces"] = mi.UInt32([0, 1, 2])
    params.update()
    scene = mi.load_dict({"type": "scene", "m": m})
    soup = scene_triangles(scene)
    assert soup.n_triangles == 1


def curve_file(tmp_path):
    """A linear curve of three control points (Mitsuba's curve text format: x y z radius)."""
    path = tmp_path / "curve.txt"
    path.write_text("0 0 0 0.1\n0 1 0 0.1\n1 1 0 0.1\n")
    return path


def test_unsupported_shape_is_an_error_unless_skipped(tmp_path):
    curve = f'<shape type="linearcurve" id="hair"><string name="filename" value="{curve_file(tmp_path)}"/></shape>'
    scene = mi.load_string(f"""<scene version="3.0.0">{SENSOR}{curve}
        <shape type="sphere" id="ball"/><shape type="rectangle"/></scene>""")
    with pytest.raises(SceneError, match="LinearCurve 'hair'"):
        scene_triangles(scene)
    soup = scene_triangles(scene, skip_unsupported=True)
    assert soup.n_triangles == 2 and soup.skipped == ["LinearCurve 'hair'"]
    assert soup.n_primitives == 3 and soup.analytic is not None      # the sphere stays
    # Mitsuba's comparison scene must not see the curve either
    assert sorted(s.class_name() for s in soup.scene.shapes()) == ["Rectangle", "Sphere"]


def test_instances_of_a_group_with_an_unsupported_shape(tmp_path):
    """A curve inside a shapegroup: an error naming the group and the curve, or with
    skip_unsupported that group's instances left out of both intersectors (the other
    group's instance stays)."""
    curve = f'<shape type="linearcurve" id="hair"><string name="filename" value="{curve_file(tmp_path)}"/></shape>'
    scene = mi.load_string(f"""<scene version="3.0.0">{SENSOR}
        <shape type="shapegroup" id="bad"><shape type="cube"/>{curve}</shape>
        <shape type="shapegroup" id="good"><shape type="cube"/><shape type="sphere"/></shape>
        <shape type="instance" id="a"><ref id="bad"/></shape>
        <shape type="instance" id="b"><ref id="good"/><transform name="to_world"><translate x="3"/></transform></shape>
        <shape type="rectangle"/></scene>""")
    with pytest.raises(SceneError, match="shapegroup 'bad'.*LinearCurve 'hair'"):
        scene_triangles(scene)
    soup = scene_triangles(scene, skip_unsupported=True)
    assert soup.skipped == ["Instance 'a'"]
    assert len(soup.instances) == 1 and soup.n_instanced == 12 + 1
    assert sorted(s.class_name() for s in soup.scene.shapes()) == ["Instance", "Rectangle"]


def test_instances_map_mitsuba_ids():
    """Two groups (meshes and analytic shapes, in Mitsuba's child order), instanced three
    times: travlab's global ids of Mitsuba's (instance, shape index, primitive) hits are
    those of the flattened scene (top-level primitives first, then each instance's)."""
    T = mi.ScalarTransform4f
    scene = mi.load_dict({"type": "scene",
                          "g1": {"type": "shapegroup", "a": {"type": "sphere", "center": [0, 0, 3]},
                                 "b": {"type": "cube"}, "c": {"type": "rectangle"}},
                          "g2": {"type": "shapegroup", "a": {"type": "disk"}},
                          "i1": {"type": "instance", "shape": {"type": "ref", "id": "g1"}},
                          "i2": {"type": "instance", "shape": {"type": "ref", "id": "g2"},
                                 "to_world": T().translate([10, 0, 0])},
                          "i3": {"type": "instance", "shape": {"type": "ref", "id": "g1"},
                                 "to_world": T().translate([0, 10, 0]).scale(2)},
                          "top": {"type": "rectangle", "to_world": T().translate([0, 0, -20])}})
    soup = scene_triangles(scene)
    assert soup.n_primitives == 2 and len(soup.instances) == 3 and soup.n_instanced == 15 + 1 + 15
    # rays down -z onto: i1's sphere, i1's cube top, i3's sphere, i2's disk, the top rectangle
    ray = mi.Ray3f(mi.Point3f([0, 0.5, 0, 10, 0.5], [0, 0.5, 10, 0, 0], [10, 1.5, 20, 1, -10]), mi.Vector3f(0, 0, -1))
    pi = scene.ray_intersect_preliminary(ray)
    ids = np.array(soup.global_ids(pi.shape, pi.prim_index, pi.instance, pi.shape_index)).tolist()
    # g1's children: the cube's 12 triangles, the rectangle's 2, then the sphere (analytic last)
    i1, i2, i3 = soup.instances.bases(soup.n_primitives)
    assert ids[0] == i1 + 14 and ids[2] == i3 + 14 and ids[3] == i2
    assert i1 <= ids[1] < i1 + 12 and ids[4] in (0, 1)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(SceneError, match="not found"):
        load_scene(tmp_path / "nope.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<scene version='3.0.0'><shape type='ply'>")
    with pytest.raises(SceneError, match="bad.xml"):
        load_scene(bad)
    missing_ply = write(tmp_path, '<shape type="ply"><string name="filename" value="gone.ply"/></shape>', "m.xml")
    with pytest.raises(SceneError, match="m.xml"):
        load_scene(missing_ply)


def test_scene_without_triangles_benchmarks_as_all_misses(tmp_path):
    path = write(tmp_path, '<emitter type="constant"/>')
    ref = SceneRef(name="empty", xml_path=path, ao_radius=1.0, triangles=0, source="path")
    rows = bench_scene(ref, BenchOptions(spp2=2, warmup=0, repeats=1))
    prim = [r for r in rows if r["ray_type"] == "primary"][0]
    assert prim["triangles"] == 0 and prim["hits"] == 0 and prim["mitsuba_hits"] == 0
    assert prim["hit_agreement"] == 1.0
    assert {r["ray_type"] for r in rows} == {"primary", "ao", "diffuse"}
    assert all(r["rays"] == 0 for r in rows if r["ray_type"] != "primary")


def test_obj_and_ply_files(tmp_path):
    (tmp_path / "quad.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n")
    m = mi.load_dict({"type": "obj", "filename": str(tmp_path / "quad.obj")})
    m.write_ply(str(tmp_path / "quad.ply"))
    path = write(tmp_path, '<shape type="obj"><string name="filename" value="quad.obj"/></shape>'
                           '<shape type="ply"><string name="filename" value="quad.ply"/>'
                           '<transform name="to_world"><translate z="1"/></transform></shape>')
    soup = scene_triangles(str(path))
    assert soup.n_triangles == 4
    assert sorted(set(np.round(soup.vertices[:, 2], 6))) == [0.0, 1.0]


def _mesh_with_nan(name="bad"):
    """Two triangles in front of the camera and one with a NaN vertex."""
    m = mi.Mesh(name, 9, 3)
    params = mi.traverse(m)
    nan = float("nan")
    params["vertex_positions"] = mi.Float([-2, -2, 0, 2, -2, 0, 2, 2, 0,
                                           -2, -2, 0, 2, 2, 0, -2, 2, 0,
                                           nan, 0, 0, 1, 1, 0, 0, 1, 1])
    params["faces"] = mi.UInt32(list(range(9)))
    params.update()
    return m


def test_nonfinite_vertices_are_an_error_naming_the_shape_unless_dropped(tmp_path):
    scene = mi.load_dict({"type": "scene", "bad": _mesh_with_nan()})
    with pytest.raises(SceneError, match=r"NaN or infinite vertex coordinates in 1 shape\(s\): "
                                         r"\w+ 'bad' \(1 of 3\).*--drop-nonfinite"):
        scene_triangles(scene)
    soup = scene_triangles(scene, drop_nonfinite=True)
    assert soup.n_triangles == 3 and soup.nonfinite == [soup.nonfinite[0]] and "bad" in soup.nonfinite[0]

    # From a file, Mitsuba's own loader already refuses such a mesh, naming the file.
    _mesh_with_nan().write_ply(str(tmp_path / "bad.ply"))
    path = write(tmp_path, '<shape type="ply" id="bad"><string name="filename" value="bad.ply"/></shape>')
    with pytest.raises(SceneError, match=r"scene.xml.*bad.ply"):
        load_scene(path)


def test_nonfinite_triangles_dropped_render_like_mitsuba():
    """An in-memory scene (where Mitsuba does not check) rendered with drop_nonfinite: the
    NaN triangle is out of travlab's tree; every pixel agrees with Mitsuba's intersector."""
    sensor = {"type": "perspective", "to_world": mi.ScalarTransform4f().look_at([0, 0, 5], [0, 0, 0], [0, 1, 0]),
              "film": {"type": "hdrfilm", "width": 16, "height": 12}}
    scene = mi.load_dict({"type": "scene", "bad": _mesh_with_nan(), "sensor": sensor})
    from travlab.plugin.pipeline import prepared_scene
    with pytest.raises(SceneError, match="drop-nonfinite"):
        prepared_scene(scene)
    props = {"type": "traversal", "rays": "primary", "drop_nonfinite": True}
    ours = np.array(mi.render(scene, integrator=mi.load_dict(props)))
    ref = np.array(mi.render(scene, integrator=mi.load_dict({**props, "reference": True})))
    assert np.array_equal(ours[..., 4] > 0, ref[..., 4] > 0) and (ours[..., 4] > 0).mean() > 0.3


def test_rounded_face_indices_signature():
    """The float32-rounding signature: every reference above 2^24 even and a float32 value,
    in a mesh with more than 2^24 vertices; anything else is a real mesh."""
    from travlab.plugin.scene_triangles import FLOAT32_EXACT as E, rounded_face_indices
    rng = np.random.default_rng(0)
    low = rng.integers(0, E, (100, 3)).astype(np.uint32)
    even = (E + 2 * rng.integers(0, 1000, (40, 3))).astype(np.uint32)
    faces = np.concatenate([low, even])
    assert rounded_face_indices(faces, E + 4000) == 40
    assert rounded_face_indices(faces, E) == 0                     # 2^24 vertices: all exact
    assert rounded_face_indices(low, E + 4000) == 0
    odd = faces.copy()
    odd[-1, 0] += 1                                                 # one odd reference: a real mesh
    assert rounded_face_indices(odd, E + 4000) == 0
    above = faces.copy()
    above[-1, 0] = 2 * E + 2                                        # not a float32 value (spacing 4)
    assert rounded_face_indices(above, 2 * E + 10) == 0
    assert rounded_face_indices(even[:5], E + 4000) == 0            # too few references to tell


@pytest.mark.slow
def test_signed_ply_indices_above_2_24_are_refused_and_unsigned_ones_load_exactly(tmp_path):
    """Mitsuba reads a PLY's signed vertex indices through float32: a mesh of more than 2^24
    vertices loses its odd indices above 2^24. travlab refuses such a mesh, naming it and the
    fix; the generator's unsigned indices load exactly."""
    from travlab.scenes.procedural import write_ply
    nv = (1 << 24) + 4096
    v = np.zeros((nv, 3), np.float32)
    v[:, 0] = np.arange(nv, dtype=np.float32) % 4096
    v[:, 1] = np.arange(nv) // 4096
    v[:, 2] = np.arange(nv) % 3
    first = (1 << 24) + 3 * np.arange(1000)
    faces = np.stack([first, first + 1, first + 2], axis=1).astype(np.uint32)
    write_ply(tmp_path / "big.ply", v, faces)
    del v
    shape = '<shape type="ply" id="big"><string name="filename" value="{}"/></shape>'
    soup = scene_triangles(load_scene(write(tmp_path, shape.format("big.ply"))))
    assert np.array_equal(soup.faces, faces)

    data = (tmp_path / "big.ply").read_bytes()
    signed = data.replace(b"uchar uint vertex_indices", b"uchar int vertex_indices", 1)
    (tmp_path / "signed.ply").write_bytes(signed)
    del data, signed
    scene = load_scene(write(tmp_path, shape.format("signed.ply"), "signed.xml"))
    with pytest.raises(SceneError, match=r"'big': 1,000 of its 1,000 triangles .* float32.*uint vertex_indices"):
        scene_triangles(scene)
