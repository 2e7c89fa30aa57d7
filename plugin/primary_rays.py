"""Primary rays from a Mitsuba scene's sensor, in 2D Morton pixel order."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from drjit_kernels import Rays
from drjit_kernels.rays.morton import morton_pixel_order


def film_resolution(scene) -> tuple[int, int]:
    return tuple(int(x) for x in scene.sensors()[0].film().crop_size())


def primary_rays(scene, resolution=None, sensor_index: int = 0):
    """(Rays, pixel ids) of one ray through each pixel centre, Morton-ordered.

    ``resolution`` (width, height) defaults to the sensor's film. tmin = 0 and tmax is
    the sensor's far clip, as Mitsuba's own camera rays; both intersectors get these.
    """
    sensors = scene.sensors()
    if not sensors:
        raise ValueError("the scene has no sensor: primary rays need a camera")
    if not 0 <= sensor_index < len(sensors):
        raise ValueError(f"sensor index {sensor_index} out of range: the scene has {len(sensors)}")
    sensor = sensors[sensor_index]
    w, h = resolution or film_resolution(scene)
    pixels = morton_pixel_order(w, h)
    idx = mi.UInt32(pixels)
    pos = mi.Point2f(mi.Float(idx % w), mi.Float(idx // w))
    ray, _ = sensor.sample_ray(0.0, 0.5, (pos + 0.5) / mi.ScalarPoint2f(w, h), mi.Point2f(0.5))
    rays = Rays(mi.Point3f(ray.o), mi.Vector3f(ray.d), dr.zeros(mi.Float, len(pixels)),
                mi.Float(ray.maxt) + dr.zeros(mi.Float, len(pixels)))
    return rays.eval(), pixels
