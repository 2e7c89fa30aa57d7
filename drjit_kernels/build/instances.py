"""Instancing: Mitsuba's shapegroups (geometry in object space) and instances (a group under
an affine ``to_world``), as a two-level structure like OptiX's instance acceleration
structures and Embree's instances: a bottom-level BVH per group in its own space, and the
top-level BVH over the instances' world boxes beside the scene's other primitives.

Primitive ids of a two-level scene: the top level's own triangles 0..M-1, its analytic
primitives M..M+K-1, then instance i's primitives from ``base[i]`` on, in its group's order
(the group's triangles, then its analytic primitives). Inside the top-level tree an
instance is the primitive M + K + i (an instance reference, with its world box).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from .analytic import AnalyticPrims


@dataclass
class Group:
    """A shapegroup's primitives in object space."""
    vertices: np.ndarray                 # (V, 3) float32
    faces: np.ndarray                    # (M, 3) uint32
    analytic: AnalyticPrims | None = None
    name: str = ""

    @property
    def n_primitives(self) -> int:
        return int(len(self.faces)) + (len(self.analytic) if self.analytic is not None else 0)

    def box(self) -> np.ndarray:
        """(6,) float64 box of the group's finite geometry (zeros if it has none)."""
        pts = [np.asarray(self.vertices, np.float64)[np.asarray(self.faces, np.int64).reshape(-1)]]
        if self.analytic is not None and len(self.analytic):
            pts.append(self.analytic.boxes().reshape(-1, 3))
        p = np.concatenate(pts) if pts else np.zeros((0, 3))
        p = p[np.isfinite(p).all(axis=1)]
        return np.concatenate([p.min(0), p.max(0)]) if len(p) else np.zeros(6)

    def empty(self) -> bool:
        return self.n_primitives == 0


