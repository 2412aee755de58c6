"""FDK reconstruction for circular cone-beam scans, HU calibration, geometry export.

Conventions are those of ``compute.geometry``: rotation about +z, the source at
angle 0 at ``(0, -sid, 0)``, detector columns along +x, rows along -z with row
0 on top. Projections are line integrals ``(views, H, W)``, as ``render``
returns them.

Reconstruction (Feldkamp, Davis, Kress 1984), per view:

1. cosine weight ``sdd / sqrt(sdd^2 + u^2 + v^2)``;
2. redundancy weight: 1/2 for a full circle, Parker weights for a short scan;
3. ramp filter along detector rows, built from the band-limited spatial
   kernel ``h(0) = 1/(4 d^2)``, ``h(odd n) = -1/(pi n d)^2`` (``d`` the column
   spacing scaled to the isocentre), zero padded to at least twice the row
   length, times a Shepp-Logan window ``sinc(f d)``;
4. voxel-driven backprojection with weight ``(D/U)^2`` (``D`` source to
   isocentre, ``U`` the voxel's depth along the central ray), bilinear
   interpolation on the detector, in OpenCL (``kernels/backproject.cl``) or
   with the float64 numpy reference.

The volume is a ``VolumeGrid``; arrays are indexed ``[z, y, x]`` (C order,
x fastest), ``[0, 0, 0]`` the voxel with the smallest x, y, z.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DeviceError, OutputError, SceneError
from ..geometry import Geometry, cylinder_points, detector_intrinsics
from ..toolkit_geometry import RTK_DEFAULTS, TO_RTK, cone_vec_rows, rtk_projection_matrix
from ..opencl.device import default_queue
from ..opencl.device import kernel as program_kernel

log = logging.getLogger(__name__)

KERNEL_FILE = "backproject.cl"
FILTERS = ("ram-lak", "shepp-logan", "cosine", "hann")


# --------------------------------------------------------------------------- volume


@dataclass(frozen=True)
class VolumeGrid:
    """A box of ``shape = (nx, ny, nz)`` voxels of ``voxel_size`` mm around ``center`` (mm)."""

    shape: tuple[int, int, int]
    voxel_size: tuple[float, float, float] = (1.0, 1.0, 1.0)
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        shape = tuple(int(n) for n in self.shape)
        size = tuple(float(s) for s in np.broadcast_to(np.asarray(self.voxel_size, dtype=np.float64), (3,)))
        center = tuple(float(c) for c in self.center)
        if len(shape) != 3 or min(shape) < 1:
            raise SceneError(f"volume: 'shape' must be three positive voxel counts, found {self.shape}")
        if min(size) <= 0:
            raise SceneError(f"volume: 'voxel_size' must be positive (mm), found {self.voxel_size}")
        if len(center) != 3:
            raise SceneError(f"volume: 'center' must be a point (x, y, z) in mm, found {self.center}")
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "voxel_size", size)
        object.__setattr__(self, "center", center)

    @property
    def array_shape(self) -> tuple[int, int, int]:
        nx, ny, nz = self.shape
        return nz, ny, nx

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Voxel-centre coordinates (mm) along x, y and z."""
        return tuple(c + (np.arange(n) - (n - 1) / 2.0) * s for n, s, c in zip(self.shape, self.voxel_size, self.center))

    def origin(self) -> tuple[float, float, float]:
        """Centre of voxel [0, 0, 0] (mm)."""
        return tuple(float(a[0]) for a in self.axes())


# --------------------------------------------------------------------------- geometry analysis


@dataclass(frozen=True)
class _Views:
    matrices: np.ndarray  # (V, 3, 4), third row a unit vector, w > 0 in front of the source
    sources: np.ndarray  # (V, 3)
    fu: np.ndarray  # (V,) sdd / du, pixels
    fv: np.ndarray  # (V,)
    u0: np.ndarray  # (V,) principal point, pixels
    v0: np.ndarray
    distance: np.ndarray  # (V,) source to isocentre along the central ray, mm
    angles: np.ndarray  # (V,) source angle about +z, radians, unwrapped
    e_u: np.ndarray  # (V, 3)
    e_v: np.ndarray
    e_w: np.ndarray


