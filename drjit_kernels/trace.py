"""trace(): rays through a packed BVH with one of the kernel variants."""

from __future__ import annotations

import drjit as dr

from .backend import backend
from .config import TraversalConfig, parse_config_spec
from .layout import LAYOUTS
from .memory import check_trace_memory
from .rays.buffers import Hits, Rays
from .kernels.cwbvh8 import trace_cwbvh8
from .kernels.if_if import trace_if_if
from .kernels.while_while import trace_while_while


def canonical_rays(rays: Rays):
    """(o, d, tmin, tmax, valid) with the values the kernels rely on.

    -0.0 in origins becomes +0.0; tmin is clamped to +0 (rays start at the origin at
    the earliest). A ray with a non-finite origin or direction, a zero direction, a NaN
    tmin or tmax, or tmax <= tmin is invalid: it returns a miss without traversal.
    """
    t = backend()
    o = t.Array3f(rays.o) + 0.0
    d = t.Array3f(rays.d)
    tmin = dr.select(rays.tmin > 0.0, t.Float(rays.tmin), 0.0)
    tmax = t.Float(rays.tmax)
    finite = dr.all(dr.isfinite(o)) & dr.all(dr.isfinite(d))
    valid = finite & (dr.squared_norm(d) > 0.0) & (tmax > tmin) & ~dr.isnan(t.Float(rays.tmin))
    return o, d, tmin, tmax, valid


def check_accel(accel, cfg: TraversalConfig):
    if getattr(accel, "layout", None) not in LAYOUTS or not hasattr(accel, "sources"):
        raise TypeError(f"trace() needs a packed BVH from drjit_kernels.pack(), got {type(accel).__name__}")
    if accel.layout != cfg.layout:
        raise ValueError(f"the BVH is packed in layout {accel.layout!r}, but the config asks for "
                         f"layout={cfg.layout!r}; pack it with layout={cfg.layout!r} or change the config")
    t = backend()
    if accel.backend != t.name:
        raise ValueError(f"the BVH was packed for the {accel.backend} backend, but {t.name} is active")
    if accel.depth > cfg.stack_size - 1:
        raise ValueError(f"the {accel.layout} BVH has depth {accel.depth}, too deep for stack_size={cfg.stack_size} "
                         f"(needs stack_size >= {accel.depth + 1})")


def prepare_rays(rays: Rays):
    """canonical_rays, evaluated: the input of launch()."""
    prepared = canonical_rays(rays)
    dr.eval(*prepared)
    return prepared


#: (layout, loop) -> kernel(accel, rays, cfg, any_hit, stats) -> (hitT, hitAddr, counters).
KERNELS = {
    ("bvh2", "while_while"): trace_while_while,
    ("bvh2", "if_if"): trace_if_if,
    ("cwbvh8", "while_while"): trace_cwbvh8,
    ("cwbvh8", "if_if"): trace_cwbvh8,
}


def launch(accel, prepared, cfg: TraversalConfig, any_hit: bool, stats: bool = False):
    """The trace kernel alone, in one ``dr.eval``: (hitT, hitAddr, counters) per ray."""
    out = KERNELS[cfg.layout, cfg.loop](accel, prepared, cfg, any_hit, stats)
    dr.eval(out)
    return out


def trace(accel, rays: Rays, config: TraversalConfig | str = "baseline",
          any_hit: bool = False, stats: bool = False) -> Hits:
    """Closest hit (or any hit with ``any_hit=True``) of every ray.

    Returns Hits with t (inf on a miss), triangle id (NO_HIT on a miss), Mitsuba-style
    barycentrics u, v and the hit mask; with ``stats``, ``Hits.stats`` holds per-ray
    UInt32 counters (inner_nodes, leaves, triangle_tests, iterations). Three kernels run:
    ray preparation, the trace kernel (launch) and the hit post-processing.
    """
    cfg = config if isinstance(config, TraversalConfig) else parse_config_spec(config)
    check_accel(accel, cfg)
    check_trace_memory(len(rays), stats=stats)
    prepared = prepare_rays(rays)
    hitT, hitAddr, counters = launch(accel, prepared, cfg, any_hit, stats)
    hits = finish_hits(accel, prepared[0], prepared[1], hitT, hitAddr)
    hits.stats = counters
    return hits


def finish_hits(accel, o, d, hitT, hitAddr) -> Hits:
    """Hits from a kernel's (hitT, hitAddr): triangle ids, and barycentrics from the raw
    vertices at the kernel's t (the same for every triangle test)."""
    t = backend()
    hit = hitAddr >= 0
    slot = t.UInt32(dr.select(hit, hitAddr, 0))
    v0, v1, v2 = (t.Array3f(dr.gather(t.Array4f, accel.verts, slot + k, hit).xyz) for k in range(3))
    p = dr.fma(d, hitT, o)
    # Mitsuba's convention: p = (1 - u - v) v0 + u v1 + v v2.
    e1, e2, ep = v1 - v0, v2 - v0, p - v0
    d11, d12, d22 = dr.dot(e1, e1), dr.dot(e1, e2), dr.dot(e2, e2)
    dp1, dp2 = dr.dot(ep, e1), dr.dot(ep, e2)
    inv = dr.rcp(d11 * d22 - d12 * d12)
    u = (d22 * dp1 - d12 * dp2) * inv
    v = (d11 * dp2 - d12 * dp1) * inv
    index = slot // accel.index_stride if accel.index_stride > 1 else slot
    tri = dr.select(hit, dr.gather(t.UInt32, accel.tri_index, index, hit), 0xFFFFFFFF)
    out = Hits(t=dr.select(hit, hitT, dr.inf), tri=tri, u=dr.select(hit, u, 0.0),
               v=dr.select(hit, v, 0.0), hit=hit)
    return out.eval()
