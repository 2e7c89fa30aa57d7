"""The Mitsuba integrator "traversal": loading (XML, dict), properties and their errors, images
and AOVs, agreement with Mitsuba's intersector, EXR/PNG/heat-map output, empty scenes."""

from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

mi.set_variant("llvm_ad_rgb")

from travlab import plugin  # noqa: E402  (registers "traversal" for the variant)
from travlab.plugin import cli, image_io, integrator  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "scenes" / "example_traversal.xml"

SCENE_XML = """<scene version="3.0.0">
    <integrator type="traversal">{props}</integrator>
    <sensor type="perspective">
        <transform name="to_world"><lookat origin="3, 2, 4" target="0, 0, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm">
            <integer name="width" value="24"/><integer name="height" value="18"/>
        </film>
    </sensor>
    <shape type="cube"/>
    <shape type="rectangle">
        <transform name="to_world"><scale value="4"/><rotate x="1" angle="-90"/><translate y="-1"/></transform>
    </shape>
    <emitter type="constant"/>
</scene>"""


def small_scene(props: str = ""):
    return mi.load_string(SCENE_XML.format(props=props))


def small_scene_dict():
    return {"type": "scene",
            "sensor": {"type": "perspective",
                       "to_world": mi.ScalarTransform4f().look_at([3, 2, 4], [0, 0, 0], [0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": 24, "height": 18}},
            "cube": {"type": "cube"}}


def load_integrator(**props):
    return mi.load_dict({"type": "traversal", **props})


def render(scene, **props):
    integ = load_integrator(**props)
    return np.array(mi.render(scene, integrator=integ)), integ


# -- loading ------------------------------------------------------------------------------

def test_xml_string_renders_ao_with_aovs():
    scene = small_scene('<string name="rays" value="ao"/><integer name="samples" value="4"/>'
                        '<string name="config" value="kepler"/><float name="ao_radius" value="1"/>')
    img = np.array(mi.render(scene, spp=1))
    assert img.shape == (18, 24, 5)
    names = [f.name for f in scene.sensors()[0].film().bitmap().struct_()]
    assert names == list(integrator.channel_names())
    hit = img[..., 4] >= 0
    assert hit.mean() > 0.5 and not hit.all()
    assert np.all((img[..., :3] >= 0) & (img[..., :3] <= 1))
    assert np.all(img[~hit, :4] == 0)
    assert np.all(img[hit, 3] > 0)
    assert 0.2 < img[hit, 0].mean() < 1.0


def test_load_dict_and_spp():
    scene = mi.load_dict({**small_scene_dict(), "integrator": {"type": "traversal", "rays": "primary"}})
    one = np.array(mi.render(scene, spp=1))
    four = np.array(mi.render(scene, spp=4))
    assert one.shape == four.shape == (18, 24, 5)
    assert np.array_equal(one[..., 4], four[..., 4])      # AOVs: the pixel-centre sample
    assert 0 < np.abs(one[..., 0] - four[..., 0]).max() <= 1   # jittered samples at the edges


def _xml_property(name, value):
    kind = {bool: "boolean", int: "integer", float: "float", str: "string"}[type(value)]
    text = str(value).lower() if isinstance(value, bool) else str(value)
    return f'<{kind} name="{name}" value="{text}"/>'


def test_every_property_parses_from_xml():
    flags = plugin.dk.resolve_config("kepler", triangle_test="watertight", stack_size=48).flags()
    own = {"rays": "diffuse", "config": "fermi", "ao_radius": 2, "samples": 3, "reference": False,
           "stats": True, "sort": True, "skip_unsupported": True, "builder": "sweep",
           "drop_nonfinite": True}
    assert set(own) | set(flags) == set(integrator.PROPERTIES)
    integ = small_scene("".join(_xml_property(k, v) for k, v in {**own, **flags}.items())).integrator()
    assert integ.config == plugin.dk.TraversalConfig(**flags)
    assert (integ.rays, integ.ao_radius, integ.samples) == ("diffuse", 2.0, 3)
    assert (integ.reference, integ.stats, integ.sort, integ.skip_unsupported) == (False, True, True, True)
    assert integ.builder == "sweep" and integ.drop_nonfinite is True
    assert integ.aov_names() == list(integrator.AOVS + integrator.STATS_AOVS)
    assert "TraversalIntegrator" in str(integ)


def test_config_spec_and_defaults():
    integ = load_integrator(config="kepler:postpone=0")
    assert integ.config == plugin.dk.resolve_config("kepler", postpone=0)
    integ = load_integrator()
    assert (integ.rays, integ.samples, integ.ao_radius, integ.reference, integ.stats) == \
        ("primary", 32, None, False, False)


@pytest.mark.parametrize("props, fragments", [
    ({"rays": "shadow"}, ["'rays'", "primary, ao, diffuse"]),
    ({"rays": 3}, ["'rays'", "must be a string"]),
    ({"samples": 0}, ["'samples'", ">= 1"]),
    ({"samples": "many"}, ["'samples'", "must be an integer"]),
    ({"ao_radius": -1.0}, ["'ao_radius'", "> 0"]),
    ({"config": "volta"}, ["'config'", "kepler"]),
    ({"loop": "for_for"}, ["'loop'", "while_while, if_if"]),
    ({"postpone": 5}, ["'postpone'", "0, 1, 2"]),
    ({"int_minmax": "yes"}, ["'int_minmax'", "must be a boolean"]),
    ({"fetch_threshold": 1.5}, ["fetch_threshold"]),
    ({"stack_size": 1}, ["stack_size", "2 to 1024"]),
    ({"loop": "if_if", "postpone": 1}, ["postpone", "while_while"]),
    ({"colour": "red"}, ["unknown property 'colour'", "valid properties", "ao_radius"]),
    ({"stats": True, "reference": True}, ["'stats'", "'reference'"]),
])
def test_bad_properties_name_the_property(props, fragments):
    with pytest.raises(RuntimeError) as e:
        load_integrator(**props)
    for fragment in fragments:
        assert fragment in str(e.value)


def test_bad_property_in_xml():
    with pytest.raises(RuntimeError, match=r"'triangle_test' = 'plucker' is invalid; valid values: auto, woop"):
        small_scene('<string name="triangle_test" value="plucker"/>')


def test_register_again_and_per_variant_class():
    plugin.register()
    assert plugin.use_variant() == "llvm_ad_rgb"
    assert integrator.integrator_class() is integrator.integrator_class()
    assert isinstance(load_integrator(), mi.SamplingIntegrator)


# -- images -------------------------------------------------------------------------------

def test_primary_shading_is_eye_light_cosine():
    tilt = 60.0
    scene = mi.load_dict({
        "type": "scene",
        "sensor": {"type": "orthographic",
                   "to_world": mi.ScalarTransform4f().look_at([0, 0, 5], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 12}},
        "wall": {"type": "rectangle", "to_world": mi.ScalarTransform4f().rotate([0, 1, 0], tilt)}})
    img, integ = render(scene, rays="primary")
    hit = img[..., 4] >= 0
    assert 0.2 < hit.mean() < 0.8
    assert np.allclose(img[hit, 0], np.cos(np.radians(tilt)), atol=1e-5)
    assert integ.last_render["secondary_rays"] == 0


def test_reference_gives_the_same_image_on_a_small_scene():
    scene = small_scene()
    for rays in ("primary", "ao", "diffuse"):
        ours, _ = render(scene, rays=rays, samples=4, ao_radius=1.0)
        ref, _ = render(scene, rays=rays, samples=4, ao_radius=1.0, reference=True)
        assert np.array_equal(ours[..., 4], ref[..., 4]), rays
        assert np.abs(ours[..., :3] - ref[..., :3]).max() <= 0.25 + 1e-6, rays


def test_crop_window_renders_the_same_pixels():
    def scene(crop):
        film = {"type": "hdrfilm", "width": 32, "height": 24}
        if crop:
            film.update(crop_offset_x=8, crop_offset_y=6, crop_width=16, crop_height=12)
        return mi.load_dict({**small_scene_dict(), "sensor": {**small_scene_dict()["sensor"], "film": film}})
    full, _ = render(scene(False), rays="ao", samples=4, ao_radius=1.0)
    crop, _ = render(scene(True), rays="ao", samples=4, ao_radius=1.0)
    assert crop.shape == (12, 16, 5)
    assert np.array_equal(crop[..., [0, 4]], full[6:18, 8:24][..., [0, 4]])


def test_diffuse_image_is_obscurance_of_closest_hits():
    scene = small_scene()
    near, _ = render(scene, rays="diffuse", samples=8, ao_radius=0.1)
    far, _ = render(scene, rays="diffuse", samples=8, ao_radius=100.0)
    ao, _ = render(scene, rays="ao", samples=8, ao_radius=100.0)
    hit = near[..., 4] >= 0
    assert np.all(near[hit, 0] >= far[hit, 0] - 1e-6) and near[hit, 0].mean() > far[hit, 0].mean()
    assert np.all(far[hit, 0] >= ao[hit, 0] - 1e-6)    # escaping rays count 1, hits count > 0


def test_bvh_is_built_once_per_scene():
    from travlab.plugin import pipeline
    scene = small_scene()
    pipeline.clear_cache()
    render(scene, rays="ao", samples=2)
    data = pipeline.prepared_scene(scene)
    render(scene, rays="diffuse", samples=2)
    render(scene, rays="primary", reference=True)
    assert pipeline.prepared_scene(scene) is data and len(pipeline._SCENES) == 1
    assert len(data.accels) == 1


def test_stats_aovs_count_the_kernel_work():
    scene = small_scene()
    prim, integ = render(scene, rays="primary", stats=True)
    names = integ.channel_names()
    assert names[-4:] == integrator.STATS_AOVS and prim.shape[-1] == len(names)
    ch = {n: prim[..., k] for k, n in enumerate(names)}
    assert np.all(ch["inner_nodes"] >= 1) and np.all(ch["triangle_tests"][ch["triangle_id"] >= 0] >= 1)
    ao, _ = render(scene, rays="ao", samples=4, ao_radius=1.0, stats=True)
    hit = ch["triangle_id"] >= 0
    assert np.all(ao[..., 5][hit] > prim[..., 5][hit])      # secondary rays add inner-node visits


def test_packet_utilisation_aov_where_packets_trace():
    """With stats, a render whose camera or secondary rays run packets gets the packet
    utilisation channel: per pixel, packet_rays / (K * inner_nodes) of the packets that traced
    its rays, checked against the counters of a direct trace of the same camera rays."""
    from travlab.drjit_kernels.rays.morton import morton_pixel_order
    from travlab.plugin import pipeline
    from travlab.plugin.intersectors import TravlabIntersector
    from travlab.plugin.primary_rays import camera_rays
    scene = small_scene()
    integ = load_integrator(rays="primary", stats=True, config="baseline", layout="cwbvh8", packet=8)
    img = np.array(mi.render(scene, integrator=integ, spp=1))        # one camera ray a pixel: its centre
    names = integ.channel_names()
    assert names[-1] == integrator.PACKET_AOV and img.shape[-1] == len(names)
    util = img[..., -1]
    assert np.all(np.isfinite(util)) and np.all((util >= 0) & (util <= 1)) and util.max() > 0.5
    data = pipeline.prepared_scene(scene)
    inter = TravlabIntersector(data, integ.configs["primary"])
    h, w = util.shape
    order = morton_pixel_order(w, h).astype(np.int64)
    c = inter.counters(inter.prepare(camera_rays(scene.sensors()[0], w, h, order.astype(np.uint32), (0.5, 0.5))),
                       False)
    expect = np.zeros(w * h)
    expect[order] = np.array(c["packet_rays"]) / (8.0 * np.array(c["inner_nodes"]))
    assert np.allclose(util.reshape(-1), expect, rtol=1e-6)
    ao, integ = render(scene, rays="ao", samples=4, ao_radius=1.0, stats=True, config="baseline")
    assert integrator.PACKET_AOV not in integ.channel_names() and ao.shape[-1] == len(integ.channel_names())
    ao, integ = render(scene, rays="ao", samples=4, ao_radius=1.0, stats=True, config="baseline", packet=4)
    assert integ.channel_names()[-1] == integrator.PACKET_AOV
    assert np.all((ao[..., -1] >= 0) & (ao[..., -1] <= 1)) and ao[..., -1].max() > 0


def test_empty_scene_renders_all_miss():
    scene = mi.load_dict({"type": "scene", "emitter": {"type": "constant"},
                          "sensor": {"type": "perspective",
                                     "film": {"type": "hdrfilm", "width": 8, "height": 6}}})
    for props in ({"rays": "ao"}, {"rays": "diffuse", "stats": True}, {"rays": "ao", "reference": True}):
        img, _ = render(scene, **props)
        assert img.shape[:2] == (6, 8), props
        assert np.all(img[..., :4] == 0) and np.all(img[..., 4] == -1), props
        if props.get("stats"):
            assert np.all(img[..., 5:] == 0)


def test_unsupported_shapes_need_skip_unsupported(tmp_path):
    (tmp_path / "curve.txt").write_text("0 2 0 0.2\n0 2.5 0 0.2\n1 2.5 0 0.2\n")
    scene = mi.load_dict({**small_scene_dict(),
                          "hair": {"type": "linearcurve", "filename": str(tmp_path / "curve.txt")}})
    with pytest.raises(RuntimeError) as e:
        render(scene, rays="primary")
    assert "LinearCurve" in str(e.value.__cause__) and "skip_unsupported" in str(e.value.__cause__)
    ours, integ = render(scene, rays="ao", samples=2, ao_radius=1.0, skip_unsupported=True)
    ref, _ = render(scene, rays="ao", samples=2, ao_radius=1.0, skip_unsupported=True, reference=True)
    assert integ.last_render["skipped_shapes"] == ["LinearCurve 'hair'"]
    assert np.array_equal(ours[..., [0, 1, 2, 4]], ref[..., [0, 1, 2, 4]])
    assert np.allclose(ours[..., 3], ref[..., 3], rtol=1e-5)


@pytest.mark.slow
def test_ao_agrees_with_mitsuba_on_sibenik(shared_scene):
    ref = shared_scene("sibenik")
    scene = mi.load_file(str(ref.xml_path), resx=64, resy=48)
    props = {"rays": "ao", "config": "kepler", "samples": 16, "ao_radius": ref.ao_radius}
    ours, _ = render(scene, **props)
    theirs, _ = render(scene, **props, reference=True)
    assert (ours[..., 4] >= 0).mean() > 0.99
    diff = image_io.image_difference(ours[..., :3], theirs[..., :3])
    assert diff.mean_de < 0.5 and diff.noticeable <= 0.001, diff.summary()
    assert 0.2 < ours[..., 0].mean() < 0.95


# -- files --------------------------------------------------------------------------------

def test_cli_render_writes_exr_png_heatmap_and_diff(tmp_path, capsys):
    out = {k: tmp_path / f"{k}.{'exr' if k == 'exr' else 'json' if k == 'json' else 'png'}"
           for k in ("exr", "png", "heat", "diff", "json")}
    rc = cli.main(["render", str(EXAMPLE), "--res", "40x30", "--samples", "4", "--reference",
                   "--out", str(out["exr"]), "--png", str(out["png"]), "--heatmap", str(out["heat"]),
                   "--diff", str(out["diff"]), "--json", str(out["json"])])
    assert rc == 0, capsys.readouterr().out
    channels, header = image_io.read_exr(out["exr"])
    assert set(channels) == set(integrator.channel_names(stats=True)) | {"ciede2000"}
    assert channels["R"].shape == (30, 40) and "travlab" in header
    assert np.all(channels["ciede2000"] == 0)
    assert channels["triangle_id"].max() > 0 and np.all(channels["inner_nodes"] >= 1)
    for k in ("png", "heat", "diff"):
        assert out[k].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    png = mi.Bitmap(str(out["png"]))
    assert tuple(png.size()) == (40, 30)
    text = capsys.readouterr().out
    assert "CIEDE2000" in text and "ao" in text
    assert not list(tmp_path.glob(".*.tmp"))


def test_cli_render_errors(tmp_path, capsys):
    assert cli.main(["render", str(EXAMPLE), "--diff", str(tmp_path / "d.png")]) == 2
    assert "--reference" in capsys.readouterr().out
    assert cli.main(["render", str(EXAMPLE), "--loop", "for_for", "--png", str(tmp_path / "p.png")]) == 2
    assert "loop" in capsys.readouterr().out
    assert not (tmp_path / "p.png").exists()
    assert cli.main(["render", str(EXAMPLE), "--builder", "octree", "--png", str(tmp_path / "p.png")]) == 2
    assert "builder" in capsys.readouterr().out
    assert not (tmp_path / "p.png").exists()


def test_cli_render_heatmap_of_packet_utilisation(tmp_path, capsys):
    import json
    heat, out = tmp_path / "u.png", tmp_path / "u.json"
    assert cli.main(["render", str(EXAMPLE), "--res", "24x18", "--rays", "primary", "--config", "baseline",
                     "--layout", "cwbvh8", "--packet", "8", "--heatmap", str(heat), "--heatmap-of", "utilisation",
                     "--json", str(out)]) == 0
    assert heat.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads(out.read_text())
    assert doc["heatmap"]["of"] == "utilisation" and 0 < doc["heatmap"]["mean_utilisation"] <= 1
    capsys.readouterr()
    bad = tmp_path / "bad.png"
    assert cli.main(["render", str(EXAMPLE), "--res", "24x18", "--config", "baseline", "--heatmap", str(bad),
                     "--heatmap-of", "utilisation"]) == 2
    assert "packet" in capsys.readouterr().out and not bad.exists()
    assert cli.main(["render", str(EXAMPLE), "--png", str(bad), "--heatmap-of", "utilisation"]) == 2
    assert "--heatmap" in capsys.readouterr().out and not bad.exists()


def test_cli_render_with_builder_and_layout(tmp_path):
    out = tmp_path / "r.json"
    assert cli.main(["render", str(EXAMPLE), "--res", "24x18", "--rays", "primary", "--config", "baseline",
                     "--builder", "sweep",
                     "--layout", "cwbvh8", "--png", str(tmp_path / "p.png"), "--json", str(out)]) == 0
    import json
    doc = json.loads(out.read_text())
    assert (tmp_path / "p.png").exists()
    assert doc["builder"] == "sweep" and doc["flags"]["layout"] == "cwbvh8"


def test_exr_round_trip_and_difference(tmp_path):
    rng = np.random.default_rng(1)
    planes = {"R": rng.random((5, 7)), "t": np.full((5, 7), 3.5), "triangle_id": np.arange(35.).reshape(5, 7)}
    image_io.write_exr(tmp_path / "x.exr", planes, {"note": "hi"})
    back, header = image_io.read_exr(tmp_path / "x.exr")
    assert set(back) == set(planes) and header["note"] == "hi"
    for k in planes:
        assert np.array_equal(back[k], planes[k].astype(np.float32))
    grey = rng.random((4, 4))
    assert image_io.image_difference(grey, grey).max_de == 0
    d = image_io.image_difference(grey, grey + 0.2)
    assert d.mean_de > 2 and d.noticeable == 1.0
    with pytest.raises(ValueError, match="shape"):
        image_io.image_difference(grey, grey[:2])
    assert image_io.srgb8(np.array([0.0, 0.0031308, 0.5, 1.0, 2.0])).tolist() == [0, 10, 188, 255, 255]


def test_builder_property():
    import mitsuba as mi
    import pytest
    ok = mi.load_dict({"type": "traversal", "rays": "primary", "builder": "sbvh"})
    assert ok.builder == "sbvh"
    with pytest.raises(Exception, match="builder"):
        mi.load_dict({"type": "traversal", "builder": "octree"})


def test_layout_property_renders_cwbvh8_like_bvh2():
    scene = small_scene()
    for rays in ("primary", "ao"):
        wide, integ = render(scene, rays=rays, samples=2, ao_radius=1.0, layout="cwbvh8",
                             int_minmax=True)
        assert integ.config.layout == "cwbvh8"
        narrow, _ = render(scene, rays=rays, samples=2, ao_radius=1.0)
        assert np.array_equal(wide, narrow), rays
    with pytest.raises(Exception, match="postpone"):
        load_integrator(layout="cwbvh8", config="kepler")


@pytest.mark.parametrize("size", [(16, 12), (160, 120), (640, 480)])
def test_heatmap_labels_fit_at_any_size(size):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from travlab.plugin.image_io import heatmap_figure
    from travlab.plugin.render_cli import HEATMAP_LABEL
    w, h = size
    fig, *_ = heatmap_figure(np.random.default_rng(0).random((h, w)) * 50, HEATMAP_LABEL, "sibenik ao")
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    box = fig.bbox
    for text in fig.texts + fig.axes[1].get_yticklabels():
        e = text.get_window_extent(canvas.get_renderer())
        assert e.x0 >= box.x0 and e.x1 <= box.x1 and e.y0 >= box.y0 and e.y1 <= box.y1, (text.get_text(), e, box)


def test_example_scene_loads_from_any_directory(tmp_path, monkeypatch):
    from travlab import scenes
    monkeypatch.chdir(tmp_path)
    scene = mi.load_file(str(scenes.EXAMPLE), resx=16, resy=12)
    assert type(scene.integrator()).__name__ == "TraversalIntegrator"
