"""The SAH cost model every builder and the wide collapse use (MacDonald & Booth 1990;
the paper's GPU platform: a node step costs 1, a triangle test 1).

A node of surface area A holding N triangles as a leaf costs ``triangle_cost * N * A``;
split, it costs ``node_cost * A`` plus its children's costs. Builders compare the two
with unnormalised areas; a tree's cost divides by the root's area.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def surface_area(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Surface area 2(xy + yz + zx) of boxes; 0 for empty (inverted) boxes."""
    e = np.maximum(np.asarray(hi, np.float64) - np.asarray(lo, np.float64), 0.0)
    return 2.0 * (e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 2] * e[..., 0])


def half_area(box: np.ndarray, dtype=np.float64) -> np.ndarray:
    """Half surface area xy + z(x + y) of boxes stored as rows (6, ...): lo xyz, hi xyz."""
    e = (box[3:] - box[:3]).astype(dtype, copy=False)
    area = e[0] * e[1]
    area += e[2] * (e[0] + e[1])
    return area


@dataclass(frozen=True)
class SahCost:
    node_cost: float = 1.0
    triangle_cost: float = 1.0

    def leaf(self, area, count):
        """Cost of a leaf of ``count`` triangles and surface ``area``."""
        return self.triangle_cost * count * area

    def inner(self, area, children_cost):
        """Cost of an inner node of ``area`` whose children cost ``children_cost``."""
        return self.node_cost * area + children_cost

    def split(self, area, children):
        """Cost of splitting a node of ``area`` into leaves whose sum of A_child * N_child
        is ``children`` (how the builders rank their splits)."""
        return self.inner(area, self.triangle_cost * children)

    def makes_leaf(self, count, area, children, max_leaf: int):
        """Which nodes become leaves: one triangle, or at most ``max_leaf`` where the leaf
        costs no more than the best split."""
        with np.errstate(invalid="ignore"):
            return (count <= 1) | ((count <= max_leaf) & (self.leaf(area, count)
                                                          <= self.split(area, children)))

    def tree(self, bvh) -> float:
        """SAH cost of a binary tree: sum over inner nodes of A/A(root) * node_cost plus sum
        over leaves of A/A(root) * count * triangle_cost."""
        if bvh.n_nodes == 0:
            return 0.0
        area = surface_area(bvh.lo, bvh.hi)
        root = area[0]
        if not root > 0:
            return float(self.node_cost + bvh.count.sum() * self.triangle_cost)
        inner = bvh.left >= 0
        return float((area[inner].sum() * self.node_cost
                      + (area * bvh.count).sum() * self.triangle_cost) / root)
