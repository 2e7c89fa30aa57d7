"""Mitsuba integrator ``traversal``: primary, AO and diffuse images traced by travlab's kernels.

    <integrator type="traversal">
        <string name="rays" value="ao"/>          <!-- primary | ao | diffuse -->
        <string name="config" value="kepler"/>    <!-- preset; any TraversalConfig flag overrides it -->
        <float name="ao_radius" value="250"/>
        <integer name="samples" value="32"/>      <!-- secondary rays per camera sample -->
    </integrator>

The integrator renders whole images in ``render()`` (not per sample), from the same batched
pieces as the benchmark: camera rays in 2D Morton order, N secondary rays per primary hit
(drjit_kernels.secondary_rays) in batches of 2^20, one ``dk.trace`` per batch. Batches are
sorted by their 6D Morton key only with ``sort=true``: the numpy sort costs more on the CPU
than it saves the LLVM kernel (sibenik AO: 3.1 s sorted, 2.1 s unsorted). With
``reference=true`` exactly the same rays go through Mitsuba's own intersector instead, so an
A/B difference of the two images measures the intersectors and nothing else.

Image: grey RGB, 0 where the camera ray misses.
    primary  |cos| between the camera ray and the geometric normal (an eye light)
    ao       share of the AO rays (length ao_radius, any hit) that hit nothing
    diffuse  obscurance from the unbounded diffuse rays (closest hit): the mean of
             1 - exp(-t / ao_radius) over the rays, t the closest hit's distance, 1 for a ray
             that escapes. Unlike AO it uses every ray's closest-hit distance, so the image
             shows (and an A/B image checks) the closest hits; the plain share of escaping
             rays would be black in any closed interior.
AOVs (channels after R, G, B): ``t`` (camera-ray hit distance, 0 on a miss) and
``triangle_id`` (travlab's global triangle id, -1 on a miss), both of each pixel's first
camera sample, which goes through the pixel centre; with ``stats=true`` also
``inner_nodes``, ``leaves``, ``triangle_tests`` and ``iterations``: the kernel's counts summed
over all rays of a camera sample (the camera ray and its secondary rays), averaged over spp.

The integrator returns what Mitsuba's film develops, so ``mi.render`` gives a TensorXf of
shape (H, W, 3 + AOVs) and ``film.bitmap()`` / ``film.write()`` work as usual.
Register with ``import plugin`` (active variant) and ``plugin.register()`` after every
``mi.set_variant``; ``plugin.use_variant(v)`` does both.
"""

from __future__ import annotations

import inspect
from collections import OrderedDict
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

import drjit_kernels as dk
from drjit_kernels.build import BUILDERS
from drjit_kernels.config import CHOICES, FIELDS, PRESETS, TraversalConfig, parse_config_spec
from drjit_kernels.rays.morton import morton_pixel_order
from drjit_kernels.rays.secondary import (BATCH_SIZE, DEFAULT_AO_FRACTION, secondary_rays,
                                          sorted_batches)

from .mitsuba_trace import mitsuba_any, mitsuba_closest
from .scene_triangles import finite_box, scene_triangles

NAME = "traversal"
RAY_TYPES = ("primary", "ao", "diffuse")
AOVS = ("t", "triangle_id")
STATS_AOVS = ("inner_nodes", "leaves", "triangle_tests", "iterations")
#: Mitsuba's default ray length, the "unbounded" length of diffuse rays for both intersectors.
UNBOUNDED = 3.4028234663852886e38
#: scenes whose triangles and packed BVH stay cached (least recently used dropped first).
MAX_CACHED_SCENES = 4


def channel_names(stats: bool = False) -> tuple:
    """The channels of a rendered image, in order: R, G, B, then the AOVs."""
    return ("R", "G", "B") + AOVS + (STATS_AOVS if stats else ())


# -- properties --------------------------------------------------------------------------

def _flag_kind(name: str) -> str:
    """The property type of a TraversalConfig flag, from the type of its default."""
    default = getattr(TraversalConfig(), name)
    return {bool: "bool", int: "int", float: "float", str: "string"}[type(default)]


