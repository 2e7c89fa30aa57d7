"""Analytic leaf primitives: Mitsuba's sphere, disk and cylinder, each a unit shape in
object space under an affine ``to_world`` (world = L object + T), as Mitsuba defines them:

    sphere     |p| = 1 (Mitsuba keeps spheres round: L is a rotation times one radius)
    disk       x^2 + y^2 <= 1, z = 0
    cylinder   x^2 + y^2 = 1, 0 <= z <= 1, open (no caps)

They join the triangles as leaf primitives of the BVH: primitive ids 0..M-1 are the M
triangles, M..M+K-1 these K primitives. This module is numpy only: boxes for the builders,
the shift into the BVH's frame, and the normals and (u, v) of hit points (the latter in
Mitsuba's parameterisation: sphere (phi / 2 pi, theta / pi), disk (r, phi / 2 pi), cylinder
(phi / 2 pi, z)).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

SPHERE, DISK, CYLINDER = 1, 2, 3
KINDS = {"sphere": SPHERE, "disk": DISK, "cylinder": CYLINDER}
NAMES = {v: k for k, v in KINDS.items()}


@dataclass
class AnalyticPrims:
    kind: np.ndarray          # (K,) int32: SPHERE, DISK or CYLINDER
    to_world: np.ndarray      # (K, 3, 4) float64: [L | T]

    def __post_init__(self):
        self.kind = np.asarray(self.kind, np.int32).reshape(-1)
        self.to_world = np.asarray(self.to_world, np.float64).reshape(-1, 3, 4)
        if len(self.kind) != len(self.to_world):
            raise ValueError(f"analytic primitives: {len(self.kind)} kinds but {len(self.to_world)} transforms")
        bad = ~np.isin(self.kind, list(NAMES))
        if bad.any():
            raise ValueError(f"analytic primitive kind {int(self.kind[bad][0])} is not one of "
                             f"{', '.join(f'{v} ({k})' for k, v in KINDS.items())}")

    def __len__(self) -> int:
        return len(self.kind)

    @property
    def linear(self) -> np.ndarray:
        return self.to_world[:, :, :3]

    @property
    def translation(self) -> np.ndarray:
        return self.to_world[:, :, 3]

    def inverse_linear(self) -> np.ndarray:
        """(K, 3, 3) L^-1 (object = L^-1 (world - T)); a singular L gives NaN (never hit)."""
        out = np.full((len(self), 3, 3), np.nan)
        ok = np.abs(np.linalg.det(self.linear)) > 0
        out[ok] = np.linalg.inv(self.linear[ok])
        return out

    def boxes(self) -> np.ndarray:
        """(K, 6) float64 world boxes lo xyz, hi xyz: each the tight box of the shape."""
        L, T = self.linear, self.translation
        col = lambda j: L[:, :, j]
        disk = np.sqrt(col(0) ** 2 + col(1) ** 2)                 # half-extent of L's unit circle
        sphere = np.linalg.norm(L, axis=2)                         # of L's unit sphere, per axis
        lo = np.where((self.kind == SPHERE)[:, None], T - sphere, T - disk)
        hi = np.where((self.kind == SPHERE)[:, None], T + sphere, T + disk)
        cyl = self.kind == CYLINDER
        top = T + col(2)
        lo[cyl] = np.minimum(lo[cyl], (top - disk)[cyl])
        hi[cyl] = np.maximum(hi[cyl], (top + disk)[cyl])
        return np.concatenate([lo, hi], axis=1)

    def shifted(self, origin) -> "AnalyticPrims":
        """The primitives in the frame of ``origin`` (build/frame.py)."""
        m = self.to_world.copy()
        m[:, :, 3] -= np.asarray(origin, np.float64)
        return AnalyticPrims(self.kind.copy(), m)

    def take(self, index) -> "AnalyticPrims":
        return AnalyticPrims(self.kind[index], self.to_world[index])

    def object_points(self, k, points) -> np.ndarray:
        """(N, 3) object-space points of world ``points`` on primitives ``k``."""
        inv = self.inverse_linear()[k]
        return np.einsum("nij,nj->ni", inv, np.asarray(points, np.float64) - self.translation[k])

    def normals(self, k, points) -> np.ndarray:
        """(N, 3) unit world normals at ``points`` on primitives ``k``: outward (sphere,
        cylinder) or along the disk's +z, as Mitsuba's geometric normals."""
        k = np.asarray(k, np.int64)
        q = self.object_points(k, points)
        kind = self.kind[k]
        n_obj = np.where((kind == SPHERE)[:, None], q,
                         np.where((kind == DISK)[:, None], [0.0, 0.0, 1.0], q * [1.0, 1.0, 0.0]))
        inv = self.inverse_linear()[k]
        n = np.einsum("nji,nj->ni", inv, n_obj)                   # L^-T n
        with np.errstate(invalid="ignore", divide="ignore"):
            return n / np.linalg.norm(n, axis=1, keepdims=True)

    def uv(self, k, points) -> tuple:
        """(u, v) of ``points`` on primitives ``k`` in Mitsuba's parameterisation."""
        k = np.asarray(k, np.int64)
        q = self.object_points(k, points)
        kind = self.kind[k]
        phi = np.arctan2(q[:, 1], q[:, 0])
        phi = np.where(phi < 0, phi + 2 * np.pi, phi) / (2 * np.pi)
        theta = np.arccos(np.clip(q[:, 2] / np.maximum(np.linalg.norm(q, axis=1), 1e-300), -1, 1)) / np.pi
        r = np.hypot(q[:, 0], q[:, 1])
        u = np.where(kind == SPHERE, phi, np.where(kind == DISK, r, phi))
        v = np.where(kind == SPHERE, theta, np.where(kind == DISK, phi, q[:, 2]))
        return u, v

    def digest(self) -> str:
        h = hashlib.blake2b(digest_size=16)
        h.update(self.kind.tobytes())
        h.update(np.ascontiguousarray(self.to_world).tobytes())
        return h.hexdigest()
