"""Built-in procedural scenes, generated deterministically into a cache as Mitsuba XML + binary PLY.

The first built-in, "hall", is a closed basilica-like interior (nave with a barrel vault, two aisles,
arcades of columns, clerestory windows, an altar platform, a spiral stair, pews, tables, bookcases,
chandeliers) plus clutter at many scales. It has what the paper's scenes have: huge and tiny
triangles side by side, heavy occlusion, a camera inside so nearly every primary ray hits, and
secondary rays that bounce around a cluttered room. Its size is a parameter: about half of the
triangle budget goes to the tessellation of the building and its furniture, the rest to clutter, so
scaling studies keep the same room, camera and AO length at every size. The second, "forest"
(forest.py), is the instancing one.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import forest
from .primitives import box, circle_profile, grid_faces, lathe, rect_profile, ribbon, sphere, sweep, torus, yaw_matrices

GENERATOR_VERSION = 2
"""v2: face indices written unsigned (Mitsuba reads signed ones through float32, which
corrupted every mesh above 2^24 vertices: hall:50M's v1 files)."""


@dataclass(frozen=True)
class Builtin:
    """Static facts about a built-in scene (the same fields as a scenes.json entry)."""

    name: str
    default_triangles: int
    min_triangles: int
    max_triangles: int
    ao_radius: float
    up: str
    kind: str


BUILTINS: dict[str, Builtin] = {
    "hall": Builtin(
        name="hall",
        default_triangles=150_000,
        min_triangles=30_000,
        max_triangles=50_000_000,
        ao_radius=5.0,  # ~8% of the hall's length, the proportion of sibenik (250) and dabrovic_sponza (3)
        up="z",
        kind="interior (procedural basilica hall with clutter at many scales)",
    ),
    "forest": Builtin(
        name="forest",
        default_triangles=120_000_000,       # instanced (the flattened scene's), from ~0.36M unique
        min_triangles=2_000_000,
        max_triangles=2_000_000_000,
        ao_radius=4.0,
        up="z",
        kind="outdoor (procedural forest: 5 shapegroups instanced 5,000 times on a terrain)",
    ),
}

# The hall, in metres, z up: x in [0, LENGTH], y in [-WIDTH/2, WIDTH/2].
LENGTH, WIDTH = 60.0, 24.0
NAVE_HALF = 6.0  # column rows at y = +-6
ARCADE_TOP = 10.0  # aisle ceiling, top of the arcade wall
SPRING = 12.0  # the vault springs here; its crown is at SPRING + NAVE_HALF
BAY = 4.0
COLUMN_TOP = 8.0
TILE_H = 0.02
EPS = 1e-3  # gap that keeps resting objects off the surfaces they rest on (no coplanar overlaps)

# Furniture placement, shared by the builders and by the clutter supports/obstacles.
PEW_XS = np.arange(9.0, 45.0, 1.25)
PEW_YC = 3.05  # pew blocks centred at y = +-PEW_YC
TABLE_XS = np.arange(10.0, 47.0, 8.0)
TABLE_Y = 9.2  # tables at y = +-TABLE_Y
BOOKCASE_XS = (5.5, 21.5, 37.5, 13.5, 29.5, 45.5)  # in the order they appear as detail grows
ALTAR_X0, ALTAR_STEPS, ALTAR_RISE, ALTAR_TREAD = 49.0, 4, 0.18, 0.45  # steps up to the altar platform

CAMERA_ORIGIN = (1.5, -1.2, 2.0)
CAMERA_TARGET = (58.0, 0.6, 6.0)
CAMERA_FOV = 70.0


@dataclass(frozen=True)
class HallMesh:
    """A generated mesh: float32 (N,3) vertices, uint32 (M,3) faces, and the camera that looks into it."""

    vertices: np.ndarray
    faces: np.ndarray
    camera_origin: tuple[float, float, float]
    camera_target: tuple[float, float, float]
    camera_up: tuple[float, float, float]
    fov: float
    detail: float


@dataclass(frozen=True)
class GeneratedScene:
    """A built-in scene written to the cache: the XML path and the facts a scenes.json entry holds."""

    name: str
    xml_path: Path
    triangles: int
    target_triangles: int
    ao_radius: float
    up: str


# ----------------------------------------------------------------------------------------------
class _Mesh:
    """Accumulates transformed copies of primitives."""

    def __init__(self):
        self._v: list[np.ndarray] = []
        self._f: list[np.ndarray] = []
        self.vertex_count = 0
        self.face_count = 0

    def add(self, prim, scale=(1, 1, 1), translate=(0, 0, 0), yaw=0.0):
        self.add_many(prim, np.asarray([scale], float), np.asarray([translate], float), np.asarray([yaw], float))

    def add_many(self, prim, scale, translate, yaw=None):
        """n copies: world = Rz(yaw) @ (scale * v) + translate; scale, translate (n,3), yaw (n,)."""
        V, F = prim
        scale = np.asarray(scale, float).reshape(-1, 3)
        translate = np.asarray(translate, float).reshape(-1, 3)
        n = len(translate)
        if n == 0:
            return
        W = V[None, :, :] * scale[:, None, :]
        if yaw is not None:
            W = np.einsum("nij,nvj->nvi", yaw_matrices(yaw), W)
        W += translate[:, None, :]
        offs = self.vertex_count + np.arange(n)[:, None, None] * len(V)
        self._v.append(W.reshape(-1, 3))
        self._f.append((F[None] + offs).reshape(-1, 3))
        self.vertex_count += n * len(V)
        self.face_count += n * len(F)

    def add_box(self, lo, hi, bottom=True, top=True):
        """Axis-aligned box between corners lo and hi."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        self.add(box(bottom, top), hi - lo, [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.vstack(self._v).astype(np.float32), np.vstack(self._f).astype(np.uint32)


def _seg(base: float, d: float, lo: int) -> int:
    return max(lo, int(round(base * d)))


# ----------------------------------------------------------------------------------------------
# The building and its furniture: everything whose tessellation follows the detail level d.


def _columns(m: _Mesh, d: float):
    s = _seg(32, d, 6)
    stacks = _seg(6, d, 1)
    shaft_r = 0.45
    z0, z1 = 0.55, COLUMN_TOP - 0.55
    shaft = lathe(
        [(shaft_r * (1 - 0.12 * (t**2)), z0 + t * (z1 - z0)) for t in np.linspace(0, 1, stacks + 1)], s
    )
    base_ring = torus(0.5, 0.1, s, _seg(8, d, 3))
    capital = lathe([(0.42, 0.0), (0.55, 0.12), (0.68, 0.3)], s, cap_top=True)
    xs = np.arange(0, LENGTH + 0.5 * BAY, BAY)
    for side in (-1, 1):
        y = side * NAVE_HALF
        pos = np.stack([xs, np.full_like(xs, y), np.zeros_like(xs)], -1)
        one = np.ones_like(pos)
        m.add_many(box(bottom=False), one * [1.3, 1.3, 0.35], pos)
        m.add_many(base_ring, one, pos + [0, 0, 0.35])
        m.add_many(shaft, one, pos)
        m.add_many(capital, one, pos + [0, 0, z1])
        m.add_many(box(), one * [1.5, 1.5, 0.25], pos + [0, 0, z1 + 0.3])


def _arcades(m: _Mesh, d: float):
    """Arches between the columns, the spandrel walls above them and the clerestory with windows."""
    r_mid, thick, depth = BAY / 2, 0.4, 0.6
    r_out = r_mid + thick / 2
    n = _seg(24, d, 6)
    th0 = math.acos((BAY / 2) / r_out)
    theta = np.concatenate([[0.0], np.linspace(th0, math.pi - th0, n + 1), [math.pi]])
    spring = COLUMN_TOP
    inner = np.linspace(th0, math.pi - th0, n + 1)
    for side in (-1, 1):
        y = side * NAVE_HALF
        for xc in np.arange(BAY / 2, LENGTH, BAY):
            path = np.stack([xc + r_mid * np.cos(theta), np.full_like(theta, y), spring + r_mid * np.sin(theta)], -1)
            radial = np.stack([np.cos(theta), np.zeros_like(theta), np.sin(theta)], -1)
            m.add(sweep(path, radial, np.tile([0.0, 1.0, 0.0], (len(theta), 1)), rect_profile(thick, depth)))
            ex = np.stack([xc + r_out * np.cos(inner), np.zeros_like(inner), spring + r_out * np.sin(inner)], -1)
            top = ex.copy()
            top[:, 2] = ARCADE_TOP + 0.3  # into the sill, above the crown of the arch
            for face_y in (y - depth / 2 + 0.02, y + depth / 2 - 0.02):
                ex[:, 1] = top[:, 1] = face_y
                m.add(ribbon(ex, top))
        # Clerestory: a sill and a lintel along the whole row, piers at the columns, a mullion per window.
        m.add_box([0, y - 0.3, ARCADE_TOP], [LENGTH, y + 0.3, ARCADE_TOP + 0.4])
        m.add_box([0, y - 0.3, SPRING - 0.4], [LENGTH, y + 0.3, SPRING])
        for xk in np.arange(0, LENGTH + 0.5 * BAY, BAY):
            m.add_box([max(xk - 1.3, 0), y - 0.3, ARCADE_TOP + 0.4], [min(xk + 1.3, LENGTH), y + 0.3, SPRING - 0.4],
                      bottom=False, top=False)
        for xc in np.arange(BAY / 2, LENGTH, BAY):
            m.add_box([xc - 0.06, y - 0.12, ARCADE_TOP + 0.4], [xc + 0.06, y + 0.12, SPRING - 0.4],
                      bottom=False, top=False)


def _shell(m: _Mesh, d: float):
    """Floor, tiles, outer walls, end walls, aisle ceilings with beams, the barrel vault and its ribs."""
    H = WIDTH / 2
    top = SPRING + NAVE_HALF + 0.3
    quad = (np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float), np.array([[0, 1, 2], [0, 2, 3]]))

    def rect(p, u, v):
        V = np.asarray(p, float) + quad[0][:, 0:1] * np.asarray(u, float) + quad[0][:, 1:2] * np.asarray(v, float)
        m.add((V, quad[1]))

    rect([0, -H, 0], [LENGTH, 0, 0], [0, WIDTH, 0])
    for side in (-1, 1):
        rect([0, side * H, 0], [LENGTH, 0, 0], [0, 0, ARCADE_TOP])
        y0 = side * (NAVE_HALF + 0.3)
        rect([0, y0, ARCADE_TOP], [LENGTH, 0, 0], [0, side * H - y0, 0])
    for x in (0.0, LENGTH):
        rect([x, -H, 0], [0, WIDTH, 0], [0, 0, top])

    tile = min(4.0, max(0.25, 1.2 / d))
    gap = 0.04 * tile
    nx, ny = int(LENGTH // tile), int(WIDTH // tile)
    cx = (np.arange(nx) + 0.5) * (LENGTH / nx)
    cy = (np.arange(ny) + 0.5) * (WIDTH / ny) - H
    gx, gy = np.meshgrid(cx, cy, indexing="ij")
    pos = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], -1)
    size = [LENGTH / nx - gap, WIDTH / ny - gap, TILE_H]
    m.add_many(box(bottom=False), np.tile(size, (len(pos), 1)), pos)

    na, nl = _seg(48, d, 12), _seg(30, d, 4)
    th = np.linspace(0, math.pi, na + 1)
    xs = np.linspace(0, LENGTH, nl + 1)
    P = np.stack(np.broadcast_arrays(xs[:, None], NAVE_HALF * np.cos(th)[None], SPRING + NAVE_HALF * np.sin(th)[None]),
                 -1)
    m.add((P.reshape(-1, 3), grid_faces(nl + 1, na + 1, False, False)))
    for x in np.arange(BAY, LENGTH, BAY):
        path = np.stack([np.full_like(th, x), NAVE_HALF * np.cos(th), SPRING + NAVE_HALF * np.sin(th)], -1)
        radial = np.stack([np.zeros_like(th), np.cos(th), np.sin(th)], -1)
        m.add(sweep(path, radial, np.tile([1.0, 0, 0], (len(th), 1)), rect_profile(0.45, 0.35) + [-0.15, 0]))

    for side in (-1, 1):
        beams = np.arange(BAY, LENGTH, BAY)
        y_in, y_out = side * (NAVE_HALF + 0.3), side * (H - 0.01)
        lo, hi = min(y_in, y_out), max(y_in, y_out)
        pos = np.stack([beams, np.full_like(beams, (lo + hi) / 2), np.full_like(beams, ARCADE_TOP - 0.42)], -1)
        m.add_many(box(), np.tile([0.3, hi - lo, 0.4], (len(beams), 1)), pos)
        # Blind windows on the outer wall: a frame and a pane standing just off the wall, one per bay.
        for xc in np.arange(BAY / 2, LENGTH, BAY):
            w0 = side * H
            inward = -side
            y_a, y_b = w0 + inward * 0.01, w0 + inward * 0.1
            ylo, yhi = min(y_a, y_b), max(y_a, y_b)
            m.add_box([xc - 0.8, ylo, 3.0], [xc + 0.8, yhi, 3.15])
            m.add_box([xc - 0.8, ylo, 7.0], [xc + 0.8, yhi, 7.15])
            m.add_box([xc - 0.8, ylo, 3.15], [xc - 0.65, yhi, 7.0], bottom=False, top=False)
            m.add_box([xc + 0.65, ylo, 3.15], [xc + 0.8, yhi, 7.0], bottom=False, top=False)
            pane_y = w0 + inward * 0.04
            m.add_box([xc - 0.64, min(pane_y, y_a), 3.15], [xc + 0.64, max(pane_y, y_a), 7.0], bottom=False, top=False)


def _rose_window(m: _Mesh, d: float):
    """A rose window on the far end wall: rings and spokes of swept tubes, facing the camera."""
    cx, cz, R = LENGTH - 0.12, SPRING + 1.5, 3.6
    n_path = _seg(96, d, 24)
    prof = circle_profile(0.09, _seg(8, d, 4))
    a = np.arange(n_path) * (2 * math.pi / n_path)
    for rad in (R, 0.62 * R, 0.25 * R):
        path = np.stack([np.full_like(a, cx), rad * np.cos(a), cz + rad * np.sin(a)], -1)
        radial = np.stack([np.zeros_like(a), np.cos(a), np.sin(a)], -1)
        m.add(sweep(path, radial, np.tile([1.0, 0, 0], (n_path, 1)), prof, closed_path=True))
    spokes = 12
    t = np.linspace(0.25 * R, R, _seg(8, d, 2) + 1)
    for k in range(spokes):
        ang = 2 * math.pi * k / spokes
        e = np.array([0.0, math.cos(ang), math.sin(ang)])
        path = np.array([cx, 0, cz]) + t[:, None] * e
        nrm = np.tile([0.0, -e[2], e[1]], (len(t), 1))
        m.add(sweep(path, nrm, np.tile([1.0, 0, 0], (len(t), 1)), prof))


def _altar(m: _Mesh, d: float):
    """Steps up to a platform at the far end, an altar with candlesticks, and a torus-knot sculpture."""
    x0, half, rise, tread = ALTAR_X0, 5.0, ALTAR_RISE, ALTAR_TREAD
    for k in range(ALTAR_STEPS):
        m.add_box([x0 + k * tread, -half, k * rise], [LENGTH - 0.01, half, (k + 1) * rise], bottom=False)
    top = ALTAR_STEPS * rise
    m.add_box([53.2, -1.6, top], [54.4, 1.6, top + 1.0], bottom=False)
    stick = lathe([(0.09, 0), (0.03, 0.05), (0.025, 0.3), (0.06, 0.33), (0.02, 0.36)], _seg(16, d, 6),
                   cap_top=True)
    candle = lathe([(0.02, 0), (0.02, 0.15)], _seg(12, d, 6), cap_top=True)
    flame = sphere(_seg(10, d, 6), _seg(6, d, 4))
    ys = np.linspace(-1.3, 1.3, 7)
    pos = np.stack([np.full_like(ys, 53.8), ys, np.full_like(ys, top + 1.0 + EPS)], -1)
    one = np.ones_like(pos)
    m.add_many(stick, one, pos)
    m.add_many(candle, one, pos + [0, 0, 0.36])
    m.add_many(flame, one * [0.03, 0.03, 0.05], pos + [0, 0, 0.51 + EPS])

    pedestal = lathe([(0.6, 0), (0.5, 0.15), (0.35, 0.25), (0.3, 1.1), (0.5, 1.2)], _seg(32, d, 8), cap_top=True)
    m.add(pedestal, translate=[57.0, 0, top])
    p, q, R, r, tube = 3, 5, 1.1, 0.45, 0.12
    n = _seg(600, d, 60)
    u = np.arange(n) * (2 * math.pi / n)
    rr = R + r * np.cos(q * u)
    core = np.stack([R * np.cos(p * u), R * np.sin(p * u), np.zeros_like(u)], -1)
    path = np.stack([rr * np.cos(p * u), rr * np.sin(p * u), r * np.sin(q * u)], -1)
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    nrm = path - core
    nrm -= np.sum(nrm * tangent, 1, keepdims=True) * tangent
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    binrm = np.cross(tangent, nrm)
    # Stand the knot upright (its axis along x, facing the nave) on the pedestal.
    rot = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], float)
    centre = np.array([57.0, 0, top + 1.2 + R + r + tube + 0.02])
    V, F = sweep(path @ rot.T, nrm @ rot.T, binrm @ rot.T, circle_profile(tube, _seg(16, d, 6)), closed_path=True)
    m.add((V + centre, F))


def _spiral_stair(m: _Mesh, d: float):
    """A spiral stair in the far corner of one aisle: newel, wedge treads, balusters, helical handrail."""
    cx, cy, steps, rise, turn = 56.5, 9.0, 34, 0.26, math.radians(22)
    m.add(lathe([(0.16, 0), (0.16, steps * rise + 1.0)], _seg(16, d, 6), cap_top=True), translate=[cx, cy, 0])
    k = np.arange(steps)
    ang = k * turn
    radial = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1)
    pos = np.array([cx, cy, 0]) + 0.75 * radial + np.stack([0 * k, 0 * k, (k + 1) * rise - 0.06], -1)
    m.add_many(box(), np.tile([1.2, 0.42, 0.06], (steps, 1)), pos, ang)
    bal = lathe([(0.015, 0), (0.015, 0.9)], _seg(8, d, 4))
    m.add_many(bal, np.ones((steps, 3)), np.array([cx, cy, 0]) + 1.28 * radial + pos * [0, 0, 1] + [0, 0, 0.06])
    n = _seg(12 * steps, d, 3 * steps)
    a = np.linspace(0, (steps - 1) * turn, n)
    h = np.linspace(rise + 0.9, steps * rise + 0.9, n)
    path = np.stack([cx + 1.28 * np.cos(a), cy + 1.28 * np.sin(a), h], -1)
    out = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], -1)
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    m.add(sweep(path, out, np.cross(tangent, out), circle_profile(0.03, _seg(8, d, 4))))


def _pews(m: _Mesh):
    """Rows of pews in two blocks either side of the central aisle."""
    xs = PEW_XS
    parts = [  # (x offset, y half-length, z, size x, size z) per piece, y spans the block
        (0.0, 2.07, 0.42, 0.45, 0.05),  # seat
        (0.22, 2.07, 0.44, 0.05, 0.53),  # back
        (-0.35, 2.07, 0.0, 0.12, 0.12),  # kneeler
    ]
    for yc in (-PEW_YC, PEW_YC):
        for dx, hy, z, sx, sz in parts:
            pos = np.stack([xs + dx, np.full_like(xs, yc), np.full_like(xs, z)], -1)
            m.add_many(box(bottom=z > 0), np.tile([sx, 2 * hy, sz], (len(xs), 1)), pos)
        for ye in (yc - 2.08, yc + 2.08):
            pos = np.stack([xs, np.full_like(xs, ye), np.zeros_like(xs)], -1)
            m.add_many(box(bottom=False), np.tile([0.6, 0.06, 1.0], (len(xs), 1)), pos)


def _tables_and_chairs(m: _Mesh, d: float, rng: np.random.Generator):
    """Tables with chairs around them in both aisles."""
    leg = lathe([(0.035, 0), (0.025, 0.7)], _seg(10, d, 4))
    chair_leg = lathe([(0.018, 0), (0.018, 0.44)], _seg(8, d, 4))
    for side in (-1, 1):
        for x in TABLE_XS:
            y = side * TABLE_Y
            yaw = rng.uniform(-0.08, 0.08)
            R = yaw_matrices([yaw])[0]
            m.add(box(), [2.0, 1.0, 0.05], [x, y, 0.7], yaw)
            off = np.array([[0.9, 0.42, 0], [-0.9, 0.42, 0], [0.9, -0.42, 0], [-0.9, -0.42, 0]]) @ R.T
            m.add_many(leg, np.ones((4, 3)), off + [x, y, 0])
            for cxo in (-0.5, 0.5):
                for sgn in (-1, 1):
                    cyaw = yaw + (0 if sgn < 0 else math.pi) + rng.uniform(-0.3, 0.3)
                    cpos = np.array([x, y, 0]) + R @ [cxo + rng.uniform(-0.1, 0.1), sgn * 0.85, 0]
                    Rc = yaw_matrices([cyaw])[0]
                    m.add(box(), [0.44, 0.44, 0.04], cpos + [0, 0, 0.44], cyaw)
                    m.add(box(), [0.42, 0.04, 0.5], cpos + Rc @ [0, -0.19, 0.47], cyaw)
                    loff = np.array([[0.19, 0.19, 0], [-0.19, 0.19, 0], [0.19, -0.19, 0], [-0.19, -0.19, 0]]) @ Rc.T
                    m.add_many(chair_leg, np.ones((4, 3)), loff + cpos)


def _bookcases(m: _Mesh, d: float, rng: np.random.Generator):
    """Bookcases against the outer walls, filled with books of random sizes."""
    count = min(12, max(1, int(round(3 * d))))
    slots = [(x, side) for x in BOOKCASE_XS for side in (1, -1)][:count]
    for x, side in slots:
        yb = side * (WIDTH / 2 - 0.02)
        yf = side * (WIDTH / 2 - 0.42)
        ylo, yhi = min(yb, yf), max(yb, yf)
        w, h, boards = 2.4, 2.4, 5
        m.add_box([x - w / 2, ylo, 0], [x - w / 2 + 0.04, yhi, h], bottom=False)
        m.add_box([x + w / 2 - 0.04, ylo, 0], [x + w / 2, yhi, h], bottom=False)
        m.add_box([x - w / 2 + 0.04, ylo, h - 0.04], [x + w / 2 - 0.04, yhi, h])
        for b in range(boards):
            z = 0.1 + b * (h - 0.2) / boards
            m.add_box([x - w / 2 + 0.04, ylo, z], [x + w / 2 - 0.04, yhi, z + 0.03])
            widths = rng.uniform(0.02, 0.06, 80) / min(1.0, 0.2 + 0.8 * d)
            xs = x - w / 2 + 0.06 + np.cumsum(widths) - widths / 2
            keep = xs + widths / 2 < x + w / 2 - 0.06
            xs, widths = xs[keep], widths[keep]
            nb = len(xs)
            heights = rng.uniform(0.2, 0.38, nb)
            depths = rng.uniform(0.22, 0.32, nb)
            pos = np.stack([xs, np.full(nb, (ylo + yhi) / 2), np.full(nb, z + 0.03 + EPS)], -1)
            m.add_many(box(), np.stack([widths * 0.97, depths, heights], -1), pos)


def _chandeliers(m: _Mesh, d: float):
    """Rings of candles hanging from the vault by three rods each."""
    ring = torus(1.1, 0.05, _seg(48, d, 12), _seg(8, d, 4))
    candle = lathe([(0.03, 0), (0.03, 0.2)], _seg(10, d, 5), cap_top=True)
    flame = sphere(_seg(8, d, 5), _seg(6, d, 3))
    rod = lathe([(0.012, 0), (0.012, 1.0)], _seg(6, d, 3))
    z = 7.0
    for x in (14.0, 26.0, 38.0):
        m.add(ring, translate=[x, 0, z])
        k = 12
        a = np.arange(k) * (2 * math.pi / k)
        pos = np.stack([x + 1.1 * np.cos(a), 1.1 * np.sin(a), np.full(k, z + 0.1 + EPS)], -1)
        m.add_many(candle, np.ones((k, 3)), pos)
        m.add_many(flame, np.tile([0.04, 0.04, 0.07], (k, 1)), pos + [0, 0, 0.2 + EPS])
        hook = np.array([x, 0, z + 3.0])
        for j in range(3):
            aj = 2 * math.pi * j / 3
            foot = np.array([x + 1.1 * math.cos(aj), 1.1 * math.sin(aj), z + 0.05])
            _rod_between(m, rod, foot, hook)
        _rod_between(m, rod, hook, np.array([x, 0, SPRING + NAVE_HALF + 0.05]))


def _rod_between(m: _Mesh, rod, a, b):
    """A unit-length lathe rod (along z) stretched and turned to run from a to b."""
    v = b - a
    L = float(np.linalg.norm(v))
    w = v / L
    t = np.cross(w, [1.0, 0, 0] if abs(w[0]) < 0.9 else [0, 1.0, 0])
    t /= np.linalg.norm(t)
    M = np.stack([t, np.cross(w, t), w], 1)
    V, F = rod
    m.add((V * [1, 1, L] @ M.T + a, F))


def _crates(m: _Mesh, rng: np.random.Generator):
    """A pile of crates near the entrance in one aisle."""
    pos, size, yaw = [], [], []
    for i in range(4):
        for j in range(3):
            h = 0.0
            for k in range(int(rng.integers(1, 4))):
                s = rng.uniform(0.5, 0.8)
                pos.append([1.0 + i * 0.9 + rng.uniform(-0.05, 0.05), -7.6 - j * 0.9, h + EPS])
                size.append([s, s, s * rng.uniform(0.7, 1.0)])
                yaw.append(rng.uniform(-0.2, 0.2))
                h += size[-1][2] + EPS
    m.add_many(box(), size, pos, np.asarray(yaw))


def _structure(d: float, seed: int) -> _Mesh:
    m = _Mesh()
    rng = np.random.default_rng(seed)
    _shell(m, d)
    _columns(m, d)
    _arcades(m, d)
    _rose_window(m, d)
    _altar(m, d)
    _spiral_stair(m, d)
    _pews(m)
    _tables_and_chairs(m, d, rng)
    _bookcases(m, d, rng)
    _chandeliers(m, d)
    _crates(m, rng)
    return m


# ----------------------------------------------------------------------------------------------
# Clutter: small objects of many kinds and sizes on floors, tables, seats and the altar platform.

_LEVELS = np.array([6, 8, 12, 16, 24, 32, 48, 64])
_KINDS = ("box", "sphere", "cylinder", "cone", "torus", "vase", "bottle")
_KIND_P = np.array([0.28, 0.16, 0.14, 0.1, 0.1, 0.12, 0.1])


def _clutter_template(kind: str, s: int):
    """Unit-size template of a clutter kind at tessellation level s, inside [-.5,.5]^2 x [0,1]."""
    if kind == "box":
        return box()
    if kind == "sphere":
        return sphere(s, max(3, s // 2))
    if kind == "cylinder":
        return lathe([(0.5, 0), (0.5, 1)], s, cap_bottom=True, cap_top=True)
    if kind == "cone":
        return lathe([(0.5, 0), (0.02, 1)], s, cap_bottom=True, cap_top=True)
    if kind == "torus":
        return torus(0.35, 0.15, s, max(4, s // 2))
    k = max(3, s // 2)
    t = np.linspace(0, 1, k + 1)
    if kind == "vase":
        r = 0.28 + 0.2 * np.sin(np.pi * (0.15 + 0.85 * t)) ** 2 - 0.1 * t
        return lathe(np.stack([r, t], -1), s, cap_bottom=True)
    r = np.where(t < 0.6, 0.5, np.maximum(0.16, 0.5 - (t - 0.6) * 1.6))
    return lathe(np.stack([r, t], -1), s, cap_bottom=True, cap_top=True)


def _supports() -> tuple[np.ndarray, np.ndarray]:
    """Rectangles objects may rest on: (x0, x1, y0, y1, z, max size, floor?) and their sampling weights."""
    H = WIDTH / 2
    rows = [
        (0.8, 59.0, 6.6, H - 0.5, TILE_H, 0.8, 1),
        (0.8, 59.0, -H + 0.5, -6.6, TILE_H, 0.8, 1),
        (6.0, 48.5, -5.4, 5.4, TILE_H, 0.5, 1),
        (ALTAR_X0 + (ALTAR_STEPS - 1) * ALTAR_TREAD + 0.15, 59.5, -4.8, 4.8, ALTAR_STEPS * ALTAR_RISE, 0.6, 1),
    ]
    for side in (-1, 1):
        for x in TABLE_XS:
            rows.append((x - 0.9, x + 0.9, side * TABLE_Y - 0.4, side * TABLE_Y + 0.4, 0.75, 0.3, 0))
    for yc in (-PEW_YC, PEW_YC):
        for x in PEW_XS[::3]:
            rows.append((x - 0.18, x + 0.18, yc - 1.9, yc + 1.9, 0.47, 0.3, 0))
    S = np.array(rows, float)
    weight = (S[:, 1] - S[:, 0]) * (S[:, 3] - S[:, 2]) * np.where(S[:, 6] > 0, 1.0, 3.0)
    return S, weight / weight.sum()


def _floor_obstacles() -> np.ndarray:
    """Footprints (x0, x1, y0, y1) on the floor that clutter must keep out of."""
    H = WIDTH / 2
    obs = [(0.0, 5.5, -2.5, 2.5)]  # the camera's standing place
    for x in np.arange(0, LENGTH + 0.5 * BAY, BAY):
        for y in (-NAVE_HALF, NAVE_HALF):
            obs.append((x - 0.8, x + 0.8, y - 0.8, y + 0.8))
    for side in (-1, 1):
        for x in TABLE_XS:
            obs.append((x - 1.4, x + 1.4, side * TABLE_Y - 1.4, side * TABLE_Y + 1.4))
        for x in BOOKCASE_XS:
            lo, hi = sorted((side * (H - 0.45), side * H))
            obs.append((x - 1.25, x + 1.25, lo, hi))
    obs += [(8.4, 45.0, -5.4, -0.9), (8.4, 45.0, 0.9, 5.4), (55.0, 58.0, 7.5, 10.5), (0.5, 4.5, -9.8, -7.0),
            (53.0, 54.6, -1.8, 1.8), (56.2, 57.8, -0.8, 0.8)]
    return np.array(obs, float)


def _clutter(m: _Mesh, budget: int, d: float, rng: np.random.Generator):
    S, w = _supports()
    obstacles = _floor_obstacles()
    templates: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    counts = np.zeros((len(_KINDS), len(_LEVELS)), np.int64)
    for k, kind in enumerate(_KINDS):
        for j, s in enumerate(_LEVELS):
            templates[k, j] = _clutter_template(kind, int(s))
            counts[k, j] = len(templates[k, j][1])

    chosen = []
    total = 0
    while total < budget:
        n = max(64, int(1.3 * (budget - total) / 150))
        sup = rng.choice(len(S), n, p=w)
        kind = rng.choice(len(_KINDS), n, p=_KIND_P)
        smax = S[sup, 5]
        size = np.exp(rng.uniform(math.log(0.02), np.log(smax)))
        aspect = rng.uniform(0.35, 1.0, (n, 3))
        u = rng.uniform(0, 1, (n, 2))
        yaw = rng.uniform(0, 2 * math.pi, n)
        x = S[sup, 0] + size / 2 + u[:, 0] * np.maximum(S[sup, 1] - S[sup, 0] - size, 0)
        y = S[sup, 2] + size / 2 + u[:, 1] * np.maximum(S[sup, 3] - S[sup, 2] - size, 0)
        r = 0.71 * size
        hit = (
            (x[:, None] + r[:, None] > obstacles[None, :, 0]) & (x[:, None] - r[:, None] < obstacles[None, :, 1])
            & (y[:, None] + r[:, None] > obstacles[None, :, 2]) & (y[:, None] - r[:, None] < obstacles[None, :, 3])
        ).any(1)
        ok = ~(hit & (S[sup, 6] > 0))
        level = np.clip(np.searchsorted(_LEVELS, 14 * d * np.sqrt(size / 0.15)), 0, len(_LEVELS) - 1)
        tris = counts[kind, level]
        cum = total + np.cumsum(np.where(ok, tris, 0))
        take = ok & (cum - tris < budget)
        total = int(cum[take][-1]) if take.any() else total
        scale = size[:, None] * aspect
        round_ = kind != _KINDS.index("box")
        scale[round_, 1] = scale[round_, 0]
        sphere = kind == _KINDS.index("sphere")
        scale[sphere] = scale[sphere, 0:1]
        torus = kind == _KINDS.index("torus")
        scale[torus, 2] = scale[torus, 0]
        z = S[sup, 4] + EPS
        chosen.append((kind[take], level[take], scale[take], np.stack([x, y, z], -1)[take], yaw[take]))

    if not chosen:
        return
    kind, level, scale, pos, yaw = (np.concatenate(c) for c in zip(*chosen))
    for k in range(len(_KINDS)):
        for j in range(len(_LEVELS)):
            sel = (kind == k) & (level == j)
            if sel.any():
                m.add_many(templates[k, j], scale[sel], pos[sel], yaw[sel])


def _detail_for(triangles: int, seed: int) -> float:
    """The detail level whose building + furniture take about half of the triangle budget."""
    lo, hi = 0.05, 64.0
    for _ in range(18):
        mid = math.sqrt(lo * hi)
        if _structure(mid, seed).face_count <= triangles // 2:
            lo = mid
        else:
            hi = mid
        if hi / lo < 1.02:
            break
    return lo


#: peak host bytes per triangle of build_hall (resident growth measured for 2M triangles: 197).
GENERATE_BYTES_PER_TRIANGLE = 250


def build_hall(triangles: int = BUILTINS["hall"].default_triangles, seed: int = 2009) -> HallMesh:
    """Generate the hall mesh in memory; deterministic for a given (triangles, seed, GENERATOR_VERSION)."""
    info = BUILTINS["hall"]
    if not info.min_triangles <= triangles <= info.max_triangles:
        raise ValueError(
            f"hall: triangles must be in [{info.min_triangles}, {info.max_triangles}], got {triangles}"
        )
    from travlab.drjit_kernels.memory import FIXED_BYTES, check_host_memory
    check_host_memory(FIXED_BYTES + GENERATE_BYTES_PER_TRIANGLE * int(triangles),
                      f"generating the hall with {int(triangles):,} triangles", "Use a smaller hall:N")
    d = _detail_for(triangles, seed)
    m = _structure(d, seed)
    _clutter(m, triangles - m.face_count, d, np.random.default_rng(seed + 1))
    V, F = m.arrays()
    return HallMesh(V, F, CAMERA_ORIGIN, CAMERA_TARGET, (0.0, 0.0, 1.0), CAMERA_FOV, d)


# ----------------------------------------------------------------------------------------------
# Files: the PLY, the XML and the cache.


def write_ply(path: os.PathLike | str, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a binary little-endian PLY (float x,y,z; uchar/uint vertex_indices) atomically;
    unsigned, since Mitsuba reads signed indices through float32 (exact only up to 2^24)."""
    V = np.ascontiguousarray(vertices, "<f4")
    rec = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<u4", (3,))])
    rec["n"] = 3
    rec["i"] = faces
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment generated by travlab scenes.procedural\n"
        f"element vertex {len(V)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(rec)}\nproperty list uchar uint vertex_indices\nend_header\n"
    ).encode("ascii")
    _atomic_write(Path(path), header + V.tobytes() + rec.tobytes())


