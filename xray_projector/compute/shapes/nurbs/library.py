"""Ready-made NURBS shapes: exact quadrics, closed blobs and tubes.

* ``ellipsoid_net``: the exact rational quadratic ellipsoid (order 3 in both
  directions, weights sqrt(2)/2 at the corners). Around (u): Blender's
  cyclic Bezier knots with 8 points, or endpoint + Bezier with 9 points and
  a seam (``cyclic=False``). Pole to pole (v): endpoint + Bezier, 5 points.
  Every point of the surface lies on the quadric to rounding error.
* ``blob_net``: a closed cubic B-spline surface (uniform cyclic around,
  endpoint pole to pole, collapsed pole rows), XCAT-like.
* ``tube_net``: a cubic B-spline tube along a centre line (cyclic around,
  endpoint along, open ends that the tessellation caps).
* ``ellipsoid_chord``: exact path length of rays through an ellipsoid, for
  checking projections in closed form.

Every ``*_net`` returns control points (nu, nv, 4) with the scene fields
(order, knot_mode, cyclic) in ``*_SPEC``.
"""

from __future__ import annotations

import numpy as np

from .basis import Direction, NurbsSurface, TimeModel

__all__ = [
    "ELLIPSOID_SPEC",
    "ELLIPSOID_SEAM_SPEC",
    "BLOB_SPEC",
    "TUBE_SPEC",
    "ellipsoid_net",
    "blob_net",
    "tube_net",
    "surface_from_spec",
    "ellipsoid_chord",
    "rotation_matrix",
]

ELLIPSOID_SPEC = {"order": [3, 3], "knot_mode": ["bezier", "endpoint+bezier"], "cyclic": [True, False]}
ELLIPSOID_SEAM_SPEC = {"order": [3, 3], "knot_mode": ["endpoint+bezier", "endpoint+bezier"], "cyclic": [False, False]}
BLOB_SPEC = {"order": [4, 4], "knot_mode": ["uniform", "endpoint"], "cyclic": [True, False]}
TUBE_SPEC = {"order": [4, 4], "knot_mode": ["uniform", "endpoint"], "cyclic": [True, False]}

_H = np.sqrt(0.5)