#: property -> (kind, default, valid values or a description).
PROPERTIES = {
    "rays": ("string", "primary", RAY_TYPES),
    "config": ("string", "baseline", f"a preset ({', '.join(PRESETS)}), optionally followed by "
               ":flag=value changes, e.g. kepler:postpone=0"),
    "ao_radius": ("float", None, "a number > 0 (default: 5% of the scene's bounding-box diagonal); "
                  "the AO ray length, and the distance scale of the diffuse image"),
    "samples": ("int", 32, "an integer >= 1"),
    "reference": ("bool", False, (False, True)),
    "stats": ("bool", False, (False, True)),
    "sort": ("bool", False, (False, True)),
    "skip_unsupported": ("bool", False, (False, True)),
    "drop_nonfinite": ("bool", False, (False, True)),
    "builder": ("string", "sah", tuple(BUILDERS)),
    **{name: (_flag_kind(name), None, CHOICES.get(name, f"see TraversalConfig.{name}"))
       for name in FIELDS},
}

_KIND_WORDS = {"string": "a string", "int": "an integer", "float": "a number", "bool": "a boolean"}


def _valid_text(valid) -> str:
    if isinstance(valid, str):
        return valid
    return ", ".join(str(v).lower() if isinstance(v, bool) else str(v) for v in valid)


def _read_property(props, name: str):
    """The value of property ``name`` with its Mitsuba type checked against PROPERTIES."""
    kind, _, valid = PROPERTIES[name]
    ptype = props.type(name)
    T = mi.Properties.Type
    accepted = {"string": (T.String,), "int": (T.Integer,), "float": (T.Float, T.Integer),
                "bool": (T.Bool,)}[kind]
    if ptype not in accepted:
        got = str(ptype).split(".")[-1].lower()
        raise ValueError(f"{NAME} integrator: property {name!r} must be {_KIND_WORDS[kind]} "
                         f"({_valid_text(valid)}), got a {got} value")
    value = props[name]
    if kind == "float":
        value = float(value)
    elif kind == "int":
        value = int(value)
    elif kind == "bool":
        value = bool(value)
    else:
        value = str(value)
    if not isinstance(valid, str) and kind in ("string", "int") and value not in valid:
        raise ValueError(f"{NAME} integrator: property {name!r} = {value!r} is invalid; "
                         f"valid values: {_valid_text(valid)}")
    return value


def parse_properties(props) -> dict:
    """Every property of ``props`` checked and converted; the defaults for the others.

    Unknown names, wrong types and bad values raise ValueError naming the property and
    what is valid. The traversal flags are resolved into ``config`` (a TraversalConfig).
    """
    unknown = [k for k in props.keys() if k not in PROPERTIES]
    if unknown:
        raise ValueError(f"{NAME} integrator: unknown propert{'y' if len(unknown) == 1 else 'ies'} "
                         f"{', '.join(repr(k) for k in unknown)}; valid properties: "
                         f"{', '.join(PROPERTIES)}")
    given = {k: _read_property(props, k) for k in props.keys()}
    out = {name: given.get(name, spec[1]) for name, spec in PROPERTIES.items() if name not in FIELDS}
    if out["ao_radius"] is not None and not (np.isfinite(out["ao_radius"]) and out["ao_radius"] > 0):
        raise ValueError(f"{NAME} integrator: property 'ao_radius' = {out['ao_radius']!r} is invalid; "
                         f"valid values: {PROPERTIES['ao_radius'][2]}")
    if out["samples"] < 1:
        raise ValueError(f"{NAME} integrator: property 'samples' = {out['samples']!r} is invalid; "
                         "valid values: an integer >= 1")
    flags = {k: v for k, v in given.items() if k in FIELDS}
    try:
        parse_config_spec(out["config"])
    except ValueError as e:
        raise ValueError(f"{NAME} integrator: property 'config' = {out['config']!r}: {e}") from None
    try:
        out["config"] = parse_config_spec(out["config"], **flags)
    except ValueError as e:
        raise ValueError(f"{NAME} integrator: traversal flag properties "
                         f"({', '.join(f'{k}={v!r}' for k, v in flags.items())}): {e}") from None
    out["config_name"] = given.get("config", PROPERTIES["config"][1])
    out["flags"] = flags
    out["given"] = given
    if out["stats"] and out["reference"]:
        raise ValueError(f"{NAME} integrator: properties 'stats' and 'reference' cannot both be true: "
                         "Mitsuba's intersector reports no traversal statistics")
    return out


