"""The built-in "forest": heavy instancing, the kind of scene OptiX's and Embree's instance
structures exist for. A terrain heightfield at the top level and five shapegroups (three
tree species with trunks, branches and leaf cards, a bush, a rock) instanced about five
thousand times (a clearing left around the camera) with random yaw, scale and, for rocks, tilt. Its size is the instanced
triangle count (the flattened scene's): the groups' detail is chosen to reach it, so the
default 120M instanced triangles come from well under 2M unique ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .primitives import grid_faces, lathe, sphere, sweep, circle_profile

#: the terrain's half extent (metres) and its relief.
HALF = 200.0
RELIEF = 8.0
#: instances per group kind, and each kind's triangles relative to a tree's.
TREES, BUSHES, ROCKS = 1200, 3000, 800
BUSH_SHARE, ROCK_SHARE = 0.1, 0.02
SPECIES = ("broadleaf", "conifer", "poplar")
#: the camera stands a few metres above the ground near one corner, looking across the forest.
CAMERA_XY, CAMERA_EYE = (-185.0, -150.0), 9.0
TARGET_XY, TARGET_EYE = (-40.0, -60.0), 4.0
#: nothing grows within this distance of the camera (it stands in a clearing).
CLEARING = 30.0
CAMERA_FOV = 65.0


@dataclass
class Forest:
    """The generated forest: the terrain (top level), the groups' meshes in object space and
    the instances (group name, 4x4 to_world), with the camera that looks across it."""
    terrain: tuple                       # (V float32 (n,3), F uint32 (m,3))
    groups: dict                         # name -> (V, F)
    instances: list                      # [(group name, (4,4) float64)]
    camera_origin: tuple = None
    camera_target: tuple = None
    camera_up: tuple = (0.0, 0.0, 1.0)
    fov: float = CAMERA_FOV

    @property
    def unique_triangles(self) -> int:
        return len(self.terrain[1]) + sum(len(f) for _, f in self.groups.values())

    @property
    def instanced_triangles(self) -> int:
        """Triangles of the flattened scene."""
        return len(self.terrain[1]) + sum(len(self.groups[g][1]) for g, _ in self.instances)


def height(x, y):
    """The terrain's height at (x, y): a few long waves."""
    return RELIEF * (0.5 * np.sin(x / 37.0) * np.cos(y / 53.0) + 0.3 * np.sin((x + 2 * y) / 23.0)
                     + 0.2 * np.cos((3 * x - y) / 71.0))


def terrain(n: int):
    """An n x n vertex heightfield over [-HALF, HALF]^2."""
    u = np.linspace(-HALF, HALF, n)
    x, y = np.meshgrid(u, u, indexing="ij")
    V = np.stack([x, y, height(x, y)], -1).reshape(-1, 3)
    return V, grid_faces(n, n, False, False)


