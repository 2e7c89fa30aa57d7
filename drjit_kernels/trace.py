"""trace(): rays through a packed BVH with one of the kernel variants."""

from __future__ import annotations

import drjit as dr

from .backend import backend
from .config import TraversalConfig, resolve_config
from .layout_bvh2 import Bvh2
from .rays import Hits, Rays
from .traverse_while_while import trace_while_while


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


def check_accel(accel: Bvh2, cfg: TraversalConfig):
    if not isinstance(accel, Bvh2):
        raise TypeError(f"trace() needs a packed BVH from drjit_kernels.pack(), got {type(accel).__name__}")
    t = backend()
    if accel.backend != t.name:
        raise ValueError(f"the BVH was packed for the {accel.backend} backend, but {t.name} is active")
    if accel.depth > cfg.stack_size - 1:
        raise ValueError(f"the BVH has depth {accel.depth}, too deep for stack_size={cfg.stack_size} "
                         f"(needs stack_size >= {accel.depth + 1})")


def prepare_rays(rays: Rays):
    """canonical_rays, evaluated: the input of launch()."""
    prepared = canonical_rays(rays)
    dr.eval(*prepared)
    return prepared


def launch(accel: Bvh2, prepared, cfg: TraversalConfig, any_hit: bool):
    """The trace kernel alone, in one ``dr.eval``: (hitT, hitAddr) per ray."""
    o, d, tmin, tmax, valid = prepared
    hitT, hitAddr = trace_while_while(accel.nodes, accel.tris, o, d, tmin, tmax, valid,
                                      any_hit, cfg.int_minmax, cfg.stack_size)
    dr.eval(hitT, hitAddr)
    return hitT, hitAddr


def trace(accel: Bvh2, rays: Rays, config: TraversalConfig | str = "baseline",
          any_hit: bool = False) -> Hits:
    """Closest hit (or any hit with ``any_hit=True``) of every ray.

    Returns Hits with t (inf on a miss), triangle id (NO_HIT on a miss), Mitsuba-style
    barycentrics u, v and the hit mask. Three kernels run: ray preparation, the trace
    kernel (launch) and the hit post-processing (ids, barycentrics).
    """
    cfg = config if isinstance(config, TraversalConfig) else resolve_config(config)
    check_accel(accel, cfg)
    prepared = prepare_rays(rays)
    hitT, hitAddr = launch(accel, prepared, cfg, any_hit)
    return finish_hits(accel, prepared[0], prepared[1], hitT, hitAddr)


def finish_hits(accel: Bvh2, o, d, hitT, hitAddr) -> Hits:
    """Hits from a kernel's (hitT, hitAddr): triangle ids and barycentrics of the hits."""
    t = backend()
    hit = hitAddr >= 0
    slot = t.UInt32(dr.select(hit, hitAddr, 0))
    w0 = dr.gather(t.Array4f, accel.tris, slot, hit)
    w1 = dr.gather(t.Array4f, accel.tris, slot + 1, hit)
    w2 = dr.gather(t.Array4f, accel.tris, slot + 2, hit)
    # Woop gives the weights of v0, v1 at the kernel's t; Mitsuba reports those of v1, v2.
    Ox = w1.w + dr.fma(o.x, w1.x, dr.fma(o.y, w1.y, o.z * w1.z))
    Dx = dr.fma(d.x, w1.x, dr.fma(d.y, w1.y, d.z * w1.z))
    Oy = w2.w + dr.fma(o.x, w2.x, dr.fma(o.y, w2.y, o.z * w2.z))
    Dy = dr.fma(d.x, w2.x, dr.fma(d.y, w2.y, d.z * w2.z))
    bu = dr.fma(hitT, Dx, Ox)
    bv = dr.fma(hitT, Dy, Oy)
    tri = dr.select(hit, dr.gather(t.UInt32, accel.tri_index, slot, hit), 0xFFFFFFFF)
    out = Hits(t=dr.select(hit, hitT, dr.inf), tri=tri,
               u=dr.select(hit, bv, 0.0), v=dr.select(hit, 1.0 - bu - bv, 0.0), hit=hit)
    return out.eval()
