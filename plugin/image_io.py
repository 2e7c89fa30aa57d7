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
from dataclasses import dataclass

import numpy as np

from .atomic_file import atomic_path

#: CIEDE2000 difference from which two pixels count as noticeably different.
NOTICEABLE_DE = 2.0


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
    import colour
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
                  cmap: str = "inferno", vmax: float | None = None, percentile: float = 99.5,
                  background: np.ndarray | None = None) -> float:
    """A heat map of (H, W) ``values`` with a labelled colour bar, as PNG; returns the vmax used.

    The scale runs from 0 to ``vmax`` (default: the ``percentile`` of the values, so a few
    extreme pixels do not wash out the rest; brighter pixels saturate, as the bar's arrow
    shows). Pixels where ``background`` is True are drawn grey (e.g. camera-ray misses).
    """
    import matplotlib
    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    v = np.asarray(values, np.float64)
    if v.ndim != 2:
        raise ValueError(f"a heat map needs an (H, W) array, got shape {v.shape}")
    h, w = v.shape
    finite = v[np.isfinite(v)]
    if vmax is None:
        vmax = float(np.percentile(finite, percentile)) if finite.size else 1.0
    vmax = vmax if vmax > 0 else 1.0
    shown = np.ma.masked_array(v, mask=background) if background is not None else v
    dpi = 100
    bar_px, pad_px, top_px = 110, 8, 28 if title else 8
    fig = Figure(figsize=((w + bar_px + 2 * pad_px) / dpi, (h + top_px + pad_px) / dpi), dpi=dpi)
    W, H = (w + bar_px + 2 * pad_px), (h + top_px + pad_px)
    ax = fig.add_axes((pad_px / W, pad_px / H, w / W, h / H))
    cm = matplotlib.colormaps[cmap].with_extremes(bad="#808080")
    im = ax.imshow(shown, cmap=cm, vmin=0.0, vmax=vmax, interpolation="nearest")
    ax.set_axis_off()
    cax = fig.add_axes(((w + 2 * pad_px) / W, pad_px / H + 0.05 * h / H, 14 / W, 0.9 * h / H))
    bar = fig.colorbar(im, cax=cax, extend="max" if finite.size and finite.max() > vmax else "neither")
    bar.set_label(label, fontsize=8)
    bar.ax.tick_params(labelsize=7)
    if title:
        fig.text(pad_px / W, 1 - 6 / H, title, fontsize=9, va="top")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return vmax


def lab(linear_rgb: np.ndarray) -> np.ndarray:
    """CIE L*a*b* (D65) of linear sRGB values (H, W, 3) or grey (H, W)."""
    import colour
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
    import colour
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        raise ValueError(f"images differ in shape: {a.shape} vs {b.shape}")
    de = np.asarray(colour.delta_E(lab(a), lab(b), method="CIE 2000"), np.float64)
    n = de.size
    return ImageDifference(mean_de=float(de.mean()) if n else 0.0, max_de=float(de.max()) if n else 0.0,
                           noticeable=float(np.count_nonzero(de > threshold)) / n if n else 0.0,
                           threshold=threshold, pixels=n, de=de)
