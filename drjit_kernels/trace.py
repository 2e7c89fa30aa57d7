"""trace(): rays through a packed BVH with one of the kernel variants."""

from __future__ import annotations

import warnings

import drjit as dr

from .backend import backend
from .config import TraversalConfig, parse_config_spec
from .kernels.analytic import analytic_uv
from .kernels.instance import instance_record, to_instance
from .layout import LAYOUTS
from .layout.woop import ANALYTIC_MARK
from .memory import check_trace_memory
from .precision import WOOP_MAX_RATIO
from .rays.buffers import Hits, Rays
from .kernels.cwbvh8 import trace_cwbvh8
from .kernels.if_if import trace_if_if
from .kernels.packet import trace_packet
from .kernels.packet_cwbvh8 import trace_packet_cwbvh8
from .kernels.while_while import trace_while_while


def canonical_rays(rays: Rays, origin=(0.0, 0.0, 0.0)):
    """(o, d, tmin, tmax, valid) with the values the kernels rely on.

    Origins are shifted into the BVH's frame (``origin``, build/frame.py: one float32
    rounding, none where the origin is near the scene) and -0.0 in them becomes +0.0; tmin
    is clamped to +0 (rays start at the origin at the earliest). A ray with a non-finite
    origin or direction, a zero direction, a NaN tmin or tmax, or tmax <= tmin is invalid:
    it returns a miss without traversal. An invalid ray's tmax is 0, so that ``tmax > tmin``
    says whether a ray is valid (persistent.load_ray reads it so for packets).
    """
    t = backend()
    o = t.Array3f(rays.o)
    if any(origin):
        o = o - t.Array3f(*(float(c) for c in origin))
    o = o + 0.0
    d = t.Array3f(rays.d)
    tmin = dr.select(rays.tmin > 0.0, t.Float(rays.tmin), 0.0)
    tmax = t.Float(rays.tmax)
    finite = dr.all(dr.isfinite(o)) & dr.all(dr.isfinite(d))
    valid = finite & (dr.squared_norm(d) > 0.0) & (tmax > tmin) & ~dr.isnan(t.Float(rays.tmin))
    return o, d, tmin, dr.select(valid, tmax, 0.0), valid


def check_accel(accel, cfg: TraversalConfig):
    if getattr(accel, "layout", None) not in LAYOUTS or not hasattr(accel, "sources"):
        raise TypeError(f"trace() needs a packed BVH from drjit_kernels.pack(), got {type(accel).__name__}")
    if accel.layout != cfg.layout:
        raise ValueError(f"the BVH is packed in layout {accel.layout!r}, but the config asks for "
                         f"layout={cfg.layout!r}; pack it with layout={cfg.layout!r} or change the config")
    t = backend()
    if accel.backend != t.name:
        raise ValueError(f"the BVH was packed for the {accel.backend} backend, but {t.name} is active")
    if cfg.postpone and getattr(accel, "instances", None) is not None:
        raise ValueError(f"TraversalConfig.postpone={cfg.postpone} does not apply to a scene with instances: a "
                         "parked leaf would have to remember whether it belongs to the top level or to an "
                         "instance; use postpone=0")
    if cfg.packet > 1 and (getattr(accel, "prims", None) is not None or getattr(accel, "instances", None) is not None):
        raise ValueError(f"TraversalConfig.packet={cfg.packet} traces triangle-only scenes; this one has "
                         f"{'instances' if getattr(accel, 'instances', None) is not None else 'analytic primitives'}"
                         ": use packet=1")
    if cfg.packet > 1 and cfg.layout not in PACKET_KERNELS:
        raise ValueError(f"TraversalConfig.packet={cfg.packet}: layout {cfg.layout!r} has no packet kernel "
                         f"(packets run on {', '.join(PACKET_KERNELS)}); use packet=1")
    if accel.depth > cfg.stack_size - 1:
        raise ValueError(f"the {accel.layout} BVH has depth {accel.depth}, too deep for stack_size={cfg.stack_size} "
                         f"(needs stack_size >= {accel.depth + 1})")


def prepare_rays(rays: Rays, origin=(0.0, 0.0, 0.0)):
    """canonical_rays, evaluated: the input of launch() (``origin``: the accel's)."""
    prepared = canonical_rays(rays, origin)
    dr.eval(*prepared)
    return prepared


#: (layout, loop) -> kernel(accel, rays, cfg, any_hit, stats) -> (hitT, hitAddr, counters).
KERNELS = {
    ("bvh2", "while_while"): trace_while_while,
    ("bvh2", "if_if"): trace_if_if,
    ("cwbvh8", "while_while"): trace_cwbvh8,
    ("cwbvh8", "if_if"): trace_cwbvh8,
}
#: the packet kernels (TraversalConfig.packet > 1), per layout.
PACKET_KERNELS = {"bvh2": trace_packet, "cwbvh8": trace_packet_cwbvh8}


