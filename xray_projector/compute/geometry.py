"""Projection geometry: 3x4 matrices, circular trajectories, rays.

Convention (pinned by tests/test_geometry.py against projections computed by hand):

* A 3x4 matrix ``P`` maps world points ``(x, y, z, 1)`` in millimetres to
  ``(u*w, v*w, w)``; ``w > 0`` in front of the source.
* Pixel column ``i``, row ``j`` of a ``W x H`` detector has its centre at
  ``u = i, v = j`` (0-based); row 0 is the first row of every output array.
* The source is the null vector of ``P``.
* The ray of pixel ``(u, v)`` leaves the source along ``M^-1 (u, v, 1)`` with
  ``M = P[:, :3]``; path lengths are true Euclidean lengths along it.

Circular trajectory: the rotation axis is the world z axis (Blender's up).
At angle 0 the source sits at ``(0, -sid, 0)`` and looks along +y (Blender's
front view); the detector's u axis (columns) is +x and its v axis (rows) is
-z, so row 0 is the top of the image seen from the source. Positive angles
turn source and detector counter-clockwise about +z (right-hand rule).
The principal point is the detector centre ``((W-1)/2, (H-1)/2)`` plus
``principal_point_offset`` in pixels.

Helical trajectory: each view of the circular one with source and detector raised along +z
by the view's ``source_z``.

Cylindrical detector (``detector_shape`` "cylindrical"): the detector is a cylinder of radius
``detector_radius`` whose axis passes through the source along the detector's v axis; column
``i`` lies at the fan angle ``gamma_i = (i - u0) * du / radius`` (``du`` the arc length of a
pixel), rows as on a flat detector. ``matrices`` then hold each view's flat detector tangent to
the cylinder at ``gamma = 0``; ``column_matrices`` gives the tangent plane of every column,
which touches the cylinder along that column's pixel centres, so its rays are the exact rays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import SceneError


DETECTOR_SHAPES = ("flat", "cylindrical")


@dataclass
class Geometry:
    """Every view's projection matrix plus the detector it images onto."""

    matrices: np.ndarray  # (views, 3, 4) float64
    detector: tuple[int, int]  # (W, H) pixels
    pixel_size: tuple[float, float]  # (du, dv) mm
    times: np.ndarray = None  # (views,) scene time of each view
    angles: np.ndarray | None = None  # (views,) degrees, circular trajectories only
    description: dict = field(default_factory=dict)  # the geometry as given, for metadata
    exposure_time: float = 0.0  # scene time units each view integrates over, centred on its time
    exposure_samples: int | None = 1  # sub-frame times the exposure is sampled at (None: not yet chosen, 1)
    detector_shape: str = "flat"  # or "cylindrical" (module docstring)
    detector_radius: float | None = None  # mm, cylindrical detectors only

    def __post_init__(self):
        self.matrices = np.asarray(self.matrices, dtype=np.float64).reshape(-1, 3, 4)
        if self.times is None:
            self.times = np.zeros(len(self.matrices))
        self.times = np.asarray(self.times, dtype=np.float64)

    @property
    def views(self) -> int:
        return len(self.matrices)

    @property
    def width(self) -> int:
        return int(self.detector[0])

    @property
    def height(self) -> int:
        return int(self.detector[1])

    @property
    def cylindrical(self) -> bool:
        return self.detector_shape == "cylindrical"


