"""Where the CPU time of a trace goes, instruction by instruction: a sampling profile of
travlab's LLVM kernels and of Mitsuba's Embree on the same rays, each sample's instruction
sorted into a class (FMA, min/max, conversion, shuffle, gather, stack spill, ...), beside the
trace kernel's static instruction mix and stack frame.

    python tools/jit_profile.py sibenik --rays primary,ao --res 512x384 --builder dsbvh+treelet \\
        --configs auto,baseline:layout=cwbvh8:int_minmax=true --out results/llvm/jit_profile.json

Samples come from tools/ip_sampler.c (built here with ``$CC``, else ``cc``): a CPU-time timer
on every thread raises SIGPROF and records the interrupted instruction pointer, so no perf is
needed. Each intersector runs its launches for ``--seconds`` while sampled; the executable
memory the samples fall in is read from /proc/self/mem (Dr.Jit's kernels sit in mappings of
their own; Embree's code is its library's text) and disassembled with objdump. Classes are
decided by the mnemonic and its operands (``classify``): a move to or from the stack is a spill
or reload, the loop state and temporaries that do not fit the 16 (AVX2) or 32 (AVX-512) vector
registers living there. Utilisation: the CPU time in the intersector's own code over threads x
kernel time (the rest is the thread pool waiting for a launch's last block).
A timer sample lands on the instruction the CPU was about to retire, often the one after a
stalled load or gather ("skid"), so classes are a guide to where time goes, not a cycle count.
"""

from __future__ import annotations

import argparse
import base64
import bisect
import collections
import ctypes
import datetime
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

#: instruction classes, in the order a report lists them.
CLASSES = ("spill_store", "spill_load", "gather", "scatter", "load", "store", "convert", "fma",
           "minmax", "compare_mask", "blend_select", "shuffle", "vector_gpr", "int_logic_shift",
           "float_arith", "reg_move", "scalar", "branch", "other")

_GATHER = re.compile(r"^v(p?gather|gather)")
_SCATTER = re.compile(r"^v(p?scatter)")
_FMA = re.compile(r"^vf(n?m(add|sub)|maddsub|msubadd)")
_MINMAX = re.compile(r"^v(p?min|p?max|min|max|range)")
_CMP = re.compile(r"^(v?p?cmp|vptest|vtestp|k[a-z]+|vpmovm2|vpmov[dqwb]2m|vmovmsk|vpmovmsk|ktest|kortest)")
_BLEND = re.compile(r"^v(p?blend|blendv)")
_CONVERT = re.compile(r"^v(cvt|pmov[sz]x)")
_SHUFFLE = re.compile(r"^v(pshuf|shuf|perm|punpck|unpck|insert|extract|broadcast|pbroadcast|pack|palignr|"
                      r"movs?ldup|movshdup|movddup|pexpand|pcompress|expand|compress|movlhps|movhlps|pinsr|pextr)")
_INT = re.compile(r"^v(pand|por|pxor|pandn|and|or|xor|andn|ps[lr]|psra|pternlog|padd|psub|pmul|plzcnt|"
                  r"popcnt|pabs|psign|pavg|pcnt)")
_FLOAT = re.compile(r"^v(add|sub|mul|div|rcp|rsqrt|sqrt|round|fixup|getexp|getmant|scalef)")
_MOVE = re.compile(r"^v?(p?maskmov[a-z]*|mov(aps|apd|ups|upd|dqa|dqu|dqa32|dqa64|dqu8|dqu16|dqu32|dqu64|d|q|ss|sd|"
                   r"ntdq|ntps|lps|hps|lpd|hpd))$")
_GPR = re.compile(r"^v?(movd|movq|pextr[bwdq]|pinsr[bwdq]|movmskp[sd]|pmovmskb|extractps)$")
_BRANCH = re.compile(r"^(j[a-z]+|call|ret|loop)")
#: the classes decided by the mnemonic alone, in the order they are tried.
_BY_MNEMONIC = ((_FMA, "fma"), (_MINMAX, "minmax"), (_CMP, "compare_mask"), (_BLEND, "blend_select"),
                (_CONVERT, "convert"), (_SHUFFLE, "shuffle"), (_INT, "int_logic_shift"), (_FLOAT, "float_arith"))