def resolve_test(cfg: TraversalConfig, accel) -> TraversalConfig:
    """``cfg`` with ``triangle_test="auto"`` replaced by the test for ``accel``'s scene: Woop
    where its error bound is small enough there (precision.WOOP_MAX_RATIO), else
    Möller–Trumbore. An explicit ``woop`` beyond the bound warns, once per accel."""
    ratio = getattr(accel, "woop_ratio", 0.0)
    if cfg.triangle_test == "auto":
        return cfg.replace(triangle_test="woop" if ratio <= WOOP_MAX_RATIO else "moller_trumbore")
    if cfg.triangle_test == "woop" and ratio > WOOP_MAX_RATIO and not getattr(accel, "_woop_warned", False):
        accel._woop_warned = True
        warnings.warn(f"triangle_test=woop on a scene where its error bound is {ratio:.2g} of the median "
                      f"triangle's smallest altitude (above {WOOP_MAX_RATIO:g}; README, Limits): rays "
                      "crossing within that share of an edge may get wrong hits; triangle_test=auto "
                      "uses moller_trumbore here", RuntimeWarning, stacklevel=3)
    return cfg


def launch(accel, prepared, cfg: TraversalConfig, any_hit: bool, stats: bool = False):
    """The trace kernel alone, in one ``dr.eval``: (hitT, hitAddr, counters) per ray."""
    cfg = resolve_test(cfg, accel)
    kernel = PACKET_KERNELS[cfg.layout] if cfg.packet > 1 else KERNELS[cfg.layout, cfg.loop]
    out = kernel(accel, prepared, cfg, any_hit, stats)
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
    prepared = prepare_rays(rays, accel.origin)
    hitT, hitAddr, counters, hitInst = launch(accel, prepared, cfg, any_hit, stats)
    hits = finish_hits(accel, prepared[0], prepared[1], hitT, hitAddr, hitInst)
    hits.stats = counters
    return hits


def finish_hits(accel, o, d, hitT, hitAddr, hitInst=None) -> Hits:
    """Hits from a kernel's (hitT, hitAddr, hitInst): primitive ids, and barycentrics from
    the raw vertices at the kernel's t (the same for every triangle test), or an analytic
    primitive's (u, v). A hit inside an instance is finished in its group's frame, and its
    id is the instance's first id plus the primitive's in the group."""
    t = backend()
    hit = hitAddr >= 0
    slot = t.UInt32(dr.select(hit, hitAddr, 0))
    base = None
    if hitInst is not None:
        inside = hit & (hitInst >= 0)
        rows, T, _, first = instance_record(accel.instances, t.UInt32(dr.select(inside, hitInst, 0)))
        oi, di = to_instance(rows, T, o, d)
        o, d = dr.select(inside, oi, o), dr.select(inside, di, d)
        base = dr.select(inside, first, 0)
    v0, v1, v2 = (t.Array3f(dr.gather(t.Array4f, accel.verts, slot + k, hit).xyz) for k in range(3))
    # Mitsuba's convention: p = (1 - u - v) v0 + u v1 + v v2. The hit point relative to v0 is
    # formed from (o - v0), not from p, so that its error scales with the ray's distance to
    # the triangle, as the vertex tests' own (precision.py), not with the frame's size.
    e1, e2, ep = v1 - v0, v2 - v0, dr.fma(d, hitT, o - v0)
    d11, d12, d22 = dr.dot(e1, e1), dr.dot(e1, e2), dr.dot(e2, e2)
    dp1, dp2 = dr.dot(ep, e1), dr.dot(ep, e2)
    inv = dr.rcp(d11 * d22 - d12 * d12)
    u = (d22 * dp1 - d12 * dp2) * inv
    v = (d11 * dp2 - d12 * dp1) * inv
    if accel.prims is not None:       # analytic primitives: Mitsuba's (u, v) of each shape
        r0 = dr.gather(t.Array4f, accel.verts, slot, hit)
        analytic = hit & (r0.x == ANALYTIC_MARK)
        ua, va = analytic_uv(accel.prims, t.UInt32(r0.z), o, d, hitT)
        u, v = dr.select(analytic, ua, u), dr.select(analytic, va, v)
    index = slot // accel.index_stride if accel.index_stride > 1 else slot
    tri = dr.gather(t.UInt32, accel.tri_index, index, hit)
    if base is not None:
        tri += base
    tri = dr.select(hit, tri, 0xFFFFFFFF)
    out = Hits(t=dr.select(hit, hitT, dr.inf), tri=tri, u=dr.select(hit, u, 0.0),
               v=dr.select(hit, v, 0.0), hit=hit)
    return out.eval()
