"""On a CUDA device: the kernels give the same hits with cuda_ad_rgb as with llvm_ad_rgb, for
every loop and layout (each variant in its own process, as Mitsuba's variants do not mix).
Skipped where no CUDA device and cuda_ad_rgb variant are available."""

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
    bvh = dk.build(v, f, cache=False)
    out = {}
    for spec in ("baseline", "baseline:loop=if_if:int_minmax=true", "kepler:persistent=true",
                 "baseline:layout=cwbvh8:int_minmax=true", "baseline:layout=cwbvh8:loop=if_if",
                 "baseline:node_fetch=texture:triangle_fetch=texture",
                 "baseline:triangle_test=watertight"):
        cfg = parse_config_spec(spec)
        h = dk.trace(dk.pack(bvh, layout=cfg.layout), dk.Rays.from_numpy(o, d), cfg).numpy()
        out[spec] = h["tri"]
    np.savez(sys.argv[2], **out)
""")


def _cuda_available() -> bool:
    probe = "import mitsuba as mi; mi.set_variant('cuda_ad_rgb'); import drjit as dr; dr.eval(mi.Float(1) + 1)"
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=300)
    return r.returncode == 0


@pytest.mark.gpu
def test_cuda_hits_equal_llvm_hits(tmp_path):
    if not _cuda_available():
        pytest.skip("no CUDA device with Mitsuba's cuda_ad_rgb variant here (run on a GPU machine)")
    env_path = f"{REPO / 'src'}:{REPO}:{REPO / 'tests'}"
    results = {}
    for variant in ("llvm_ad_rgb", "cuda_ad_rgb"):
        out = tmp_path / f"{variant}.npz"
        subprocess.run([sys.executable, "-c", TRACE, variant, str(out)], check=True, timeout=900,
                       env={**os.environ, "PYTHONPATH": env_path})
        results[variant] = np.load(out)
    for spec in results["llvm_ad_rgb"].files:
        a, b = results["llvm_ad_rgb"][spec], results["cuda_ad_rgb"][spec]
        assert np.mean(a == b) >= 0.9999, (spec, np.mean(a == b))
