"""The ``travlab`` command line: bench and scenes."""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import sys

from .cli_args import RAY_TYPES, add_flag_options, flag_overrides, positive_int, ray_types, resolution


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="travlab", description="Aila-Laine GPU ray traversal kernels "
                                "in Dr.Jit, measured against Mitsuba 3's own intersector.")
    sub = p.add_subparsers(dest="command", required=True)

    from .report import COLUMNS
    b = sub.add_parser("bench", help="trace primary/AO/diffuse rays with travlab and Mitsuba; "
                       "compare hits and MRays/s", epilog="The table's columns:\n" + COLUMNS,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("scenes", nargs="*", metavar="SCENE",
                   help="scene XML, folder or known name (default: the built-in scene)")
    b.add_argument("--rays", type=ray_types, default=RAY_TYPES,
                   help="comma-separated ray types (default: primary,ao,diffuse)")
    b.add_argument("--configs", default="baseline,auto",
                   help="comma-separated configs: PRESET[:flag=value...], presets baseline, tesla, "
                        "fermi, kepler and auto (the tuned or default best of this backend); "
                        "e.g. kepler,kepler:int_minmax=false (default: baseline,auto)")
    b.add_argument("--variant", default="llvm_ad_rgb", help="llvm_ad_rgb | cuda_ad_rgb")
    b.add_argument("--res", type=resolution, default=None, help="WIDTHxHEIGHT (default: the film's)")
    b.add_argument("--spp2", type=positive_int, default=32,
                   help="AO and diffuse rays per primary hit (default: 32, the paper's)")
    b.add_argument("--repeats", type=positive_int, default=None,
                   help="timed runs per measurement (default 3 on llvm, 10 on cuda)")
    b.add_argument("--warmup", type=int, default=None, help="untimed runs first (default 1 / 2)")
    b.add_argument("--rounds", type=positive_int, default=1,
                   help="N > 1: time Mitsuba and every config in turn, N rounds of --repeats each, "
                        "so that a shared machine's drift reaches all alike (default 1: one after another)")
    b.add_argument("--no-sort", action="store_true", help="do not sort secondary rays")
    b.add_argument("--batch", type=positive_int, default=1 << 20,
                   help="secondary rays per sorted batch (default: 1048576 = 2^20, the paper's)")
    b.add_argument("--builder", default="sah",
                   help="BVH builder(s), comma-separated: sah, sweep, sbvh (numpy, host), lbvh, ploc, "
                        "dsbvh (Dr.Jit, on the variant's device; dsbvh: spatial splits; +split: Karras & "
                        "Aila's triangle splitting first, lbvh and ploc); "
                        "any with +treelet: restructured by treelets on the device (e.g. sbvh+treelet, "
                        "ploc+split+treelet); each scene is "
                        "run once per builder")
    b.add_argument("--ao-radius", type=float, default=None, help="AO ray length (scene units)")
    b.add_argument("--drop-nonfinite", action="store_true",
                   help="leave triangles with NaN/inf vertices out of travlab's tree (default: an error)")
    b.add_argument("--skip-unsupported", action="store_true",
                   help="leave non-mesh shapes out of both intersectors instead of failing")
    b.add_argument("--ablate", metavar="BASE", default=None,
                   help="ablation: add BASE and every single-flag change of it to --configs "
                        "(Table 2 for today's hardware)")
    b.add_argument("--json", metavar="PATH", help="write the results as JSON")
    add_flag_options(b, "every config")

    tn = sub.add_parser("tune", help="search the flag space on this backend and device; "
                        "store the best configuration for the 'auto' preset")
    tn.add_argument("scenes", nargs="*", metavar="SCENE", help="scenes to tune on (default: built-in)")
    tn.add_argument("--rays", type=ray_types, default=RAY_TYPES, help="primary,ao,diffuse")
    tn.add_argument("--variant", default="llvm_ad_rgb", help="llvm_ad_rgb | cuda_ad_rgb")
    tn.add_argument("--res", type=resolution, default=(256, 192), help="WIDTHxHEIGHT (default 256x192)")
    tn.add_argument("--spp2", type=positive_int, default=8, help="secondary rays per primary hit")
    tn.add_argument("--repeats", type=positive_int, default=None, help="timed runs per measurement")
    tn.add_argument("--json", metavar="PATH", help="also write every measurement as JSON")

    sub.add_parser("scenes", help="list the scenes travlab knows")
    from travlab.plugin import render_cli
    render_cli.add_parser(sub)
    return p


def cmd_scenes(args, console):
    from rich.table import Table
    from travlab.scenes.search import list_scenes
    table = Table(title="travlab scenes")
    for col in ("name", "source", "triangles", "ao_radius", "path"):
        table.add_column(col)
    for ref in list_scenes():
        table.add_row(ref.name, ref.source, f"{ref.triangles:,}" if ref.triangles else "?",
                      f"{ref.ao_radius:g}" if ref.ao_radius else "default",
                      str(ref.xml_path) if ref.xml_path else "(generated on first use)")
    console.print(table)
    return 0


def cmd_bench(args, console):
    from travlab import plugin
    from travlab.plugin.bench import BenchOptions, bench_scene
    from travlab.plugin.progress import BenchProgress
    from travlab.plugin.report import print_ablation, print_table, result_document
    from travlab.scenes.search import DEFAULT_SCENE, resolve

    variant = plugin.use_variant(args.variant)
    cuda = variant.startswith("cuda")
    from travlab.drjit_kernels.config import parse_config_spec
    overrides = flag_overrides(args)
    configs = tuple(x.strip() for x in args.configs.split(",") if x.strip())
    if args.ablate:
        from travlab.drjit_kernels.config import ablation_specs
        configs = tuple(dict.fromkeys(configs + tuple(ablation_specs(args.ablate))))
    for spec in configs:
        parse_config_spec(spec, **overrides)          # fail early on bad presets or flags
    opts = BenchOptions(ray_types=args.rays, configs=configs, resolution=args.res, spp2=args.spp2,
                        warmup=args.warmup if args.warmup is not None else (2 if cuda else 1),
                        repeats=args.repeats or (10 if cuda else 3), rounds=args.rounds,
                        sort=not args.no_sort, batch_size=args.batch, builder=args.builder, ao_radius=args.ao_radius,
                        skip_unsupported=args.skip_unsupported, drop_nonfinite=args.drop_nonfinite,
                        overrides=overrides)
    from travlab.drjit_kernels.build import BUILDER_NAMES
    builders = [b.strip() for b in args.builder.split(",") if b.strip()]
    for b in builders:
        if b not in BUILDER_NAMES:
            raise ValueError(f"--builder {b!r} is not a builder; valid builders: {', '.join(sorted(BUILDER_NAMES))}")
    refs = [resolve(s) for s in (args.scenes or [DEFAULT_SCENE])]
    rows, failed, interrupted = [], [], False
    started = datetime.datetime.now(datetime.timezone.utc)
    from travlab.plugin.bench import work_units
    with BenchProgress(console) as progress:
        progress.plan(work_units(opts, len(refs) * len(builders)))
        for ref, builder in ((r, b) for r in refs for b in builders):
            try:
                bench_scene(ref, dataclasses.replace(opts, builder=builder), progress, rows)
                if args.json:      # after each scene: a kill later keeps what is done
                    from travlab.plugin.atomic_file import write_json
                    write_json(args.json, {**result_document(rows, variant, opts, started),
                                           "failed_scenes": failed, "partial": True})
            except KeyboardInterrupt:
                interrupted = True
                break
            except Exception as e:        # report the scene, keep going with the others
                failed.append({"scene": ref.name, "builder": builder, "error": f"{type(e).__name__}: {e}"})
                console.print(f"[bold red]{ref.name} ({builder}) failed:[/] {e}", highlight=False)
    opts.builder = ",".join(builders)
    doc = result_document(rows, variant, opts, started)
    doc["failed_scenes"] = failed
    if interrupted:
        doc["interrupted"] = True
    if args.ablate:
        doc["ablation_base"] = args.ablate
    if rows or not failed:        # a run where every scene failed shows its errors alone
        print_table(console, doc)
    if args.ablate:
        print_ablation(console, doc, args.ablate)
    if args.json:
        from travlab.plugin.atomic_file import write_json
        write_json(args.json, doc)
        console.print(f"wrote {args.json}" + (" (partial: interrupted)" if interrupted else ""))
    if interrupted:
        console.print("[bold red]travlab: interrupted[/]; completed runs are above")
        return 130
    return 1 if failed or any("error" in r for r in rows) else 0


def cmd_tune(args, console):
    import datetime as _dt

    from travlab import plugin
    from travlab.plugin.bench import BenchOptions
    from travlab.plugin.progress import BenchProgress
    from travlab.plugin.report import result_document
    from travlab.plugin.tune import run_tune
    from travlab.scenes.search import DEFAULT_SCENE, resolve

    variant = plugin.use_variant(args.variant)
    cuda = variant.startswith("cuda")
    opts = BenchOptions(ray_types=args.rays, resolution=args.res, spp2=args.spp2,
                        warmup=2 if cuda else 1, repeats=args.repeats or (10 if cuda else 3),
                        stats=False, mitsuba=False)
    refs = [resolve(s) for s in (args.scenes or [DEFAULT_SCENE])]
    started = _dt.datetime.now(_dt.timezone.utc)
    with BenchProgress(console) as progress:
        flags, best, rows, path, per_ray_type = run_tune(refs, opts, variant, progress,
                                                         log=lambda m: console.print(m, highlight=False))
    from travlab.drjit_kernels import TraversalConfig
    changed = {k: v for k, v in flags.items() if v != getattr(TraversalConfig(), k)}
    own = "".join(f"; {rt} rays: " + ", ".join(f"{k}={v}" for k, v in extra.items())
                  for rt, extra in per_ray_type.items())
    console.print(f"best: baseline{''.join(f':{k}={v}' for k, v in changed.items())} "
                  f"({best:.2f} MRays/s geometric mean){own}; stored for 'auto' in {path}")
    if args.json:
        from travlab.plugin.atomic_file import write_json
        doc = result_document(rows, variant, opts, started)
        doc["tuned_flags"] = flags
        doc["tuned_per_ray_type"] = per_ray_type
        write_json(args.json, doc)
        console.print(f"wrote {args.json}")
    return 0


def main(argv=None) -> int:
    from rich.console import Console
    console = Console() if sys.stdout.isatty() else Console(width=160)
    args = parser().parse_args(argv)
    try:
        if args.command == "scenes":
            return cmd_scenes(args, console)
        if args.command == "tune":
            return cmd_tune(args, console)
        if args.command == "render":
            from travlab.plugin import render_cli
            return render_cli.run(args, console)
        return cmd_bench(args, console)
    except (ValueError, OSError, MemoryError) as e:
        console.print(f"[bold red]travlab: error:[/] {e}", highlight=False)
        return 2
    except KeyboardInterrupt:
        console.print("[bold red]travlab: interrupted[/]")
        return 130


if __name__ == "__main__":
    sys.exit(main())
