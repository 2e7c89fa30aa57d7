"""Mesh primitives the procedural scenes are made of: (V float64 (n,3), F int64 (m,3)) in
local coordinates, outward-facing where closed."""

from __future__ import annotations

import math

import numpy as np


def grid_faces(nu: int, nv: int, wrap_u: bool, wrap_v: bool) -> np.ndarray:
    """Two triangles per quad of a (nu x nv)-vertex grid, indices i*nv + j, optionally periodic."""
    cu = nu if wrap_u else nu - 1
    cv = nv if wrap_v else nv - 1
    i, j = np.meshgrid(np.arange(cu), np.arange(cv), indexing="ij")
    i1, j1 = (i + 1) % nu, (j + 1) % nv
    a, b, c, d = i * nv + j, i1 * nv + j, i1 * nv + j1, i * nv + j1
    return np.stack([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], 2).reshape(-1, 3)


def box(bottom: bool = True, top: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Unit box [-.5,.5]^2 x [0,1]; faces that would lie on a support or under a lid can be left out."""
    V = np.array([[x, y, z] for z in (0, 1) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], float)
    quads = [(0, 1, 5, 4), (1, 3, 7, 5), (3, 2, 6, 7), (2, 0, 4, 6)]
    if bottom:
        quads.append((0, 2, 3, 1))
    if top:
        quads.append((4, 5, 7, 6))
    F = [(a, b, c) for a, b, c, d in quads] + [(a, c, d) for a, b, c, d in quads]
    return V, np.array(F, np.int64)


def lathe(profile, segments: int, cap_bottom: bool = False, cap_top: bool = False):
    """Surface of revolution about z of a (r, z) profile with r > 0, closed by fans where asked."""
    prof = np.asarray(profile, float)
    phi = np.arange(segments) * (2 * math.pi / segments)
    r, z = prof[:, 0:1], prof[:, 1:2]
    V = np.stack([r * np.cos(phi), r * np.sin(phi), np.broadcast_to(z, r.shape[:1] + phi.shape)], -1)
    V = V.reshape(-1, 3)
    F = [grid_faces(len(prof), segments, False, True)[:, ::-1]]
    ring = np.arange(segments)
    for on, k, flip in ((cap_bottom, 0, False), (cap_top, len(prof) - 1, True)):
        if on:
            c = len(V)
            V = np.vstack([V, [[0.0, 0.0, prof[k, 1]]]])
            tri = np.stack([np.full(segments, c), k * segments + (ring + 1) % segments, k * segments + ring], -1)
            F.append(tri[:, ::-1] if flip else tri)
    return V, np.vstack(F)


def sphere(segments: int, rings: int):
    """Unit-diameter UV sphere resting on z=0 (centre at z=.5), with pole fans (no degenerate triangles)."""
    theta = np.arange(1, rings) * (math.pi / rings)
    phi = np.arange(segments) * (2 * math.pi / segments)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    V = np.stack([st * np.cos(phi), st * np.sin(phi), np.broadcast_to(ct, st.shape[:1] + phi.shape)], -1)
    V = np.vstack([V.reshape(-1, 3), [[0, 0, 1], [0, 0, -1]]]) * 0.5 + [0, 0, 0.5]
    n = rings - 1
    F = [grid_faces(n, segments, False, True)]
    ring = np.arange(segments)
    top, bot = n * segments, n * segments + 1
    F.append(np.stack([np.full(segments, top), ring, (ring + 1) % segments], -1))
    last = (n - 1) * segments
    F.append(np.stack([np.full(segments, bot), last + (ring + 1) % segments, last + ring], -1))
    return V, np.vstack(F)


def torus(major: float, minor: float, seg_major: int, seg_minor: int):
    """Torus about z, resting on z=0."""
    u = np.arange(seg_major) * (2 * math.pi / seg_major)
    v = np.arange(seg_minor) * (2 * math.pi / seg_minor)
    rr = major + minor * np.cos(v)[None, :]
    shape = (seg_major, seg_minor)
    V = np.stack(
        [rr * np.cos(u)[:, None], rr * np.sin(u)[:, None], np.broadcast_to(minor * (1 + np.sin(v)), shape)], -1
    )
    return V.reshape(-1, 3), grid_faces(seg_major, seg_minor, True, True)


def sweep(path, normal, binormal, profile, closed_path: bool = False):
    """Tube of a counter-clockwise 2D profile (k,2) carried along a path (n,3) with frames (normal, binormal).

    Faces point away from the path whichever handedness the frames have.
    """
    path, normal, binormal = (np.asarray(a, float) for a in (path, normal, binormal))
    prof = np.asarray(profile, float)
    V = path[:, None, :] + prof[None, :, 0:1] * normal[:, None, :] + prof[None, :, 1:2] * binormal[:, None, :]
    F = grid_faces(len(path), len(prof), closed_path, True)
    right_handed = np.dot(np.cross(path[1] - path[0], normal[0]), binormal[0]) > 0
    return V.reshape(-1, 3), F[:, ::-1] if right_handed else F


def ribbon(lower, upper):
    """Strip of quads between two polylines (n,3) of matching length."""
    V = np.stack([np.asarray(lower, float), np.asarray(upper, float)], 1).reshape(-1, 3)
    return V, grid_faces(len(lower), 2, False, False)


def circle_profile(radius: float, n: int):
    a = np.arange(n) * (2 * math.pi / n)
    return np.stack([radius * np.cos(a), radius * np.sin(a)], -1)


def rect_profile(w: float, h: float):
    return np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])


def yaw_matrices(angles) -> np.ndarray:
    """Rotation matrices about z, (n,3,3) for an array of angles."""
    a = np.asarray(angles, float)
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)