def column_matrices(matrix: np.ndarray, width: int, pixel_size: tuple[float, float], radius: float) -> np.ndarray:
    """(W, 3, 4): per column of a cylindrical detector, a one-column flat detector whose plane
    holds the column's line of pixel centres, those at ``u = 0`` and the rows as in ``matrix``
    (the flat detector tangent to the cylinder at ``gamma = 0``, the detector's centre).

    The cylinder's axis runs along the detector's v axis at ``radius`` in front of the detector
    centre (through the source when ``radius`` is the source-to-detector distance). Each
    column's plane is perpendicular to the ray towards its line, so it touches the cylinder
    along the line when the axis passes through the source; either way every pixel centre keeps
    its place, the rays are exact, and each pixel belongs to exactly one of these views.
    """
    frame, intrinsics = detector_intrinsics(matrix, pixel_size)
    across, depth = cylinder_points(np.arange(width) - intrinsics[0, 2], pixel_size[0], radius, frame["sdd"])
    distance = np.hypot(across, depth)
    c, s = (depth / distance)[:, None], (across / distance)[:, None]
    e_u = c * frame["e_u"] - s * frame["normal"]
    normal = s * frame["e_u"] + c * frame["normal"]
    rotations = np.stack([e_u, np.broadcast_to(frame["e_v"], e_u.shape), normal], axis=1)  # (W, 3, 3)
    extrinsics = np.concatenate([rotations, -(rotations @ frame["source"])[:, :, None]], axis=2)
    own = np.repeat(intrinsics[None], width, axis=0)
    own[:, :2, :2] *= (distance / frame["sdd"])[:, None, None]  # the line lies at its own distance
    own[:, 0, 2] = 0.0  # the column's pixel centres sit on the principal line u = 0
    return own @ extrinsics


def detector_intrinsics(matrix: np.ndarray, pixel_size: tuple[float, float]) -> tuple[dict, np.ndarray]:
    """``detector_frame`` of ``matrix`` and its intrinsics ``K`` (``M = K R``, ``K[2, 2] = 1``):
    ``K[0, 2]``, ``K[1, 2]`` are the principal point's column and row."""
    frame = detector_frame(matrix, pixel_size)
    axes = np.stack([frame["e_u"], frame["e_v"], frame["normal"]])
    intrinsics = np.asarray(matrix, dtype=np.float64)[:, :3] @ axes.T
    return frame, intrinsics / intrinsics[2, 2]


def cylinder_points(columns, du: float, radius: float, sdd: float) -> tuple[np.ndarray, np.ndarray]:
    """Where a cylindrical detector's columns ``columns`` (from the principal point, in pixels)
    lie, from the source: (across along e_u, depth along the normal) in mm."""
    gammas = np.asarray(columns, dtype=np.float64) * du / radius
    return radius * np.sin(gammas), sdd - radius + radius * np.cos(gammas)


def view_columns(geometry: Geometry, views) -> Geometry:
    """A flat geometry of ``len(views) * W`` one-column views: view ``k``'s column ``i`` is view
    ``k * W + i``, at view ``views[k]``'s time (``column_matrices``)."""
    views = [int(v) for v in views]
    matrices = np.concatenate([column_matrices(geometry.matrices[v], geometry.width, geometry.pixel_size,
                                               geometry.detector_radius) for v in views]) if views else np.zeros((0, 3, 4))
    return Geometry(matrices, (1, geometry.height), geometry.pixel_size, np.repeat(geometry.times[views], geometry.width),
                    description=dict(geometry.description, columns_of_views=views))


def pixel_matrices(geometry: Geometry, view: int) -> list[np.ndarray]:
    """The flat matrices whose pixels make up ``view``'s image, with the columns each covers:
    the view's own matrix for a flat detector, one per column for a cylindrical one."""
    if not geometry.cylindrical:
        return [geometry.matrices[view]]
    return list(column_matrices(geometry.matrices[view], geometry.width, geometry.pixel_size, geometry.detector_radius))


