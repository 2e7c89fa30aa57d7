"""TraversalConfig: the architecture knobs of the Aila–Laine kernel family.

Every field is also a property of the Mitsuba integrator and an option of the command
line, under the same name. Presets follow Table 2 of the 2012 addendum.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


def flag(default, choices=None, *, tune: bool = True, doc: str = ""):
    """A TraversalConfig field: its default, its valid values (None: checked in
    __post_init__), whether ``travlab tune`` varies it, and one line of help. Value parsing,
    the command line, the integrator's properties and the tuner's space all read this."""
    return field(default=default, metadata={"choices": choices, "tune": tune and choices is not None,
                                            "doc": doc})


@dataclass(frozen=True)
class TraversalConfig:
    """One traversal kernel variant; every field is a flag (see ``flag`` and each doc).

    fetch_threshold: the Kepler kernel's dynamic-fetch rule (refill once fewer than this
    share of a warp's lanes work) needs a warp vote, which Dr.Jit lacks: only 1.0 is
    accepted, meaning a persistent lane refills whenever its SIMD packet or warp comes back
    to the outer loop (kernels/persistent.py). int_minmax is exact because tmin is clamped
    to +0 and origins/boxes carry no -0.0 (kernels/ray_box.py).
    """
    # layout first: the tuner varies flags in field order, and postpone applies to bvh2 only.
    layout: str = flag("bvh2", ("bvh2", "cwbvh8"), doc="device node layout: bvh2, the paper's "
                       "64-byte two-child node; cwbvh8, the 80-byte compressed 8-wide node of "
                       "Ylitie et al. 2017")
    loop: str = flag("while_while", ("while_while", "if_if"),
                     doc="the two loop structures of the 2009 paper")
    postpone: int = flag(0, (0, 1, 2), doc="speculative traversal: leaves a lane parks while it "
                         "keeps traversing (while_while, bvh2)")
    persistent: bool = flag(False, (False, True),
                            doc="persistent lanes that take new rays from a global counter")
    fetch_threshold: float = flag(1.0, tune=False, doc="dynamic fetch: refill when fewer than "
                                  "this share of lanes have work (only 1.0: no warp vote)")
    int_minmax: bool = flag(False, (False, True), doc="integer min/max on float bits in the "
                            "slab test (the VMIN/VMAX analogue)")
    node_fetch: str = flag("gather", ("gather", "texture", "words"),
                           doc="node data through float4 gathers, 32-bit gathers (words) or the "
                           "texture unit")
    triangle_fetch: str = flag("gather", ("gather", "texture", "words"),
                               doc="triangle data through float4 gathers, 32-bit gathers (words) "
                               "or the texture unit")
    triangle_test: str = flag("auto", ("auto", "woop", "moller_trumbore", "watertight"),
                              doc="ray-triangle test; auto: woop where its error bound is small "
                              "for the scene, else moller_trumbore (README, Limits)")
    stack_size: int = flag(64, tune=False, doc="per-lane traversal stack entries (2..1024); "
                           "the tree's depth must fit")
    stack_top: int = flag(0, (0, 1, 2, 3, 4), doc="stack entries a lane keeps in registers "
                          "above its local-memory stack (cwbvh8; 0: all in local memory, as the "
                          "paper's kernels)")
    any_hit_order: str = flag("nearest", ("nearest", "slot", "farthest"), doc="which hit child an "
                              "any-hit ray takes first: the nearest (the paper's kernels), the first "
                              "slot, or the farthest")
    packet: int = flag(1, (1, 4, 8, 16), doc="rays per lane: 1, per-ray traversal; K > 1, "
                       "packets of K consecutive rays with one stack and one node fetch "
                       "(while_while, either layout)")
    packet_planes: bool = flag(False, (False, True), tune=False, doc="cwbvh8 packets (packet > 1): "
                               "a node's 48 plane bytes converted to floats once per packet instead of "
                               "once per ray; no effect on other kernels (tuned per ray type)")
    child_loop: bool = flag(False, (False, True), tune=False, doc="cwbvh8 packets with packet_planes: "
                            "a node's eight children tested in a loop instead of unrolled, half the "
                            "code; no effect on other kernels (tuned per ray type)")

    def __post_init__(self):
        for name, valid in CHOICES.items():
            value = getattr(self, name)
            if isinstance(valid[0], bool):
                ok = isinstance(value, bool)
            elif isinstance(valid[0], int):
                ok = isinstance(value, int) and not isinstance(value, bool) and value in valid
            else:
                ok = value in valid
            if not ok:
                raise ValueError(f"TraversalConfig.{name}={value!r} is invalid; "
                                 f"valid values: {', '.join(map(str, valid))}")
        if not (isinstance(self.fetch_threshold, (int, float)) and not isinstance(self.fetch_threshold, bool)
                and 0.0 < self.fetch_threshold <= 1.0):
            raise ValueError(f"TraversalConfig.fetch_threshold={self.fetch_threshold!r} is invalid; "
                             "valid values: a number with 0 < x <= 1")
        if self.fetch_threshold != 1.0:
            raise ValueError(f"TraversalConfig.fetch_threshold={self.fetch_threshold!r} cannot be "
                             "built: refilling once fewer than that share of a warp's lanes work "
                             "needs a warp vote, which Dr.Jit has not; the valid value is 1.0 "
                             "(a persistent lane refills whenever its packet/warp returns to the "
                             "outer loop)")
        if self.postpone and self.loop != "while_while":
            raise ValueError(f"TraversalConfig.postpone={self.postpone} needs loop='while_while' "
                             f"(speculative traversal parks leaves between the node and leaf "
                             f"loops); with loop={self.loop!r} use postpone=0")
        if self.postpone and self.layout == "cwbvh8":
            raise ValueError(f"TraversalConfig.postpone={self.postpone} does not apply to "
                             "layout='cwbvh8': its kernel holds the hit leaves of a node as a "
                             "triangle group, there is no leaf to park; use postpone=0")
        if self.packet_planes and (self.packet == 1 or self.layout != "cwbvh8"):
            object.__setattr__(self, "packet_planes", False)     # no kernel reads it: one config
        if self.child_loop and not self.packet_planes:
            object.__setattr__(self, "child_loop", False)
        if self.packet > 1 and (self.loop != "while_while" or self.postpone or self.persistent):
            raise ValueError(f"TraversalConfig.packet={self.packet} is built for loop='while_while', "
                             "postpone=0, persistent=false (one stack and one node fetch per packet "
                             f"of rays, on either layout); use packet=1 with loop={self.loop!r}, "
                             f"postpone={self.postpone}, persistent={str(self.persistent).lower()}")
        if self.stack_top and self.layout != "cwbvh8":
            raise ValueError(f"TraversalConfig.stack_top={self.stack_top} is built for layout='cwbvh8' "
                             f"(its stack of node groups); with layout={self.layout!r} use stack_top=0")
        if not (isinstance(self.stack_size, int) and not isinstance(self.stack_size, bool)
                and 2 <= self.stack_size <= 1024):
            raise ValueError(f"TraversalConfig.stack_size={self.stack_size!r} is invalid; "
                             "valid values: an integer from 2 to 1024")

    def flags(self) -> dict:
        return dataclasses.asdict(self)

    def traversal_order(self, any_hit: bool) -> str:
        """The order a kernel takes a node's hit children in: ``any_hit_order`` for any-hit
        rays; closest-hit rays always nearest first (their hitT culls what lies behind)."""
        return self.any_hit_order if any_hit else "nearest"

    def replace(self, **changes) -> "TraversalConfig":
        unknown = set(changes) - set(FIELDS)
        if unknown:
            raise ValueError(f"unknown traversal flag(s) {', '.join(sorted(unknown))}; "
                             f"valid flags: {', '.join(FIELDS)}")
        return dataclasses.replace(self, **changes)


FIELDS = tuple(f.name for f in dataclasses.fields(TraversalConfig))
#: flag -> its valid values, for the flags that have a list of them.
CHOICES = {f.name: f.metadata["choices"] for f in dataclasses.fields(TraversalConfig)
           if f.metadata["choices"] is not None}
#: the flags ``travlab tune`` varies, in field order.
TUNABLE = tuple(f.name for f in dataclasses.fields(TraversalConfig) if f.metadata["tune"])
#: flag -> its one-line help.
DOCS = {f.name: f.metadata["doc"] for f in dataclasses.fields(TraversalConfig)}
DEFAULTS = {f.name: f.default for f in dataclasses.fields(TraversalConfig)}

#: Table 2 of the addendum, as far as this version expresses it (see README).
PRESETS = {
    "baseline": {},
    # Tesla: speculative traversal "nearly always useful"; no VMIN/VMAX.
    "tesla": {"loop": "while_while", "postpone": 1, "int_minmax": False},
    # Fermi: speculation a small win; VMIN/VMAX "a trivial +10%".
    "fermi": {"loop": "while_while", "postpone": 1, "int_minmax": True},
    # Kepler: a one- or two-slot postpone buffer; VMIN/VMAX +5%.
    "kepler": {"loop": "while_while", "postpone": 2, "int_minmax": True},
}


def resolve_config(spec="baseline", ray_type: str | None = None, **overrides) -> TraversalConfig:
    """A TraversalConfig from a preset name (or a TraversalConfig) plus flag overrides.
    ``auto`` is the tuned configuration of the active backend and device (tuning.py), for
    ``ray_type`` ('primary', 'ao', 'diffuse') that ray type's where it has its own."""
    if isinstance(spec, TraversalConfig):
        base = spec
    elif spec == "auto":
        from .tuning import auto_flags
        base = TraversalConfig(**auto_flags(ray_type=ray_type)[0])
        if ray_type is not None and overrides:
            # The ray type's own flags give way to flags given with them (auto:loop=if_if
            # on camera rays is the per-ray if-if kernel, not an invalid packet one).
            try:
                return base.replace(**overrides)
            except ValueError:
                return resolve_config("auto", None, **overrides)
    else:
        if spec not in PRESETS:
            raise ValueError(f"unknown traversal preset {spec!r}; valid presets: "
                             f"{', '.join(PRESETS)}, auto")
        base = TraversalConfig(**PRESETS[spec])
    return base.replace(**overrides) if overrides else base