def classify(mnemonic: str, operands: str) -> str:
    """The class of one instruction in AT&T syntax (objdump's default): ``operands`` as
    written, source first, destination last. A move to or from the stack is a spill or a
    reload; an operation that reads its operand from the stack keeps its own class (x86
    folds the reload into it)."""
    m = mnemonic.split(".")[0].split("{")[0]
    if m in ("nop", "int3", "endbr64", "data16", "cs") or not m:
        return "other"
    ops = operands.split("#")[0].strip()
    mem = "(" in ops
    on_stack = "(%rsp)" in ops or "(%rbp)" in ops or "(%rsp," in ops
    if _GATHER.match(m):
        return "gather"
    if _SCATTER.match(m):
        return "scatter"
    if on_stack and (_MOVE.match(m) or m in ("mov", "kmovw", "kmovq", "kmovd", "kmovb")):
        last = ops.rsplit(",", 1)[-1].strip()
        return "spill_store" if "(" in last else "spill_load"
    if _BRANCH.match(m):
        return "branch"
    if _GPR.match(m) and not mem:
        return "vector_gpr"
    if _MOVE.match(m) or (mem and m.startswith(("vbroadcast", "vpbroadcast", "vinsert", "vpinsr", "vmovs"))):
        if not mem:
            return "reg_move"
        last = ops.rsplit(",", 1)[-1].strip()
        return "store" if "(" in last else "load"
    for pattern, cls in _BY_MNEMONIC:
        if pattern.match(m):
            return cls
    if m.startswith("v"):
        return "other"
    return "scalar"


_LINE = re.compile(r"^\s*([0-9a-f]+):\s+(?:(?:[0-9a-f]{2} )+\s*)?([a-z][a-z0-9.{}]*)\s*(.*)$")


def disassemble(blob: bytes, base: int) -> list:
    """[(address, mnemonic, operands)] of raw x86-64 code ``blob`` loaded at ``base``."""
    objdump = shutil.which("objdump")
    if objdump is None:
        raise SystemExit("jit_profile needs objdump (binutils) to disassemble the sampled code: install binutils")
    with tempfile.NamedTemporaryFile(suffix=".bin") as f:
        f.write(blob)
        f.flush()
        out = subprocess.run([objdump, "-D", "-b", "binary", "-mi386:x86-64", f"--adjust-vma={base:#x}", f.name],
                             capture_output=True, text=True, check=True).stdout
    rows = []
    for line in out.splitlines():
        m = _LINE.match(line)
        if m:
            rows.append((int(m.group(1), 16), m.group(2), m.group(3)))
    return rows


def executable_mappings() -> list:
    """[(start, end, path)] of this process's executable mappings ('' for anonymous)."""
    rows = []
    with open("/proc/self/maps") as f:
        for line in f:
            parts = line.split(maxsplit=5)
            if "x" in parts[1]:
                a, b = (int(x, 16) for x in parts[0].split("-"))
                rows.append((a, b, parts[5].strip() if len(parts) > 5 else ""))
    return rows


def read_memory(start: int, end: int) -> bytes:
    with open("/proc/self/mem", "rb", 0) as mem:
        mem.seek(start)
        return mem.read(end - start)


class Sampler:
    """tools/ip_sampler.c, built into ``folder`` and loaded into this process."""

    def __init__(self, folder: Path):
        cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
        if cc is None:
            raise SystemExit("jit_profile needs a C compiler to build tools/ip_sampler.c: install gcc, or set CC")
        so = folder / "ip_sampler.so"
        subprocess.run([cc, "-shared", "-fPIC", "-O2", "-o", str(so), str(ROOT / "tools" / "ip_sampler.c"), "-lrt"],
                       check=True)
        self.lib = ctypes.CDLL(str(so))
        self.lib.ips_start.argtypes, self.lib.ips_start.restype = [ctypes.c_long], ctypes.c_int
        self.lib.ips_stop.restype = ctypes.c_int
        self.lib.ips_copy.argtypes, self.lib.ips_copy.restype = [ctypes.c_void_p, ctypes.c_long], ctypes.c_long

    def sample(self, work, seconds: float, period_us: int) -> list:
        """(instruction pointers, timing) sampled while ``work()`` (returning the milliseconds
        its Dr.Jit kernels ran) runs again and again for ``seconds``; timing holds the
        launches, their mean kernel time and the process's CPU time meanwhile."""
        if self.lib.ips_start(period_us) <= 0:
            raise SystemExit("jit_profile: could not arm a CPU-time timer on any thread")
        t0, cpu0 = time.perf_counter(), time.process_time()
        runs, kernel_ms = 0, 0.0
        while time.perf_counter() - t0 < seconds or runs == 0:
            kernel_ms += work()
            runs += 1
        n = self.lib.ips_stop()
        cpu = time.process_time() - cpu0
        buf = (ctypes.c_ulong * max(n, 1))()
        n = self.lib.ips_copy(buf, n)
        return list(buf[:n]), {"launches": runs, "kernel_ms_per_launch": kernel_ms / runs,
                               "process_cpu_seconds": cpu}


