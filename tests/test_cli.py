"""The command line: the main job end to end on a small built-in scene, and bad options."""

import dataclasses
import json

import pytest

from travlab.plugin.cli import main


def test_bench_json_schema(tmp_path):
    out = tmp_path / "r.json"
    rc = main(["bench", "hall:30k", "--res", "48x32", "--spp2", "2", "--repeats", "1",
               "--configs", "baseline,kepler:int_minmax=false", "--json", str(out)])
    assert rc == 0
    doc = json.loads(out.read_text())
    for key in ("travlab_version", "variant", "device", "runs"):
        assert key in doc
    assert doc["variant"] == "llvm_ad_rgb"
    assert len(doc["runs"]) == 6
    for r in doc["runs"]:
        for key in ("scene", "triangles", "ray_type", "config", "flags", "rays", "mrays_per_s",
                    "mitsuba_mrays_per_s", "hit_agreement", "triangle_agreement",
                    "max_rel_t_error", "build_seconds"):
            assert key in r
        assert r["hit_agreement"] >= 0.999
    assert doc["runs"][1]["flags"]["int_minmax"] is False
    assert doc["runs"][1]["flags"]["postpone"] == 2


def test_bench_several_builders_and_layouts_in_one_run(tmp_path, capsys):
    out = tmp_path / "b.json"
    rc = main(["bench", "hall:30k", "--res", "32x24", "--spp2", "1", "--repeats", "1",
               "--rays", "primary,ao", "--builder", "sah,sweep",
               "--configs", "baseline,baseline:layout=cwbvh8", "--json", str(out)])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["options"]["builder"] == "sah,sweep"
    assert [(r["builder"], r["ray_type"], r["config"]) for r in doc["runs"]] == [
        (b, t, c) for b in ("sah", "sweep") for t in ("primary", "ao")
        for c in ("baseline", "baseline:layout=cwbvh8")]
    for r in doc["runs"]:
        assert r["bvh"]["builder"] == r["builder"] and r["hit_agreement"] >= 0.999
        assert set(r["layout_bytes"]) == {"nodes", "triangles", "tri_index"}
        assert (r["wide_bvh"] is not None) == (r["flags"]["layout"] == "cwbvh8")
    assert "baseline (sweep)" in capsys.readouterr().out


