"""Ray and hit buffers: structure-of-arrays Dr.Jit values on the active backend."""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import numpy as np

from ..backend import backend, upload

#: tri value of a ray that hit nothing.
NO_HIT = 0xFFFFFFFF


@dataclass
class Rays:
    """Rays o + t d with t in (tmin, tmax). ``tmin`` and ``tmax`` are per-ray Floats."""
    o: object
    d: object
    tmin: object
    tmax: object

    def __len__(self) -> int:
        return dr.width(self.tmax)

    @classmethod
    def from_numpy(cls, o, d, tmin=0.0, tmax=np.inf) -> "Rays":
        """Rays from (N,3) arrays; scalar or (N,) tmin/tmax. Validates shapes."""
        o = np.asarray(o, dtype=np.float32)
        d = np.asarray(d, dtype=np.float32)
        if o.ndim != 2 or o.shape[1] != 3:
            raise ValueError(f"ray origins must have shape (N, 3), got {o.shape}")
        if d.shape != o.shape:
            raise ValueError(f"ray directions must have the origins' shape {o.shape}, got {d.shape}")
        n = o.shape[0]
        tmin = np.broadcast_to(np.asarray(tmin, dtype=np.float32), (n,))
        tmax = np.broadcast_to(np.asarray(tmax, dtype=np.float32), (n,))
        t = backend()
        return cls(t.Array3f(*(upload(o[:, k], t.Float) for k in range(3))),
                   t.Array3f(*(upload(d[:, k], t.Float) for k in range(3))),
                   upload(tmin, t.Float), upload(tmax, t.Float))

    def to_numpy(self):
        """(o, d, tmin, tmax) as numpy, (N, 3) and (N,); width-1 values (a pinhole camera's
        shared origin) are broadcast to the N rays."""
        n = len(self)
        vec = lambda x: np.broadcast_to(np.array(x, np.float32).T.reshape(-1, 3), (n, 3)).copy() \
            if dr.width(x) else np.zeros((0, 3), np.float32)
        scalar = lambda x: np.broadcast_to(np.array(x, np.float32), (n,)).copy()
        return vec(self.o), vec(self.d), scalar(self.tmin), scalar(self.tmax)

    def take(self, index) -> "Rays":
        """The rays at ``index`` (a UInt32 array), as a new evaluated buffer."""
        t = backend()
        idx = index if isinstance(index, t.UInt32) else t.UInt32(np.asarray(index, dtype=np.uint32))
        out = Rays(dr.gather(t.Array3f, self.o, idx), dr.gather(t.Array3f, self.d, idx),
                   dr.gather(t.Float, self.tmin, idx), dr.gather(t.Float, self.tmax, idx))
        dr.eval(out.o, out.d, out.tmin, out.tmax)
        return out

    def eval(self) -> "Rays":
        dr.eval(self.o, self.d, self.tmin, self.tmax)
        return self


@dataclass
class Hits:
    """Closest hits: distance ``t`` (inf on a miss), triangle id (NO_HIT on a miss) and
    barycentrics ``u, v`` in Mitsuba's convention (weights of the triangle's second and
    third vertex). For any-hit queries only ``hit`` is meaningful."""
    t: object
    tri: object
    u: object
    v: object
    hit: object
    stats: dict | None = None

    def eval(self) -> "Hits":
        dr.eval(self.t, self.tri, self.u, self.v, self.hit)
        return self

    def numpy(self) -> dict:
        return {"t": np.array(self.t), "tri": np.array(self.tri), "u": np.array(self.u),
                "v": np.array(self.v), "hit": np.array(self.hit)}