@dataclass
class Instances:
    groups: list                         # [Group]
    group: np.ndarray                    # (I,) int64: the group each instance shows
    to_world: np.ndarray                 # (I, 3, 4) float64: world = L object + T
    names: list = field(default_factory=list)

    def __post_init__(self):
        self.group = np.asarray(self.group, np.int64).reshape(-1)
        self.to_world = np.asarray(self.to_world, np.float64).reshape(-1, 3, 4)
        if len(self.group) != len(self.to_world):
            raise ValueError(f"instances: {len(self.group)} groups but {len(self.to_world)} transforms")
        if len(self.group) and (self.group.min() < 0 or self.group.max() >= len(self.groups)):
            raise ValueError(f"instances name groups 0..{self.group.max()}, but there are {len(self.groups)}")

    def __len__(self) -> int:
        return len(self.group)

    def nonempty(self) -> "Instances":
        """The instances whose group has primitives (the others can never be hit and own
        no ids, so the global ids stay the same)."""
        keep = np.array([not self.groups[g].empty() for g in self.group], bool) if len(self) else \
            np.zeros(0, bool)
        if keep.all():
            return self
        return Instances(self.groups, self.group[keep], self.to_world[keep],
                         [n for n, k in zip(self.names, keep) if k] if self.names else [])

    def sizes(self) -> np.ndarray:
        """(I,) primitives of each instance (its group's)."""
        return np.array([g.n_primitives for g in self.groups], np.int64)[self.group] if len(self) else \
            np.zeros(0, np.int64)

    def bases(self, first: int) -> np.ndarray:
        """(I,) the first global primitive id of each instance, from ``first`` on."""
        s = self.sizes()
        return first + np.cumsum(s) - s

    def boxes(self) -> np.ndarray:
        """(I, 6) float64 world boxes: each group box's eight corners under its instance's
        transform (an empty group: a zero box at the instance's origin)."""
        gb = np.stack([g.box() for g in self.groups])[self.group] if len(self) else np.zeros((0, 6))
        corners = np.stack([np.where(np.array([(c >> k) & 1 for k in range(3)], bool), gb[:, 3:], gb[:, :3])
                            for c in range(8)], axis=1)                     # (I, 8, 3)
        w = np.einsum("nij,ncj->nci", self.to_world[:, :, :3], corners) + self.to_world[:, None, :, 3]
        return np.concatenate([w.min(1), w.max(1)], axis=1)

    def digest(self) -> str:
        h = hashlib.blake2b(digest_size=16)
        for g in self.groups:
            h.update(np.ascontiguousarray(g.vertices, np.float32).tobytes())
            h.update(np.ascontiguousarray(g.faces, np.uint32).tobytes())
            if g.analytic is not None:
                h.update(g.analytic.digest().encode())
            h.update(b"|")
        h.update(self.group.tobytes())
        h.update(np.ascontiguousarray(self.to_world).tobytes())
        return h.hexdigest()

    def flattened(self, first: int = 0):
        """(vertices, faces, tri_ids, AnalyticPrims | None, prim_ids): every instance's
        primitives in world space (float64 vertices) with their global ids (instance i's
        from ``bases(first)[i]``): for oracles and checks, not for tracing (that is what
        the two levels avoid)."""
        vs, fs, tids, kinds, mats, pids, nv = [], [], [], [], [], [], 0
        for i, (g, base) in enumerate(zip(self.group, self.bases(first))):
            grp = self.groups[g]
            L, T = self.to_world[i, :, :3], self.to_world[i, :, 3]
            vs.append(np.asarray(grp.vertices, np.float64) @ L.T + T)
            fs.append(np.asarray(grp.faces, np.int64) + nv)
            nv += len(grp.vertices)
            m = len(grp.faces)
            tids.append(base + np.arange(m))
            if grp.analytic is not None and len(grp.analytic):
                kinds.append(grp.analytic.kind)
                w = grp.analytic.to_world.copy()
                w[:, :, :3] = np.einsum("ij,njk->nik", L, w[:, :, :3])
                w[:, :, 3] = w[:, :, 3] @ L.T + T
                mats.append(w)
                pids.append(base + m + np.arange(len(grp.analytic)))
        cat = lambda xs, shape, dtype: np.concatenate(xs) if xs else np.zeros(shape, dtype)
        a = AnalyticPrims(np.concatenate(kinds), np.concatenate(mats)) if kinds else None
        return (cat(vs, (0, 3), np.float64), cat(fs, (0, 3), np.int64), cat(tids, (0,), np.int64), a,
                cat(pids, (0,), np.int64))

    def locate(self, ids, first: int = 0):
        """(instance, id in its group) of global ids ``ids`` inside instances."""
        bases = self.bases(first)
        ids = np.asarray(ids, np.int64)
        i = np.searchsorted(bases, ids, side="right") - 1
        return i, ids - bases[i]

    def _tables(self):
        if getattr(self, "_cat", None) is None:
            tri_n, ana_kind, ana_m, tri_off, ana_off, m = [], [], [], [], [], []
            nt = na = 0
            for g in self.groups:
                v = np.asarray(g.vertices, np.float64)
                f = np.asarray(g.faces, np.int64)
                tri_n.append(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]) if len(f) else np.zeros((0, 3)))
                tri_off.append(nt)
                ana_off.append(na)
                m.append(len(f))
                nt += len(f)
                if g.analytic is not None:
                    ana_kind.append(g.analytic.kind)
                    ana_m.append(g.analytic.to_world)
                    na += len(g.analytic)
            cat = lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape)
            self._cat = (cat(tri_n, (0, 3)), np.array(tri_off), np.array(m), cat(ana_kind, (0,)).astype(np.int64),
                         cat(ana_m, (0, 3, 4)), np.array(ana_off))
        return self._cat

    def normals(self, ids, points, first: int = 0, unit: bool = False) -> np.ndarray:
        """(N, 3) float64 world geometric normals at ``points`` on instanced primitives
        ``ids``: a triangle's cross product under its instance (the cofactor of L: not
        normalised unless ``unit``), an analytic primitive's (unit)."""
        tri_n, tri_off, m, ana_kind, ana_m, ana_off = self._tables()
        i, local = self.locate(ids, first)
        g = self.group[i]
        L = self.to_world[i, :, :3]
        out = np.zeros((len(i), 3))
        tri = local < m[g]
        if tri.any():
            with np.errstate(all="ignore"):
                cof = np.linalg.det(L[tri])[:, None, None] * np.swapaxes(np.linalg.inv(L[tri]), 1, 2)
            n = np.einsum("nij,nj->ni", cof, tri_n[tri_off[g[tri]] + local[tri]])
            if unit:
                with np.errstate(invalid="ignore"):
                    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
            out[tri] = n
        if (~tri).any():
            k = ana_off[g[~tri]] + local[~tri] - m[g[~tri]]
            w = ana_m[k].copy()
            Li, Ti = L[~tri], self.to_world[i[~tri], :, 3]
            w[:, :, :3] = np.einsum("nij,njk->nik", Li, w[:, :, :3])
            w[:, :, 3] = np.einsum("nij,nj->ni", Li, w[:, :, 3]) + Ti
            prims = AnalyticPrims(ana_kind[k], w)
            out[~tri] = prims.normals(np.arange(len(k)), np.asarray(points, np.float64)[~tri])
        return out
