"""On a CUDA device: the kernels give float64 brute force's closest hits with cuda_ad_rgb, and the
same hits as with llvm_ad_rgb where this Mitsuba build has that variant too, for every loop and
layout, and for packets (on 19,997 of the rays, so that every packet size ends on a partial packet;
each variant in its own process, as Mitsuba's variants do not mix). Skipped where no CUDA device
and cuda_ad_rgb variant are available."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

TRACE = textwrap.dedent("""
    import sys
    import numpy as np
    import mitsuba as mi
    mi.set_variant(sys.argv[1])
    from travlab import plugin, drjit_kernels as dk
    from travlab.drjit_kernels.config import parse_config_spec
    from checks import rays, soup
    v, f = soup(3, m=2000)
    o, d = rays(3, 20000, v)
    PARTIAL = 19997
    bvh = dk.build(v, f, cache=False)
    out = {}
    for spec in ("baseline", "baseline:loop=if_if:int_minmax=true", "kepler:persistent=true",
                 "baseline:layout=cwbvh8:int_minmax=true", "baseline:layout=cwbvh8:loop=if_if",
                 "baseline:node_fetch=texture:triangle_fetch=texture",
                 "baseline:node_fetch=words:triangle_fetch=words",
                 "baseline:triangle_test=watertight", "baseline:packet=4",
                 "baseline:layout=cwbvh8:int_minmax=true:stack_top=3:packet=8:packet_planes=true:child_loop=true",
                 "baseline:layout=cwbvh8:packet=16"):
        cfg = parse_config_spec(spec)
        n = PARTIAL if cfg.packet > 1 else len(o)
        h = dk.trace(dk.pack(bvh, layout=cfg.layout), dk.Rays.from_numpy(o[:n], d[:n]), cfg).numpy()
        out[spec + "/hit"], out[spec + "/tri"], out[spec + "/t"] = h["hit"], h["tri"], h["t"]
    np.savez(sys.argv[2], **out)
""")


def _available(variant: str) -> bool:
    probe = f"import mitsuba as mi; mi.set_variant('{variant}'); import drjit as dr; dr.eval(mi.Float(1) + 1)"
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=300)
    return r.returncode == 0


@pytest.mark.gpu
def test_cuda_hits_equal_brute_force_and_llvm_hits(tmp_path):
    if not _available("cuda_ad_rgb"):
        pytest.skip("no CUDA device with Mitsuba's cuda_ad_rgb variant here (run on a GPU machine)")
    from checks import rays, soup
    from oracle import unexplained_mismatches
    env_path = os.pathsep.join(p for p in (str(REPO / "src"), str(REPO), str(REPO / "tests"),
                                           os.environ.get("PYTHONPATH", "")) if p)
    variants = ["cuda_ad_rgb"] + (["llvm_ad_rgb"] if _available("llvm_ad_rgb") else [])
    results = {}
    for variant in variants:
        out = tmp_path / f"{variant}.npz"
        subprocess.run([sys.executable, "-c", TRACE, variant, str(out)], check=True, timeout=900,
                       env={**os.environ, "PYTHONPATH": env_path})
        results[variant] = np.load(out)
    v, f = soup(3, m=2000)
    o, d = rays(3, 20000, v)
    cuda = results["cuda_ad_rgb"]
    specs = sorted({k.rsplit("/", 1)[0] for k in cuda.files})
    for spec in specs:
        n = len(cuda[spec + "/hit"])
        bad = unexplained_mismatches(o[:n], d[:n], 0.0, np.inf, v, f, cuda[spec + "/hit"], cuda[spec + "/tri"],
                                     cuda[spec + "/t"])
        assert len(bad) == 0, (spec, bad[:10])
        if "llvm_ad_rgb" in results:
            a, b = results["llvm_ad_rgb"][spec + "/tri"], cuda[spec + "/tri"]
            assert np.mean(a == b) >= 0.9999, (spec, np.mean(a == b))


RELEASE = textwrap.dedent("""
    import numpy as np
    import mitsuba as mi
    mi.set_variant("cuda_ad_rgb")
    import drjit as dr
    from travlab import drjit_kernels as dk
    from travlab.drjit_kernels import memory
    from checks import soup
    v, f = soup(5, m=400_000)
    memory.release_cached_device_memory()
    before = memory._cuda_free()
    bvh = dk.build(v, f, builder="dsbvh", cache=False)
    held = before - memory._cuda_free()
    memory.release_cached_device_memory()
    print(before, held, before - memory._cuda_free())
""")


@pytest.mark.gpu
def test_released_device_memory_is_free_again():
    """After a device build, release_cached_device_memory() hands back what Dr.Jit's cache
    kept: cuMemGetInfo is back to within 64 MiB of its figure before the build (one flush
    alone left 42 GiB of a 20M-triangle build counted as used; memory._check depends on it)."""
    if not _available("cuda_ad_rgb"):
        pytest.skip("no CUDA device with Mitsuba's cuda_ad_rgb variant here (run on a GPU machine)")
    env_path = os.pathsep.join(p for p in (str(REPO / "src"), str(REPO), str(REPO / "tests"),
                                           os.environ.get("PYTHONPATH", "")) if p)
    r = subprocess.run([sys.executable, "-c", RELEASE], check=True, timeout=600, capture_output=True,
                       text=True, env={**os.environ, "PYTHONPATH": env_path})
    before, held, after = map(int, r.stdout.split()[-3:])
    assert held > 64 << 20, (before, held)                        # the build did keep memory
    assert after <= 64 << 20, (before, held, after)
