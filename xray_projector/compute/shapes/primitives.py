"""Closed, outward-oriented triangle meshes of simple solids (float64).

Used by tests and sample scenes. Every generator returns
``(vertices (N, 3) float64 mm, triangles (M, 3) int64)``; the meshes are
closed (every directed edge has its reverse twin), have no zero-area
triangles, and are wound so that ``compute.shapes.mesh.signed_volume`` is positive
(outward normals by the right-hand rule).

Curved solids are *inscribed*: every vertex lies exactly (up to rounding) on
the analytic surface, so the tessellation error is a sagitta, which tests
use to bound the difference between mesh and analytic chords.

Transforms: ``rotation`` arguments are 3x3 matrices whose columns are the
images of the local x, y, z axes; a point ``p`` of the local solid lands at
``center + rotation @ p``. A matrix with negative determinant (a reflection)
is allowed: the winding is reversed so the mesh stays outward.
"""

from __future__ import annotations

import math

import numpy as np

from ..checks import finite_number, whole_number

__all__ = [
    "box",
    "ellipsoid",
    "icosphere",
    "rotation_about",
    "torus",
    "uv_sphere",
]


def _vector3(value, label: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64).reshape(-1)
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{label} must be 3 finite numbers, found {value!r}")
    return array


def _linear(matrix, label: str) -> np.ndarray:
    array = np.asarray(matrix, dtype=np.float64)
    if array.shape != (3, 3) or not np.all(np.isfinite(array)):
        raise ValueError(f"{label} must be a finite 3x3 matrix")
    scale = np.abs(array).max()
    if scale == 0 or abs(np.linalg.det(array)) < 1e-12 * scale**3:
        raise ValueError(f"{label} is singular")
    return array


def _place(vertices: np.ndarray, triangles: np.ndarray, center: np.ndarray, linear: np.ndarray | None):
    """Map local vertices through ``center + linear @ p``; keep the mesh outward."""
    if linear is not None:
        vertices = vertices @ linear.T
        if np.linalg.det(linear) < 0:
            triangles = triangles[:, ::-1]
    vertices = vertices + center
    return np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(triangles, dtype=np.int64)


def rotation_about(axis, angle_degrees: float) -> np.ndarray:
    """Right-handed rotation by ``angle_degrees`` about ``axis`` (3x3, float64)."""
    axis = _vector3(axis, "axis")
    length = np.linalg.norm(axis)
    if length == 0:
        raise ValueError("axis must not be the zero vector")
    x, y, z = axis / length
    angle = math.radians(float(angle_degrees))
    c, s = math.cos(angle), math.sin(angle)
    t = 1.0 - c
    return np.array(
        [
            [c + x * x * t, x * y * t - z * s, x * z * t + y * s],
            [y * x * t + z * s, c + y * y * t, y * z * t - x * s],
            [z * x * t - y * s, z * y * t + x * s, c + z * z * t],
        ]
    )