def capture(ips: list) -> dict:
    """The samples of one measurement with the code they fall in, ready for ``analyse`` here
    or on another machine: per executable mapping with samples its kind ("jit": a Dr.Jit
    kernel, whole; "library": a shared library's text, in windows around its samples, only
    where it holds 2% of them or more), the sampled addresses and the code bytes."""
    maps = executable_mappings()
    starts = [m[0] for m in maps]
    local = collections.defaultdict(collections.Counter)
    unmapped = 0
    for ip in ips:
        i = bisect.bisect_right(starts, ip) - 1
        if i >= 0 and ip < maps[i][1]:
            local[i][ip] += 1
        else:
            unmapped += 1
    regions = []
    for i, counts in local.items():
        a, b, path = maps[i]
        n = sum(counts.values())
        region = {"name": os.path.basename(path) if path else "jit kernel", "kind": "library" if path else "jit",
                  "samples": n, "ips": {f"{k:x}": v for k, v in counts.items()}, "code": []}
        if not path:
            region["code"].append((a, read_memory(a, b)))
        elif n >= 0.02 * len(ips):
            # Windows from a little before each run of samples: objdump resynchronises on the
            # instruction stream within a few instructions.
            for lo, hi in _windows(sorted(counts), gap=4096):
                w0, w1 = max(a, lo - 4096), min(b, hi + 64)
                region["code"].append((w0, read_memory(w0, w1)))
        regions.append(region)
    return {"samples": len(ips), "unmapped": unmapped, "regions": regions}


def _windows(addrs: list, gap: int) -> list:
    out = [[addrs[0], addrs[0]]]
    for x in addrs[1:]:
        if x - out[-1][1] > gap:
            out.append([x, x])
        else:
            out[-1][1] = x
    return out


def to_json(cap: dict) -> dict:
    """``capture``'s result with its code bytes as zlib + base64 text."""
    return {**cap, "regions": [{**r, "code": [(f"{a:x}", base64.b64encode(zlib.compress(blob, 9)).decode())
                                              for a, blob in r["code"]]} for r in cap["regions"]]}


def from_json(doc: dict) -> dict:
    return {**doc, "regions": [{**r, "code": [(int(a, 16), zlib.decompress(base64.b64decode(blob)))
                                              for a, blob in r["code"]]} for r in doc["regions"]]}


def static_function(rows: list, ips: dict) -> dict:
    """Size, stack frame, vector registers and instruction mix of the function with the most
    samples among ``rows`` (a Dr.Jit kernel mapping: a constant pool, then one function or
    more, each opening with ``push %rbp; mov %rsp,%rbp``)."""
    starts = [k for k in range(len(rows) - 1)
              if rows[k][1] == "push" and rows[k][2] == "%rbp" and rows[k + 1][1] == "mov"
              and rows[k + 1][2] == "%rsp,%rbp"] or [0]
    bounds = list(zip(starts, starts[1:] + [len(rows)]))
    counts = {int(k, 16): v for k, v in ips.items()}
    samples = [sum(counts.get(rows[k][0], 0) for k in range(a, b)) for a, b in bounds]
    a, b = bounds[max(range(len(bounds)), key=samples.__getitem__)]
    fn = rows[a:b]
    mix = collections.Counter(classify(m, o) for _, m, o in fn)
    frames = [int(f.group(1), 16) for _, m, o in fn if m == "sub" and (f := re.match(r"\$0x([0-9a-f]+),%rsp$", o))]
    return {"functions_in_mapping": len(bounds), "samples": max(samples), "instructions": len(fn),
            "stack_frame_bytes": max(frames) if frames else 0,
            "zmm_operands": sum("%zmm" in o for _, _, o in fn), "ymm_operands": sum("%ymm" in o for _, _, o in fn),
            "static_mix": {c: mix[c] for c in CLASSES if mix[c]}}


