"""cwbvh8's traversal step: the stack of node groups, and the work at a node
(Ylitie et al. 2017, Sec. 4): fetch its 80 bytes, decode the eight quantised child boxes,
test them, and return the hit children as two groups.

A group is a (base, bits) pair. The node group holds the hit inner children in bits
24..31, at bit ``24 + (slot ^ octinv)``, so that taking the highest bit first visits the
slot of the ray's octant first; its low 8 bits carry the node's ``imask``, from which a
child's index is ``childBase + popc(imask & below(slot))``. The triangle group holds one
bit per triangle of the hit leaf children (bits 0..23), relative to ``triBase``.
"""

from __future__ import annotations

from typing import NamedTuple

import drjit as dr

from ..backend import backend
from ..layout.fetch import TextureBuffer, WordBuffer, fetch4, gather16
from ..layout.cwbvh8 import ROOT_GROUP, WIDTH
from ..precision import CONSERVATIVE_BOX_TESTS
from .ray_box import CONSERVATIVE, vmax, vmin
from .syntax import syntax


def new_stack(cfg):
    """A lane's stack of node groups below its top ``cfg.stack_top`` entries (new_top):
    two local arrays in step, the base and the bits of each entry."""
    UInt32 = backend().UInt32
    return dr.alloc_local(UInt32, cfg.stack_size), dr.alloc_local(UInt32, cfg.stack_size)


def new_top(cfg, lanes: int) -> tuple:
    """The stack's top ``cfg.stack_top`` entries, held in registers (loop state): (base,
    bits) of each, newest first.

    On the CPU a local-memory push is a scatter, which AVX2 has not: LLVM writes each lane
    under a branch of its own. A shallow stack (an AO ray's holds at most 3 groups on 96%
    of rays) then never leaves registers."""
    return tuple(dr.zeros(backend().UInt32, lanes) for _ in range(2 * cfg.stack_top))


def start(ray, order: str = "nearest"):
    """(nodeBase, nodeBits, triBase, triBits, stackPtr, busy, octinv) of a lane at the root
    of ``ray`` (the root as the only hit inner child), octinv for ``order`` (child_order);
    an invalid ray starts with nothing to do."""
    UInt32 = backend().UInt32
    L = dr.width(ray.valid)
    zero = dr.zeros(UInt32, L)
    return (zero, dr.select(ray.valid, UInt32(ROOT_GROUP), 0), dr.zeros(UInt32, L),
            dr.zeros(UInt32, L), dr.zeros(UInt32, L), backend().Bool(ray.valid),
            child_order(ray.idir, order, L))


def push(stack, stackPtr, top, nodeBase, nodeBits):
    """(stackPtr, top) after pushing the node group (nodeBase, nodeBits); with a top in
    registers, its oldest entry moves to local memory when they are full."""
    if not top:
        stackBase, stackBits = stack
        stackBase[stackPtr] = nodeBase
        stackBits[stackPtr] = nodeBits
        return stackPtr + 1, top
    return _push_cached(stack, stackPtr, top, nodeBase, nodeBits)


def pop(stack, stackPtr, top):
    """(nodeBase, nodeBits, stackPtr, top): the top node group, and the stack below it."""
    stackPtr = stackPtr - 1
    if not top:
        stackBase, stackBits = stack
        return stackBase[stackPtr], stackBits[stackPtr], stackPtr, top
    return _pop_cached(stack, stackPtr, top)


@syntax
def _push_cached(stack, stackPtr, top, nodeBase, nodeBits):
    """The registers hold copies: a caller's in-place update of nodeBits (``&=``) must not
    reach the entry it pushed."""
    UInt32 = backend().UInt32
    T = len(top) // 2
    stackBase, stackBits = stack
    if stackPtr >= T:
        stackBase[stackPtr - T] = top[-2]
        stackBits[stackPtr - T] = top[-1]
    return stackPtr + 1, (UInt32(nodeBase), UInt32(nodeBits)) + tuple(top[:-2])


@syntax
def _pop_cached(stack, stackPtr, top):
    """``stackPtr`` already decremented."""
    T = len(top) // 2
    stackBase, stackBits = stack
    UInt32 = backend().UInt32
    lanes = dr.width(stackPtr)
    deeperBase, deeperBits = dr.zeros(UInt32, lanes), dr.zeros(UInt32, lanes)
    if stackPtr >= T:
        deeperBase = stackBase[stackPtr - T]
        deeperBits = stackBits[stackPtr - T]
    return top[0], top[1], stackPtr, tuple(top[2:]) + (deeperBase, deeperBits)


def ray_octant(idir):
    """The ray's octant: bits set where it goes negative (x: 4, y: 2, z: 1). The sign is
    read from idir, which is what the slab test sees (a -0.0 direction component has a
    negative idir)."""
    UInt32 = backend().UInt32
    return (dr.select(idir.x < 0.0, UInt32(4), 0) | dr.select(idir.y < 0.0, UInt32(2), 0)
            | dr.select(idir.z < 0.0, UInt32(1), 0))