def rotation_matrix(angles_deg=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Rotation about x, then y, then z (degrees), as a 3x3 matrix."""
    ax, ay, az = np.radians(np.asarray(angles_deg, dtype=np.float64))
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _transform(net: np.ndarray, center, radii, rotation) -> np.ndarray:
    out = net.copy()
    xyz = net[..., :3] * np.asarray(radii, dtype=np.float64)
    r = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    out[..., :3] = xyz @ r.T + np.asarray(center, dtype=np.float64)
    return out


def ellipsoid_net(center=(0.0, 0.0, 0.0), radii=(1.0, 1.0, 1.0), rotation=None, cyclic: bool = True) -> np.ndarray:
    """Control points (nu, nv, 4) of the exact ellipsoid ``|R^T (x - c) / radii| = 1``.

    With ``cyclic`` (ELLIPSOID_SPEC) u has 8 points: Blender's cyclic Bezier
    order-3 knots start the curve at point 1, so odd points lie on the circle
    (weight 1) and even ones are the corners (weight sqrt(2)/2). Without
    (ELLIPSOID_SEAM_SPEC) u has 9 points, the last repeating the first.
    """
    if cyclic:
        idx = np.arange(8)
        angle = (idx - 1) * np.pi / 4
        corner = idx % 2 == 0
    else:
        idx = np.arange(9)
        angle = idx * np.pi / 4
        corner = idx % 2 == 1
    radius = np.where(corner, np.sqrt(2.0), 1.0)
    cx, cy = radius * np.cos(angle), radius * np.sin(angle)
    wu = np.where(corner, _H, 1.0)
    # meridian from the south pole to the north pole: (r, z, w)
    mer = np.array([[0.0, -1.0, 1.0], [1.0, -1.0, _H], [1.0, 0.0, 1.0], [1.0, 1.0, _H], [0.0, 1.0, 1.0]])
    net = np.zeros((len(idx), 5, 4))
    net[..., 0] = cx[:, None] * mer[None, :, 0]
    net[..., 1] = cy[:, None] * mer[None, :, 0]
    net[..., 2] = mer[None, :, 1]
    net[..., 3] = wu[:, None] * mer[None, :, 2]
    return _transform(net, center, radii, rotation)


def blob_net(
    center=(0.0, 0.0, 0.0),
    radii=(1.0, 1.0, 1.0),
    rotation=None,
    around: int = 10,
    along: int = 8,
    bulge=None,
) -> np.ndarray:
    """A closed, smooth, egg-like cubic surface (BLOB_SPEC).

    Around: ``around`` points, uniform cyclic cubic; pole to pole: ``along``
    points, endpoint cubic, the first and last rows collapsed to the poles.
    ``bulge(theta, phi) -> factor`` optionally scales the radius per point.
    """
    theta = 2 * np.pi * np.arange(around) / around
    phi = np.linspace(-np.pi / 2, np.pi / 2, along)
    # cubic B-spline control polygons shrink the shape; scale by the
    # cyclic cubic's factor (1 + 2 cos(step)) / 3 around and a mild factor along
    grow_u = 3.0 / (2.0 + np.cos(2 * np.pi / around))
    net = np.zeros((around, along, 4))
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    r = np.cos(ph) * grow_u * 1.08
    z = np.sin(ph) * 1.04
    if bulge is not None:
        f = np.asarray(bulge(th, ph), dtype=np.float64)
        r = r * f
        z = z * f
    net[..., 0] = r * np.cos(th)
    net[..., 1] = r * np.sin(th)
    net[..., 2] = z
    net[:, 0, :2] = 0.0
    net[:, -1, :2] = 0.0
    net[..., 3] = 1.0
    return _transform(net, center, radii, rotation)


def tube_net(center_line, radius, around: int = 8) -> np.ndarray:
    """A cubic tube (TUBE_SPEC) around the polyline ``center_line`` (m, 3).

    ``radius`` is a number or one value per centre-line point. The ring of
    control points at each centre-line point is perpendicular to the local
    direction (rotation-minimising frames), enlarged so the cubic surface has
    about the requested radius.
    """
    line = np.asarray(center_line, dtype=np.float64)
    m = len(line)
    radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), (m,))
    tangent = np.gradient(line, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    helper = np.array([0.0, 0.0, 1.0]) if abs(tangent[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    normal = np.cross(tangent[0], helper)
    normal /= np.linalg.norm(normal)
    frames = []
    for k in range(m):
        if k:
            normal = normal - np.dot(normal, tangent[k]) * tangent[k]
            normal /= np.linalg.norm(normal)
        binormal = np.cross(tangent[k], normal)
        frames.append((normal.copy(), binormal))
    grow = 3.0 / (2.0 + np.cos(2 * np.pi / around))
    theta = 2 * np.pi * np.arange(around) / around
    net = np.zeros((around, m, 4))
    for k, (n, b) in enumerate(frames):
        ring = line[k] + grow * radius[k] * (np.cos(theta)[:, None] * n + np.sin(theta)[:, None] * b)
        net[:, k, :3] = ring
    net[..., 3] = 1.0
    return net


def surface_from_spec(control_points, spec: dict, times=None, time_mode="clamp", interpolation="interpolating", name="") -> NurbsSurface:
    """A ``NurbsSurface`` from control points and a *_SPEC dict (or scene-like fields)."""
    from .surface import KNOT_MODES

    cp = np.asarray(control_points, dtype=np.float64)
    if cp.ndim == 3:
        cp = cp[None]
    nu, nv = cp.shape[1:3]
    dirs = []
    for axis, points in enumerate((nu, nv)):
        order = spec["order"][axis]
        cyclic = spec.get("cyclic", [False, False])[axis]
        knots = spec.get("knots_" + "uv"[axis])
        if knots is not None:
            dirs.append(Direction.from_knots(points, order, knots, cyclic))
        else:
            endpoint, bezier = KNOT_MODES[spec["knot_mode"][axis]]
            dirs.append(Direction.from_blender(points, order, endpoint, bezier, cyclic))
    if times is None:
        times = np.arange(cp.shape[0], dtype=np.float64)
    return NurbsSurface(cp, dirs[0], dirs[1], TimeModel(times, time_mode, interpolation), name=name)


def ellipsoid_chord(origins, directions, center, radii, rotation=None) -> np.ndarray:
    """Length (mm) of each ray's path inside the ellipsoid (0 where it misses).

    ``origins`` (..., 3), ``directions`` (..., 3) any non-zero length; rays are
    full lines through the source, fine for sources outside the ellipsoid.
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    r = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    inv = 1.0 / np.asarray(radii, dtype=np.float64)
    lo = ((o - np.asarray(center, dtype=np.float64)) @ r) * inv
    ld = (d @ r) * inv
    a = np.einsum("...c,...c->...", ld, ld)
    b = np.einsum("...c,...c->...", lo, ld)
    c = np.einsum("...c,...c->...", lo, lo) - 1.0
    disc = b * b - a * c
    length = 2.0 * np.sqrt(np.maximum(disc, 0.0)) / a * np.linalg.norm(d, axis=-1)
    return np.where(disc > 0, length, 0.0)