def parse_value(name: str, text: str):
    """A flag value from text, typed as the field's default (errors name the flag and the
    valid values)."""
    if name not in FIELDS:
        raise ValueError(f"unknown traversal flag {name!r}; valid flags: {', '.join(FIELDS)}")
    lowered = str(text).strip().lower()
    kind = type(DEFAULTS[name])
    if kind is bool:
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{name}={text!r}: valid values are true, false")
    if kind is int:
        try:
            return int(lowered)
        except ValueError:
            raise ValueError(f"{name}={text!r}: expected an integer") from None
    if kind is float:
        try:
            return float(lowered)
        except ValueError:
            raise ValueError(f"{name}={text!r}: expected a number") from None
    return lowered


def parse_config_spec(spec: str, ray_type: str | None = None, **overrides) -> TraversalConfig:
    """``PRESET[:flag=value...]``, e.g. ``kepler:postpone=0:int_minmax=false``; ``auto`` for
    ``ray_type`` as resolve_config."""
    preset, *changes = spec.split(":")
    flags = dict(overrides)
    for change in changes:
        if "=" not in change:
            raise ValueError(f"config {spec!r}: expected flag=value after ':', got {change!r}")
        k, v = change.split("=", 1)
        flags[k.strip()] = parse_value(k.strip(), v)
    return resolve_config(preset.strip() or "baseline", ray_type, **flags)


