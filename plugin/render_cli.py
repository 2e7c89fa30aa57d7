"""``travlab render``: an image from the ``traversal`` integrator, as EXR / PNG / heat map,
optionally A/B against the same integrator on Mitsuba's own intersector.

    travlab render SCENE --rays ao [--config kepler] [--spp N] [--res WxH] --out image.exr
                   [--png preview.png] [--heatmap heat.png] [--reference [--diff diff.png]]

EXR channels (float32): R, G, B, t, triangle_id; with --stats or --heatmap also inner_nodes,
leaves, triangle_tests, iterations, and packet_utilisation where a ray type traces packets; with
--reference also ciede2000 (per-pixel difference to Mitsuba's image). See plugin/integrator.py for
what each channel holds.
"""

from __future__ import annotations

import json
import time

import numpy as np

from .cli_args import RAY_TYPES
#: the traversal-cost measure of the heat map.
HEATMAP_LABEL = "inner nodes + triangle tests per pixel"
#: what ``--heatmap-of`` can map, and the label of each.
HEATMAP_OF = {"cost": HEATMAP_LABEL,
              "utilisation": "packet utilisation: share of a packet's rays that hit a child of each node it visits"}
#: the top of the CIEDE2000 map's colour scale.
DIFF_VMAX = 10.0


def add_parser(subparsers):
    """Add the ``render`` subcommand to the ``travlab`` command line."""
    from .cli_args import add_flag_options, positive_int, resolution

    r = subparsers.add_parser(
        "render", help="render primary/AO/diffuse images with the traversal integrator "
        "(EXR, PNG, heat map); --reference compares with Mitsuba's intersector",
        description="Render SCENE with the Mitsuba integrator 'traversal' (travlab's kernels). "
        "EXR channels: R, G, B, t, triangle_id; with --stats/--heatmap also inner_nodes, leaves, "
        "triangle_tests, iterations; with --reference also ciede2000.")
    r.add_argument("scene", metavar="SCENE", help="scene XML, folder or known name")
    r.add_argument("--rays", choices=RAY_TYPES, default=None,
                   help="primary | ao | diffuse (default: the scene's traversal integrator's, else ao)")
    r.add_argument("--config", default=None,
                   help="traversal preset (baseline, tesla, fermi, kepler), optionally "
                   "PRESET:flag=value... (default: the scene's traversal integrator's, else baseline)")
    r.add_argument("--spp", type=positive_int, default=None,
                   help="camera samples per pixel (default: the sensor's sampler's sample_count)")
    r.add_argument("--samples", type=positive_int, default=None,
                   help="AO / diffuse rays per camera sample (default: the scene's traversal "
                   "integrator's, else 32)")
    r.add_argument("--res", type=resolution, default=None, help="WIDTHxHEIGHT (default: the film's)")
    r.add_argument("--ao-radius", type=float, default=None,
                   help="AO ray length (default: the scene's traversal integrator's, else the scene "
                   "manifest's, else 5%% of the scene diagonal)")
    r.add_argument("--seed", type=int, default=0, help="seed of the sample pattern (default 0)")
    r.add_argument("--out", metavar="EXR", help="multi-channel EXR of the image and its AOVs")
    r.add_argument("--png", metavar="PNG", help="sRGB preview of the image")
    r.add_argument("--heatmap", metavar="PNG", help=f"heat map of traversal cost ({HEATMAP_LABEL})")
    r.add_argument("--heatmap-of", choices=tuple(HEATMAP_OF), default="cost",
                   help="what --heatmap maps: cost (default) or utilisation (packet configs: the share "
                        "of a packet's rays that hit a child of each node it visits)")
    r.add_argument("--stats", action="store_true", help="add the kernel statistics channels to the EXR")
    r.add_argument("--reference", action="store_true",
                   help="also render with Mitsuba's intersector on the same rays; report CIEDE2000")
    r.add_argument("--diff", metavar="PNG", help="with --reference: map of the per-pixel CIEDE2000")
    r.add_argument("--json", metavar="PATH", help="write what was rendered and the comparison as JSON")
    r.add_argument("--variant", default="llvm_ad_rgb", help="llvm_ad_rgb | cuda_ad_rgb")
    r.add_argument("--sort", action="store_true",
                   help="sort secondary rays by their 6D Morton key (the benchmark protocol)")
    r.add_argument("--builder", default=None, help="BVH builder: sah (default), sweep, sbvh, lbvh, ploc; any with +treelet (restructured), "
                        "lbvh and ploc also with +split (triangle splitting), e.g. sbvh+treelet, ploc+split+treelet")
    r.add_argument("--drop-nonfinite", action="store_true",
                   help="leave triangles with NaN/inf vertices out of travlab's tree (default: an error)")
    r.add_argument("--skip-unsupported", action="store_true",
                   help="leave non-mesh shapes out of both intersectors instead of failing")
    add_flag_options(r, "the rendered config")
    return r