def scene_xml(mesh_file: str, shape_id: str, origin, target, up, fov: float, comment: str = "",
              body: str | None = None) -> str:
    """A Mitsuba 3 scene in the style of the benchmark scenes: one PLY (or the shapes of
    ``body``, which may refer to the bsdf "gray"), gray twosided diffuse, constant sky."""
    def vec(v):
        return ", ".join(f"{float(c):g}" for c in v)

    head = f"<!-- {comment} -->\n" if comment else ""
    shapes = body if body is not None else f"""    <shape type="ply" id="{shape_id}">
        <string name="filename" value="{mesh_file}"/>
        <boolean name="face_normals" value="true"/>
        <ref id="gray"/>
    </shape>"""
    return f"""{head}<scene version="3.0.0">
    <default name="spp" value="1"/>
    <default name="resx" value="1024"/>
    <default name="resy" value="768"/>

    <sensor type="perspective">
        <float name="fov" value="{fov:g}"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="{vec(origin)}" target="{vec(target)}" up="{vec(up)}"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <bsdf type="twosided" id="gray">
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.6, 0.6, 0.6"/>
        </bsdf>
    </bsdf>

{shapes}

    <emitter type="constant">
        <rgb name="radiance" value="1.0"/>
    </emitter>
</scene>
"""