def circular_matrices(
    sid: float,
    sdd: float,
    detector: tuple[int, int],
    pixel_size: tuple[float, float],
    angles_deg: np.ndarray,
    principal_point_offset: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """Projection matrices of a circular source-detector trajectory about +z."""
    width, height = detector
    du, dv = pixel_size
    u0 = (width - 1) / 2.0 + principal_point_offset[0]
    v0 = (height - 1) / 2.0 + principal_point_offset[1]
    intrinsics = np.array([[sdd / du, 0.0, u0], [0.0, sdd / dv, v0], [0.0, 0.0, 1.0]])
    matrices = []
    for angle in np.radians(np.asarray(angles_deg, dtype=np.float64)):
        c, s = np.cos(angle), np.sin(angle)
        source = np.array([sid * s, -sid * c, 0.0])
        e_u = np.array([c, s, 0.0])
        e_v = np.array([0.0, 0.0, -1.0])
        e_w = np.array([-s, c, 0.0])  # from the source towards the isocentre
        rotation = np.stack([e_u, e_v, e_w])
        extrinsics = np.hstack([rotation, (-rotation @ source)[:, None]])
        matrices.append(intrinsics @ extrinsics)
    return np.array(matrices).reshape(-1, 3, 4)


def helical_matrices(
    sid: float,
    sdd: float,
    detector: tuple[int, int],
    pixel_size: tuple[float, float],
    angles_deg: np.ndarray,
    source_z: np.ndarray,
    principal_point_offset: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """Projection matrices of a helix: each view of the circular trajectory with source and
    detector raised by its ``source_z`` (mm) along the rotation axis, ``P_circ T(-z)``."""
    circular = circular_matrices(sid, sdd, detector, pixel_size, angles_deg, principal_point_offset)
    raise_by = np.tile(np.eye(4), (len(circular), 1, 1))
    raise_by[:, 2, 3] = -np.asarray(source_z, dtype=np.float64)
    return circular @ raise_by


def helical_source_z(angles_deg: np.ndarray, start_z: float, table_feed: float) -> np.ndarray:
    """Height (mm) of the source of each view: ``start_z`` at the first, ``table_feed`` more per
    turn travelled, in whichever direction the angles run."""
    angles = np.asarray(angles_deg, dtype=np.float64)
    return start_z + table_feed * np.abs(angles - angles[0]) / 360.0


def circular_angles(views: int, start_angle: float = 0.0, arc: float = 360.0) -> np.ndarray:
    """View angles in degrees: ``views`` steps over ``arc`` from ``start_angle``.

    A full circle does not repeat its first view; a shorter arc includes both ends.
    """
    if views == 1:
        return np.array([float(start_angle)])
    if np.isclose(abs(arc) % 360.0, 0.0) and arc != 0:
        step = arc / views
    else:
        step = arc / (views - 1)
    return start_angle + step * np.arange(views)


def source_position(matrix: np.ndarray) -> np.ndarray:
    """The source: the null vector of ``P``, dehomogenised, in mm."""
    m = np.asarray(matrix, dtype=np.float64)
    return -np.linalg.solve(m[:, :3], m[:, 3])


def orientation_sign(matrix: np.ndarray) -> float:
    """+1 if ``M = P[:, :3]`` keeps handedness, else -1.

    Screen-space winding of a triangle seen from the source flips with it.
    """
    return float(np.sign(np.linalg.det(np.asarray(matrix, dtype=np.float64)[:, :3])))


def ray_directions(matrix: np.ndarray, width: int, height: int) -> np.ndarray:
    """Unit ray directions (H, W, 3) through every pixel centre, float64."""
    m_inv = np.linalg.inv(np.asarray(matrix, dtype=np.float64)[:, :3])
    j, i = np.mgrid[0:height, 0:width]
    pixels = np.stack([i, j, np.ones_like(i)], axis=-1).astype(np.float64)
    d = pixels @ m_inv.T
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def detector_shape_of(geometry: Geometry) -> dict:
    """The detector shape fields of ``geometry``, for geometries derived from it."""
    return {"detector_shape": geometry.detector_shape, "detector_radius": geometry.detector_radius}


def subpixel_geometry(geometry: Geometry, n: int) -> Geometry:
    """The same views on a detector with ``n x n`` sub-pixels per pixel.

    Sub-pixel ``(a, b)`` of pixel ``(i, j)`` has its centre at
    ``u = i + (a + 0.5) / n - 0.5``: the new matrices are ``A @ P`` with
    ``A`` mapping ``u`` to ``n * u + (n - 1) / 2``.
    """
    scale = np.array([[n, 0.0, (n - 1) / 2.0], [0.0, n, (n - 1) / 2.0], [0.0, 0.0, 1.0]])
    return Geometry(
        scale @ geometry.matrices,
        (geometry.width * n, geometry.height * n),
        (geometry.pixel_size[0] / n, geometry.pixel_size[1] / n),
        geometry.times.copy(),
        None if geometry.angles is None else geometry.angles.copy(),
        description=dict(geometry.description, rays_per_pixel=n),
        # on a cylinder the sub-columns then lie at their own fan angles: u0 and radius / du scale alike
        **detector_shape_of(geometry),
    )


def exposure_offsets(geometry: Geometry) -> np.ndarray:
    """Sub-frame time offsets of every view: the midpoints of ``exposure_samples`` equal parts of
    an exposure centred on the view's time (one offset, 0, without an exposure)."""
    n = max(1, int(geometry.exposure_samples or 1))
    return geometry.exposure_time * ((np.arange(n) + 0.5) / n - 0.5)


def time_shifted_geometry(geometry: Geometry, offset: float) -> Geometry:
    """The same views ``offset`` scene time units later (a sub-frame of the exposure)."""
    return Geometry(geometry.matrices, geometry.detector, geometry.pixel_size, geometry.times + offset,
                    None if geometry.angles is None else geometry.angles.copy(),
                    description=dict(geometry.description, time_offset=float(offset)), **detector_shape_of(geometry))


def motion_pixels(objects, geometry: Geometry) -> float:
    """The largest distance in pixels that a vertex of a moving object travels on the detector
    during any view's exposure (from the exposure's start to its end)."""
    half = 0.5 * geometry.exposure_time
    widest = 0.0
    for obj in (o for o in objects if not o.is_static):
        for matrix, time in zip(geometry.matrices, geometry.times):
            (start, _), (end, _) = obj.mesh_at(float(time) - half), obj.mesh_at(float(time) + half)
            if start.shape != end.shape:  # another tessellation: its box corners stand in
                start, end = (box_corners(np.stack([v.min(axis=0), v.max(axis=0)])[None])[0] for v in (start, end))
            pixels = [(h[:, :2] / h[:, 2:]) for h in (np.c_[p, np.ones(len(p))] @ matrix.T for p in (start, end))]
            widest = max(widest, float(np.max(np.linalg.norm(pixels[1] - pixels[0], axis=1))))
    return widest


def principal_axis(matrix: np.ndarray) -> np.ndarray:
    """Unit vector from the source along the principal ray (the direction in which ``w`` grows)."""
    row = np.asarray(matrix, dtype=np.float64)[2, :3]
    return row / np.linalg.norm(row)


def cosine_weights(matrix: np.ndarray, width: int, height: int) -> np.ndarray:
    """cos of the angle between each pixel's ray and the principal ray, (H, W) float64."""
    return ray_directions(matrix, width, height) @ principal_axis(matrix)


def view_cosine_weights(geometry: Geometry, view: int) -> np.ndarray:
    """``cosine_weights`` of a view, (H, W); on a cylindrical detector the cosine of each ray's
    angle to its column's radial direction (the cone angle), the detector facing every column."""
    columns = pixel_matrices(geometry, view)
    width = geometry.width if len(columns) == 1 else 1
    return np.concatenate([cosine_weights(m, width, geometry.height) for m in columns], axis=1)


def beam_falloff(matrix: np.ndarray, width: int, height: int) -> np.ndarray:
    """Photons reaching each pixel relative to the principal point, (H, W): cos^3 of the ray's
    angle to the principal ray, the inverse square of the distance from the source (cos^2)
    times the pixel's area seen from the source (cos) of a flat detector."""
    return cosine_weights(matrix, width, height) ** 3


def view_beam_falloff(geometry: Geometry, view: int) -> np.ndarray:
    """``beam_falloff`` of a view, (H, W); on a cylindrical detector every pixel faces the axis
    at the radius, so only the cone angle counts: cos^3 of the ray's angle to its column's
    radial direction, which is its one-column tangent view's own falloff."""
    return view_cosine_weights(geometry, view) ** 3


def detector_frame(matrix: np.ndarray, pixel_size: tuple[float, float]) -> dict:
    """The physical frame behind ``P``: source, unit detector axes, normal and distance.

    ``M = P[:, :3]`` factors as ``K R`` (RQ decomposition, ``K`` upper triangular
    with a positive diagonal); rows of ``R`` are the directions of increasing
    ``u`` and ``v`` and the principal axis, and ``K[0, 0] = sdd / du``, so the
    detector is the plane at ``sdd`` along the axis. ``P`` alone does not fix
    that distance; the pixel size does.
    """
    m = np.asarray(matrix, dtype=np.float64)
    flip = np.eye(3)[::-1]
    q, r = np.linalg.qr((flip @ m[:, :3]).T)
    k = flip @ r.T @ flip
    rot = flip @ q.T
    signs = np.sign(np.diag(k))
    k, rot = k * signs[None, :], rot * signs[:, None]
    k = k / k[2, 2]
    sdd_u, sdd_v = k[0, 0] * pixel_size[0], k[1, 1] * pixel_size[1]
    axis = principal_axis(m)
    return {"source": source_position(m), "e_u": rot[0], "e_v": rot[1], "normal": axis,
            "sdd": 0.5 * (sdd_u + sdd_v)}


def detector_offsets_mm(geometry: Geometry, axis: int, where: str) -> tuple[np.ndarray, float]:
    """Pixel centres' offsets (mm) from the principal point along detector axis ``axis`` (0: u,
    columns; 1: v, rows) and the source-to-detector distance, which every view must share."""
    frames = [detector_frame(m, geometry.pixel_size) for m in geometry.matrices]
    points = []
    for matrix, frame in zip(geometry.matrices, frames):
        h = matrix @ np.r_[frame["source"] + frame["normal"], 1.0]
        points.append((h[0] / h[2], h[1] / h[2], frame["sdd"]))
    points = np.array(points)
    if np.ptp(points, axis=0).max() > 1e-6 * max(1.0, points[:, 2].max()):
        raise SceneError(f"{where}: the heel effect needs the same principal point and source-to-detector distance "
                         "in every view")
    count = geometry.width if axis == 0 else geometry.height
    return (np.arange(count) - points[0, axis]) * geometry.pixel_size[axis], float(points[0, 2])


def moved_source_matrix(matrix: np.ndarray, pixel_size: tuple[float, float], offset_mm: tuple[float, float]) -> np.ndarray:
    """``P`` for the source moved by ``offset_mm`` along the detector's u and v axes,
    the detector staying where it is (a focal spot sample).

    A point ``X`` seen from the new source ``C'`` lands on the detector plane
    ``n.Y = c`` at ``Y = C' + s (X - C')``; in homogeneous coordinates ``Y``
    is linear in ``X``, ``Y_h = A X_h``, so the new matrix is ``P A``.
    """
    frame = detector_frame(matrix, pixel_size)
    n = frame["normal"]
    moved = frame["source"] + offset_mm[0] * frame["e_u"] + offset_mm[1] * frame["e_v"]
    c = float(n @ frame["source"]) + frame["sdd"]
    a = np.zeros((4, 4))
    a[:3, :3] = np.outer(moved, n) + (c - n @ moved) * np.eye(3)
    a[:3, 3] = -c * moved
    a[3, :3] = n
    a[3, 3] = -(n @ moved)
    moved_matrix = np.asarray(matrix, dtype=np.float64) @ a
    return moved_matrix / np.abs(moved_matrix).max()


def moved_source_geometry(geometry: Geometry, offset_mm: tuple[float, float]) -> Geometry:
    """Every view of ``geometry`` with its source moved by ``offset_mm`` (u, v) in mm."""
    matrices = np.stack([moved_source_matrix(m, geometry.pixel_size, offset_mm) for m in geometry.matrices])
    return Geometry(matrices, geometry.detector, geometry.pixel_size, geometry.times.copy(),
                    None if geometry.angles is None else geometry.angles.copy(),
                    description=dict(geometry.description, source_offset_mm=list(offset_mm)))


# --------------------------------------------------------------------------- checks at load time

# Lengths of a circular trajectory (mm) outside this range make its matrices
# overflow or lose their digits in float64 (a pixel size of 1e-320 makes
# sdd / du infinite, a sid of 1e300 the products of the projector); real
# scanners lie far inside it.
LENGTH_RANGE_MM = (1e-6, 1e9)
MAX_PRINCIPAL_POINT_OFFSET = 1e9  # pixels


def check_circular_values(sid: float, sdd: float, pixel_size, offset, label) -> None:
    """Raise ``SceneError`` naming the circular geometry field (``label(name)``) out of range."""
    low, high = LENGTH_RANGE_MM
    for name, values in (("sid", [sid]), ("sdd", [sdd]), ("pixel_size", list(pixel_size))):
        for value in values:
            if not low <= value <= high:
                raise SceneError(f"{label(name)} must lie between {low:g} and {high:g} mm, found {value:g}")
    if max(abs(x) for x in offset) > MAX_PRINCIPAL_POINT_OFFSET:
        raise SceneError(f"{label('principal_point_offset')} must lie within {MAX_PRINCIPAL_POINT_OFFSET:g} pixels, "
                         f"found {list(offset)}")


# The projector squares ray directions (M^-1 times pixel coordinates) and multiplies matrix
# entries by coordinates: entries of a size outside this range overflow or underflow float64.
MATRIX_SCALE_RANGE = (1e-100, 1e100)


def check_views_finite(matrices: np.ndarray, where: str) -> None:
    """Raise ``SceneError`` for a view whose matrix entries, source or ray directions leave the
    range float64 computes them in."""
    low, high = MATRIX_SCALE_RANGE
    for k, matrix in enumerate(matrices):
        scale = float(np.abs(matrix[:, :3]).max())
        if not low <= scale <= high:
            raise SceneError(f"{where}: view {k}: the matrix's entries are of size {scale:.3g}; scale it (any "
                             f"positive factor gives the same projection) to entries between {low:g} and {high:g}")
        with np.errstate(all="ignore"):
            try:
                derived = np.concatenate([np.linalg.inv(matrix[:, :3]).ravel(), source_position(matrix)])
            except np.linalg.LinAlgError:
                derived = np.array([np.inf])
        if not np.all(np.isfinite(derived)):
            raise SceneError(f"{where}: view {k}: the source position or the ray directions of this matrix "
                             "overflow float64 (is its left 3x3 block singular?)")


def point_box(points: np.ndarray) -> np.ndarray:
    """(2, 3): the smallest and largest coordinates of (N, 3) points, column by column: numpy's
    reduction along the first axis of an (N, 3) array walks it with a stride of three values and
    took 25 times as long (13 ms for a 455,000-triangle scene's vertices, per render)."""
    return np.array([[points[:, axis].min() for axis in range(3)], [points[:, axis].max() for axis in range(3)]],
                    dtype=points.dtype)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(n, 8, 3): the corners of n boxes given as (n, 2, 3) (low, high)."""
    pick = np.array([[(c >> axis) & 1 for axis in range(3)] for c in range(8)])  # (8, 3) of 0/1
    return np.where(pick[None], boxes[:, 1][:, None, :], boxes[:, 0][:, None, :])


def penumbra_px_per_mm(objects, geometry: Geometry) -> tuple[float, float]:
    """The widest edge penumbra on the detector, in pixels along u and v per mm of focal spot.

    An edge at distance ``d`` from the source along the principal axis is blurred by a spot of
    size ``s`` over ``s (sdd - d) / d`` mm of the detector; the nearest point of any object's box
    in any view bounds it. Box corners behind the source plane are left out (the objects
    themselves are in front: ``check_in_front_of_the_source``).
    """
    corners = box_corners(np.array([obj.bounds() for obj in objects], dtype=np.float64)).reshape(-1, 3)
    widest = 0.0
    for matrix in geometry.matrices:
        frame = detector_frame(matrix, geometry.pixel_size)
        depth = (corners - frame["source"]) @ frame["normal"]
        depth = depth[depth > 0]
        if depth.size:
            nearest = float(depth.min())
            widest = max(widest, (frame["sdd"] - nearest) / nearest)
    return widest / geometry.pixel_size[0], widest / geometry.pixel_size[1]


def reaching_behind(w: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Per triangle: some corners behind the source plane (``w <= 0``, one value per vertex),
    some in front. Its projection is unbounded, so the projector cannot draw it."""
    behind = w[triangles] <= 0
    return behind.any(axis=1) & ~behind.all(axis=1)


def find_object_behind_the_source(objects, geometry: Geometry) -> tuple[int, int] | None:
    """The first (object index, view) where an object reaches across the plane through the source
    parallel to the detector, or None.

    An object's box wholly on one side settles a view at once; only where the box crosses the
    plane is the mesh at the view's time checked, triangle by triangle, as the projector would.
    """
    corners = box_corners(np.array([obj.bounds() for obj in objects], dtype=np.float64))
    meshes = {}
    for view, matrix in enumerate(geometry.matrices):
        w = corners @ matrix[2, :3] + matrix[2, 3]  # (objects, 8)
        for k in np.flatnonzero((w > 0).any(axis=1) & (w <= 0).any(axis=1)):
            time = 0.0 if objects[k].is_static else float(geometry.times[view])
            if (k, time) not in meshes:
                meshes[k, time] = objects[k].mesh_at(time)
            vertices, triangles = meshes[k, time]
            if reaching_behind(vertices @ matrix[2, :3] + matrix[2, 3], triangles).any():
                return int(k), view
    return None


def check_in_front_of_the_source(objects, geometry: Geometry, where: str) -> None:
    """Raise ``SceneError`` naming the first object and view where it reaches behind the source."""
    found = find_object_behind_the_source(objects, geometry)
    if found is not None:
        k, view = found
        raise SceneError(f"{where}: view {view}: object {objects[k].name!r} reaches behind the source (it crosses "
                         "the plane through the source parallel to the detector); move it in front of the source")


# A scene wider than this loses the digits of its small parts: the projector keeps vertices
# in float64 relative to the centre of the scene's box, 5e8 mm from its farthest part at
# most, where float64 still resolves 1e-7 mm (below float32 rounding of a 1 mm coordinate).
MAX_SCENE_EXTENT_MM = 1e9


def check_scene_extent(objects, where: str) -> None:
    """Raise ``SceneError`` naming the objects (or the one object) a scene's box spans wider
    than ``MAX_SCENE_EXTENT_MM`` between: a stray vertex far away would flatten the image."""
    boxes = np.array([obj.bounds() for obj in objects], dtype=np.float64)  # (objects, 2, 3)
    low, high = boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)
    axis = int(np.argmax(high - low))
    span = high[axis] - low[axis]
    if span <= MAX_SCENE_EXTENT_MM:
        return
    own = boxes[:, 1, axis] - boxes[:, 0, axis]
    if own.max() > MAX_SCENE_EXTENT_MM:  # one object is too wide by itself: a stray vertex
        between = f"object {objects[int(np.argmax(own))].name!r} spans"
    else:
        first, last = objects[int(np.argmin(boxes[:, 0, axis]))].name, objects[int(np.argmax(boxes[:, 1, axis]))].name
        between = f"objects {first!r} and {last!r} span"
    raise SceneError(f"{where}: {between} {span:.3g} mm along {'xyz'[axis]}; a scene must fit in "
                     f"{MAX_SCENE_EXTENT_MM:g} mm (is a vertex misplaced, or a unit wrong?)")