# -- per-scene data: triangles and packed BVHs, built once ---------------------------------

@dataclass
class SceneData:
    """What the integrator keeps per scene: its triangles, normals and packed BVHs."""
    soup: object
    normals: np.ndarray                    # (M, 3) float64 unit geometric normals
    box: tuple                             # (lo, hi) float64
    bvh: object = None
    accels: dict = field(default_factory=dict)

    @property
    def diagonal(self) -> float:
        return float(np.linalg.norm(self.box[1] - self.box[0]))

    def accel(self, cfg: TraversalConfig):
        key = (cfg.layout, cfg.stack_size)
        if key not in self.accels:
            self.accels[key] = dk.pack(self.bvh, layout=cfg.layout, stack_size=cfg.stack_size)
        return self.accels[key]


_SCENES: OrderedDict = OrderedDict()


def _fingerprint(scene) -> tuple:
    """Identifies a live scene and its geometry cheaply: object id, shapes, their sizes, bounds.

    mi.Scene cannot be weakly referenced; the id alone could be reused by a later scene.
    """
    bbox = scene.bbox()
    return (id(scene), mi.variant(),
            tuple(sorted((s.id(), type(s).__name__, int(s.primitive_count())) for s in scene.shapes())),
            tuple(bbox.min), tuple(bbox.max))


def scene_data(scene, skip_unsupported: bool = False, progress=None, builder: str = "sah",
               drop_nonfinite: bool = False) -> SceneData:
    """Triangles and BVH of ``scene``, cached per scene object (and by dk.build on disk)."""
    key = (_fingerprint(scene), skip_unsupported, builder, drop_nonfinite)
    if key in _SCENES:
        _SCENES.move_to_end(key)
        return _SCENES[key]
    soup = scene_triangles(scene, skip_unsupported=skip_unsupported, drop_nonfinite=drop_nonfinite)
    v = soup.vertices.astype(np.float64)
    f = soup.faces.astype(np.int64)
    with np.errstate(invalid="ignore"):
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]) if len(f) else np.zeros((0, 3))
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    box = finite_box(v)
    data = SceneData(soup=soup, normals=n, box=box)
    if soup.n_triangles:
        cb = (lambda done, total: progress("building BVH", done, total)) if progress else None
        data.bvh = dk.build(soup.vertices, soup.faces, builder=builder, progress=cb,
                            drop_nonfinite=drop_nonfinite)
    _SCENES[key] = data
    while len(_SCENES) > MAX_CACHED_SCENES:
        _SCENES.popitem(last=False)
    return data


def clear_cache():
    """Forget every cached scene (their BVHs stay in dk.build's disk cache)."""
    _SCENES.clear()


# -- the two intersectors on identical ray buffers ----------------------------------------

def _trace_has_stats() -> bool:
    return "stats" in inspect.signature(dk.trace).parameters