def analyse(cap: dict) -> dict:
    """Samples by class and by mnemonic (JIT kernels and libraries apart), where they fall
    (share per kernel / library), and for the JIT kernel with the most samples (the trace
    kernel) its static instruction mix, size and stack frame."""
    total = cap["samples"]
    classes = {"jit": collections.Counter(), "library": collections.Counter()}
    mnemonics = {"jit": collections.Counter(), "library": collections.Counter()}
    where = collections.Counter({"unmapped": cap["unmapped"]} if cap["unmapped"] else {})
    jit = [r for r in cap["regions"] if r["kind"] == "jit"]
    hot = max(jit, key=lambda r: r["samples"]) if jit else None
    hot_kernel = None
    for r in cap["regions"]:
        where["jit kernels" if r["kind"] == "jit" else r["name"]] += r["samples"]
        if not r["code"]:
            continue
        rows = [row for a, blob in r["code"] for row in disassemble(blob, a)]
        addrs = [row[0] for row in rows]
        for key, count in r["ips"].items():
            ip = int(key, 16)
            j = bisect.bisect_right(addrs, ip) - 1
            exact = j >= 0 and addrs[j] == ip
            classes[r["kind"]][classify(rows[j][1], rows[j][2]) if exact else "other"] += count
            mnemonics[r["kind"]][rows[j][1] if exact else "?"] += count
        if r is hot:
            hot_kernel = static_function(rows, r["ips"])
    share = lambda c: {k: round(c[k] / max(1, sum(c.values())), 4) for k in CLASSES if c[k]}
    top = lambda c: {k: round(v / max(1, sum(c.values())), 4) for k, v in c.most_common(24)}
    return {"samples": total, "where": {k: round(v / max(1, total), 4) for k, v in where.most_common()},
            "jit_classes": share(classes["jit"]), "library_classes": share(classes["library"]),
            "jit_mnemonics": top(mnemonics["jit"]), "library_mnemonics": top(mnemonics["library"]),
            "trace_kernel": hot_kernel}


def utilisation(row: dict, threads: int) -> dict:
    """How much of the kernels' time the threads spent in the intersector's own code: the
    CPU seconds of the samples in JIT kernels (and, for Mitsuba, in Embree) over threads x
    kernel wall time. The rest is Dr.Jit's thread pool waiting for the last block of a launch
    (or, between launches, for Python to trace the next one: those samples count against
    neither, as the kernel time excludes them)."""
    busy = sum(v for k, v in row["where"].items() if k == "jit kernels" or k.startswith("libembree"))
    busy_cpu = busy * row["process_cpu_seconds"]
    wall = row["launches"] * row["kernel_ms_per_launch"] / 1e3
    return {"busy_cpu_seconds": busy_cpu, "kernel_wall_seconds": wall,
            "thread_utilisation": busy_cpu / (threads * wall) if wall > 0 else None}


