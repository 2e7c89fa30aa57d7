"""Agreement between travlab's hits and Mitsuba's on the same rays (DESIGN.md's measures)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: two hits on different triangles at relative distance below this count as the same hit.
SAME_T = 1e-5


@dataclass
class Agreement:
    rays: int = 0
    hit_agree: int = 0
    both_hit: int = 0
    tri_agree: int = 0
    max_rel_t_error: float = 0.0
    ours_hits: int = 0
    mitsuba_hits: int = 0

    def add_closest(self, ours_hit, ours_tri, ours_t, mi_hit, mi_tri, mi_t):
        ours_hit, mi_hit = np.asarray(ours_hit, bool), np.asarray(mi_hit, bool)
        self.rays += len(ours_hit)
        self.hit_agree += int(np.count_nonzero(ours_hit == mi_hit))
        self.ours_hits += int(ours_hit.sum())
        self.mitsuba_hits += int(mi_hit.sum())
        both = ours_hit & mi_hit
        self.both_hit += int(both.sum())
        ot, mt = np.asarray(ours_t, np.float64)[both], np.asarray(mi_t, np.float64)[both]
        same = np.asarray(ours_tri)[both] == np.asarray(mi_tri)[both]
        rel = np.abs(ot - mt) / np.maximum(np.abs(mt), 1e-30)
        self.tri_agree += int(np.count_nonzero(same | (rel <= SAME_T)))
        if same.any():
            self.max_rel_t_error = max(self.max_rel_t_error, float(rel[same].max()))

    def add_any(self, ours_hit, mi_hit):
        ours_hit, mi_hit = np.asarray(ours_hit, bool), np.asarray(mi_hit, bool)
        self.rays += len(ours_hit)
        self.hit_agree += int(np.count_nonzero(ours_hit == mi_hit))
        self.ours_hits += int(ours_hit.sum())
        self.mitsuba_hits += int(mi_hit.sum())

    @property
    def hit_agreement(self) -> float:
        return self.hit_agree / self.rays if self.rays else 1.0

    @property
    def triangle_agreement(self):
        return self.tri_agree / self.both_hit if self.both_hit else 1.0