class _Kernels:
    """travlab's kernels; per-ray statistics (numpy) when asked."""

    def __init__(self, data: SceneData, cfg: TraversalConfig, stats: bool):
        self.data, self.cfg, self.stats = data, cfg, stats
        if stats and not _trace_has_stats():
            raise RuntimeError(f"{NAME} integrator: stats=true needs kernel statistics "
                               "(drjit_kernels.trace(..., stats=True)), which this version of "
                               "drjit_kernels does not provide")
        self.accel = data.accel(cfg) if data.bvh is not None else None

    def _trace(self, rays, any_hit):
        n = len(rays)
        if self.accel is None:
            stats = {k: np.zeros(n, np.uint32) for k in STATS_AOVS} if self.stats else None
            return np.zeros(n, bool), np.zeros(n, np.float32), np.full(n, -1, np.int64), stats
        kw = {"stats": True} if self.stats else {}
        hits = dk.trace(self.accel, rays, self.cfg, any_hit=any_hit, **kw)
        h = hits.numpy()
        stats = None
        if self.stats:
            missing = [k for k in STATS_AOVS if k not in (hits.stats or {})]
            if missing:
                raise RuntimeError(f"{NAME} integrator: drjit_kernels.trace(stats=True) returned no "
                                   f"counter(s) {', '.join(missing)}")
            stats = {k: np.array(hits.stats[k]) for k in STATS_AOVS}
        tri = np.where(h["hit"], h["tri"].astype(np.int64), -1)
        return h["hit"], h["t"], tri, stats

    def closest(self, rays):
        return self._trace(rays, False)

    def occluded(self, rays):
        hit, _, _, stats = self._trace(rays, True)
        return hit, stats


class _Mitsuba:
    """Mitsuba's intersector (Embree / OptiX) on the same rays, hits mapped to global ids."""

    def __init__(self, data: SceneData):
        self.data = data

    def closest(self, rays):
        soup = self.data.soup
        t, shape, prim, valid = mitsuba_closest(soup.scene, rays, coherent=False)
        hit = np.array(valid)
        tri = np.where(hit, np.array(soup.global_ids(shape, prim)).astype(np.int64), -1) if \
            soup.n_triangles else np.full(len(hit), -1, np.int64)
        return hit, np.where(hit, np.array(t), np.float32(np.inf)), tri, None

    def occluded(self, rays):
        return np.array(mitsuba_any(self.data.soup.scene, rays)), None


# -- rendering ----------------------------------------------------------------------------

def _seed_int(seed) -> int:
    if isinstance(seed, (int, np.integer)):
        return int(seed)
    return int(dr.ravel(seed)[0]) if dr.width(seed) else 0


def _jitter(s: int, seed: int) -> tuple:
    """Sub-pixel offset of camera sample ``s``: the centre for s = 0, then an R2 sequence
    (Roberts 2018) shifted per seed."""
    if s == 0:
        return 0.5, 0.5
    g = 1.32471795724474602596
    shift = (seed * 0.6180339887498949) % 1.0
    return (0.5 + s / g + shift) % 1.0, (0.5 + s / (g * g) + shift) % 1.0


