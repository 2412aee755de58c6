"""Closed-form chord lengths and scene builders for tests.

All chord functions take ray origins ``o`` and unit directions ``d`` as
float64 arrays of shape (..., 3) (broadcast against each other) and return
the length of the half-line ``o + t d, t >= 0`` inside the solid, shape (...).
"""

from __future__ import annotations

import numpy as np

from xray_projector.compute.geometry import ray_directions, source_position
from xray_projector.compute.scene.model import FORMAT_NAME, FORMAT_VERSION


def _rays(o, d):
    o = np.asarray(o, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    o, d = np.broadcast_arrays(o, d)
    return o, d


def _local(o, d, center, rotation):
    """Origins and directions in the solid's frame (rotation columns = local axes)."""
    o, d = _rays(o, d)
    c = np.asarray(center, dtype=np.float64)
    r = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    return (o - c) @ r, d @ r


def clip_interval(t0, t1):
    """Length of [t0, t1] intersected with [0, inf); NaN (a miss) gives 0."""
    length = np.maximum(t1 - np.maximum(t0, 0.0), 0.0)
    return np.where(np.isfinite(length), length, 0.0)


def sphere_interval(o, d, center, radius):
    """Parameters (t_enter, t_exit) of the full line in the ball; NaN where it misses."""
    o, d = _rays(o, d)
    oc = np.asarray(center, dtype=np.float64) - o
    t_mid = np.einsum("...i,...i->...", oc, d)
    perp = oc - t_mid[..., None] * d  # closest point offset: no cancellation near tangency
    h2 = radius * radius - np.einsum("...i,...i->...", perp, perp)
    with np.errstate(invalid="ignore"):
        half = np.where(h2 >= 0, np.sqrt(h2), np.nan)
    return t_mid - half, t_mid + half


def sphere_chord(o, d, center, radius):
    return clip_interval(*sphere_interval(o, d, center, radius))


def ellipsoid_interval(o, d, center, radii, rotation=None):
    """Full-line interval in ``{center + rotation @ diag(radii) @ s : |s| <= 1}``."""
    lo, ld = _local(o, d, center, rotation)
    radii = np.asarray(radii, dtype=np.float64)
    s0 = lo / radii
    e = ld / radii  # s(t) = s0 + t e, t in world length units (|d| = 1)
    ee = np.einsum("...i,...i->...", e, e)
    t_mid = -np.einsum("...i,...i->...", s0, e) / ee
    perp = s0 + t_mid[..., None] * e
    h2 = 1.0 - np.einsum("...i,...i->...", perp, perp)
    with np.errstate(invalid="ignore"):
        half = np.where(h2 >= 0, np.sqrt(h2 / ee), np.nan)
    return t_mid - half, t_mid + half


def ellipsoid_chord(o, d, center, radii, rotation=None):
    return clip_interval(*ellipsoid_interval(o, d, center, radii, rotation))


def box_chord(o, d, min_corner, max_corner):
    """Slab method for an axis-aligned box."""
    o, d = _rays(o, d)
    lo = np.asarray(min_corner, dtype=np.float64)
    hi = np.asarray(max_corner, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (lo - o) / d
        b = (hi - o) / d
    near = np.where(d == 0, np.where((o >= lo) & (o <= hi), -np.inf, np.nan), np.minimum(a, b))
    far = np.where(d == 0, np.where((o >= lo) & (o <= hi), np.inf, np.nan), np.maximum(a, b))
    t0 = np.max(near, axis=-1)
    t1 = np.min(far, axis=-1)
    t0 = np.where(np.isnan(near).any(axis=-1), np.nan, t0)
    return clip_interval(t0, t1)


def torus_intervals(o, d, center, major, minor, rotation=None):
    """Full-line intervals inside a ring torus around the local z axis.

    Returns (..., 2, 2): up to two (t_enter, t_exit) pairs per ray, sorted,
    NaN where absent. The quartic of every ray is solved as a stacked
    companion-matrix eigenvalue problem (float64) after moving the ray origin
    to its point closest to the centre and scaling by ``major + minor``; real
    roots are polished by Newton steps and every gap between consecutive
    roots is kept when its midpoint lies inside the tube (so near-tangent
    root pairs cannot flip the answer by more than their tiny separation).
    """
    lo, ld = _local(o, d, center, rotation)
    shape = lo.shape[:-1]
    lo = lo.reshape(-1, 3)
    ld = ld.reshape(-1, 3)
    scale = major + minor
    t_shift = -np.einsum("ij,ij->i", lo, ld)
    p = (lo + t_shift[:, None] * ld) / scale
    big, small = major / scale, minor / scale
    beta = np.einsum("ij,ij->i", p, ld)
    k = np.einsum("ij,ij->i", p, p) + big * big - small * small
    dxy = ld[:, 0] ** 2 + ld[:, 1] ** 2
    pdxy = p[:, 0] * ld[:, 0] + p[:, 1] * ld[:, 1]
    pxy = p[:, 0] ** 2 + p[:, 1] ** 2
    four_r2 = 4.0 * big * big
    # (|x|^2 + R^2 - r^2)^2 = 4 R^2 (x^2 + y^2) along x = p + s d, |d| = 1
    c1 = 4.0 * beta
    c2 = 4.0 * beta * beta + 2.0 * k - four_r2 * dxy
    c3 = 4.0 * beta * k - 2.0 * four_r2 * pdxy
    c4 = k * k - four_r2 * pxy
    n = len(p)
    companion = np.zeros((n, 4, 4))
    companion[:, 0, 0] = -c1
    companion[:, 0, 1] = -c2
    companion[:, 0, 2] = -c3
    companion[:, 0, 3] = -c4
    companion[:, 1, 0] = companion[:, 2, 1] = companion[:, 3, 2] = 1.0
    roots = np.linalg.eigvals(companion) if n else np.zeros((0, 4), complex)
    real = np.where(np.abs(roots.imag) <= 1e-6, roots.real, np.nan)
    c1, c2, c3, c4 = (c[:, None] for c in (c1, c2, c3, c4))
    for _ in range(4):  # Newton polish; a stalled step (double root) is harmless
        f = (((real + c1) * real + c2) * real + c3) * real + c4
        df = ((4.0 * real + 3.0 * c1) * real + 2.0 * c2) * real + c3
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(np.abs(df) > 1e-12, f / df, 0.0)
        real = real - np.where(np.abs(step) < 1e-3, step, 0.0)
    real = np.sort(real, axis=1)  # NaN last
    inside = []
    for q in range(3):
        a, b = real[:, q], real[:, q + 1]
        valid = np.isfinite(a) & np.isfinite(b)
        point = p + np.where(valid, 0.5 * (a + b), 0.0)[:, None] * ld
        rho = np.hypot(point[:, 0], point[:, 1])
        inside.append(valid & ((rho - big) ** 2 + point[:, 2] ** 2 < small * small))
    inside.append(np.zeros(n, dtype=bool))
    out = np.full((n, 2, 2), np.nan)
    count = np.zeros(n, dtype=np.int64)
    open_at = np.full(n, np.nan)
    rows = np.arange(n)
    for q in range(3):
        open_at = np.where(inside[q] & np.isnan(open_at), real[:, q], open_at)
        close = inside[q] & ~inside[q + 1]  # adjacent inside gaps (a spurious root pair) merge
        slot = np.minimum(count, 1)
        out[rows[close], slot[close], 0] = open_at[close]
        out[rows[close], slot[close], 1] = real[close, q + 1]
        count += close
        open_at = np.where(close, np.nan, open_at)
    out = out * scale + t_shift[:, None, None]
    return out.reshape(shape + (2, 2))


def torus_chord(o, d, center, major, minor, rotation=None):
    """Chord of a ring torus around the local z axis (``rotation[:, 2]`` in the world).

    Rays may enter and leave twice; the lengths of both intervals are summed.
    """
    intervals = torus_intervals(o, d, center, major, minor, rotation)
    return clip_interval(intervals[..., 0], intervals[..., 1]).sum(axis=-1)


def torus_tube_distance(points, center, major, rotation=None):
    """Distance of world points (..., 3) from the torus core circle of radius ``major``."""
    p = np.asarray(points, dtype=np.float64) - np.asarray(center, dtype=np.float64)
    if rotation is not None:
        p = p @ np.asarray(rotation, dtype=np.float64)
    return np.hypot(np.hypot(p[..., 0], p[..., 1]) - major, p[..., 2])


def pixel_rays(matrix, width: int, height: int, pixels=None):
    """Origins and unit directions of the pixel rays of one view.

    Shapes (H, W, 3), or (n, 3) for an (n, 2) array of (i, j) ``pixels``.
    """
    directions = ray_directions(matrix, width, height)
    if pixels is not None:
        pixels = np.asarray(pixels, dtype=np.int64)
        directions = directions[pixels[:, 1], pixels[:, 0]]
    origins = np.broadcast_to(source_position(matrix), directions.shape).copy()
    return origins, directions


def circular_geometry(detector=(64, 48), pixel_size=(2.0, 2.0), sid=800.0, sdd=1200.0, views=1, **extra):
    """A circular geometry dict (``start_angle``, ``arc``, ``principal_point_offset`` via ``extra``)."""
    geometry = {
        "type": "circular",
        "detector": list(detector),
        "pixel_size": list(pixel_size),
        "sid": float(sid),
        "sdd": float(sdd),
        "views": int(views),
    }
    geometry.update(extra)
    return geometry


def matrices_geometry(matrices, detector, pixel_size=(1.0, 1.0), times=None):
    geometry = {
        "type": "matrices",
        "detector": list(detector),
        "pixel_size": list(pixel_size),
        "matrices": np.asarray(matrices, dtype=np.float64).reshape(-1, 3, 4).tolist(),
    }
    if times is not None:
        geometry["times"] = [float(x) for x in times]
    return geometry


CUBE_VERTICES = [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]]
CUBE_TRIANGLES = [
    [0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
    [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7],
]  # the corners of [-1, 1]^3, outward


def cube_scene_dict(geometry, i0: float | None = None) -> dict:
    """A scene dict of one water cube "cube", 40 mm across at the origin, written as by hand
    (no "type" or "priority": the defaults apply); ``geometry``: a geometry dict."""
    data = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "materials": {"water": {"mu": 0.01929}},
        "objects": [
            {
                "name": "cube",
                "material": "water",
                "vertices": [[20.0 * c for c in v] for v in CUBE_VERTICES],
                "triangles": [list(t) for t in CUBE_TRIANGLES],
            }
        ],
        "geometry": dict(geometry),
    }
    if i0 is not None:
        data["i0"] = float(i0)
    return data


def scene_dict(objects, materials, geometry, i0: float | None = None) -> dict:
    """A scene dict for ``load_scene``.

    ``objects``: iterable of (name, material, priority, vertices, triangles);
    ``materials``: {name: mu} or {name: {"mu": mu}}; ``geometry``: a geometry dict.
    """
    data = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "materials": {
            name: (dict(spec) if isinstance(spec, dict) else {"mu": float(spec)}) for name, spec in materials.items()
        },
        "objects": [
            {
                "name": name,
                "type": "mesh",
                "material": material,
                "priority": int(priority),
                "vertices": np.asarray(vertices, dtype=np.float64).tolist(),
                "triangles": np.asarray(triangles, dtype=np.int64).tolist(),
            }
            for name, material, priority, vertices, triangles in objects
        ],
        "geometry": dict(geometry),
    }
    if i0 is not None:
        data["i0"] = float(i0)
    return data
