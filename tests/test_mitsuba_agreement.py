"""travlab's kernels and Mitsuba's own intersector on the same rays of the benchmark
scenes, through the benchmark pipeline itself, at reduced resolution."""

import pytest

mi = pytest.importorskip("mitsuba")

from travlab import plugin  # noqa: E402
from travlab.plugin.bench import BenchOptions, bench_scene  # noqa: E402

plugin.use_variant("llvm_ad_rgb")

SCENES = ("sibenik", "crytek_sponza")
_rows = {}


def rows_of(name, shared_scene):
    if name not in _rows:
        ref = shared_scene(name)
        opts = BenchOptions(resolution=(192, 144), spp2=4, warmup=0, repeats=1,
                            configs=("baseline", "kepler", "baseline:layout=cwbvh8",
                                     "auto:layout=cwbvh8:loop=if_if:int_minmax=true"))
        _rows[name] = bench_scene(ref, opts)
    return _rows[name]


@pytest.mark.slow
@pytest.mark.parametrize("scene", SCENES)
@pytest.mark.parametrize("ray_type", ("primary", "ao", "diffuse"))
def test_agreement_with_mitsuba(scene, ray_type, shared_scene):
    for row in (r for r in rows_of(scene, shared_scene) if r["ray_type"] == ray_type):
        assert row["rays"] > 10000
        assert row["hits"] > 0.2 * row["rays"], "too few hits for a meaningful comparison"
        assert row["hit_agreement"] >= 0.9999, row
        if ray_type != "ao":
            assert row["triangle_agreement"] >= 0.9999, row
        assert row["mrays_per_s"] > 0 and row["mitsuba_mrays_per_s"] > 0


@pytest.mark.slow
def test_schema_fields(shared_scene):
    required = {"scene", "triangles", "ray_type", "config", "flags", "rays", "mrays_per_s",
                "mitsuba_mrays_per_s", "hit_agreement", "triangle_agreement", "max_rel_t_error",
                "build_seconds"}
    for row in rows_of("sibenik", shared_scene):
        assert required <= set(row)
        assert row["triangles"] == 76529


@pytest.mark.slow
def test_every_flag_value_agrees_with_mitsuba_and_baseline(shared_scene):
    """Each single-flag change of the baseline and of kepler, plus persistent/texture
    combinations: the same hits as Mitsuba and as the baseline, on sibenik."""
    from travlab.drjit_kernels.config import ablation_specs
    specs = list(dict.fromkeys(ablation_specs("baseline") + ablation_specs("kepler") + [
        "kepler:persistent=true:node_fetch=texture:triangle_fetch=texture",
        "baseline:loop=if_if:persistent=true:triangle_test=watertight:int_minmax=true",
        "baseline:layout=cwbvh8:persistent=true:node_fetch=texture:triangle_fetch=texture",
        "baseline:layout=cwbvh8:loop=if_if:triangle_test=moller_trumbore:int_minmax=true",
        "baseline:packet=8:node_fetch=texture:triangle_fetch=texture:int_minmax=true:triangle_test=watertight",
        "baseline:layout=cwbvh8:packet=4:node_fetch=texture:triangle_test=moller_trumbore:int_minmax=true",
        "baseline:layout=cwbvh8:stack_top=3:int_minmax=true", "baseline:layout=cwbvh8:stack_top=1:loop=if_if",
        "baseline:layout=cwbvh8:packet=4:stack_top=2",
        "baseline:layout=cwbvh8:packet=4:node_fetch=words:triangle_fetch=words:int_minmax=true",
        "baseline:layout=cwbvh8:packet=4:packet_planes=true:int_minmax=true:stack_top=3",
        "baseline:layout=cwbvh8:packet=8:packet_planes=true:triangle_test=watertight",
        "baseline:layout=cwbvh8:packet=16:packet_planes=true:child_loop=true:triangle_test=moller_trumbore"]))
    opts = BenchOptions(resolution=(96, 72), spp2=2, warmup=0, repeats=1, configs=tuple(specs),
                        stats=False)
    rows = bench_scene(shared_scene("sibenik"), opts)
    assert {r["config"] for r in rows} == set(specs)
    for row in rows:
        assert "error" not in row, row
        assert row["hit_agreement"] >= 0.9999, (row["config"], row["ray_type"])
        if row["ray_type"] != "ao":
            assert row["triangle_agreement"] >= 0.9999, (row["config"], row["ray_type"])
    base = {r["ray_type"]: r["hits"] for r in rows if r["config"] == "baseline"}
    for row in rows:   # hit counts equal the baseline's up to edge cases (1e-4 of the rays)
        assert abs(row["hits"] - base[row["ray_type"]]) <= max(1, 1e-4 * row["rays"]), row["config"]
