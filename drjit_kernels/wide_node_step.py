"""The work at a cwbvh8 node (Ylitie et al. 2017, Sec. 4): fetch its 80 bytes, decode the
eight quantised child boxes, test them, and return the hit children as two groups.

A group is a (base, bits) pair. The node group holds the hit inner children in bits
24..31, at bit ``24 + (slot ^ octinv)``, so that taking the highest bit first visits the
slot of the ray's octant first; its low 8 bits carry the node's ``imask``, from which a
child's index is ``childBase + popc(imask & below(slot))``. The triangle group holds one
bit per triangle of the hit leaf children (bits 0..23), relative to ``triBase``.
"""

from __future__ import annotations

import drjit as dr

from .backend import backend
from .fetch import fetch4
from .layout_cwbvh8 import WIDTH
from .ray_box import CONSERVATIVE, vmax, vmin


def ray_octant_inverse(idir):
    """``octinv`` = 7 - octant, octant bits set where the ray goes negative (x: 4, y: 2,
    z: 1). The sign is read from idir, which is what the slab test sees (a -0.0
    direction component has a negative idir)."""
    UInt32 = backend().UInt32
    octant = (dr.select(idir.x < 0.0, UInt32(4), 0) | dr.select(idir.y < 0.0, UInt32(2), 0)
              | dr.select(idir.z < 0.0, UInt32(1), 0))
    return 7 - octant


#: float bits of 2^23: OR-ing a byte into its low mantissa bits gives 2^23 + byte, exactly.
MAGIC_BITS = 0x4B000000
MAGIC = 8388608.0


def quantised_planes(word):
    """The four bytes of ``word`` as exact floats, each with the factor its position
    leaves in it: byte 0 and byte 1 are masked in place (byte 1 reads as 256 x its value,
    which the caller folds into its scale), bytes 2 and 3 are shifted down first. This
    avoids int-to-float conversions, which run at a fraction of the ALU rate on GPUs."""
    t = backend()
    f = lambda bits: dr.reinterpret_array(t.Float, bits | MAGIC_BITS) - MAGIC
    return (f(word & 0xFF), f(word & 0xFF00), f((word >> 16) & 0xFF), f(word >> 24))


def visit_wide_node(nodes, nodeIdx, idir, ood, octinv, tmin, hitT, int_minmax: bool,
                    stats: bool = False, o=None):
    """(nodeBase, nodeBits, triBase, triBits, leafHits): the hit children of node
    ``nodeIdx`` (UInt32) as a node group and a triangle group; ``leafHits`` counts the
    leaf children hit (with ``stats``, else None).

    Given the ray origin ``o`` the box test is conservative, as ray_box's for the
    watertight test: each child plane ``p + q * scale`` is formed in float32 (it still
    encloses the real box, rounding being monotonic), its slab distance is
    ``(plane - o) * idir``, and the far end is widened by CONSERVATIVE."""
    t = backend()
    UInt32, Int32, Float = t.UInt32, t.Int32, t.Float
    u = lambda x: dr.reinterpret_array(UInt32, x)
    addr = nodeIdx * 5
    n0, n1, n2, n3, n4 = (fetch4(nodes, addr + k) for k in range(5))

    w3 = u(n0.w)
    scale = [dr.reinterpret_array(Float, ((w3 >> (8 * a)) & 0xFF) << 23) for a in range(3)]
    adj_idir = [scale[a] * idir[a] for a in range(3)]
    adj_idir_hi = [adj_idir[a] * (1.0 / 256.0) for a in range(3)]   # for byte 1, read x256
    adj_orig = [dr.fma(n0[a], idir[a], -ood[a]) for a in range(3)]
    imask = w3 >> 24
    childBase, triBase = u(n1.x), u(n1.y)
    meta = (u(n1.z), u(n1.w))
    qlo = ((u(n2.x), u(n2.y)), (u(n2.z), u(n2.w)), (u(n3.x), u(n3.y)))
    qhi = ((u(n3.z), u(n3.w)), (u(n4.x), u(n4.y)), (u(n4.z), u(n4.w)))
    # Per axis, the near plane of a ray going negative is the box's high side.
    neg = [idir[a] < 0.0 for a in range(3)]
    near = [[quantised_planes(dr.select(neg[a], qhi[a][h], qlo[a][h])) for h in range(2)]
            for a in range(3)]
    far = [[quantised_planes(dr.select(neg[a], qlo[a][h], qhi[a][h])) for h in range(2)]
           for a in range(3)]

    if int_minmax:
        i = lambda x: dr.reinterpret_array(Int32, x)
        lower, upper = i(tmin), i(hitT)
    else:
        i = lambda x: x
        lower, upper = tmin, hitT
    # Four children at a time (SWAR): inner children get bit 24 + (slot ^ octinv), leaf
    # children their triangles' unary mask at their offset.
    octinv4 = octinv * 0x01010101
    bitIndex4, childBits4 = [], []
    for h in range(2):
        m4 = meta[h]
        inner4 = (m4 & (m4 << 1)) & 0x10101010
        bitIndex4.append((m4 ^ (octinv4 & ((inner4 >> 4) * 0xFF))) & 0x1F1F1F1F)
        childBits4.append((m4 >> 5) & 0x07070707)

    hitmask = dr.zeros(UInt32, dr.width(nodeIdx))
    leafHits = dr.zeros(UInt32, dr.width(nodeIdx)) if stats else None
    for c in range(WIDTH):
        h, j = c // 4, c % 4
        if o is None:
            a_idir = [adj_idir_hi[a] if j == 1 else adj_idir[a] for a in range(3)]
            slab = lambda q, a: dr.fma(q, a_idir[a], adj_orig[a])
        else:
            a_scale = [scale[a] * (1.0 / 256.0) if j == 1 else scale[a] for a in range(3)]
            slab = lambda q, a: (dr.fma(q, a_scale[a], n0[a]) - o[a]) * idir[a]
        tnear = [i(slab(near[a][h][j], a)) for a in range(3)]
        tfar = [slab(far[a][h][j], a) for a in range(3)]
        if o is not None:
            tfar = [x * CONSERVATIVE for x in tfar]
        tfar = [i(x) for x in tfar]
        entry = vmax(vmax(tnear[0], tnear[1]), vmax(tnear[2], lower))
        exit_ = vmin(vmin(tfar[0], tfar[1]), vmin(tfar[2], upper))
        hit = entry <= exit_
        bitIndex = (bitIndex4[h] >> (8 * j)) & 0xFF if j < 3 else bitIndex4[h] >> 24
        childBits = (childBits4[h] >> (8 * j)) & 0xFF if j < 3 else childBits4[h] >> 24
        hitmask |= dr.select(hit, childBits << bitIndex, 0)
        if stats:
            leafHits += dr.select(hit & (childBits != 0) & (bitIndex < 24), 1, 0)
    return childBase, (hitmask & 0xFF000000) | imask, triBase, hitmask & 0x00FFFFFF, leafHits