def cache_root() -> Path:
    """Where generated scenes go: $TRAVLAB_CACHE/scenes, else ~/.cache/travlab/scenes."""
    base = os.environ.get("TRAVLAB_CACHE")
    return (Path(base) if base else Path.home() / ".cache" / "travlab") / "scenes"


def generate(name: str = "hall", triangles: int | None = None, cache_dir: os.PathLike | str | None = None
             ) -> GeneratedScene:
    """Generate a built-in scene (or reuse the cached one) and return where it is and what it holds.

    The folder is keyed by name, target size and GENERATOR_VERSION; every file is written to a
    temporary name and renamed into place, the XML last, so a present scene.xml means a complete scene.
    """
    if name not in BUILTINS:
        raise ValueError(f"unknown built-in scene {name!r}; built-ins: {', '.join(BUILTINS)}")
    info = BUILTINS[name]
    target = info.default_triangles if triangles is None else int(triangles)
    root = Path(cache_dir) if cache_dir is not None else cache_root()
    folder = root / f"{name}-{target}-v{GENERATOR_VERSION}"
    xml, meta = folder / "scene.xml", folder / "scene.json"
    if xml.is_file() and meta.is_file():
        try:
            facts = json.loads(meta.read_text())
            return GeneratedScene(name, xml, int(facts["triangles"]), target, info.ao_radius, info.up)
        except (ValueError, KeyError):
            pass

    if name == "forest":
        return _generate_forest(info, target, folder)
    mesh = build_hall(target)
    (folder / "meshes").mkdir(parents=True, exist_ok=True)
    write_ply(folder / "meshes" / f"{name}.ply", mesh.vertices, mesh.faces)
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    facts = {
        "triangles": int(len(mesh.faces)),
        "target_triangles": target,
        "kind": info.kind,
        "up": info.up,
        "ao_radius": info.ao_radius,
        "generator_version": GENERATOR_VERSION,
        "detail": mesh.detail,
        "bbox": [lo.tolist(), hi.tolist()],
        "source": "generated by travlab (scenes.procedural)",
    }
    _atomic_write(meta, (json.dumps(facts, indent=1) + "\n").encode())
    comment = f"travlab built-in scene '{name}', generator v{GENERATOR_VERSION}, {len(mesh.faces)} triangles"
    text = scene_xml(f"meshes/{name}.ply", name, mesh.camera_origin, mesh.camera_target, mesh.camera_up,
                     mesh.fov, comment)
    _atomic_write(xml, text.encode())
    return GeneratedScene(name, xml, int(len(mesh.faces)), target, info.ao_radius, info.up)


