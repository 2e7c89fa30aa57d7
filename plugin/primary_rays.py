"""Camera rays from a Mitsuba scene's sensor: one per pixel, in a given pixel order (2D
Morton order for the benchmark)."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from travlab.drjit_kernels import Rays
from travlab.drjit_kernels.rays.morton import morton_pixel_order


def film_resolution(scene) -> tuple[int, int]:
    return tuple(int(x) for x in scene.sensors()[0].film().crop_size())


def camera_rays(sensor, width: int, height: int, order, offset=(0.5, 0.5)) -> Rays:
    """One ray through each pixel of ``order`` (pixel ids y * width + x) at sub-pixel
    ``offset``. tmin = 0 and tmax is the sensor's far clip, as Mitsuba's own camera rays;
    both intersectors get these."""
    idx = mi.UInt32(order)
    pos = mi.Point2f(mi.Float(idx % width) + offset[0], mi.Float(idx // width) + offset[1])
    ray, _ = sensor.sample_ray(0.0, 0.5, pos / mi.ScalarPoint2f(width, height), mi.Point2f(0.5))
    n = len(order)
    return Rays(mi.Point3f(ray.o), mi.Vector3f(ray.d), dr.zeros(mi.Float, n),
                mi.Float(ray.maxt) + dr.zeros(mi.Float, n)).eval()


def primary_rays(scene, resolution=None, sensor_index: int = 0):
    """(Rays, pixel ids) of one ray through each pixel centre, Morton-ordered.

    ``resolution`` (width, height) defaults to the sensor's film."""
    sensors = scene.sensors()
    if not sensors:
        raise ValueError("the scene has no sensor: primary rays need a camera")
    if not 0 <= sensor_index < len(sensors):
        raise ValueError(f"sensor index {sensor_index} out of range: the scene has {len(sensors)}")
    w, h = resolution or film_resolution(scene)
    pixels = morton_pixel_order(w, h)
    return camera_rays(sensors[sensor_index], w, h, pixels), pixels
