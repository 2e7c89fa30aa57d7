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
over all rays of a camera sample (the camera ray and its secondary rays), averaged over spp;
and where a ray type traces packets (``packet`` > 1), ``packet_utilisation``: over the pixel's
rays that packets traced, the share of a packet's rays that hit a child of each node it visits
(packet_rays / (K * inner_nodes), the packet analogue of the paper's SIMD efficiency; NaN where
no packet traced any of them).

The integrator returns what Mitsuba's film develops, so ``mi.render`` gives a TensorXf of
shape (H, W, 3 + AOVs) and ``film.bitmap()`` / ``film.write()`` work as usual.
Register with ``import plugin`` (active variant) and ``plugin.register()`` after every
``mi.set_variant``; ``plugin.use_variant(v)`` does both.
"""

from __future__ import annotations


import drjit as dr
import mitsuba as mi
import numpy as np

from travlab import drjit_kernels as dk
from travlab.drjit_kernels.build import BUILDER_NAMES
from travlab.drjit_kernels.config import CHOICES, FIELDS, PRESETS, TraversalConfig, parse_config_spec
from travlab.drjit_kernels.rays.morton import morton_pixel_order
from travlab.drjit_kernels.rays.device import gathered_rays, sorted_batches_device
from travlab.drjit_kernels.rays.secondary import BATCH_SIZE, DEFAULT_AO_FRACTION
from travlab.drjit_kernels.tuning import RAY_TYPES

from .intersectors import MitsubaIntersector, TravlabIntersector
from .pipeline import prepared_scene
from .primary_rays import camera_rays

NAME = "traversal"
AOVS = ("t", "triangle_id")
STATS_AOVS = ("inner_nodes", "leaves", "triangle_tests", "iterations")
#: the AOV of packet kernels' utilisation (with stats, where a ray type traces packets).
PACKET_AOV = "packet_utilisation"
#: Mitsuba's default ray length, the "unbounded" length of diffuse rays for both intersectors.
UNBOUNDED = 3.4028234663852886e38


def channel_names(stats: bool = False, packets: bool = False) -> tuple:
    """The channels of a rendered image, in order: R, G, B, then the AOVs (``packets``: a ray
    type of the render traces packets)."""
    return ("R", "G", "B") + AOVS + (STATS_AOVS + ((PACKET_AOV,) if packets else ()) if stats else ())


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
    "builder": ("string", "sah", BUILDER_NAMES),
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
    # ``auto`` resolves per ray type: the camera rays and the secondary rays may differ.
    out["configs"] = {ray_type: parse_config_spec(out["config_name"], ray_type, **flags) for ray_type in RAY_TYPES}
    out["flags"] = flags
    out["given"] = given
    if out["stats"] and out["reference"]:
        raise ValueError(f"{NAME} integrator: properties 'stats' and 'reference' cannot both be true: "
                         "Mitsuba's intersector reports no traversal statistics")
    return out


# -- the intersectors' hits as the integrator uses them --------------------------------

def _closest(inter, rays, stats: bool):
    """(hit, t, triangle id or -1, per-ray counters or None) as numpy."""
    prepared = inter.prepare(rays)
    h = inter.hits(prepared, inter.launch(prepared, False), False)
    tri = np.where(h["hit"], h["tri"].astype(np.int64), -1)
    return h["hit"], h["t"], tri, _counters(inter, prepared, False) if stats else None


def _occluded(inter, rays, stats: bool):
    prepared = inter.prepare(rays)
    h = inter.hits(prepared, inter.launch(prepared, True), True)
    return h["hit"], _counters(inter, prepared, True) if stats else None


def _counters(inter, prepared, any_hit: bool) -> dict:
    """Per-ray counters as numpy; a packet kernel's also as packet_rays and its node slots
    (K * inner_nodes), the two sums of the packet utilisation."""
    c = inter.counters(prepared, any_hit)
    out = {k: np.array(c[k]) for k in STATS_AOVS}
    if "packet_rays" in c:
        out["packet_rays"] = np.array(c["packet_rays"])
        out["packet_slots"] = inter.cfg.packet * out["inner_nodes"]
    return out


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
            #: the configuration each ray type runs ("primary", "ao", "diffuse"): ``auto``'s
            #: may differ per ray type (tuning.DEFAULT_AUTO_PER_RAY_TYPE).
            self.configs = opts["configs"]
            self.config_name = opts["config_name"]
            self.flags = opts["flags"]
            self.ao_radius = opts["ao_radius"]
            self.samples = opts["samples"]
            self.reference = opts["reference"]
            self.stats = opts["stats"]
            #: whether a ray type this render traces (camera rays and self.rays) runs packets.
            self.packets = not opts["reference"] and any(
                self.configs[r].packet > 1 for r in ("primary", self.rays))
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
            return list(channel_names(self.stats, self.packets)[3:])

        def channel_names(self):
            return channel_names(self.stats, self.packets)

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
            data = prepared_scene(scene, builder=self.builder, skip_unsupported=self.skip_unsupported,
                                  drop_nonfinite=self.drop_nonfinite, progress=progress)
            if self.reference:
                inter = inter2 = MitsubaIntersector(data)
            else:
                inter = TravlabIntersector(data, self.configs["primary"])
                second = self.configs[self.rays]
                inter2 = inter if second == self.configs["primary"] else TravlabIntersector(data, second)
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
            sums = STATS_AOVS + (("packet_rays", "packet_slots") if self.packets else ())
            stats = {k: np.zeros(npx) for k in sums} if self.stats else {}
            n_primary = n_secondary = 0
            per_sample = self.samples if self.rays != "primary" else 0
            total = spp * npx * (1 + per_sample)
            done = 0
            for s in range(spp):
                progress(f"{self.rays} rays", done, total)
                rays = camera_rays(sensor, w, h, order.astype(np.uint32), _jitter(s, seed))
                o, d = (x.astype(np.float64) for x in rays.to_numpy()[:2])
                hit, t, tri, st = _closest(inter, rays, self.stats)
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
                    points = o[hi] + d[hi] * t[hi, None].astype(np.float64)
                    value[order[hi]] += np.abs(np.sum(data.hit_normals(tri[hi], points, unit=True) * d[hi], axis=1))
                    continue
                film_pixel = (order // w + oy) * fw + order % w + ox
                keys = (film_pixel.astype(np.uint64) + np.uint64(fw * fh) * np.uint64(s + spp * seed)) \
                    & np.uint64(0xFFFFFFFF)
                chunk = max(1, BATCH_SIZE // self.samples)
                for start in range(0, len(hi), chunk):
                    sel = hi[start:start + chunk]
                    p = o[sel] + d[sel] * t[sel, None].astype(np.float64)
                    so, sd, src = data.secondary_rays_device(p, tri[sel], d[sel], keys[sel], self.samples)
                    n_rays = dr.width(src)
                    idx = sorted_batches_device(so, sd, *data.box, batch_size=n_rays, sort=self.sort)[0]
                    owner = order[sel[src.numpy()[idx.numpy()]]]
                    if self.rays == "ao":
                        blocked, st2 = _occluded(inter2, gathered_rays(so, sd, idx, 0.0, ao_radius), self.stats)
                        free = ~blocked
                    else:
                        hit2, t2, _, st2 = _closest(inter2, gathered_rays(so, sd, idx, 0.0, UNBOUNDED), self.stats)
                        free = np.where(hit2, -np.expm1(-np.where(hit2, t2, 0.0) / ao_radius), 1.0)
                    value += np.bincount(owner, weights=free, minlength=npx) / self.samples
                    for k, a in (st2 or {}).items():
                        stats[k] += np.bincount(owner, weights=a, minlength=npx)
                    n_secondary += n_rays
                    done += n_rays
                    progress(f"{self.rays} rays", done, total)
                done += (npx - len(hi)) * per_sample
            progress(f"{self.rays} rays", total, total)
            self.last_render = {"primary_rays": n_primary, "secondary_rays": n_secondary,
                                "ao_radius": ao_radius if self.rays != "primary" else None,
                                "triangles": data.soup.n_triangles, "spp": spp,
                                "build_seconds": data.build_seconds,
                                "skipped_shapes": list(data.soup.skipped)}
            out = {"value": value / spp, "alpha": alpha / spp, "t": t0, "triangle_id": tri0}
            out.update({k: stats[k] / spp for k in STATS_AOVS if k in stats})
            if self.stats and self.packets:
                slots = stats["packet_slots"]
                out[PACKET_AOV] = np.where(slots > 0, stats["packet_rays"] / np.maximum(slots, 1), np.nan)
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
