"""Argument types and the traversal-flag options shared by the ``travlab`` subcommands."""

from __future__ import annotations

import argparse

from travlab.drjit_kernels.tuning import RAY_TYPES


def resolution(text: str):
    try:
        w, h = (int(x) for x in text.lower().split("x"))
        if w > 0 and h > 0:
            return w, h
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"--res {text!r}: expected WIDTHxHEIGHT, e.g. 1024x768")


def ray_types(text: str):
    items = tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [x for x in items if x not in RAY_TYPES]
    if bad or not items:
        raise argparse.ArgumentTypeError(f"--rays {text!r}: valid ray types are {', '.join(RAY_TYPES)}")
    return items


def positive_int(text: str):
    try:
        v = int(text)
        if v > 0:
            return v
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"{text!r} is not a positive integer")


def add_flag_options(parser, what: str):
    """One ``--flag-name VALUE`` option per TraversalConfig field, with its help and valid
    values from the dataclass; ``what`` says what it overrides ("every config", ...)."""
    from travlab.drjit_kernels.config import CHOICES, DEFAULTS, DOCS, FIELDS
    group = parser.add_argument_group("traversal flags", f"each overrides the flag for {what}")
    for name in FIELDS:
        valid = CHOICES.get(name)
        values = ", ".join(str(v).lower() for v in valid) if valid else f"default {DEFAULTS[name]}"
        group.add_argument(f"--{name.replace('_', '-')}", dest=f"flag_{name}", default=None,
                           metavar="VALUE", help=f"{DOCS[name]} ({values})")


def flag_overrides(args) -> dict:
    """The flags given on the command line, parsed and typed."""
    from travlab.drjit_kernels.config import FIELDS, parse_value
    return {name: parse_value(name, getattr(args, f"flag_{name}")) for name in FIELDS
            if getattr(args, f"flag_{name}", None) is not None}