class _ProgressHook:
    """The integrator's progress(stage, done, total) shown as rich progress lines."""

    def __init__(self, progress, prefix):
        self.progress, self.prefix, self.stage = progress, prefix, None

    def __call__(self, stage, done, total):
        if stage != self.stage:
            self.progress.stage(f"{self.prefix}: {stage}", total=max(total, 1))
            self.stage = stage
        self.progress.build(done, total)


def set_resolution(sensor, width: int, height: int) -> None:
    """Resize the sensor's film (and drop its crop window); the camera's aspect follows."""
    import mitsuba as mi
    params = mi.traverse(sensor)
    params["film.size"] = mi.ScalarVector2u(width, height)
    params["film.crop_size"] = mi.ScalarVector2u(width, height)
    params["film.crop_offset"] = mi.ScalarPoint2u(0, 0)
    params.update()


def integrator_dict(args, base: dict, reference: bool, stats: bool, ao_radius) -> dict:
    """The mi.load_dict description of the integrator the arguments ask for: the ``base``
    properties (those of the scene's own traversal integrator, if any) with the command
    line's options on top."""
    from .cli_args import flag_overrides
    d = {"type": "traversal", **base, "reference": reference, "stats": stats}
    for key in ("rays", "config", "samples"):
        if getattr(args, key) is not None:
            d[key] = getattr(args, key)
    d.setdefault("rays", "ao")
    if args.sort:
        d["sort"] = True
    if args.skip_unsupported:
        d["skip_unsupported"] = True
    if args.drop_nonfinite:
        d["drop_nonfinite"] = True
    if args.builder:
        d["builder"] = args.builder
    if ao_radius is not None:
        d["ao_radius"] = float(ao_radius)
    d.update(flag_overrides(args))
    return d


def _load_integrator(mi, desc: dict):
    try:
        return mi.load_dict(desc)
    except RuntimeError as e:        # Mitsuba wraps the integrator's ValueError
        raise ValueError(str(e).strip()) from None


def _render(mi, scene, integrator, args, progress, label):
    integrator.progress = _ProgressHook(progress, label)
    t0 = time.perf_counter()
    try:
        image = np.array(mi.render(scene, integrator=integrator, spp=args.spp or 0, seed=args.seed))
    except RuntimeError as e:        # mi.render's custom op wraps the integrator's error
        if isinstance(e.__cause__, (ValueError, OSError)):
            raise e.__cause__ from None
        raise
    seconds = time.perf_counter() - t0
    channels = {name: image[..., k] for k, name in enumerate(integrator.channel_names())}
    return channels, seconds