def ray_octant_inverse(idir):
    """``octinv`` = 7 - octant: taking a node group's highest bit first visits the child
    slots nearest first along the ray."""
    return 7 - ray_octant(idir)


def child_order(idir, order: str, lanes: int):
    """``octinv`` for TraversalConfig.any_hit_order (an any-hit ray ends at its first hit
    wherever it lies, so any order is correct): ``nearest``, ray_octant_inverse; ``slot``, 0 as
    a literal (no octant xor at any child, one register less of loop state); ``farthest``,
    the octant itself, which reverses the nearest order."""
    if order == "slot":
        return dr.zeros(backend().UInt32, lanes)
    return ray_octant(idir) if order == "farthest" else ray_octant_inverse(idir)


class WideWords(NamedTuple):
    """A fetched cwbvh8 node's words, before any ray sees them (one fetch per packet)."""
    n0: object          # float4 0: p.xyz and the exponent/imask word
    scale: list         # per axis 2^(e - 127)
    imask: object
    childBase: object
    triBase: object
    meta: tuple         # two words of four meta bytes
    qlo: tuple          # per axis two words of quantised low planes
    qhi: tuple


class WideNode(NamedTuple):
    """A fetched cwbvh8 node, decoded as far as every child test of one ray shares it."""
    n0: object
    scale: list
    adj_idir: list      # per axis scale * idir
    adj_orig: list      # per axis (p - o) * idir, as one FMA
    imask: object
    childBase: object
    triBase: object
    meta: tuple
    near: list          # per axis two words of quantised near planes (octant-swapped)
    far: list


def fetch_node_float4(nodes, nodeIdx, k: int):
    """Float4 ``k`` (0..4) of node ``nodeIdx`` in the split node array (layout.cwbvh8.WideNodes)."""
    return fetch4(nodes.buf, nodes.tail + nodeIdx if k == 4 else nodeIdx * 4 + k)


def fetch_wide_words(nodes, nodeIdx) -> WideWords:
    """Fetch node ``nodeIdx`` (of layout.cwbvh8.WideNodes) and split its header: its first 64
    bytes as one packet gather, the last 16 as another (texture and word fetches: five float4)."""
    t = backend()
    u = lambda x: dr.reinterpret_array(t.UInt32, x)
    if isinstance(nodes.buf, (TextureBuffer, WordBuffer)):
        n0, n1, n2, n3 = (fetch_node_float4(nodes, nodeIdx, k) for k in range(4))
    else:
        n0, n1, n2, n3 = gather16(nodes.buf, nodeIdx)
    n4 = fetch_node_float4(nodes, nodeIdx, 4)
    w3 = u(n0.w)
    scale = [dr.reinterpret_array(t.Float, ((w3 >> (8 * a)) & 0xFF) << 23) for a in range(3)]
    qlo = ((u(n2.x), u(n2.y)), (u(n2.z), u(n2.w)), (u(n3.x), u(n3.y)))
    qhi = ((u(n3.z), u(n3.w)), (u(n4.x), u(n4.y)), (u(n4.z), u(n4.w)))
    return WideWords(n0, scale, w3 >> 24, u(n1.x), u(n1.y), (u(n1.z), u(n1.w)), qlo, qhi)


def decode_for_ray(w: WideWords, idir, ood) -> WideNode:
    """``w`` as one ray's slab test reads it; per axis, the near plane of a ray going
    negative is the box's high side."""
    neg = [idir[a] < 0.0 for a in range(3)]
    return WideNode(
        w.n0, w.scale, [w.scale[a] * idir[a] for a in range(3)],
        [dr.fma(w.n0[a], idir[a], -ood[a]) for a in range(3)], w.imask, w.childBase, w.triBase,
        w.meta,
        [tuple(dr.select(neg[a], w.qhi[a][h], w.qlo[a][h]) for h in range(2)) for a in range(3)],
        [tuple(dr.select(neg[a], w.qlo[a][h], w.qhi[a][h]) for h in range(2)) for a in range(3)])


def fetch_wide_node(nodes, nodeIdx, idir, ood) -> WideNode:
    """Fetch node ``nodeIdx`` and decode it for the ray of ``idir``, ``ood``."""
    return decode_for_ray(fetch_wide_words(nodes, nodeIdx), idir, ood)


def visit_wide_node(nodes, nodeIdx, ray, octinv, hitT, cfg, stats: bool = False):
    """(nodeBase, nodeBits, triBase, triBits, leafHits): the hit children of node
    ``nodeIdx`` (UInt32) as a node group and a triangle group; ``leafHits`` counts the
    leaf children hit (with ``stats``, else None)."""
    node = fetch_wide_node(nodes, nodeIdx, ray.idir, ray.ood)
    hitmask, leafHits = child_hits(node, ray, octinv, hitT, cfg, stats)
    return node.childBase, (hitmask & 0xFF000000) | node.imask, node.triBase, hitmask & 0x00FFFFFF, leafHits