def _analyse(geometry) -> _Views:
    """Intrinsics and pose of every view, read from the projection matrices."""
    mats = np.asarray(geometry.matrices, dtype=np.float64).reshape(-1, 3, 4)
    if len(mats) == 0:
        raise SceneError("FDK: the geometry has no views")
    norms = np.linalg.norm(mats[:, 2, :3], axis=1)
    sign = np.sign(mats[:, 2, 3])
    sign[sign == 0] = 1.0
    mats = mats / (norms * sign)[:, None, None]
    e_w = mats[:, 2, :3]
    u0 = np.einsum("vi,vi->v", mats[:, 0, :3], e_w)
    v0 = np.einsum("vi,vi->v", mats[:, 1, :3], e_w)
    a = mats[:, 0, :3] - u0[:, None] * e_w
    b = mats[:, 1, :3] - v0[:, None] * e_w
    fu = np.linalg.norm(a, axis=1)
    fv = np.linalg.norm(b, axis=1)
    e_u, e_v = a / fu[:, None], b / fv[:, None]
    if np.max(np.abs(np.einsum("vi,vi->v", e_u, e_v))) > 1e-6:
        raise SceneError("FDK: the detector axes are not perpendicular (skewed projection matrices)")
    sources = np.array([-np.linalg.solve(m[:, :3], m[:, 3]) for m in mats])
    distance = mats[:, 2, 3]  # depth of the isocentre (world origin)
    if np.any(distance <= 0):
        raise SceneError("FDK: the isocentre (world origin) must lie in front of the source in every view")
    angles = np.unwrap(np.arctan2(sources[:, 0], -sources[:, 1]))
    return _Views(mats, sources, fu, fv, u0, v0, distance, angles, e_u, e_v, e_w)


def _check_circular(views: _Views, tol: float = 1e-6) -> None:
    """Raise unless every view is the circular trajectory of compute.geometry, or a helix: the
    same views raised along z."""
    z = np.array([0.0, 0.0, 1.0])
    ok = (
        np.all(np.abs(views.e_v @ z + 1.0) <= tol)
        and np.all(np.abs(views.e_w @ z) <= tol)
        and np.allclose(np.linalg.norm(views.sources[:, :2], axis=1), views.distance, rtol=tol)
    )
    if not ok:
        raise SceneError(
            "geometry export: needs a circular or helical trajectory about +z (source aimed at the z axis, "
            "detector rows along -z), as made by geometry types 'circular' and 'helical'"
        )


# --------------------------------------------------------------------------- weights and filter


