"""The error bounds travlab states for its triangle tests (README, "Limits and behaviour"),
and the rule by which ``triangle_test="auto"`` picks one.

A float32 test decides hit or miss from positions it knows to ``pos = ERR * EPS32 * S``,
where the coordinate scale S depends on the test, in the frame of build/frame.py:

    woop               S = the largest coordinate magnitude of the ray origin and the
                       triangle's vertices (its records hold plane equations whose terms
                       cancel at that magnitude)
    moller_trumbore,   S = max(distance from the ray origin to the triangle's first vertex,
    watertight             the triangle's longest edge), plus the ray origin's magnitude
                       where shifting it into the frame rounded it

The consequences for a ray and a triangle of smallest altitude h, with cos the cosine
between the ray and the normal: where ``cos - pos / h > 0`` (not grazing), t is known to
``pos / (|d| (cos - pos / h))`` and the barycentrics to ``pos / (h (cos - pos / h))``; a
crossing farther inside the edges than that, and farther from tmin and the nearest other
hit than the t uncertainty, is found and reported as the float64 answer would be.
tests/oracle.py checks exactly this, independently of the kernels.
"""

from __future__ import annotations

EPS32 = 2.0 ** -24
#: rounding a float32 kernel may accumulate, in units of EPS32 * S.
ERR = 64.0
#: ``auto`` uses the Woop test where its bound at the scene's radius is at most this share of
#: the median triangle's smallest altitude (frame.woop_error_ratio), else Möller–Trumbore.
WOOP_MAX_RATIO = 1e-2

#: the tests whose bound scales with the ray's distance to the triangle: their traversal uses
#: the conservative box test (kernels/ray_box.py), whose error scales the same way; the fast
#: one's grows with the frame's size, and would cull boxes, flat or a few float32 steps thick
#: (a triangle in or near an axis plane), that the test itself would hit.
CONSERVATIVE_BOX_TESTS = ("moller_trumbore", "watertight")