def _generate_forest(info, target: int, folder: Path) -> GeneratedScene:
    """The forest's PLYs (the terrain and one per group), its facts and its XML (last)."""
    f = forest.build_forest(target)
    write_ply(folder / "meshes" / "terrain.ply", *f.terrain)
    for name, (v, faces) in f.groups.items():
        write_ply(folder / "meshes" / f"{name}.ply", v, faces)
    lo, hi = forest.bounds(f)
    facts = {
        "triangles": f.instanced_triangles,
        "unique_triangles": f.unique_triangles,
        "instances": len(f.instances),
        "target_triangles": target,
        "kind": info.kind,
        "up": info.up,
        "ao_radius": info.ao_radius,
        "generator_version": GENERATOR_VERSION,
        "bbox": [lo.tolist(), hi.tolist()],
        "source": "generated by travlab (scenes.forest)",
    }
    _atomic_write(folder / "scene.json", (json.dumps(facts, indent=1) + "\n").encode())
    comment = (f"travlab built-in scene 'forest', generator v{GENERATOR_VERSION}: {f.instanced_triangles} "
               f"instanced triangles from {f.unique_triangles} unique ones in {len(f.instances)} instances")
    text = scene_xml("", "forest", f.camera_origin, f.camera_target, f.camera_up, f.fov, comment,
                     body=forest.xml_body(f))
    _atomic_write(folder / "scene.xml", text.encode())
    return GeneratedScene("forest", folder / "scene.xml", f.instanced_triangles, target, info.ao_radius, info.up)


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