def run(args, console) -> int:
    """Render, write the requested files, print a summary; 0 on success."""
    import mitsuba as mi

    from travlab import plugin
    from travlab.scenes.search import resolve

    from . import image_io
    from .progress import BenchProgress
    from .scene_triangles import load_scene

    if not (args.out or args.png or args.heatmap or args.diff or args.json):
        raise ValueError("travlab render: nothing to write; give --out EXR and/or --png, --heatmap, "
                         "--diff, --json")
    if args.diff and not args.reference:
        raise ValueError("--diff needs --reference (it maps the difference to Mitsuba's image)")
    if args.ao_radius is not None and not args.ao_radius > 0:
        raise ValueError(f"--ao-radius {args.ao_radius}: must be > 0")
    variant = plugin.use_variant(args.variant)
    ref = resolve(args.scene)
    stats = bool(args.stats or args.heatmap)
    if args.heatmap_of != "cost" and not args.heatmap:
        raise ValueError(f"--heatmap-of {args.heatmap_of} needs --heatmap PNG")

    with BenchProgress(console) as progress:
        progress.stage(f"{ref.name}: loading scene")
        scene = load_scene(ref.xml_path)
        if not scene.sensors():
            raise ValueError(f"scene {ref.xml_path} has no sensor to render from")
        sensor = scene.sensors()[0]
        if args.res:
            set_resolution(sensor, *args.res)
        own = getattr(scene.integrator(), "properties", None)
        base = {k: v for k, v in (own or {}).items() if k not in ("reference", "stats")}
        ao_radius = args.ao_radius or (None if "ao_radius" in base else ref.ao_radius)
        ours = _load_integrator(mi, integrator_dict(args, base, False, stats, ao_radius))
        if args.heatmap_of == "utilisation" and not ours.packets:
            raise ValueError(f"--heatmap-of utilisation maps packet kernels, but config {ours.config_name!r} "
                             f"traces {ours.rays} rays (and camera rays) one per lane; give a config with "
                             "packet > 1, e.g. --packet 8")
        theirs = _load_integrator(mi, integrator_dict(args, base, True, False, ao_radius)) \
            if args.reference else None
        channels, seconds = _render(mi, scene, ours, args, progress, f"{ref.name} travlab")
        facts = dict(ours.last_render)
        ref_channels = ref_seconds = diff = None
        if theirs is not None:
            ref_channels, ref_seconds = _render(mi, scene, theirs, args, progress, f"{ref.name} Mitsuba")
            rgb = np.stack([channels[c] for c in "RGB"], axis=-1)
            ref_rgb = np.stack([ref_channels[c] for c in "RGB"], axis=-1)
            diff = image_io.image_difference(rgb, ref_rgb)

    h, w = channels["R"].shape
    rays = facts["primary_rays"] + facts["secondary_rays"]
    doc = {"scene": ref.name, "xml": str(ref.xml_path), "variant": variant, "ray_type": ours.rays,
           "config": ours.config_name, "flags": ours.config.flags(), "builder": ours.builder,
           "resolution": [w, h],
           "spp": facts["spp"], "samples": ours.samples if ours.rays != "primary" else None,
           "ao_radius": facts["ao_radius"], "triangles": facts["triangles"], "rays": rays,
           "seconds": seconds, "skipped_shapes": facts["skipped_shapes"]}
    if diff is not None:
        doc["reference_seconds"] = ref_seconds
        doc["comparison"] = diff.summary()

    written = []
    if args.out:
        out = dict(channels)
        if diff is not None:
            out["ciede2000"] = diff.de.astype(np.float32)
        image_io.write_exr(args.out, out, {"travlab": json.dumps(
            {k: doc[k] for k in ("scene", "ray_type", "config", "flags", "spp", "samples", "ao_radius",
                                 "variant")})})
        written.append(args.out)
    if args.png:
        image_io.write_png(args.png, np.stack([channels[c] for c in "RGB"], axis=-1))
        written.append(args.png)
    if args.heatmap and args.heatmap_of == "cost":
        cost = channels["inner_nodes"] + channels["triangle_tests"]
        scale = image_io.write_heatmap(args.heatmap, cost, HEATMAP_LABEL,
                                       title=f"{ref.name} {ours.rays}, {ours.config_name}: traversal cost")
        doc["heatmap"] = {"mean_cost": float(cost.mean()), "max_cost": float(cost.max()),
                          "scale": list(scale)}
        written.append(args.heatmap)
    elif args.heatmap:
        util = channels["packet_utilisation"]
        scale = image_io.write_heatmap(args.heatmap, util, HEATMAP_OF["utilisation"], cmap="viridis",
                                       vmin=0.0, vmax=1.0,
                                       title=f"{ref.name} {ours.rays}, {ours.config_name}: packet utilisation")
        known = util[np.isfinite(util)]
        doc["heatmap"] = {"of": "utilisation", "mean_utilisation": float(known.mean()) if known.size else None,
                          "scale": list(scale)}
        written.append(args.heatmap)
    if args.diff:
        image_io.write_heatmap(args.diff, diff.de, "CIEDE2000 (travlab vs Mitsuba); rings: dE > "
                               f"{diff.threshold:g}", marks=diff.de > diff.threshold,
                               title=f"{ref.name} {ours.rays}: CIEDE2000 mean {diff.mean_de:.4f}, "
                                     f"max {diff.max_de:.1f}, {100 * diff.noticeable:.3f}% > "
                                     f"{diff.threshold:g}", cmap="magma",
                               vmin=0.0, vmax=DIFF_VMAX)
        written.append(args.diff)
    if args.json:
        from .atomic_file import write_json
        write_json(args.json, doc)
        written.append(args.json)
    _print_summary(console, doc, facts)
    for path in written:
        console.print(f"wrote {path}", highlight=False)
    return 0


def _print_summary(console, doc, facts):
    from rich.table import Table
    t = Table(title=f"travlab render: {doc['scene']} ({doc['ray_type']}, {doc['config']}, "
                    f"{doc['resolution'][0]}x{doc['resolution'][1]}, {doc['spp']} spp)")
    t.add_column("")
    t.add_column("travlab", justify="right")
    has_ref = "comparison" in doc
    if has_ref:
        t.add_column("Mitsuba", justify="right")
    rate = lambda s: f"{doc['rays'] / s / 1e6:.2f}" if s > 0 else "-"
    row = lambda name, a, b="": t.add_row(name, a, *([b] if has_ref else []))
    row("rays traced", f"{doc['rays']:,}", f"{doc['rays']:,}")
    row("seconds (wall, incl. ray generation)", f"{doc['seconds']:.2f}",
        f"{doc.get('reference_seconds', 0):.2f}")
    row("MRays/s (wall)", rate(doc["seconds"]), rate(doc.get("reference_seconds", 0.0)))
    console.print(t)
    if doc["ao_radius"] is not None:
        what = "AO radius" if doc["ray_type"] == "ao" else "distance scale of the diffuse image (ao_radius)"
        console.print(f"{what}: {doc['ao_radius']:g}", highlight=False)
    if facts["skipped_shapes"]:
        console.print(f"skipped non-mesh shapes: {', '.join(facts['skipped_shapes'])}", highlight=False)
    if has_ref:
        c = doc["comparison"]
        ok = c["mean_ciede2000"] < 0.5 and c["noticeable_share"] <= 0.001
        colour = "green" if ok else "yellow"
        console.print(f"[{colour}]image difference travlab vs Mitsuba: mean CIEDE2000 "
                      f"{c['mean_ciede2000']:.4f}, max {c['max_ciede2000']:.3f}, "
                      f"{100 * c['noticeable_share']:.3f}% of {c['pixels']:,} pixels with dE > "
                      f"{c['noticeable_threshold']:g}[/]", highlight=False)
