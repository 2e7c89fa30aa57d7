"""Where the kernels read node and triangle data from: plain gathers, or the texture unit.

``gather``: one packet load of a float4 (``dr.gather(Array4f, buf, i)``: on LLVM, a 16-byte
load per SIMD lane and a transpose; on CUDA, one 128-bit load). ``words``: the float4 as four
32-bit gathers (on x86, four gather instructions across the SIMD lanes; on CUDA, four 32-bit
loads). ``texture``: the same float4 through a 2D nearest-filtered float4 texture (a hardware
texture on CUDA, as the 2012 kernels' ``tex1Dfetch``; on LLVM Dr.Jit evaluates the same lookup
in software).
Texels are laid out row by row in a power-of-two grid, so texel centres are exact in
float32, and nearest filtering returns each texel's bits unchanged (child indices and the
leaf terminator are integer bit patterns).
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from ..backend import aligned_zeros, backend

TEXTURE_WIDTH = 4096


class TextureBuffer:
    """A float4 array held in a 2D texture of TEXTURE_WIDTH x height texels.

    A plain class, not a dataclass: Dr.Jit would take a dataclass read inside a kernel's
    loop apart into loop state; this one passes through untouched, as a Float buffer's
    reads are captured from outside the loop."""
    __slots__ = ("texture", "width", "height", "n")

    def __init__(self, texture, width: int, height: int, n: int):
        self.texture, self.width, self.height, self.n = texture, width, height, n


def texture_buffer(array4: np.ndarray) -> TextureBuffer:
    """(N, 4) float32 -> TextureBuffer on the active backend."""
    t = backend()
    n = len(array4)
    width = min(TEXTURE_WIDTH, 1 << max(0, int(np.ceil(np.log2(max(n, 1))))))
    height = 1 << max(0, int(np.ceil(np.log2(max(1, -(-n // width))))))
    # Dr.Jit keeps the tensor's numpy memory on LLVM: aligned, so that its texel loads are
    # packet gathers in every run (numpy's own alignment varies between runs, and with it the
    # compiled lookup: packet or scalar gathers).
    grid = aligned_zeros((height * width, 4), np.float32)
    grid[:n] = array4
    tensor = t.TensorXf(grid.reshape(height, width, 4))
    tex = t.Texture2f(tensor, use_accel=True, filter_mode=dr.FilterMode.Nearest,
                      wrap_mode=dr.WrapMode.Clamp)
    return TextureBuffer(tex, width, height, n)


class WordBuffer:
    """A Float buffer of float4s that fetch4 reads a 32-bit word at a time (``words``). A
    plain class, as TextureBuffer."""
    __slots__ = ("buf",)

    def __init__(self, buf):
        self.buf = buf


def fetch4(source, index, active=True):
    """The float4 at ``index`` (UInt32) of a Float buffer, a WordBuffer or a TextureBuffer."""
    t = backend()
    if isinstance(source, WordBuffer):
        return t.Array4f(*(dr.gather(t.Float, source.buf, index * 4 + c, active) for c in range(4)))
    if isinstance(source, TextureBuffer):
        x = t.Float(index & (source.width - 1)) + 0.5
        y = t.Float(index >> int(np.log2(source.width))) + 0.5
        r = source.texture.eval(t.Array2f(x * (1.0 / source.width), y * (1.0 / source.height)),
                                active=active)
        return t.Array4f(r[0], r[1], r[2], r[3])
    return dr.gather(t.Array4f, source, index, active)


def fetch16(source, index4, active=True):
    """The four float4 at ``index4`` .. ``index4`` + 3 (UInt32, a multiple of 4) of a Float
    buffer, a WordBuffer or a TextureBuffer: a 64-byte node. On LLVM a Float buffer of whole
    blocks gives them as one 16-word packet gather (one address and one 64-byte load per SIMD
    lane instead of four of each); CUDA keeps its four 128-bit loads."""
    if (backend().name == "llvm" and not isinstance(source, (TextureBuffer, WordBuffer))
            and dr.width(source) % 16 == 0):
        return gather16(source, index4 >> 2, active)
    return tuple(fetch4(source, index4 + k if k else index4, active) for k in range(4))


def gather16(source, block, active=True):
    """The 16 words of ``block`` (UInt32) of a Float buffer (whose size is a multiple of 16)
    as four float4, from one packet gather."""
    t = backend()
    words = dr.gather(t.ArrayXf, source, block, active, shape=(16, dr.width(block)))
    return tuple(t.Array4f(*(words[4 * k + c] for c in range(4))) for k in range(4))


class FetchSources:
    """For a layout's buffers (attributes ``nodes``, ``tris``, ``verts``, ``_textures``): what
    a kernel of a given TraversalConfig reads them through."""

    def sources(self, cfg):
        """(nodes, tris, verts): Float buffers, WordBuffers for node_fetch / triangle_fetch
        = "words", or TextureBuffers for "texture" (made once, on demand)."""
        def tex(name):
            if self._textures is None:
                self._textures = {}
            if name not in self._textures:
                self._textures[name] = texture_buffer(np.array(getattr(self, name)).reshape(-1, 4))
            return self._textures[name]
        def source(name, fetch):
            if fetch == "texture":
                return tex(name)
            return WordBuffer(getattr(self, name)) if fetch == "words" else getattr(self, name)
        woop = cfg.triangle_test == "woop"
        nodes = source("nodes", cfg.node_fetch)
        tris = source("tris", cfg.triangle_fetch) if woop else self.tris
        verts = self.verts if woop else source("verts", cfg.triangle_fetch)
        return nodes, tris, verts