def _unit_uv_sphere(n_theta: int, n_phi: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit sphere: ``n_theta`` latitude bands, ``n_phi`` longitude sectors."""
    theta = np.pi * np.arange(1, n_theta) / n_theta  # ring polar angles, poles excluded
    phi = 2.0 * np.pi * np.arange(n_phi) / n_phi
    sin_t, cos_t = np.sin(theta)[:, None], np.cos(theta)[:, None]
    rings = np.stack(
        [sin_t * np.cos(phi)[None, :], sin_t * np.sin(phi)[None, :], np.broadcast_to(cos_t, (n_theta - 1, n_phi))],
        axis=-1,
    ).reshape(-1, 3)
    north = 0
    south = 1 + rings.shape[0]
    vertices = np.vstack([[0.0, 0.0, 1.0], rings, [0.0, 0.0, -1.0]])

    m = np.arange(n_phi)
    m_next = (m + 1) % n_phi

    def ring(k, col):  # vertex index of ring k (0-based), column col
        return 1 + k * n_phi + col

    faces = [np.stack([np.full(n_phi, north), ring(0, m), ring(0, m_next)], axis=1)]
    for k in range(n_theta - 2):
        a, b = ring(k, m), ring(k + 1, m)
        c, d = ring(k + 1, m_next), ring(k, m_next)
        # tangent e_theta (southwards) x e_phi (eastwards) is the outward normal
        faces.append(np.stack([a, b, c], axis=1))
        faces.append(np.stack([a, c, d], axis=1))
    last = n_theta - 2
    faces.append(np.stack([ring(last, m), np.full(n_phi, south), ring(last, m_next)], axis=1))
    return vertices, np.concatenate(faces).astype(np.int64)


def uv_sphere(center=(0.0, 0.0, 0.0), radius: float = 1.0, n_theta: int = 16, n_phi: int = 32):
    """Latitude-longitude sphere with single-vertex poles on the local z axis.

    ``n_theta`` latitude bands (>= 2) from pole to pole and ``n_phi`` sectors
    (>= 3) around; ``2 * n_phi * (n_theta - 1)`` triangles. The mesh is
    convex and inscribed; every quad of a band is planar.
    """
    center = _vector3(center, "center")
    radius = finite_number(radius, "radius", positive=True, error=ValueError)
    n_theta = whole_number(n_theta, "n_theta", minimum=2, error=ValueError)
    n_phi = whole_number(n_phi, "n_phi", minimum=3, error=ValueError)
    vertices, triangles = _unit_uv_sphere(n_theta, n_phi)
    return _place(vertices * radius, triangles, center, None)


def _unit_icosahedron() -> tuple[np.ndarray, np.ndarray]:
    golden = (1.0 + math.sqrt(5.0)) / 2.0
    points = []
    for a in (-1.0, 1.0):
        for b in (-golden, golden):
            points += [(0.0, a, b), (a, b, 0.0), (b, 0.0, a)]
    vertices = np.array(points)
    vertices /= np.linalg.norm(vertices, axis=1, keepdims=True)
    # The faces are the triples of mutually adjacent vertices (edge = shortest distance).
    dist = np.linalg.norm(vertices[:, None] - vertices[None, :], axis=-1)
    edge = dist[dist > 0].min()
    adjacent = np.abs(dist - edge) < 1e-9
    faces = []
    for i in range(12):
        for j in range(i + 1, 12):
            if not adjacent[i, j]:
                continue
            for k in range(j + 1, 12):
                if adjacent[i, k] and adjacent[j, k]:
                    normal = np.cross(vertices[j] - vertices[i], vertices[k] - vertices[i])
                    faces.append((i, j, k) if normal @ vertices[i] > 0 else (i, k, j))
    triangles = np.array(faces, dtype=np.int64)
    assert len(triangles) == 20
    return vertices, triangles


def _subdivide(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split every triangle in four at its edge midpoints, pushed onto the unit sphere."""
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    keys = np.sort(edges, axis=1)
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    mid = vertices[unique[:, 0]] + vertices[unique[:, 1]]
    mid /= np.linalg.norm(mid, axis=1, keepdims=True)
    new_vertices = np.vstack([vertices, mid])
    m = len(triangles)
    ab, bc, ca = (len(vertices) + inverse[k * m : (k + 1) * m] for k in range(3))
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    new_triangles = np.concatenate(
        [np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]
    )
    return new_vertices, new_triangles


def icosphere(center=(0.0, 0.0, 0.0), radius: float = 1.0, subdivisions: int = 3):
    """Geodesic sphere: an icosahedron split ``subdivisions`` times (20 * 4**s triangles)."""
    center = _vector3(center, "center")
    radius = finite_number(radius, "radius", positive=True, error=ValueError)
    subdivisions = whole_number(subdivisions, "subdivisions", minimum=0, error=ValueError)
    vertices, triangles = _unit_icosahedron()
    for _ in range(subdivisions):
        vertices, triangles = _subdivide(vertices, triangles)
    return _place(vertices * radius, triangles, center, None)


def ellipsoid(
    center=(0.0, 0.0, 0.0),
    radii=(1.0, 1.0, 1.0),
    rotation=None,
    n_theta: int = 16,
    n_phi: int = 32,
    subdivisions: int | None = None,
):
    """Ellipsoid ``{center + rotation @ diag(radii) @ s : |s| <= 1}``.

    The unit sphere is a UV sphere (``n_theta``, ``n_phi``) or, when
    ``subdivisions`` is given, an icosphere. ``rotation`` columns are the
    principal axes (identity when None).
    """
    center = _vector3(center, "center")
    radii = _vector3(radii, "radii")
    for k, r in enumerate(radii):
        finite_number(r, f"radii[{k}]", positive=True, error=ValueError)
    linear = np.diag(radii) if rotation is None else _linear(rotation, "rotation") @ np.diag(radii)
    if subdivisions is None:
        n_theta = whole_number(n_theta, "n_theta", minimum=2, error=ValueError)
        vertices, triangles = _unit_uv_sphere(n_theta, whole_number(n_phi, "n_phi", minimum=3, error=ValueError))
    else:
        vertices, triangles = icosphere((0, 0, 0), 1.0, subdivisions)
    return _place(vertices, triangles, center, linear)


def torus(
    center=(0.0, 0.0, 0.0),
    major: float = 2.0,
    minor: float = 0.5,
    n_major: int = 48,
    n_minor: int = 24,
    rotation=None,
):
    """Ring torus around the local z axis: tube radius ``minor`` at distance ``major``.

    ``n_major`` segments around the axis, ``n_minor`` around the tube;
    ``2 * n_major * n_minor`` triangles, all vertices on the surface.
    ``rotation`` (3x3) turns the local z axis into ``rotation[:, 2]``.
    """
    center = _vector3(center, "center")
    major = finite_number(major, "major", positive=True, error=ValueError)
    minor = finite_number(minor, "minor", positive=True, error=ValueError)
    if not minor < major:
        raise ValueError(f"a ring torus needs minor < major, found minor={minor}, major={major}")
    n_major = whole_number(n_major, "n_major", minimum=3, error=ValueError)
    n_minor = whole_number(n_minor, "n_minor", minimum=3, error=ValueError)
    linear = None if rotation is None else _linear(rotation, "rotation")
    u = 2.0 * np.pi * np.arange(n_major) / n_major
    v = 2.0 * np.pi * np.arange(n_minor) / n_minor
    rho = major + minor * np.cos(v)  # (n_minor,)
    vertices = np.stack(
        [
            np.cos(u)[:, None] * rho[None, :],
            np.sin(u)[:, None] * rho[None, :],
            np.broadcast_to(minor * np.sin(v)[None, :], (n_major, n_minor)),
        ],
        axis=-1,
    ).reshape(-1, 3)
    a_idx, b_idx = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    a_idx, b_idx = a_idx.ravel(), b_idx.ravel()

    def index(a, b):
        return (a % n_major) * n_minor + (b % n_minor)

    p00 = index(a_idx, b_idx)
    p10 = index(a_idx + 1, b_idx)
    p11 = index(a_idx + 1, b_idx + 1)
    p01 = index(a_idx, b_idx + 1)
    # e_u (around the axis) x e_v (around the tube) is the outward normal
    triangles = np.concatenate([np.stack([p00, p10, p11], axis=1), np.stack([p00, p11, p01], axis=1)])
    return _place(vertices, triangles, center, linear)


def box(min_corner=(-1.0, -1.0, -1.0), max_corner=(1.0, 1.0, 1.0)):
    """Axis-aligned box: 8 vertices, 12 triangles."""
    lo = _vector3(min_corner, "min_corner")
    hi = _vector3(max_corner, "max_corner")
    if not np.all(hi > lo):
        raise ValueError(f"max_corner must exceed min_corner on every axis, found {lo.tolist()} and {hi.tolist()}")
    # vertex index = x_bit + 2*y_bit + 4*z_bit
    bits = np.array([[(n >> k) & 1 for k in range(3)] for n in range(8)], dtype=bool)
    vertices = np.where(bits, hi, lo)
    quads = [  # each listed counter-clockwise seen from outside
        (0, 2, 3, 1),  # z = lo
        (4, 5, 7, 6),  # z = hi
        (0, 1, 5, 4),  # y = lo
        (2, 6, 7, 3),  # y = hi
        (0, 4, 6, 2),  # x = lo
        (1, 3, 7, 5),  # x = hi
    ]
    triangles = []
    for a, b, c, d in quads:
        triangles += [(a, b, c), (a, c, d)]
    return _place(vertices, np.array(triangles, dtype=np.int64), np.zeros(3), None)
