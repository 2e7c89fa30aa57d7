"""BVH construction: the public entry ``build`` (validate the mesh, pick a builder, go
through the disk cache), the builders (numpy on the host: binned.py, sweep.py, sbvh.py;
Dr.Jit kernels on the active backend: lbvh.py, ploc.py, with triangle splitting first,
presplit.py), treelet restructuring of either kind's tree (treelet.py, retree.py), the
neutral tree (bvh.py), the 8-wide collapse (collapse_wide.py) and the cache (cache.py)."""

from __future__ import annotations

import inspect
import operator
import warnings
from time import perf_counter

import numpy as np

from . import cache as build_cache
from .binned import build_sah
from .sbvh import build_sbvh
from .sweep import build_sweep
from .lbvh import build_lbvh
from .ploc import build_ploc
from .dsbvh import build_dsbvh
from .presplit import KARRAS_AILA_FRACTION
from .analytic import AnalyticPrims
from .instances import Instances
from .bvh import BVH
from .frame import extra_boxes, frame_origin, to_frame
from ..memory import check_build_memory

BUILDERS = {"sah": build_sah, "sweep": build_sweep, "sbvh": build_sbvh, "lbvh": build_lbvh, "ploc": build_ploc,
            "dsbvh": build_dsbvh}
"""Builder name -> function(vertices, faces, *, progress=None, **options) -> BVH."""

#: builder-name suffixes of the device builders, and the options they set.
SUFFIXES = {"split": ("presplit", KARRAS_AILA_FRACTION), "treelet": ("optimize", "treelet")}

BUILDER_NAMES = tuple(BUILDERS) + tuple(f"{b}+treelet" for b in ("sah", "sweep", "sbvh", "dsbvh")) + \
    tuple(f"{b}{s}" for b in ("lbvh", "ploc") for s in ("+treelet", "+split", "+split+treelet"))
"""What ``builder=`` and ``--builder`` take: a builder; with the suffix ``+treelet`` its tree
restructured by treelets (``optimize="treelet"``: treelet.py, on the device; retree.py for
the top-down builders); a device builder also with ``+split`` first (``presplit=0.3``:
Karras & Aila's triangle splitting). Options given explicitly win over a suffix's."""


def split_builder(name: str, options: dict | None = None):
    """(builder, options) of a builder name with optional ``+split`` / ``+treelet``
    suffixes; an error naming the valid names for anything else."""
    options = dict(options or {})
    if name not in BUILDER_NAMES:
        raise ValueError(f"unknown builder {name!r}; valid builders: {', '.join(sorted(BUILDER_NAMES))}")
    base, *suffixes = str(name).split("+")
    for suffix in suffixes:
        key, value = SUFFIXES[suffix]
        options.setdefault(key, value)
    return base, options


def validate_mesh(vertices, faces):
    """The mesh as contiguous float32 (V, 3) vertices and uint32 (M, 3) faces.

    Raises ValueError naming the offending array, its shape and dtype, and
    what was expected.
    """
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3 or v.dtype.kind not in "iuf":
        raise ValueError(f"vertices must be a (V, 3) array of real numbers convertible to float32; "
                         f"got shape {v.shape}, dtype {v.dtype}")
    f = np.asarray(faces)
    if f.size == 0 and f.shape in ((0,), (0, 3)):
        f = f.reshape(0, 3).astype(np.uint32)
    if f.ndim != 2 or f.shape[1] != 3 or f.dtype.kind not in "iu":
        raise ValueError(f"faces must be a (M, 3) integer array of vertex indices; "
                         f"got shape {f.shape}, dtype {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        raise ValueError(f"faces (shape {f.shape}, dtype {f.dtype}) must index vertices 0..{v.shape[0] - 1}; "
                         f"found indices {f.min()}..{f.max()}")
    return (np.ascontiguousarray(v, dtype=np.float32),
            np.ascontiguousarray(f, dtype=np.uint32 if v.shape[0] <= 2 ** 32 else np.int64))


def resolve_options(builder: str, options: dict) -> dict:
    """All of ``builder``'s options, defaults filled in and types normalised, so equal builds share a cache key."""
    params = inspect.signature(BUILDERS[builder]).parameters
    defaults = {name: p.default for name, p in params.items()
                if p.kind is inspect.Parameter.KEYWORD_ONLY and name not in ("progress", "extra_boxes")}
    unknown = sorted(set(options) - set(defaults))
    if unknown:
        raise TypeError(f"unknown option(s) {', '.join(unknown)} for builder {builder!r}; "
                        f"valid options: {', '.join(defaults)}")
    resolved = {}
    for name, default in defaults.items():
        value = options.get(name, default)
        if isinstance(default, int) and not isinstance(default, bool):
            value = operator.index(value)
        elif isinstance(default, float):
            value = float(value)
        resolved[name] = value
    return resolved


