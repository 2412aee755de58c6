"""A Blender camera as the projector's pinhole: its 3x4 matrix in mm and the detector in pixels.

The camera's centre is the x-ray source and its image plane the detector. The
intrinsics follow Blender's own view plane (``BKE_camera_params_compute_viewplane``):
the focal length over the sensor size that the sensor fit picks (Auto: the
width when the raster, pixel aspect included, is at least as wide as tall,
else the height), the shift in units of that fitted side, and the pixel aspect
stretching rows (``pixel_aspect_y / pixel_aspect_x``). The result uses the
engine's conventions (compute/geometry.py): pixel ``(i, j)`` centred at
``u = i, v = j``, row 0 the top row of the image, u along the camera's +x and
v along its -y, ``w > 0`` in front of it.

An orthographic or panoramic camera has no point source: it is refused with a
message naming it. Only ``lens_of`` and ``raster_of`` read ``bpy`` objects
(duck-typed); the rest is numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..compute.errors import SceneError

SENSOR_FITS = ("AUTO", "HORIZONTAL", "VERTICAL")


class CameraError(SceneError):
    """The camera cannot be the projector's source; the message names it."""


@dataclass(frozen=True)
class Lens:
    """A perspective camera's optics, lengths in mm."""

    focal_mm: float
    sensor_mm: tuple  # (width, height)
    sensor_fit: str  # one of SENSOR_FITS
    shift: tuple  # (x, y) in units of the fitted sensor side


@dataclass(frozen=True)
class Raster:
    """The rendered image: pixels and their aspect."""

    width: int
    height: int
    pixel_aspect: tuple = (1.0, 1.0)  # (x, y) as Blender's pixel_aspect_x, pixel_aspect_y


def lens_of(camera) -> Lens:
    """The lens of the camera object ``camera`` (its data as they are now); refuses other projections."""
    data = camera.data
    if data.type != "PERSP":
        kind = {"ORTHO": "orthographic", "PANO": "panoramic"}.get(data.type, data.type.lower())
        raise CameraError(
            f"camera {camera.name!r} is {kind}: X-ray Projector images from a point source and needs a "
            "perspective camera (Camera > Lens > Type: Perspective)"
        )
    if not data.lens > 0:
        raise CameraError(f"camera {camera.name!r}: the focal length must be positive, found {data.lens:g} mm")
    return Lens(float(data.lens), (float(data.sensor_width), float(data.sensor_height)), str(data.sensor_fit),
                (float(data.shift_x), float(data.shift_y)))


def raster_of(render) -> Raster:
    """The size Blender renders at (``scene.render``): resolution times percentage, as Blender rounds it."""
    percentage = int(render.resolution_percentage)
    return Raster(int(render.resolution_x) * percentage // 100, int(render.resolution_y) * percentage // 100,
                  (float(render.pixel_aspect_x), float(render.pixel_aspect_y)))


def fitted_side(lens: Lens, raster: Raster) -> tuple[float, str]:
    """(sensor length in mm, "HORIZONTAL" or "VERTICAL"): the sensor side that spans the raster's side."""
    aspect_x, aspect_y = raster.pixel_aspect
    fit = lens.sensor_fit
    if fit == "AUTO":
        fit = "HORIZONTAL" if aspect_x * raster.width >= aspect_y * raster.height else "VERTICAL"
    # Blender's Auto takes the sensor width whichever side it fits
    sensor = lens.sensor_mm[1] if lens.sensor_fit == "VERTICAL" else lens.sensor_mm[0]
    return sensor, fit


def intrinsics(lens: Lens, raster: Raster, sdd_mm: float) -> tuple[np.ndarray, tuple]:
    """(3x3 intrinsics, (du, dv) pixel size in mm of a detector ``sdd_mm`` from the source)."""
    sensor, fit = fitted_side(lens, raster)
    row_stretch = raster.pixel_aspect[1] / raster.pixel_aspect[0]
    pixels_on_fitted_side = raster.width if fit == "HORIZONTAL" else row_stretch * raster.height
    step = sensor / lens.focal_mm / pixels_on_fitted_side  # a column's width at unit distance
    # the shift moves the frame; the principal point moves the other way (rows count downwards)
    u0 = raster.width / 2.0 - 0.5 - lens.shift[0] * pixels_on_fitted_side
    v0 = raster.height / 2.0 - 0.5 + lens.shift[1] * pixels_on_fitted_side / row_stretch
    matrix = np.array([[1.0 / step, 0.0, u0], [0.0, 1.0 / (step * row_stretch), v0], [0.0, 0.0, 1.0]])
    return matrix, (step * sdd_mm, step * row_stretch * sdd_mm)


def extrinsics(world: np.ndarray, mm_per_unit: float) -> np.ndarray:
    """3x4 ``[R | -R s]`` of a camera's world matrix: rows u (+x), v (-y), w (-z, the view axis), in mm."""
    rotation = np.array(world, dtype=np.float64)[:3, :3]
    # orthonormalise: cameras may be scaled or sheared
    u, _, vt = np.linalg.svd(rotation)
    rotation = u @ vt
    if np.linalg.det(rotation) < 0:
        rotation = -rotation
    source = np.array(world, dtype=np.float64)[:3, 3] * mm_per_unit
    axes = np.stack([rotation[:, 0], -rotation[:, 1], -rotation[:, 2]])
    return np.hstack([axes, (-axes @ source)[:, None]])


def projection(world: np.ndarray, lens: Lens, raster: Raster, sdd_mm: float, mm_per_unit: float) -> tuple:
    """(3x4 projection matrix in mm, (du, dv) pixel size in mm at ``sdd_mm``) of a camera."""
    matrix, pixel_size = intrinsics(lens, raster, sdd_mm)
    return matrix @ extrinsics(world, mm_per_unit), pixel_size