def camera_rays(sensor, width: int, height: int, order: np.ndarray, offset=(0.5, 0.5)):
    """(Rays, o, d) of one ray per pixel in ``order``, at sub-pixel ``offset``; tmin = 0,
    tmax = the sensor's far clip, as Mitsuba's own camera rays."""
    idx = mi.UInt32(order)
    pos = mi.Point2f(mi.Float(idx % width) + offset[0], mi.Float(idx // width) + offset[1])
    ray, _ = sensor.sample_ray(0.0, 0.5, pos / mi.ScalarPoint2f(width, height), mi.Point2f(0.5))
    n = len(order)
    o = np.broadcast_to(np.array(ray.o, np.float64).reshape(3, -1).T, (n, 3)).copy()
    d = np.broadcast_to(np.array(ray.d, np.float64).reshape(3, -1).T, (n, 3)).copy()
    maxt = np.broadcast_to(np.array(ray.maxt, np.float32), (n,))
    return dk.Rays.from_numpy(o, d, 0.0, maxt), o, d


class _NoProgress:
    def __call__(self, stage, done, total):
        pass


def _make_class():
    base = mi.SamplingIntegrator

    class TraversalIntegrator(base):
        """Images of primary, AO or diffuse rays traced by travlab's kernels (see module doc)."""

        def __init__(self, props=None):
            props = mi.Properties() if props is None else props
            super().__init__(props)
            opts = parse_properties(props)
            self.rays = opts["rays"]
            self.config = opts["config"]
            self.config_name = opts["config_name"]
            self.flags = opts["flags"]
            self.ao_radius = opts["ao_radius"]
            self.samples = opts["samples"]
            self.reference = opts["reference"]
            self.stats = opts["stats"]
            self.sort = opts["sort"]
            self.skip_unsupported = opts["skip_unsupported"]
            self.drop_nonfinite = opts["drop_nonfinite"]
            self.builder = opts["builder"]
            #: the properties as given (typed), e.g. to derive a variant of this integrator.
            self.properties = dict(opts["given"])
            #: callable(stage, done, total) told about long work (the CLI sets one).
            self.progress = None
            #: facts of the last render: ray counts, AO radius used, BVH build time.
            self.last_render = {}

        def aov_names(self):
            return list(AOVS + (STATS_AOVS if self.stats else ()))

        def channel_names(self):
            return channel_names(self.stats)

        def to_string(self):
            flags = ", ".join(f"{k}={v}" for k, v in self.config.flags().items())
            return (f"TraversalIntegrator[rays={self.rays}, config={self.config_name} ({flags}), "
                    f"samples={self.samples}, ao_radius={self.ao_radius}, "
                    f"intersector={'mitsuba' if self.reference else 'travlab'}, stats={self.stats}]")

        def sample(self, scene, sampler, ray, medium=None, active=True):
            raise RuntimeError(f"the {NAME} integrator renders whole images through render() "
                               "(mi.render); it has no per-sample evaluation")

        def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
            """Render the whole image with batched traces and develop it through the film."""
            if isinstance(sensor, int):
                sensors = scene.sensors()
                if not 0 <= sensor < len(sensors):
                    raise ValueError(f"sensor index {sensor} out of range: the scene has "
                                     f"{len(sensors)} sensor(s)")
                sensor = sensors[sensor]
            _sync_backend()
            film = sensor.film()
            aovs = self.aov_names()
            n_channels = film.prepare(aovs)
            n_base = film.base_channels_count()
            if n_base not in (1, 2, 3, 4) or n_channels != n_base + 1 + len(aovs):
                raise ValueError(f"{NAME} integrator: film {type(film).__name__} with {n_base} base "
                                 "channels is not supported; use an hdrfilm (rgb, rgba or luminance)")
            spp = int(spp) or int(sensor.sampler().sample_count())
            channels = self.render_channels(scene, sensor, seed=_seed_int(seed), spp=spp)
            w, h = (int(x) for x in film.crop_size())
            value, alpha = channels["value"], channels["alpha"]
            base = {1: [value], 2: [value, alpha], 3: [value] * 3, 4: [value] * 3 + [alpha]}[n_base]
            stack = base + [np.ones_like(value)] + [channels[k] for k in aovs]
            block = mi.ImageBlock(mi.TensorXf(np.stack(stack, axis=-1).astype(np.float32)),
                                  offset=film.crop_offset(), rfilter=None, normalize=False)
            film.put_block(block)
            return film.develop() if develop else mi.TensorXf()

        def render_channels(self, scene, sensor=0, seed: int = 0, spp: int = 1) -> dict:
            """The image as numpy (H, W) arrays: "value" (the grey shading), "alpha" (share
            of camera samples that hit) and one array per AOV."""
            if isinstance(sensor, int):
                sensor = scene.sensors()[sensor]
            _sync_backend()
            progress = self.progress or _NoProgress()
            data = scene_data(scene, self.skip_unsupported, progress, self.builder, self.drop_nonfinite)
            inter = _Mitsuba(data) if self.reference else _Kernels(data, self.config, self.stats)
            film = sensor.film()
            w, h = (int(x) for x in film.crop_size())
            npx = w * h
            # Per-pixel rotations are seeded by the pixel's id in the whole film, so a crop
            # window renders the same rays as the full image there.
            (fw, fh), (ox, oy) = (int(x) for x in film.size()), (int(x) for x in film.crop_offset())
            order = morton_pixel_order(w, h).astype(np.int64)
            ao_radius = self.ao_radius or DEFAULT_AO_FRACTION * max(data.diagonal, 1e-30)
            value = np.zeros(npx)
            alpha = np.zeros(npx)
            t0 = np.zeros(npx, np.float32)
            tri0 = np.full(npx, -1.0, np.float32)
            stats = {k: np.zeros(npx) for k in STATS_AOVS} if self.stats else {}
            n_primary = n_secondary = 0
            per_sample = self.samples if self.rays != "primary" else 0
            total = spp * npx * (1 + per_sample)
            done = 0
            for s in range(spp):
                progress(f"{self.rays} rays", done, total)
                rays, o, d = camera_rays(sensor, w, h, order.astype(np.uint32), _jitter(s, seed))
                hit, t, tri, st = inter.closest(rays)
                n_primary += npx
                done += npx
                if s == 0:
                    t0[order] = np.where(hit, t, 0.0)
                    tri0[order] = tri.astype(np.float32)
                alpha[order] += hit
                for k, a in (st or {}).items():
                    stats[k][order] += a
                hi = np.flatnonzero(hit)
                if self.rays == "primary":
                    value[order[hi]] += np.abs(np.sum(data.normals[tri[hi]] * d[hi], axis=1))
                    continue
                film_pixel = (order // w + oy) * fw + order % w + ox
                keys = (film_pixel.astype(np.uint64) + np.uint64(fw * fh) * np.uint64(s + spp * seed)) \
                    & np.uint64(0xFFFFFFFF)
                chunk = max(1, BATCH_SIZE // self.samples)
                for start in range(0, len(hi), chunk):
                    sel = hi[start:start + chunk]
                    p = o[sel] + d[sel] * t[sel, None].astype(np.float64)
                    so, sd, src = secondary_rays(p, data.normals[tri[sel]], d[sel], keys[sel],
                                                 self.samples, *data.box)
                    idx = sorted_batches(so, sd, *data.box, batch_size=len(so), sort=self.sort)[0]
                    owner = order[sel[src[idx]]]
                    if self.rays == "ao":
                        blocked, st2 = inter.occluded(dk.Rays.from_numpy(so[idx], sd[idx], 0.0, ao_radius))
                        free = ~blocked
                    else:
                        hit2, t2, _, st2 = inter.closest(dk.Rays.from_numpy(so[idx], sd[idx], 0.0, UNBOUNDED))
                        free = np.where(hit2, -np.expm1(-np.where(hit2, t2, 0.0) / ao_radius), 1.0)
                    value += np.bincount(owner, weights=free, minlength=npx) / self.samples
                    for k, a in (st2 or {}).items():
                        stats[k] += np.bincount(owner, weights=a, minlength=npx)
                    n_secondary += len(so)
                    done += len(so)
                    progress(f"{self.rays} rays", done, total)
                done += (npx - len(hi)) * per_sample
            progress(f"{self.rays} rays", total, total)
            self.last_render = {"primary_rays": n_primary, "secondary_rays": n_secondary,
                                "ao_radius": ao_radius if self.rays != "primary" else None,
                                "triangles": data.soup.n_triangles, "spp": spp,
                                "build_seconds": getattr(data.bvh, "build_seconds", 0.0),
                                "skipped_shapes": list(data.soup.skipped)}
            out = {"value": value / spp, "alpha": alpha / spp, "t": t0, "triangle_id": tri0}
            out.update({k: v / spp for k, v in stats.items()})
            return {k: np.asarray(v, np.float32).reshape(h, w) for k, v in out.items()}

    return TraversalIntegrator


def _sync_backend():
    """Point drjit_kernels at the backend of the active Mitsuba variant."""
    variant = mi.variant()
    dk.set_backend("cuda" if variant.startswith("cuda") else "llvm", ad="_ad_" in variant)


_CLASSES: dict = {}


def integrator_class():
    """The TraversalIntegrator class of the active variant (Mitsuba types are per variant)."""
    variant = mi.variant()
    if variant is None:
        raise RuntimeError("no Mitsuba variant is set: call mi.set_variant(...) first")
    if variant not in _CLASSES:
        _CLASSES[variant] = _make_class()
    return _CLASSES[variant]


def register() -> None:
    """Register integrator "traversal" for the active variant. Mitsuba's plugin registry is
    per variant: call again after ``mi.set_variant`` (``plugin.use_variant`` does)."""
    cls = integrator_class()
    mi.register_integrator(NAME, lambda props: cls(props))