def check_finite(vertices: np.ndarray, faces: np.ndarray, drop_nonfinite: bool) -> int:
    """The number of triangles with a NaN or infinite vertex coordinate; an error naming
    how many (and the first) unless ``drop_nonfinite``, which leaves them out of the tree."""
    if not faces.size:
        return 0
    bad = ~np.isfinite(vertices).all(axis=1)[faces.astype(np.int64)].all(axis=1)
    count = int(np.count_nonzero(bad))
    if count and not drop_nonfinite:
        raise ValueError(f"{count:,} of {len(faces):,} triangles have NaN or infinite vertex "
                         f"coordinates (the first: triangle {int(np.argmax(bad))}); pass "
                         "drop_nonfinite=True to leave them out of the tree")
    return count


def build(vertices, faces, builder: str = "sah", *, cache: bool = True, progress=None,
          drop_nonfinite: bool = False, analytic=None, instances=None, **options) -> BVH:
    """Build (or load from the disk cache) a BVH over triangles ``faces`` of ``vertices``.

    The tree lives in the frame of build/frame.py (``bvh.origin``; boxes relative to it);
    ``bvh.vertices`` keep the input, which pack() shifts the same way. ``analytic``
    (build/analytic.py's AnalyticPrims) adds spheres, disks and cylinders as primitives
    n_triangles.. of the tree; ``instances`` (build/instances.py) makes it two-level: a tree
    per group (``bvh.blas``, each in its own frame) and this one over the instances' world
    boxes beside the other primitives (instance i as primitive n_triangles + K + i).

    ``builder`` names an entry of BUILDERS (or of BUILDER_NAMES: ``"ploc+treelet"`` is
    ``"ploc"`` with ``optimize="treelet"``); ``options`` go to it. With
    ``cache`` the result is looked up by a hash of the mesh, builder and
    options, and stored after a build; a cached BVH has ``cached=True``, the original
    build's ``build_seconds`` and ``load_seconds``, the time taken to find and load it.
    Triangles with NaN or infinite vertex coordinates are an error, or with
    ``drop_nonfinite`` left out (counted in ``excluded``). Before building (not on a cache
    hit) the host memory the builder needs is estimated: when it exceeds what is available,
    memory.InsufficientMemoryError (a MemoryError) says so.
    """
    t0 = perf_counter()
    builder, options = split_builder(builder, options)
    vertices, faces = validate_mesh(vertices, faces)
    check_finite(vertices, faces, drop_nonfinite)
    options = resolve_options(builder, options)
    if analytic is not None and not isinstance(analytic, AnalyticPrims):
        raise TypeError(f"analytic must be drjit_kernels.build.analytic.AnalyticPrims, got {type(analytic).__name__}")
    if analytic is not None and not len(analytic):
        analytic = None
    if instances is not None and not isinstance(instances, Instances):
        raise TypeError(f"instances must be drjit_kernels.build.instances.Instances, got {type(instances).__name__}")
    if instances is not None:
        instances = instances.nonempty()
    if instances is not None and not len(instances):
        instances = None
    blas = None
    if instances is not None:
        blas = [build(g.vertices, g.faces, builder, cache=cache, drop_nonfinite=drop_nonfinite,
                      analytic=g.analytic, **options) for g in instances.groups]
    key = build_cache.cache_key(vertices, faces, builder, options, analytic, instances) if cache else None
    if key is not None:
        bvh = build_cache.load(key)
        if bvh is not None:
            bvh.load_seconds = perf_counter() - t0
            if progress is not None:
                progress(bvh.prim_index.shape[0], bvh.prim_index.shape[0])
            return _with_mesh(bvh, vertices, faces, analytic, instances, blas)
    world = extra_boxes(analytic, instances)
    n_prims = faces.shape[0] + (world.shape[1] if world is not None else 0)
    check_build_memory(int(n_prims + options.get("presplit", 0.0) * faces.shape[0]), builder)   # + split references
    origin = frame_origin(vertices, world)
    extra = extra_boxes(analytic, instances, origin)
    bvh = BUILDERS[builder](to_frame(vertices, origin), faces, progress=progress, extra_boxes=extra, **options)
    bvh.origin = tuple(float(x) for x in origin)
    if key is not None:
        try:
            build_cache.store(key, bvh)
        except OSError as exc:
            warnings.warn(f"could not write the BVH cache ({exc}); continuing without it", RuntimeWarning,
                          stacklevel=2)
    return _with_mesh(bvh, vertices, faces, analytic, instances, blas)


def _with_mesh(bvh: BVH, vertices, faces, analytic=None, instances=None, blas=None) -> BVH:
    """The tree with the primitives it was built over, for pack()."""
    bvh.vertices = np.asarray(vertices, np.float32)
    bvh.faces = np.asarray(faces, np.uint32)
    bvh.analytic = analytic
    bvh.instances, bvh.blas = instances, blas
    return bvh
