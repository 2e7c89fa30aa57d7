"""Image files and image comparison for the ``traversal`` integrator.

- multi-channel EXR through the OpenEXR package (float32 channels named as the integrator's
  channels: R, G, B, t, triangle_id, inner_nodes, leaves, triangle_tests, iterations);
- sRGB PNG previews (colour-science's sRGB encoding, written by mi.Bitmap);
- heat maps of per-pixel values with a colour bar (matplotlib, perceptual colour map);
- CIEDE2000 differences of two linear-sRGB images (colour-science).

Every file is written through plugin.atomic_file.atomic_path: complete or not at all.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass

import numpy as np

from .atomic_file import atomic_path

#: CIEDE2000 difference from which two pixels count as noticeably different.
NOTICEABLE_DE = 2.0
#: colour-map entries of a heat map; the rest of its 256-entry PNG palette is greys and MARK_COLOUR.
COLOURMAP_ENTRIES = 216
MARK_COLOUR = "#00e5ff"


def _colour():
    """colour-science, imported without its notice that SciPy is missing (travlab needs only
    the sRGB, Lab and CIEDE2000 functions, which do not use SciPy)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message='.*"SciPy" related API features are not available')
        import colour
    return colour


def _check_planes(channels: dict) -> tuple:
    if not channels:
        raise ValueError("no channels to write")
    shapes = {name: np.shape(a) for name, a in channels.items()}
    first = next(iter(shapes.values()))
    if len(first) != 2 or any(s != first for s in shapes.values()):
        raise ValueError(f"channels must be (H, W) arrays of one shape; got {shapes}")
    return first


def write_exr(path, channels: dict, attributes: dict | None = None) -> None:
    """Write ``channels`` (name -> (H, W) array) as float32 channels of a ZIP-compressed EXR.

    ``attributes`` (name -> str) go into the header, e.g. what was rendered and how.
    """
    import OpenEXR
    _check_planes(channels)
    planes = {name: np.ascontiguousarray(a, dtype=np.float32) for name, a in channels.items()}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    for key, value in (attributes or {}).items():
        header[key] = str(value)
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, planes) as f:
            f.write(tmp)


def read_exr(path) -> tuple[dict, dict]:
    """(channels name -> (H, W) float32 array, header) of an EXR file."""
    import OpenEXR
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise OSError(f"EXR file not found: {path}")
    with OpenEXR.File(path, separate_channels=True) as f:
        channels = {name: np.array(c.pixels, dtype=np.float32) for name, c in f.channels().items()}
        header = dict(f.header())
    return channels, header


def srgb8(linear: np.ndarray) -> np.ndarray:
    """Linear RGB (or grey) values to 8-bit sRGB (clipped to [0, 1] first)."""
    colour = _colour()
    encoded = colour.models.eotf_inverse_sRGB(np.clip(np.nan_to_num(linear), 0.0, 1.0))
    return np.round(np.asarray(encoded) * 255.0).astype(np.uint8)


def write_png(path, linear: np.ndarray) -> None:
    """An sRGB PNG of a linear (H, W, 3) or (H, W) image."""
    import mitsuba as mi
    a = np.asarray(linear, np.float64)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"a PNG preview needs an (H, W, 3) or (H, W) image, got shape {a.shape}")
    bitmap = mi.Bitmap(np.ascontiguousarray(srgb8(a)), pixel_format=mi.Bitmap.PixelFormat.RGB)
    bitmap.set_srgb_gamma(True)
    with atomic_path(path) as tmp:
        bitmap.write(tmp, format=mi.Bitmap.FileFormat.PNG)


