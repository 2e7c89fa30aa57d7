"""Ray and hit buffers, Morton orders, and secondary-ray generation."""

from .buffers import NO_HIT, Hits, Rays

__all__ = ["NO_HIT", "Hits", "Rays"]