def ramp_filter(n: int, spacing: float, window: str = "shepp-logan", pad_to: int | None = None) -> np.ndarray:
    """Frequency response (rfft layout) for rows of ``n`` samples ``spacing`` apart.

    Built from the spatial ramp kernel, zero padded to ``pad_to`` (default: the
    next power of two >= 2n), so its DC value is the small positive number of
    a band-limited ramp rather than zero. Includes the factor ``spacing`` of the
    convolution sum; multiply the rfft of a zero-padded row, take irfft.
    """
    if window not in FILTERS:
        raise SceneError(f"FDK: unknown filter {window!r} (known: {', '.join(FILTERS)})")
    size = pad_to or 1 << int(math.ceil(math.log2(max(2 * n, 2))))
    if size < 2 * n:
        raise SceneError(f"FDK: filter padding {size} is shorter than twice the row length {n}")
    idx = np.arange(size)
    signed = np.where(idx <= size // 2, idx, idx - size).astype(np.float64)
    kernel = np.zeros(size)
    kernel[0] = 1.0 / (4.0 * spacing**2)
    odd = (signed.astype(np.int64) % 2) != 0
    kernel[odd] = -1.0 / (np.pi * signed[odd] * spacing) ** 2
    response = np.fft.rfft(kernel).real * spacing
    freq = np.fft.rfftfreq(size, d=spacing)
    x = freq * spacing  # 0 .. 1/2
    if window == "shepp-logan":
        response *= np.sinc(x)
    elif window == "cosine":
        response *= np.cos(np.pi * x)
    elif window == "hann":
        response *= 0.5 * (1.0 + np.cos(2.0 * np.pi * x))
    return response


def _redundancy_weights(views: _Views, width: int, short_scan: bool | None):
    """(per-view angular step * redundancy weight) as a (V, W) array."""
    angles = views.angles
    count = len(angles)
    if count == 1:
        raise SceneError("FDK: needs more than one view")
    steps = np.diff(angles)
    direction = np.sign(np.mean(steps))
    if direction == 0 or np.any(steps * direction <= 0):
        raise SceneError("FDK: view angles must increase or decrease monotonically")
    step = abs(float(np.mean(steps)))
    span = abs(float(angles[-1] - angles[0]))
    full = span + step >= 2.0 * np.pi * (1.0 - 1e-6)
    if short_scan is None:
        short_scan = not full
    # angular integration weights (trapezoid rule; a full circle wraps around)
    if full and not short_scan:
        delta = np.full(count, (span + step) / count)
    else:
        delta = np.empty(count)
        delta[1:-1] = 0.5 * np.abs(angles[2:] - angles[:-2])
        delta[0] = 0.5 * abs(angles[1] - angles[0])
        delta[-1] = 0.5 * abs(angles[-1] - angles[-2])
    if not short_scan:
        total = delta.sum()
        return np.repeat((delta * 0.5 * (2.0 * np.pi / total))[:, None], width, axis=1), False
    columns = np.arange(width, dtype=np.float64)
    gamma = np.arctan((columns[None, :] - views.u0[:, None]) / views.fu[:, None])  # (V, W)
    gamma_std = -direction * gamma  # Parker's convention: (beta, g) ~ (beta + pi + 2 g, -g)
    half_fan = float(np.max(np.abs(gamma)))
    delta_scan = 0.5 * (span - np.pi)
    if delta_scan < half_fan - 1e-9:
        log.warning(
            "FDK: short scan of %.1f degrees is less than 180 + fan angle (%.1f degrees); the reconstruction is incomplete",
            np.degrees(span), np.degrees(np.pi + 2 * half_fan),
        )
    delta_scan = max(delta_scan, 1e-6)
    beta = np.abs(angles - angles[0])[:, None]
    weights = parker_weight(beta, gamma_std, delta_scan)
    return weights * delta[:, None], True


def parker_weight(beta, gamma, delta):
    """Parker (1982) weights for scan angle ``beta`` in [0, pi + 2 delta] and fan angle ``gamma``,
    with redundant rays ``(beta, gamma) ~ (beta + pi + 2 gamma, -gamma)``."""
    beta = np.asarray(beta, dtype=np.float64)
    gamma = np.asarray(gamma, dtype=np.float64)
    beta, gamma = np.broadcast_arrays(beta, gamma)
    w = np.zeros(beta.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        rise = (beta >= 0) & (beta < 2 * delta - 2 * gamma)
        w = np.where(rise, np.sin(np.pi / 4 * beta / (delta - gamma)) ** 2, w)
        flat = (beta >= 2 * delta - 2 * gamma) & (beta <= np.pi - 2 * gamma)
        w = np.where(flat, 1.0, w)
        fall = (beta > np.pi - 2 * gamma) & (beta <= np.pi + 2 * delta)
        w = np.where(fall, np.sin(np.pi / 4 * (np.pi + 2 * delta - beta) / (delta + gamma)) ** 2, w)
    return np.nan_to_num(w)


def filter_projections(projections, geometry, filter: str = "shepp-logan", short_scan: bool | None = None,
                       dtype=np.float64) -> np.ndarray:
    """Weighted, ramp-filtered projections ``q`` (V, H, W), scaled so that the volume
    is ``sum_views q(u, v) / U^2`` at every voxel (``U`` its depth in mm). Computed in
    float64 view by view, stored as ``dtype``."""
    proj = np.asarray(projections)
    if not np.issubdtype(proj.dtype, np.floating):
        proj = proj.astype(np.float64)
    views = _analyse(geometry)
    if proj.ndim == 2:
        proj = proj[None]
    count, height, width = proj.shape
    if count != len(views.angles):
        raise SceneError(f"FDK: {count} projections but the geometry has {len(views.angles)} views")
    if (width, height) != (int(geometry.detector[0]), int(geometry.detector[1])):
        raise SceneError(f"FDK: projections are {width}x{height} pixels, the geometry's detector is {geometry.detector[0]}x{geometry.detector[1]}")
    if not np.all(np.isfinite(proj)):
        raise SceneError("FDK: projections hold NaN or infinite values")
    redundancy, _ = _redundancy_weights(views, width, short_scan)
    columns = np.arange(width, dtype=np.float64)
    rows = np.arange(height, dtype=np.float64)
    out = np.empty(proj.shape, dtype=dtype)
    cache: dict = {}
    for k in range(count):
        tu = (columns - views.u0[k]) / views.fu[k]
        tv = (rows - views.v0[k]) / views.fv[k]
        cosine = 1.0 / np.sqrt(1.0 + tu[None, :] ** 2 + tv[:, None] ** 2)
        spacing = views.distance[k] / views.fu[k]  # column spacing at the isocentre, mm
        key = round(spacing, 12)
        if key not in cache:
            cache[key] = ramp_filter(width, spacing, filter)
        response = cache[key]
        size = 2 * (len(response) - 1)
        weighted = proj[k].astype(np.float64) * cosine * redundancy[k][None, :]
        filtered = np.fft.irfft(np.fft.rfft(weighted, n=size, axis=1) * response[None, :], n=size, axis=1)[:, :width]
        out[k] = filtered * views.distance[k] ** 2
    return out


# --------------------------------------------------------------------------- backprojection


def backproject_numpy(filtered, geometry, grid: VolumeGrid) -> np.ndarray:
    """Reference voxel-driven backprojection in float64: sum_views bilinear(q, u, v) / U^2."""
    q = np.asarray(filtered, dtype=np.float64)
    views = _analyse(geometry)
    count, height, width = q.shape
    xs, ys, zs = grid.axes()
    volume = np.zeros(grid.array_shape)
    for k in range(count):
        m = views.matrices[k]
        rows = [m[r, 0] * xs[None, None, :] + m[r, 1] * ys[None, :, None] + m[r, 2] * zs[:, None, None] + m[r, 3] for r in range(3)]
        w = rows[2]
        valid = w > 0
        w_safe = np.where(valid, w, 1.0)
        u = rows[0] / w_safe
        v = rows[1] / w_safe
        volume += np.where(valid, _bilinear(q[k], u, v) / (w_safe * w_safe), 0.0)
    return volume


def _bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear interpolation at column u, row v; samples outside the detector are 0."""
    height, width = image.shape
    u = np.clip(u, -2.0, width + 1.0)
    v = np.clip(v, -2.0, height + 1.0)
    i0 = np.floor(u)
    j0 = np.floor(v)
    fu = u - i0
    fv = v - j0
    i0 = i0.astype(np.int64)
    j0 = j0.astype(np.int64)

    def sample(i, j):
        inside = (i >= 0) & (i < width) & (j >= 0) & (j < height)
        return np.where(inside, image[np.clip(j, 0, height - 1), np.clip(i, 0, width - 1)], 0.0)

    return ((1 - fu) * (1 - fv) * sample(i0, j0) + fu * (1 - fv) * sample(i0 + 1, j0)
            + (1 - fu) * fv * sample(i0, j0 + 1) + fu * fv * sample(i0 + 1, j0 + 1))


def backproject_opencl(filtered, geometry, grid: VolumeGrid, queue=None, max_views_per_launch: int = 256,
                       max_bytes_per_launch: int = 256 << 20) -> np.ndarray:
    """Voxel-driven backprojection on an OpenCL device, float32; same result as ``backproject_numpy``."""
    import pyopencl as cl

    queue = queue or default_queue()
    context = queue.context
    backproject = program_kernel(context, (KERNEL_FILE,), "backproject")
    q = np.ascontiguousarray(filtered, dtype=np.float32)
    views = _analyse(geometry)
    count, height, width = q.shape
    nx, ny, nz = grid.shape
    origin = grid.origin()
    size = grid.voxel_size
    volume = np.zeros(grid.array_shape, dtype=np.float32)
    mf = cl.mem_flags
    try:
        vol_buf = cl.Buffer(context, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=volume)
        per_view = width * height * 4
        chunk = max(1, min(max_views_per_launch, max_bytes_per_launch // per_view, 1024))
        mats = views.matrices.astype(np.float32).reshape(count, 12)
        for start in range(0, count, chunk):
            stop = min(count, start + chunk)
            proj_buf = cl.Buffer(context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=q[start:stop])
            mat_buf = cl.Buffer(context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(mats[start:stop]))
            backproject(
                queue, (nx, ny, nz), None, vol_buf, proj_buf, mat_buf,
                np.int32(stop - start), np.int32(width), np.int32(height),
                np.int32(nx), np.int32(ny), np.int32(nz),
                np.float32(origin[0]), np.float32(origin[1]), np.float32(origin[2]),
                np.float32(size[0]), np.float32(size[1]), np.float32(size[2]),
            )
            queue.finish()
            proj_buf.release()
            mat_buf.release()
        cl.enqueue_copy(queue, volume, vol_buf)
        queue.finish()
    except cl.Error as exc:
        raise DeviceError(f"FDK backprojection failed on {queue.device.name}: {exc}") from None
    return volume


def fdk(projections, geometry, grid: VolumeGrid, filter: str = "shepp-logan", short_scan: bool | None = None,
        queue=None, backend: str = "opencl") -> np.ndarray:
    """Reconstruct mu (1/mm) on ``grid`` from line integrals (V, H, W); returns (nz, ny, nx).

    ``short_scan``: ``None`` chooses Parker weights when the views cover less
    than a full circle. ``backend``: ``"opencl"`` (float32, device from
    ``queue`` or ``opencl.device.choose_device``'s) or ``"numpy"`` (float64 reference).
    """
    if backend not in ("opencl", "numpy"):
        raise SceneError(f"FDK: unknown backend {backend!r} (known: opencl, numpy)")
    if geometry.cylindrical:
        projections, geometry = flat_equivalent(projections, geometry)
    q = filter_projections(projections, geometry, filter, short_scan,
                           dtype=np.float32 if backend == "opencl" else np.float64)
    if backend == "opencl":
        return backproject_opencl(q, geometry, grid, queue)
    return backproject_numpy(q, geometry, grid)


def flat_equivalent(projections, geometry) -> tuple[np.ndarray, Geometry]:
    """Projections of a cylindrical detector (V, H, W) resampled onto the flat detector tangent at
    its centre, widened to take in its outer columns, and that flat geometry: FDK's cosine weight,
    ramp filter and backprojection then hold as they are. Each flat pixel's ray meets the
    cylinder at a fan angle and height, where the curved projection is read bilinearly; a ray's
    line integral is the same wherever it meets a detector, so only the interpolation differs."""
    frame, intrinsics = detector_intrinsics(geometry.matrices[0], geometry.pixel_size)
    (du, dv), radius, sdd = geometry.pixel_size, geometry.detector_radius, frame["sdd"]
    u0, v0 = intrinsics[0, 2], intrinsics[1, 2]
    across, depth = cylinder_points(np.array([-u0, geometry.width - 1 - u0]), du, radius, sdd)
    reach = np.abs(sdd * across / depth) / du  # the outer columns' place on the flat plane, in pixels
    pad = int(np.ceil(max(reach[0] - u0, reach[1] - (geometry.width - 1 - u0), 0.0)))
    width = geometry.width + 2 * pad
    j, i = np.mgrid[0:geometry.height, 0:width]
    x, y = (i - u0 - pad) * du, (j - v0) * dv  # flat pixel offsets at distance sdd
    # the ray (x, y, sdd) meets the cylinder about the axis (0, *, sdd - radius) at t (x, y, sdd)
    centre = sdd - radius
    ray = x * x + sdd * sdd
    t = (sdd * centre + np.sqrt((sdd * centre) ** 2 - ray * (centre * centre - radius * radius))) / ray
    column = u0 + radius * np.arctan2(t * x, t * sdd - centre) / du
    row = v0 + t * y / dv
    flat = np.stack([_bilinear(np.asarray(view, dtype=np.float64), column, row) for view in projections])
    shift = np.array([[1.0, 0.0, pad], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    return flat, Geometry(shift @ geometry.matrices, (width, geometry.height), geometry.pixel_size,
                          geometry.times.copy(), None if geometry.angles is None else geometry.angles.copy())


# --------------------------------------------------------------------------- HU


@dataclass(frozen=True)
class Calibration:
    """Linear attenuation (1/mm) that maps to 0 HU (water) and -1000 HU (air)."""

    mu_water: float
    mu_air: float = 0.0

    def to_hu(self, volume) -> np.ndarray:
        return to_hu(volume, self.mu_water, self.mu_air)


def to_hu(volume, mu_water: float, mu_air: float = 0.0) -> np.ndarray:
    """HU = 1000 (mu - mu_water) / (mu_water - mu_air)."""
    if not mu_water > mu_air:
        raise SceneError(f"HU calibration: mu_water ({mu_water}) must exceed mu_air ({mu_air})")
    return 1000.0 * (np.asarray(volume, dtype=np.float64) - mu_water) / (mu_water - mu_air)


def water_calibration(spectrum, detector=None, thickness_mm: float = 200.0) -> Calibration:
    """Calibration simulated for a spectrum and detector: the effective mu that a
    noise-free polychromatic measurement gives for ``thickness_mm`` of water and
    of dry air (materials database). One energy bin gives mu_water(E), mu_air(E)."""
    from ..physics.absorption import effective_mu
    from ..physics.materials import material_from_spec

    water = material_from_spec("water", {"database": "water"})
    air = material_from_spec("air", {"database": "air"})
    return Calibration(
        mu_water=effective_mu(water, spectrum, detector, thickness_mm),
        mu_air=effective_mu(air, spectrum, detector, thickness_mm),
    )


def calibration_from_volume(volume, water_mask, air_mask=None) -> Calibration:
    """Calibration measured in a reconstruction: mean mu inside the water (and air) masks."""
    volume = np.asarray(volume, dtype=np.float64)
    water = volume[np.asarray(water_mask, dtype=bool)]
    if water.size == 0:
        raise SceneError("HU calibration: the water mask selects no voxels")
    mu_air = 0.0
    if air_mask is not None:
        air = volume[np.asarray(air_mask, dtype=bool)]
        if air.size == 0:
            raise SceneError("HU calibration: the air mask selects no voxels")
        mu_air = float(air.mean())
    return Calibration(float(water.mean()), mu_air)


# --------------------------------------------------------------------------- export

# RTK's fixed frame has the rotation axis along y and the source at angle 0 on +z; ours maps to
# it by TO_RTK (toolkit_geometry, which reads RTK's files back).


def rtk_parameters(geometry) -> dict:
    """Per-view RTK ThreeDCircularProjectionGeometry parameters (mm, degrees). A helix raises
    source and detector together: SourceOffsetY (RTK's y is our z) and the same added to
    ProjectionOffsetY, which leaves RTK's detector shift ``so - po`` as on the circle."""
    views = _analyse(geometry)
    _check_circular(views)
    width, height = int(geometry.detector[0]), int(geometry.detector[1])
    du, dv = (float(p) for p in geometry.pixel_size)
    sdd = views.fu * du
    if not np.allclose(views.fv * dv, sdd, rtol=1e-6):
        raise SceneError("geometry export: the pixel size does not match the projection matrices")
    off_u = views.u0 - (width - 1) / 2.0
    off_v = views.v0 - (height - 1) / 2.0
    # rounded to 1e-9 (mm, degrees) so that values equal up to rounding are written once
    params = {
        "gantry_angle": np.round(np.degrees(views.angles) % 360.0, 9) % 360.0,
        "sid": np.round(views.distance, 9),
        "sdd": np.round(sdd, 9),
        "projection_offset_x": np.round(-off_u * du, 9) + 0.0,
        "projection_offset_y": np.round(off_v * dv + views.sources[:, 2], 9) + 0.0,
        "source_offset_y": np.round(views.sources[:, 2], 9) + 0.0,
    }
    return params


def rtk_matrices(geometry) -> np.ndarray:
    """RTK's 3x4 matrices (RTK frame, detector coordinates in mm), as RTK would compute them."""
    p = rtk_parameters(geometry)
    return np.array([rtk_projection_matrix({**RTK_DEFAULTS, "SourceToIsocenterDistance": sid,
                                            "SourceToDetectorDistance": sdd, "GantryAngle": angle,
                                            "ProjectionOffsetX": pox, "ProjectionOffsetY": poy, "SourceOffsetY": soy})
                     for angle, sid, sdd, pox, poy, soy in zip(p["gantry_angle"], p["sid"], p["sdd"],
                                                               p["projection_offset_x"], p["projection_offset_y"],
                                                               p["source_offset_y"])])


def write_rtk_geometry(path, geometry) -> None:
    """Write ``rtk_geometry_xml(geometry)`` to ``path``."""
    try:
        Path(path).write_text(rtk_geometry_xml(geometry), encoding="utf-8")
    except OSError as exc:
        raise OutputError(f"{path}: cannot write RTK geometry: {exc.strerror or exc}") from None


def rtk_geometry_xml(geometry) -> str:
    """An RTK ThreeDCircularProjectionGeometry XML file (version 3) of a circular or helical sweep.

    RTK's frame is ours rotated by ``TO_RTK``: RTK (x, y, z) = ours (x, z, -y),
    so RTK's rotation axis y is our z, and GantryAngle equals our view angle.
    RTK's detector v axis is its +y (our +z), the opposite of our row order:
    give RTK the projections with rows reversed (``rtk_projections``) and the
    image origin ``rtk_projection_origin(geometry)`` with spacing ``pixel_size``.
    """
    p = rtk_parameters(geometry)
    matrices = rtk_matrices(geometry)
    lines = ['<?xml version="1.0"?>', "<!DOCTYPE RTKGEOMETRY>", '<RTKThreeDCircularGeometry version="3">']
    names = [("sid", "SourceToIsocenterDistance"), ("sdd", "SourceToDetectorDistance"),
             ("projection_offset_x", "ProjectionOffsetX"), ("projection_offset_y", "ProjectionOffsetY"),
             ("source_offset_y", "SourceOffsetY")]
    global_names = set()
    for key, tag in names:
        values = p[key]
        if np.all(values == values[0]):
            global_names.add(key)
            if key in ("sid", "sdd") or values[0] != 0.0:
                lines.append(f"  <{tag}>{_num(values[0])}</{tag}>")
    if geometry.cylindrical:  # RTK's curved detector: columns by arc length, the matrices as for the flat one
        lines.append(f"  <RadiusCylindricalDetector>{_num(geometry.detector_radius)}</RadiusCylindricalDetector>")
    for k in range(len(matrices)):
        lines.append("  <Projection>")
        lines.append(f"    <GantryAngle>{_num(p['gantry_angle'][k])}</GantryAngle>")
        for key, tag in names:
            if key not in global_names:
                lines.append(f"    <{tag}>{_num(p[key][k])}</{tag}>")
        lines.append("    <Matrix>")
        for row in matrices[k]:
            lines.append("      " + " ".join(f"{_num(x):>22}" for x in row))
        lines.append("    </Matrix>")
        lines.append("  </Projection>")
    lines.append("</RTKThreeDCircularGeometry>")
    return "\n".join(lines) + "\n"


def _num(x: float) -> str:
    value = float(x)
    if value == 0.0:
        return "0"
    return repr(value)


def rtk_projection_origin(geometry) -> tuple[float, float]:
    """Physical coordinates (mm) of pixel (0, 0) of the row-reversed projections in RTK."""
    width, height = int(geometry.detector[0]), int(geometry.detector[1])
    du, dv = (float(p) for p in geometry.pixel_size)
    return (-(width - 1) / 2.0 * du, -(height - 1) / 2.0 * dv)


def rtk_projections(stack) -> np.ndarray:
    """Projections (V, H, W) with rows reversed for RTK (its row 0 is our bottom row)."""
    return np.ascontiguousarray(np.asarray(stack)[..., ::-1, :])


def astra_cone_vec(geometry, voxel_size: float = 1.0) -> np.ndarray:
    """ASTRA ``cone_vec`` vectors, (V, 12): source, detector centre, u and v pixel steps.

    Our world coordinates divided by ``voxel_size`` (ASTRA measures in voxels
    unless the volume geometry is given in mm with its min/max arguments).
    ``u`` steps one detector column, ``v`` one row (row 0 on top, so ``v``
    points along -z): pass projections as ``stack.transpose(1, 0, 2)``
    (rows, views, columns) without flipping. The rows are
    ``toolkit_geometry.cone_vec_rows``; the pixel size must match the matrices.
    """
    if geometry.cylindrical:
        raise SceneError("ASTRA cone_vec: the rows describe a flat detector; this sweep's detector is cylindrical")
    vectors = cone_vec_rows(geometry.matrices, geometry.detector, geometry.pixel_size)
    if not np.allclose(np.linalg.norm(vectors[:, 9:12], axis=1), float(geometry.pixel_size[1]), rtol=1e-6):
        raise SceneError("geometry export: the pixel size does not match the projection matrices")
    return vectors / float(voxel_size)