def write_heatmap(path, values: np.ndarray, label: str, title: str | None = None,
                  cmap: str = "inferno", vmin: float | None = None, vmax: float | None = None,
                  percentile: float = 99.5, marks: np.ndarray | None = None) -> tuple:
    """A heat map of (H, W) ``values`` with a labelled colour bar, as PNG; returns (vmin, vmax).

    The scale runs from ``vmin`` to ``vmax``, by default the (100 - ``percentile``)th and
    ``percentile``th percentiles of the values, so that a few extreme pixels do not wash out
    the rest; pixels beyond saturate, as the bar's arrows show. Pixels where ``marks`` is
    True get a ring, so that single pixels stay visible. One image pixel is one PNG pixel.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig, colours, vmin, vmax = heatmap_figure(values, label, title, cmap, vmin, vmax, percentile, marks)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    rgb = np.ascontiguousarray(np.asarray(canvas.buffer_rgba())[..., :3])
    with atomic_path(path) as tmp:
        _palette_png(rgb, colours, tmp)
    return vmin, vmax


def _text_px(text: str, size: float, dpi: int) -> float:
    """Width in pixels of ``text`` at font ``size`` (points)."""
    from matplotlib.font_manager import FontProperties
    from matplotlib.textpath import TextToPath
    width, _, _ = TextToPath().get_text_width_height_descent(text, FontProperties(size=size), ismath=False)
    return width * dpi / 72.0


def heatmap_figure(values, label, title=None, cmap="inferno", vmin=None, vmax=None, percentile=99.5,
                   marks=None):
    """(figure, colour map, vmin, vmax) of write_heatmap. The title and the colour bar's label
    are lines of text above the image, and the figure is at least as wide as they are, so
    they fit at any image size (a label along a short bar would be cut)."""
    import matplotlib
    from matplotlib.figure import Figure

    v = np.asarray(values, np.float64)
    if v.ndim != 2:
        raise ValueError(f"a heat map needs an (H, W) array, got shape {v.shape}")
    h, w = v.shape
    finite = v[np.isfinite(v)]
    if vmin is None:
        vmin = float(np.percentile(finite, 100.0 - percentile)) if finite.size else 0.0
    if vmax is None:
        vmax = float(np.percentile(finite, percentile)) if finite.size else 1.0
    vmax = vmax if vmax > vmin else vmin + 1.0
    below = bool(finite.size and finite.min() < vmin)
    above = bool(finite.size and finite.max() > vmax)
    dpi, pad_px, line_px, bar_px = 100, 8, 16, 60
    lines = [(t, size) for t, size in ((title, 9), (label, 8)) if t]
    top_px = pad_px + line_px * len(lines)
    text_px = max((_text_px(t, size, dpi) for t, size in lines), default=0.0)
    W = int(max(w + bar_px + 2 * pad_px, np.ceil(text_px) + 2 * pad_px))
    H = h + top_px + pad_px
    fig = Figure(figsize=(W / dpi, H / dpi), dpi=dpi)
    ax = fig.add_axes((pad_px / W, pad_px / H, w / W, h / H))
    colours = matplotlib.colormaps[cmap].resampled(COLOURMAP_ENTRIES)
    im = ax.imshow(v, cmap=colours, vmin=vmin, vmax=vmax, interpolation="nearest")
    if marks is not None and np.any(marks):
        ys, xs = np.nonzero(marks)
        ax.scatter(xs, ys, s=70, facecolors="none", edgecolors=MARK_COLOUR, linewidths=0.9)
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
    ax.set_axis_off()
    cax = fig.add_axes(((w + 2 * pad_px) / W, pad_px / H + 0.05 * h / H, 14 / W, 0.9 * h / H))
    extend = {(False, False): "neither", (True, False): "min", (False, True): "max"}.get((below, above), "both")
    bar = fig.colorbar(im, cax=cax, extend=extend)
    bar.ax.tick_params(labelsize=7)
    for k, (text, size) in enumerate(lines):
        fig.text(pad_px / W, 1 - (pad_px / 2 + k * line_px) / H, text, fontsize=size, va="top")
    return fig, colours, vmin, vmax


def _palette_png(rgb: np.ndarray, colours, path) -> None:
    """An 8-bit palette PNG: the colour map's entries plus greys (labels) and the ring colour,
    mapped without dithering, so the map itself stays exact and the file stays small."""
    from PIL import Image
    lut = np.round(colours(np.arange(COLOURMAP_ENTRIES))[:, :3] * 255).astype(np.uint8)
    greys = np.repeat(np.linspace(0, 255, 256 - COLOURMAP_ENTRIES - 1).round().astype(np.uint8)[:, None], 3, 1)
    mark = np.array([[int(MARK_COLOUR[k:k + 2], 16) for k in (1, 3, 5)]], np.uint8)
    pal = Image.new("P", (1, 1))
    pal.putpalette(np.concatenate([lut, greys, mark]).reshape(-1).tolist())
    Image.fromarray(rgb).quantize(palette=pal, dither=Image.Dither.NONE).save(path, format="PNG", optimize=True)


def lab(linear_rgb: np.ndarray) -> np.ndarray:
    """CIE L*a*b* (D65) of linear sRGB values (H, W, 3) or grey (H, W)."""
    colour = _colour()
    a = np.asarray(linear_rgb, np.float64)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    space = colour.RGB_COLOURSPACES["sRGB"]
    xyz = colour.RGB_to_XYZ(np.clip(np.nan_to_num(a), 0.0, None), space, apply_cctf_decoding=False)
    return colour.XYZ_to_Lab(xyz, space.whitepoint)


@dataclass
class ImageDifference:
    """CIEDE2000 statistics of two images of the same shape."""
    mean_de: float
    max_de: float
    noticeable: float          # share of pixels with dE > threshold
    threshold: float
    pixels: int
    de: np.ndarray             # (H, W) per-pixel dE

    def summary(self) -> dict:
        return {"mean_ciede2000": self.mean_de, "max_ciede2000": self.max_de,
                "noticeable_share": self.noticeable, "noticeable_threshold": self.threshold,
                "pixels": self.pixels}


def image_difference(a: np.ndarray, b: np.ndarray, threshold: float = NOTICEABLE_DE) -> ImageDifference:
    """Per-pixel CIEDE2000 of two linear-sRGB images (H, W, 3) or grey (H, W)."""
    colour = _colour()
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        raise ValueError(f"images differ in shape: {a.shape} vs {b.shape}")
    de = np.asarray(colour.delta_E(lab(a), lab(b), method="CIE 2000"), np.float64)
    n = de.size
    return ImageDifference(mean_de=float(de.mean()) if n else 0.0, max_de=float(de.max()) if n else 0.0,
                           noticeable=float(np.count_nonzero(de > threshold)) / n if n else 0.0,
                           threshold=threshold, pixels=n, de=de)