@pytest.mark.parametrize("argv,message", [
    (["bench", "--configs", "warp9"], "valid presets"),
    (["bench", "--builder", "sah,octree"], "valid builders"),
    (["bench", "--configs", "kepler:layout=cwbvh8"], "postpone"),
    (["bench", "--configs", "kepler:loop=spiral"], "valid values"),
    (["bench", "--configs", "kepler:wobble=1"], "valid flags"),
    (["bench", "--configs", "kepler:loop=if_if"], "postpone"),
    (["bench", "--int-minmax", "maybe"], "true, false"),
    (["bench", "--variant", "scalar_spectral"], "variant"),
    (["bench", "no_such_scene_anywhere"], "no_such_scene_anywhere"),
])
def test_bad_options_are_clear_errors(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().out


@pytest.mark.parametrize("argv", [["bench", "--res", "10by10"], ["bench", "--rays", "gamma"],
                                  ["bench", "--spp2", "0"]])
def test_bad_arguments_exit_with_usage(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert "travlab bench" in capsys.readouterr().err


def test_main_job_defaults_to_the_paper_baseline_and_auto():
    from travlab.plugin.cli import parser
    args = parser().parse_args(["bench"])
    assert args.configs == "baseline,auto" and args.scenes == [] and args.builder == "sah"


def test_scenes_lists_builtin(capsys):
    assert main(["scenes"]) == 0
    assert "hall" in capsys.readouterr().out


@pytest.mark.slow
def test_ablation_and_tune_store_auto(tmp_path, monkeypatch, capsys):
    from travlab import drjit_kernels as dk
    from travlab.drjit_kernels.config import ablation_specs
    from travlab.drjit_kernels.tuning import auto_flags, tuning_file
    specs = ablation_specs("kepler")
    assert specs[0] == "kepler" and "kepler:int_minmax=false" in specs
    assert all(dk.config.parse_config_spec(s) for s in specs)        # every row is valid
    assert not any("loop=if_if" in s for s in specs)                  # invalid with postpone=2
    assert "kepler:layout=cwbvh8:postpone=0" in specs                 # the 8-wide layout has no postpone
    monkeypatch.setenv("TRAVLAB_CACHE", str(tmp_path))
    assert auto_flags("llvm")[1] == "default"
    out = tmp_path / "tune.json"
    assert main(["tune", "hall:30k", "--res", "32x24", "--spp2", "1", "--repeats", "1",
                 "--rays", "primary", "--json", str(out)]) == 0
    flags, source = auto_flags("llvm")
    assert source.startswith("tuned") and tuning_file().exists()
    assert dk.resolve_config("auto") == dk.TraversalConfig(**flags)
    assert json.loads(out.read_text())["tuned_flags"] == flags


@pytest.mark.parametrize("rounds", [False, True])
def test_failing_config_is_reported_and_the_rest_go_on(tmp_path, monkeypatch, rounds):
    import travlab.plugin.bench as pb
    real = pb.Timing.round

    def flaky(self):
        cfg = getattr(self.inter, "cfg", None)
        if cfg is not None and cfg.int_minmax is False and cfg.postpone == 2:
            raise RuntimeError("simulated kernel failure")
        return real(self)
    monkeypatch.setattr(pb.Timing, "round", flaky)
    out = tmp_path / "r.json"
    rc = main(["bench", "hall:30k", "--res", "32x24", "--spp2", "1", "--repeats", "1",
               "--rays", "primary", "--configs", "kepler:int_minmax=false,kepler", "--json", str(out)]
              + (["--rounds", "2"] if rounds else []))
    assert rc == 1
    runs = json.loads(out.read_text())["runs"]
    assert "simulated kernel failure" in runs[0]["error"] and runs[0]["mrays_per_s"] is None
    assert runs[1]["mrays_per_s"] > 0


def test_interrupted_benchmark_keeps_completed_results(tmp_path, monkeypatch):
    import travlab.plugin.bench as pb
    real, calls = pb.bench_scene, []

    def interrupt_second(ref, opts, progress=None, rows=None):
        """Ctrl-C in the second scene, after its primary-ray row."""
        calls.append(ref.name)
        if len(calls) == 2:
            real(ref, dataclasses.replace(opts, ray_types=("primary",)), progress, rows)
            raise KeyboardInterrupt
        return real(ref, opts, progress, rows)
    monkeypatch.setattr(pb, "bench_scene", interrupt_second)
    out = tmp_path / "r.json"
    rc = main(["bench", "hall:30k", "hall:40k", "--res", "32x24", "--spp2", "1", "--repeats", "1",
               "--rays", "primary,ao", "--configs", "baseline", "--json", str(out)])
    assert rc == 130
    doc = json.loads(out.read_text())
    assert doc["interrupted"] is True
    assert [(r["scene"], r["ray_type"]) for r in doc["runs"]] == [
        ("hall:30000", "primary"), ("hall:30000", "ao"), ("hall:40000", "primary")]


def test_results_are_on_disk_after_each_scene(tmp_path, monkeypatch):
    """A run killed in its second scene (here: SystemExit, which nothing catches) has the
    first scene's rows in the JSON file already, marked partial."""
    import travlab.plugin.bench as pb
    real, calls = pb.bench_scene, []

    def die_second(ref, opts, progress=None, rows=None):
        calls.append(ref.name)
        if len(calls) == 2:
            raise SystemExit(9)
        return real(ref, opts, progress, rows)
    monkeypatch.setattr(pb, "bench_scene", die_second)
    out = tmp_path / "r.json"
    with pytest.raises(SystemExit):
        main(["bench", "hall:30k", "hall:40k", "--res", "32x24", "--spp2", "1", "--repeats", "1",
              "--rays", "primary", "--configs", "baseline", "--json", str(out)])
    doc = json.loads(out.read_text())
    assert doc["partial"] is True and [r["scene"] for r in doc["runs"]] == ["hall:30000"]


def test_malformed_scene_prints_the_error_alone(tmp_path, capsys):
    bad = tmp_path / "bad.xml"
    bad.write_text('<scene version="3.0.0"><shape type="ply"')
    assert main(["bench", str(bad), "--res", "8x6", "--spp2", "1", "--repeats", "1"]) == 1
    out = capsys.readouterr().out
    assert "bad.xml" in out and "failed" in out
    assert "MRays/s" not in out and "travlab 0" not in out        # no (empty) results table


def test_bench_help_explains_the_columns_and_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["bench", "--help"])
    out = capsys.readouterr().out
    for text in ("max rel t err", "hit agree", "tri agree", "default: primary,ao,diffuse",
                 "default: 32", "default: 1048576"):
        assert text in " ".join(out.split()), text


def test_rounds_interleave_every_intersector(tmp_path, monkeypatch):
    """--rounds 3: Mitsuba and each config timed in turn, three rounds each, same hits."""
    import travlab.plugin.bench as pb
    real, order = pb.Timing.round, []

    def spy(self):
        order.append(getattr(getattr(self.inter, "cfg", None), "layout", "mitsuba"))
        return real(self)
    monkeypatch.setattr(pb.Timing, "round", spy)
    out = tmp_path / "r.json"
    args = ["bench", "hall:30k", "--res", "32x24", "--repeats", "1", "--rays", "primary",
            "--configs", "baseline,baseline:layout=cwbvh8", "--json", str(out)]
    assert main(args + ["--rounds", "3"]) == 0
    assert order == ["mitsuba", "bvh2", "cwbvh8"] * 3
    doc = json.loads(out.read_text())
    assert doc["options"]["rounds"] == 3 and "over 3 rounds" in doc["timing"]
    order.clear()
    assert main(args) == 0
    assert order == ["mitsuba", "bvh2", "cwbvh8"]
    once = json.loads(out.read_text())
    assert [r["hits"] for r in once["runs"]] == [r["hits"] for r in doc["runs"]]
    assert all(r["hit_agreement"] == 1.0 for r in doc["runs"])
