"""``auto`` per ray type (tuning.DEFAULT_AUTO_PER_RAY_TYPE, a tuned entry's ``per_ray_type``):
camera rays on LLVM take packets of 4 on the 8-wide layout, AO and diffuse rays per-ray
traversal; flags given with ``auto`` win over the ray type's own; the benchmark, the
integrator and ``travlab tune`` resolve it per ray type."""

from __future__ import annotations

import json

import mitsuba as mi
import numpy as np
import pytest

mi.set_variant("llvm_ad_rgb")

from travlab import plugin  # noqa: E402,F401  (registers the integrator)
from travlab.drjit_kernels import tuning  # noqa: E402
from travlab.drjit_kernels.config import TraversalConfig, parse_config_spec  # noqa: E402
from travlab.plugin.cli import main  # noqa: E402


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAVLAB_CACHE", str(tmp_path))
    return tmp_path


def test_default_auto_per_ray_type(fresh_cache):
    base = parse_config_spec("auto")
    assert base.layout == "cwbvh8" and base.int_minmax and base.packet == 1
    assert parse_config_spec("auto", "primary") == base.replace(packet=8, packet_planes=True, child_loop=True)
    assert parse_config_spec("auto", "ao") == base == parse_config_spec("auto", "diffuse")
    assert tuning.auto_flags("cuda", "primary") == tuning.auto_flags("cuda")    # per ray on the GPU


def test_flags_given_with_auto_win(fresh_cache):
    assert parse_config_spec("auto:packet=8", "primary").packet == 8
    assert parse_config_spec("auto:packet=1", "primary").packet == 1
    cfg = parse_config_spec("auto:loop=if_if", "primary")         # packets need while_while
    assert cfg.loop == "if_if" and cfg.packet == 1 and cfg.layout == "cwbvh8"
    with pytest.raises(ValueError, match="unknown ray type 'camera'; valid ray types: primary, ao, diffuse"):
        parse_config_spec("auto", "camera")
    assert parse_config_spec("kepler", "primary") == parse_config_spec("kepler")  # presets do not change


def test_tuned_entry_per_ray_type(fresh_cache):
    tuning.store({"loop": "if_if"}, {"score_mrays_per_s_geomean": 1.0}, "llvm")
    assert parse_config_spec("auto", "primary") == TraversalConfig(loop="if_if")   # tuned: no default overlay
    tuning.store({"layout": "cwbvh8"}, {}, "llvm", per_ray_type={"primary": {"packet": 8}, "ao": {"packet": 4}})
    assert parse_config_spec("auto", "primary") == TraversalConfig(layout="cwbvh8", packet=8)
    assert parse_config_spec("auto", "ao").packet == 4 and parse_config_spec("auto", "diffuse").packet == 1
    assert json.loads(tuning.tuning_file().read_text())[tuning.device_key("llvm")]["per_ray_type"]["ao"] == {"packet": 4}


def test_bench_rows_resolve_auto_per_ray_type(fresh_cache, tmp_path):
    out = tmp_path / "b.json"
    assert main(["bench", "hall:30k", "--res", "32x24", "--spp2", "1", "--repeats", "1",
                 "--configs", "auto", "--json", str(out)]) == 0
    rows = {r["ray_type"]: r for r in json.loads(out.read_text())["runs"]}
    assert rows["primary"]["flags"]["packet"] == 8 and rows["ao"]["flags"]["packet"] == 1
    assert rows["primary"]["flags"]["packet_planes"] and not rows["ao"]["flags"]["packet_planes"]
    assert rows["primary"]["flags"]["child_loop"] and not rows["ao"]["flags"]["child_loop"]
    assert rows["diffuse"]["flags"]["packet"] == 1 and rows["primary"]["flags"]["layout"] == "cwbvh8"
    assert all(r["hit_agreement"] >= 0.999 for r in rows.values())
    from travlab.plugin.report import resolved_presets
    assert resolved_presets(json.loads(out.read_text())["runs"]) == [
        "auto: primary rays layout=cwbvh8, int_minmax=true, stack_top=3, any_hit_order=farthest, packet=8, packet_planes=true, "
        "child_loop=true; ao, "
        "diffuse rays layout=cwbvh8, int_minmax=true, stack_top=3, any_hit_order=farthest"]


def test_integrator_traces_camera_rays_with_their_own_auto(fresh_cache):
    from test_integrator import render, small_scene
    scene = small_scene()
    img, integ = render(scene, rays="ao", samples=4, ao_radius=1.0, config="auto")
    assert integ.configs["primary"].packet == 8 and integ.configs["ao"].packet == 1
    per_ray, _ = render(scene, rays="ao", samples=4, ao_radius=1.0, config="auto", packet=1)
    assert np.array_equal(img, per_ray)                         # packets hit what each ray hits


@pytest.mark.slow
def test_tune_stores_what_wins_per_ray_type(fresh_cache, tmp_path):
    out = tmp_path / "tune.json"
    assert main(["tune", "hall:30k", "--res", "32x24", "--spp2", "1", "--repeats", "1",
                 "--rays", "primary,ao", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    per = doc["tuned_per_ray_type"]
    allowed = {"packet", "packet_planes", "child_loop", "loop", "postpone", "persistent"}
    assert set(per) <= {"primary", "ao"} and all("packet" in v and set(v) <= allowed for v in per.values())
    assert any(r["config"].endswith("packet=4") or "packet=4" in r["config"] for r in doc["runs"])
    for ray_type in ("primary", "ao"):
        flags = {**doc["tuned_flags"], **per.get(ray_type, {})}
        assert parse_config_spec("auto", ray_type) == TraversalConfig(**flags)


def test_ablation_of_auto_has_each_ray_types_single_flag_rows(fresh_cache):
    from travlab.drjit_kernels.config import ablation_specs
    specs = ablation_specs("auto")
    assert specs[0] == "auto" and len(specs) == len(set(specs))
    assert "auto:packet=1" in specs and "auto:packet=4" in specs      # camera rays' and the others' change
    assert parse_config_spec("auto:packet=1", "primary") == parse_config_spec("auto", "ao")
    # the other layout keeps its row: stack_top, which bvh2 has not, goes back to its default with it
    assert "auto:layout=bvh2:stack_top=0" in specs
    for spec in specs:
        for ray_type in tuning.RAY_TYPES:
            parse_config_spec(spec, ray_type)                          # every row valid for every ray type


def test_tuner_tries_packets_after_a_per_ray_loop_win():
    """A per-ray best whose loop flags packets exclude (if-if, persistent) still has each packet
    size tried, with those flags back at their defaults."""
    from travlab.plugin.tune import _candidates
    specs = dict(_candidates({"layout": "cwbvh8", "loop": "if_if", "persistent": True}, "packet"))
    assert set(specs) == {"baseline:layout=cwbvh8:loop=if_if:persistent=true", "baseline:layout=cwbvh8:packet=4",
                          "baseline:layout=cwbvh8:packet=8", "baseline:layout=cwbvh8:packet=16"}