def child_hits(node: WideNode, ray, octinv, hitT, cfg, stats: bool = False, active=None,
               leaf_mask: bool = False):
    """(hitmask, leafHits): inner children hit by ``ray`` at bits 24 + (slot ^ octinv),
    the triangles of its hit leaf children at bits 0..23; ``leafHits`` counts the hit leaf
    children (with ``stats``, else None), or with ``leaf_mask`` has bit c set for each hit
    leaf child c. With ``active``, a lane where it is false hits nothing.

    Each quantised plane is ``byte * scale * idir + (p - o) * idir``, one int-to-float
    conversion and one FMA (on the H100, ptxas turns the byte extraction and conversion
    into fewer instructions than a magic-number float trick needs: results/cuda/
    cwbvh8_variants.json, "convert" is this form). For the tests on vertices
    (precision.CONSERVATIVE_BOX_TESTS) the box test is conservative, as ray_box's
    (slab_distance, interval_hit)."""
    t = backend()
    UInt32, Float = t.UInt32, t.Float
    slab = slab_distance(node, ray, cfg)
    lower, upper = box_bits(ray.tmin, cfg), box_bits(hitT, cfg)
    width = dr.width(octinv)
    hitmask = dr.zeros(UInt32, width)
    leafHits = dr.zeros(UInt32, width) if stats else None
    for c in range(WIDTH):
        tnear = [box_bits(slab(Float(child_byte(node.near[a], c)), a), cfg) for a in range(3)]
        tfar = [slab(Float(child_byte(node.far[a], c)), a) for a in range(3)]
        hit = interval_hit(tnear, tfar, lower, upper, cfg)
        if active is not None:
            hit &= active
        m = child_byte(node.meta, c)
        inner, bits = group_bits(m, octinv, hit)
        hitmask |= bits
        if stats:
            leafHits += dr.select(hit & ~inner & (m != 0), 1 << c if leaf_mask else 1, 0)
    return hitmask, leafHits


def slab_distance(node: WideNode, ray, cfg):
    """(q, axis) -> the slab distance of plane byte ``q`` (a float) of ``node`` along ``ray``:
    ``q * scale * idir + (p - o) * idir`` in one FMA, or for the tests on vertices
    (precision.CONSERVATIVE_BOX_TESTS) ``(plane - o) * idir`` of the plane ``p + q * scale``
    formed in float32, which still encloses the real box, rounding being monotonic."""
    if cfg.triangle_test in CONSERVATIVE_BOX_TESTS:
        return lambda q, a: (dr.fma(q, node.scale[a], node.n0[a]) - ray.o[a]) * ray.idir[a]
    return lambda q, a: dr.fma(q, node.adj_idir[a], node.adj_orig[a])


def box_bits(x, cfg):
    """``x`` as the box test compares it: its float bits as Int32 with int_minmax, else itself."""
    return dr.reinterpret_array(backend().Int32, x) if cfg.int_minmax else x


def interval_hit(tnear, tfar, lower, upper, cfg):
    """Whether the slabs' entries ``tnear`` (box_bits) and exits ``tfar`` (floats, widened by
    CONSERVATIVE for the tests on vertices) overlap the ray's [lower, upper] (box_bits)."""
    if cfg.triangle_test in CONSERVATIVE_BOX_TESTS:
        tfar = [x * CONSERVATIVE for x in tfar]
    tfar = [box_bits(x, cfg) for x in tfar]
    entry = vmax(vmax(tnear[0], tnear[1]), vmax(tnear[2], lower))
    exit_ = vmin(vmin(tfar[0], tfar[1]), vmin(tfar[2], upper))
    return entry <= exit_


def group_bits(m, octinv, hit):
    """(inner, bits) of a child of meta byte ``m``: whether it is an inner child, and where
    ``hit`` its group bits (inner children: bit 24 + (slot ^ octinv); leaves: their triangles'
    unary mask), else 0."""
    inner = (m & 0x18) == 0x18
    bitIndex = dr.select(inner, m ^ octinv, m) & 0x1F
    return inner, dr.select(hit, (m >> 5) << bitIndex, 0)


def packet_planes(w: WideWords, neg) -> tuple:
    """(near, far), each [axis][half]: the node's quantised plane words for a packet, near and
    far for the directions' signs ``neg`` (per axis: the packet's first ray going negative);
    plane_floats gives one child's as floats."""
    near = [[dr.select(neg[a], w.qhi[a][h], w.qlo[a][h]) for h in range(2)] for a in range(3)]
    far = [[dr.select(neg[a], w.qlo[a][h], w.qhi[a][h]) for h in range(2)] for a in range(3)]
    return near, far


def plane_floats(words, c) -> list:
    """Child ``c``'s three planes of packet_planes' near or far ``words``, as floats; ``c`` a
    slot, or per lane (a UInt32: child_loop)."""
    return [backend().Float(child_byte(words[a], c)) for a in range(3)]


def child_byte(pair, c):
    """Child ``c``'s byte of a pair of words holding one per child, four per word (the plane
    and meta words; ``c`` as in plane_floats)."""
    if isinstance(c, int):
        return (pair[c // 4] >> (8 * (c % 4))) & 0xFF
    return (dr.select(c >= 4, pair[1], pair[0]) >> ((c & 3) * 8)) & 0xFF