def leaf_cards(rng, n, centre, radii, size, cone: bool = False):
    """n randomly oriented quads (two triangles each) of ``size`` (w, h) inside an ellipsoid
    (or, with ``cone``, a cone with its apex up) of ``radii`` about ``centre``."""
    p = rng.normal(size=(n, 3))
    p *= (rng.random(n) ** (1 / 3) / np.linalg.norm(p, axis=1))[:, None]
    if cone:           # z in [-1, 1] -> radius shrinking to 0 at the top
        p[:, :2] *= (1 - (p[:, 2:3] + 1) / 2) * 1.6
    c = np.asarray(centre) + p * np.asarray(radii)
    a = rng.normal(size=(n, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(a, rng.normal(size=(n, 3)))
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    w, h = (np.asarray(size, float) / 2)[:, None, None] * rng.uniform(0.7, 1.3, (2, n, 1))
    V = np.stack([c - w * a - h * b, c + w * a - h * b, c + w * a + h * b, c - w * a + h * b], 1).reshape(-1, 3)
    q = 4 * np.arange(n)[:, None]
    F = np.concatenate([q + [0, 1, 2], q + [0, 2, 3]])
    return V, F


def _join(parts):
    V, F, base = [], [], 0
    for v, f in parts:
        V.append(v)
        F.append(f + base)
        base += len(v)
    return np.vstack(V), np.vstack(F)


def tree(rng, triangles: int, height_m: float, crown: str):
    """A tree of about ``triangles`` triangles: a tapering trunk (lathe), a few branches
    (swept tubes) and leaf cards in its crown; ``crown`` is 'round', 'cone' or 'tall'."""
    seg = max(6, min(24, int(math.sqrt(triangles) / 12)))
    rings = max(2, seg // 2)
    z = np.linspace(0.0, 0.75 * height_m, rings)
    trunk = lathe(np.stack([np.linspace(0.03 * height_m, 0.01 * height_m, rings), z], 1), seg, cap_top=True)
    parts = [trunk]
    n_branch = 0 if crown == "cone" else max(3, min(10, triangles // 2000))
    for k in range(n_branch):
        a = 2 * math.pi * (k / max(n_branch, 1) + rng.uniform(0, 0.1))
        z0 = height_m * rng.uniform(0.35, 0.6)
        s = np.linspace(0, 1, 5)[:, None]
        out = np.array([math.cos(a), math.sin(a), 0.0])
        path = np.array([0, 0, z0]) + s * (out * 0.25 * height_m + [0, 0, 0.2 * height_m])
        t = path[1] - path[0]
        t /= np.linalg.norm(t)
        nrm = np.cross(t, [0, 0, 1.0]) if abs(t[2]) < 0.99 else np.array([1.0, 0, 0])
        nrm /= np.linalg.norm(nrm)
        parts.append(sweep(path, np.repeat([nrm], 5, 0), np.repeat([np.cross(t, nrm)], 5, 0),
                           circle_profile(0.008 * height_m, 6)))
    used = sum(len(f) for _, f in parts)
    leaves = max(8, (triangles - used) // 2)
    if crown == "round":
        parts.append(leaf_cards(rng, leaves, (0, 0, 0.68 * height_m), np.array([0.3, 0.3, 0.28]) * height_m,
                                (0.03 * height_m, 0.02 * height_m)))
    elif crown == "tall":
        parts.append(leaf_cards(rng, leaves, (0, 0, 0.62 * height_m), np.array([0.14, 0.14, 0.35]) * height_m,
                                (0.02 * height_m, 0.015 * height_m)))
    else:
        parts.append(leaf_cards(rng, leaves, (0, 0, 0.55 * height_m), np.array([0.22, 0.22, 0.42]) * height_m,
                                (0.03 * height_m, 0.004 * height_m), cone=True))
    return _join(parts)


def bush(rng, triangles: int):
    return leaf_cards(rng, max(8, triangles // 2), (0, 0, 0.6), (1.2, 1.2, 0.7), (0.25, 0.18))


def rock(rng, triangles: int):
    """A noisy UV sphere about 1.6 m across, its base a little below the ground."""
    segments = max(6, int(math.sqrt(triangles / 2)))
    V, F = sphere(segments, max(4, segments // 2))
    V = (V - [0, 0, 0.5]) * rng.uniform(0.85, 1.15, (len(V), 1)) + [0, 0, 0.3]
    return V * [1.6, 1.3, 1.0], F


def _affine(rot, scale, translate):
    m = np.eye(4)
    m[:3, :3] = rot * scale
    m[:3, 3] = translate
    return m


def _rotation(yaw, tilt_axis=None, tilt=0.0):
    c, s = math.cos(yaw), math.sin(yaw)
    r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    if tilt_axis is not None and tilt:
        k = np.asarray(tilt_axis, float) / np.linalg.norm(tilt_axis)
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        r = (np.eye(3) + math.sin(tilt) * K + (1 - math.cos(tilt)) * K @ K) @ r
    return r


def build_forest(instanced_triangles: int, seed: int = 2012) -> Forest:
    """Generate the forest in memory, its flattened size close to ``instanced_triangles``;
    deterministic for a given (size, seed)."""
    rng = np.random.default_rng(seed)
    per_tree = instanced_triangles / (TREES + BUSHES * BUSH_SHARE + ROCKS * ROCK_SHARE)
    n_terrain = int(np.clip(math.sqrt(instanced_triangles / 1000 / 2), 16, 257))
    groups = {name: tree(rng, int(per_tree), 15.0, crown)
              for name, crown in zip(SPECIES, ("round", "cone", "tall"))}
    groups["bush"] = bush(rng, int(per_tree * BUSH_SHARE))
    groups["rock"] = rock(rng, int(per_tree * ROCK_SHARE))
    instances = []
    cells = int(math.ceil(math.sqrt(TREES)))
    step = 2 * HALF / cells
    for k in range(TREES):                  # a jittered grid: trees keep their distance
        i, j = divmod(k, cells)
        x, y = -HALF + (np.array([i, j]) + 0.5) * step + rng.uniform(-0.35, 0.35, 2) * step
        rot = _rotation(rng.uniform(0, 2 * math.pi))
        species, s = SPECIES[rng.integers(len(SPECIES))], rng.uniform(0.7, 1.3)
        if math.dist((x, y), CAMERA_XY) > CLEARING:
            instances.append((species, _affine(rot, s, (x, y, float(height(x, y)) - 0.2))))
    for name, count in (("bush", BUSHES), ("rock", ROCKS)):
        xy = rng.uniform(-HALF * 0.98, HALF * 0.98, (count, 2))
        for x, y in xy:
            tilt = rng.uniform(0, 0.3) if name == "rock" else 0.0
            rot = _rotation(rng.uniform(0, 2 * math.pi), rng.normal(size=3), tilt)
            s = rng.uniform(0.6, 1.6, 3) if name == "rock" else rng.uniform(0.7, 1.4)
            if math.dist((x, y), CAMERA_XY) > CLEARING:
                instances.append((name, _affine(rot, s, (x, y, float(height(x, y)) - 0.1))))
    cast = lambda m: (np.asarray(m[0], np.float32), np.asarray(m[1], np.uint32))
    eye = lambda xy, above: (float(xy[0]), float(xy[1]), float(height(*xy)) + above)
    return Forest(cast(terrain(n_terrain)), {k: cast(v) for k, v in groups.items()}, instances,
                  eye(CAMERA_XY, CAMERA_EYE), eye(TARGET_XY, TARGET_EYE))


def xml_body(forest: Forest, mesh_dir: str = "meshes") -> str:
    """The scene's shapes as Mitsuba XML: the terrain, one shapegroup per group (its PLY
    ``mesh_dir/NAME.ply``) and an instance per placement, its to_world as a matrix."""
    ply = lambda name: (f'<shape type="ply"><string name="filename" value="{mesh_dir}/{name}.ply"/>'
                        f'<boolean name="face_normals" value="true"/><ref id="gray"/></shape>')
    lines = [f'    <shape type="ply" id="terrain"><string name="filename" value="{mesh_dir}/terrain.ply"/>'
             '<boolean name="face_normals" value="true"/><ref id="gray"/></shape>']
    lines += [f'    <shape type="shapegroup" id="{name}">{ply(name)}</shape>' for name in forest.groups]
    for k, (name, m) in enumerate(forest.instances):
        values = " ".join(f"{x:.9g}" for x in m.reshape(-1))
        lines.append(f'    <shape type="instance" id="{name}_{k}"><ref id="{name}"/>'
                     f'<transform name="to_world"><matrix value="{values}"/></transform></shape>')
    return "\n".join(lines)


def bounds(forest: Forest):
    """(lo, hi) float64 of the flattened scene: the terrain and every instance's box."""
    lo, hi = forest.terrain[0].min(0).astype(np.float64), forest.terrain[0].max(0).astype(np.float64)
    boxes = {k: (v.min(0).astype(np.float64), v.max(0).astype(np.float64)) for k, (v, _) in forest.groups.items()}
    for name, m in forest.instances:
        b0, b1 = boxes[name]
        corners = np.array([[(b0, b1)[(c >> a) & 1][a] for a in range(3)] for c in range(8)])
        w = corners @ m[:3, :3].T + m[:3, 3]
        lo, hi = np.minimum(lo, w.min(0)), np.maximum(hi, w.max(0))
    return lo, hi