def _valid_change(cfg: TraversalConfig, name: str, value) -> dict | None:
    """{name: value} if that is a valid change of ``cfg``; for ``layout``, else with the one
    flag of ``cfg`` that only the other layout has set back to its default (``auto`` on LLVM:
    ``layout=bvh2:stack_top=0``; ``kepler``: ``layout=cwbvh8:postpone=0``); else None."""
    extras = [{}]
    if name == "layout":
        extras += [{k: DEFAULTS[k]} for k in FIELDS if k != name and getattr(cfg, k) != DEFAULTS[k]]
    for extra in extras:
        try:
            cfg.replace(**{name: value}, **extra)
        except ValueError:
            continue
        return {name: value, **extra}
    return None


def _inert(cfg: TraversalConfig, change: dict) -> bool:
    """Whether ``change`` leaves every kernel of ``cfg`` as it is (a flag no kernel of it reads,
    such as packet_planes without cwbvh8 packets, reads as its default)."""
    return cfg.replace(**change) == cfg


def ablation_specs(base: str = "kepler") -> list[str]:
    """``base`` and each single-flag change of it that forms a valid config: the rows of
    a Table 2 for today's hardware. For ``auto``, the changes of its configuration of any
    ray type (camera rays' packets differ), so that each ray type has its single-flag rows."""
    from .tuning import RAY_TYPES
    cfgs = [resolve_config(base, ray_type) for ray_type in (RAY_TYPES if base == "auto" else (None,))]
    specs = [base]
    for cfg in cfgs:
        for name, values in CHOICES.items():
            for value in values:
                if value == getattr(cfg, name):
                    continue
                change = _valid_change(cfg, name, value)
                if change is not None and not _inert(cfg, change):
                    specs.append(":".join([base] + [f"{k}={str(v).lower()}" for k, v in change.items()]))
        for size in (32, 128):
            if size != cfg.stack_size:
                specs.append(f"{base}:stack_size={size}")
    return list(dict.fromkeys(specs))
