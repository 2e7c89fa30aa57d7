"""CONTRIBUTING.md's "adding a flag" diff, applied to a copy of the package, gives a flag that
every part of travlab knows (value parsing, command line, integrator, tuner, ablation) and that
changes the generated kernel but not the hits: the two places it touches are all it takes."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]

CHECK = textwrap.dedent("""
    import sys
    sys.path.insert(0, sys.argv[1] + "/src")    # the copy's travlab (an editable install's comes last)
    import drjit as dr, numpy as np
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    from travlab import drjit_kernels as dk
    from travlab import plugin
    from travlab.drjit_kernels.config import CHOICES, TUNABLE, ablation_specs, parse_config_spec
    from travlab.plugin.cli import parser
    from travlab.plugin.integrator import PROPERTIES, parse_properties
    assert dk.__file__.startswith(sys.argv[1]), dk.__file__
    cfg = parse_config_spec("baseline:child_order=fixed")
    assert cfg.child_order == "fixed" and CHOICES["child_order"] == ("nearest", "fixed")
    assert "child_order" in TUNABLE
    assert "baseline:child_order=fixed" in ablation_specs("baseline")
    args = parser().parse_args(["bench", "--child-order", "fixed"])
    assert args.flag_child_order == "fixed"
    assert "child_order" in PROPERTIES
    props = mi.Properties(); props["child_order"] = "fixed"
    assert parse_properties(props)["config"].child_order == "fixed"
    try:
        parse_config_spec("baseline:child_order=sideways")
        raise SystemExit("a bad value was accepted")
    except ValueError as e:
        assert "nearest, fixed" in str(e), e

    rng = np.random.default_rng(3)
    v = (rng.random((300, 1, 3)) + rng.normal(0, 0.05, (300, 3, 3))).reshape(-1, 3).astype(np.float32)
    f = np.arange(len(v), dtype=np.uint32).reshape(-1, 3)
    accel = dk.pack(dk.build(v, f, cache=False))
    rays = dk.Rays.from_numpy(rng.random((2000, 3)) * 1.2 - 0.1, rng.normal(size=(2000, 3)))
    hashes, hits = [], []
    for c in (dk.TraversalConfig(), cfg):
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
            dr.kernel_history()
            h = dk.trace(accel, rays, c, stats=True).numpy()
            k = max((x for x in dr.kernel_history() if x["type"] == dr.KernelType.JIT),
                    key=lambda x: x["operation_count"])
        hashes.append(k["hash"]); hits.append(h)
    assert hashes[0] != hashes[1], "the flag did not change the kernel"
    assert np.array_equal(hits[0]["hit"], hits[1]["hit"]) and np.array_equal(hits[0]["tri"], hits[1]["tri"])
    print("OK")
""")


def flag_diff() -> str:
    text = (REPO / "CONTRIBUTING.md").read_text()
    section = text[text.index("## Adding a flag"):text.index("## Adding a layout")]
    return re.search(r"```diff\n(.*?)```", section, re.S).group(1)


def test_the_flag_diff_touches_two_places():
    files = re.findall(r"^\+\+\+ b/(\S+)", flag_diff(), re.M)
    assert files == ["drjit_kernels/config.py", "drjit_kernels/kernels/node_bvh2.py"]


def test_the_flag_diff_gives_a_working_flag(tmp_path):
    copy = tmp_path / "travlab"
    for name in ("drjit_kernels", "plugin", "scenes", "src"):
        shutil.copytree(REPO / name, copy / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", copy)
    (tmp_path / "flag.diff").write_text(flag_diff())
    subprocess.run(["git", "apply", str(tmp_path / "flag.diff")], cwd=copy, check=True)
    out = subprocess.run([sys.executable, "-c", CHECK, str(copy)], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0 and out.stdout.strip().endswith("OK"), out.stdout + out.stderr