def summary_line(row: dict) -> str:
    cls = row["library_classes"] if row["intersector"] == "mitsuba" else row["jit_classes"]
    top = sorted(cls.items(), key=lambda kv: -kv[1])[:6]
    return (f"{row['scene']:14s} {row['ray_type']:8s} {row['intersector']:28s} "
            f"{row['kernel_mrays_per_s_while_sampled']:7.1f} MRays/s, threads busy {row['thread_utilisation']:.0%}, "
            f"{row['samples']:6d} samples: " + ", ".join(f"{k} {v:.0%}" for k, v in top))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scenes", nargs="*")
    p.add_argument("--rays", default="primary", help="comma-separated: primary, ao, diffuse")
    p.add_argument("--configs", default="auto")
    p.add_argument("--res", default="512x384")
    p.add_argument("--spp2", type=int, default=8)
    p.add_argument("--builder", default="sah")
    p.add_argument("--seconds", type=float, default=4.0, help="sampled time per intersector (default 4)")
    p.add_argument("--period-us", type=int, default=500, help="CPU time between samples on each thread")
    p.add_argument("--no-mitsuba", action="store_true", help="profile travlab's kernels only")
    p.add_argument("--raw", type=Path, help="also write the samples and sampled code here (for --from-raw)")
    p.add_argument("--from-raw", type=Path, help="analyse a --raw file (from this or another machine) instead")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    from travlab.plugin.atomic_file import write_json
    if args.from_raw:
        doc = json.loads(args.from_raw.read_text())
        rows = []
        for r in doc["rows"]:
            row = {**{k: v for k, v in r.items() if k != "capture"}, **analyse(from_json(r["capture"]))}
            rows.append({**row, **utilisation(row, doc["threads"])})
        for row in rows:
            print(summary_line(row))
        if args.out:
            write_json(args.out, {**doc, "options": doc["options"] | {"from_raw": args.from_raw.name},
                                    "rows": rows})
            print(f"wrote {args.out}")
        return 0
    if not args.scenes:
        p.error("name at least one scene (or give --from-raw)")

    import drjit as dr
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    from travlab.drjit_kernels.config import parse_config_spec
    from travlab.drjit_kernels.cpu_target import llvm_target
    from travlab.drjit_kernels.device import device_name
    from travlab.plugin import bench as B
    from travlab.plugin.cli_args import resolution
    from travlab.plugin.intersectors import MitsubaIntersector, TravlabIntersector
    from travlab.plugin.timing import kernel_ms
    from travlab.scenes.search import resolve

    date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    can_analyse = shutil.which("objdump") is not None
    if not can_analyse and not args.raw:
        raise SystemExit("jit_profile needs objdump (binutils) here, or --raw FILE to analyse elsewhere with --from-raw")
    rows, raw_rows = [], []
    with tempfile.TemporaryDirectory() as tmp:
        sampler = Sampler(Path(tmp))
        for scene in args.scenes:
            for ray_type in args.rays.split(","):
                opts = B.BenchOptions(ray_types=(ray_type,), resolution=resolution(args.res), spp2=args.spp2,
                                      builder=args.builder)
                setup = B.prepare_scene(resolve(scene), opts, B._NullProgress())
                batches, any_hit = setup.sets[ray_type], ray_type == "ao"
                n_rays = sum(len(b) for b in batches)
                inters = {} if args.no_mitsuba else {
                    "mitsuba": MitsubaIntersector(setup.data, coherent=ray_type == "primary")}
                for spec in args.configs.split(","):
                    inters[spec] = TravlabIntersector(setup.data, parse_config_spec(spec, ray_type))
                for name, inter in inters.items():
                    prepared = [inter.prepare(b) for b in batches]

                    def work():
                        return sum(kernel_ms(inter.launch, pr, any_hit)[1] for pr in prepared)
                    work()                                   # compiles the kernels
                    ips, timing = sampler.sample(work, args.seconds, args.period_us)
                    cap = capture(ips)
                    head = {"scene": scene, "ray_type": ray_type, "intersector": name, "rays": n_rays, **timing,
                            "kernel_mrays_per_s_while_sampled": n_rays / (timing["kernel_ms_per_launch"] * 1e3)}
                    raw_rows.append({**head, "capture": to_json(cap)})
                    if can_analyse:
                        row = {**head, **analyse(cap)}
                        rows.append({**row, **utilisation(row, dr.thread_count())})
                        print(summary_line(rows[-1]), flush=True)
                    else:
                        print(f"{scene} {ray_type} {name}: {len(ips)} samples captured", flush=True)
    doc = {"what": __doc__.split("\n\n")[0], "device": device_name("llvm_ad_rgb"), "date": date,
           "mitsuba_version": mi.__version__, "drjit_version": dr.__version__, "threads": dr.thread_count(),
           "cpu_target": llvm_target(), "classes": list(CLASSES),
           "options": {k: (v.name if isinstance(v, Path) else v) for k, v in vars(args).items()}}
    if args.raw:
        write_json(args.raw, {**doc, "rows": raw_rows})
        print(f"wrote {args.raw}")
    if args.out and can_analyse:
        write_json(args.out, {**doc, "rows": rows})
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
