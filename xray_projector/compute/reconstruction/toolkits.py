"""What reconstruction toolkits need to reconstruct our sweeps, from the projection matrices alone
(docs/scene-format.md, "Geometry for reconstruction toolkits"): ASTRA ``cone_vec`` rows, LEAP's
modular-beam parameters, TIGRE's geometry fields per view, CIL's ``AcquisitionGeometry`` (per view, and
for a circular sweep by rotation angles) and, for circular and helical sweeps, RTK's geometry XML.
``toolkit_files`` gives them as file contents; the command line's ``export-geometry`` writes them.
"""

from __future__ import annotations

import io
import json

import numpy as np

from ..errors import SceneError
from ..geometry import cylinder_points, detector_intrinsics
from ..toolkit_geometry import cone_vec_rows
from .fdk import rtk_geometry_xml

ASTRA_FILE = "astra_cone_vec.txt"
ASTRA_CYL_FILE = "astra_cyl_cone_vec.txt"  # cylindrical detectors
LEAP_FILE = "leap_modular_beam.npz"
RTK_FILE = "rtk_geometry.xml"
TIGRE_FILE = "tigre_geometry.json"
CIL_FILE = "cil_geometry.json"


def rectangular_pixel_rows(geometry, toolkit: str) -> tuple[np.ndarray, float, float]:
    """``cone_vec`` rows of every view, and the pixel width and height, for a toolkit that takes
    one pixel size for all views and pixels whose rows and columns are perpendicular (LEAP, TIGRE,
    CIL); ``SceneError`` naming the first view that is not so."""
    rows = cone_vec_rows(geometry.matrices, geometry.detector, geometry.pixel_size)
    width = np.linalg.norm(rows[:, 6:9], axis=1)
    height = np.linalg.norm(rows[:, 9:12], axis=1)
    uneven = np.flatnonzero(np.abs(height - height[0]) > 1e-6 * height[0])
    if uneven.size:
        raise SceneError(f"{toolkit}: view {int(uneven[0])} has pixels {height[uneven[0]]:.9g} mm high, view 0 "
                         f"{height[0]:.9g} mm; {toolkit} takes one pixel height for every view")
    skew = np.abs(np.einsum("vi,vi->v", rows[:, 6:9], rows[:, 9:12])) / (width * height)
    if skew.max() > 1e-6:
        raise SceneError(f"{toolkit}: view {int(np.argmax(skew))}: the detector's rows and columns are not "
                         f"perpendicular, which {toolkit}'s detector must be")
    return rows, float(width[0]), float(height[0])


def leap_modular_beam(geometry) -> dict:
    """The arguments of LEAP's ``set_modularbeam`` (float32, C-contiguous arrays) for our views.

    LEAP's pixel ``(row i, column j)`` lies at ``moduleCenter + (j - (numCols-1)/2) pixelWidth
    colVector + (i - (numRows-1)/2) pixelHeight rowVector``, its projections indexed
    ``[view, row, column]``: our rows and columns in our order, so ``rowVectors`` point down the
    image (our ``v``) and ``colVectors`` along a row (our ``u``).
    """
    rows, width, height = rectangular_pixel_rows(geometry, "LEAP modular beam")

    def vectors(values):
        return np.ascontiguousarray(values, dtype=np.float32)

    return {"numAngles": int(geometry.views), "numRows": int(geometry.height), "numCols": int(geometry.width),
            "pixelHeight": height, "pixelWidth": width,
            "sourcePositions": vectors(rows[:, 0:3]), "moduleCenters": vectors(rows[:, 3:6]),
            "rowVectors": vectors(rows[:, 9:12] / height), "colVectors": vectors(rows[:, 6:9] / width)}


def tigre_geometry(geometry) -> dict:
    """TIGRE's cone-beam geometry fields (Python TIGRE: mm, radians, its [z, y, x] and [v, u]
    orders), one value per view, for a volume centred at our world origin.

    TIGRE (``computeDeltas_Siddon`` and ``eulerZYZ`` of its CUDA projectors) places a view's source
    at ``R (DSO, 0, 0)`` and its pixel (row r, column c) at ``R (DSO - DSD, (c - (nU-1)/2) dU +
    offU, (r - (nV-1)/2) dV + offV)``, ``R = Rz(alpha) Ry(theta) Rz(psi)`` from the view's
    ``angles`` row, then subtracts ``offOrigin``. Here ``R``'s columns are the detector normal
    towards the source, our ``u`` and our ``-v`` (TIGRE's rows run up: its row 0 is our last), its
    local origin is the foot of our world origin on the principal ray, and ``rotDetector``, ``COR``
    are zero. Every view of any trajectory fits; pixels must be rectangular and of one size.
    """
    rows, du, dv = rectangular_pixel_rows(geometry, "TIGRE")
    source, centre = rows[:, 0:3], rows[:, 3:6]
    e_u, e_v = rows[:, 6:9] / du, rows[:, 9:12] / dv
    normal = np.cross(e_v, e_u)  # TIGRE's local +x, from the detector towards the source
    dsd = np.einsum("vi,vi->v", source - centre, normal)
    dso = np.einsum("vi,vi->v", source, normal)
    for values, why in ((dsd, "its pixel axes are mirrored (columns and rows seen from the source turn the other "
                               "way), which TIGRE's detector cannot be"),
                        (dso, "the world origin lies behind the source, where TIGRE cannot put its origin")):
        if np.any(values <= 0.0):
            raise SceneError(f"TIGRE: view {int(np.argmax(values <= 0.0))}: {why}")
    rotations = np.stack([normal, e_u, -e_v], axis=2)
    local_origin = source - dso[:, None] * normal
    to_centre = centre - source
    views = geometry.views
    return {"mode": "cone", "DSD": dsd.tolist(), "DSO": dso.tolist(),
            "nDetector": [geometry.height, geometry.width], "dDetector": [dv, du],
            "sDetector": [geometry.height * dv, geometry.width * du],
            "offOrigin": (-local_origin[:, ::-1]).tolist(),
            "offDetector": np.stack([-np.einsum("vi,vi->v", to_centre, e_v),
                                     np.einsum("vi,vi->v", to_centre, e_u)], axis=1).tolist(),
            "rotDetector": np.zeros((views, 3)).tolist(), "COR": np.zeros(views).tolist(),
            "angles": [zyz_angles(rotation) for rotation in rotations],
            "projections": "stack[:, ::-1, :] (TIGRE's row 0 is the bottom of the image: our rows reversed), "
                           "float32, C-contiguous; the volume is centred at the world origin"}


def zyz_angles(rotation: np.ndarray) -> list[float]:
    """``(alpha, theta, psi)`` in radians with ``rotation = Rz(alpha) Ry(theta) Rz(psi)``."""
    theta = float(np.arccos(np.clip(rotation[2, 2], -1.0, 1.0)))
    if np.hypot(rotation[0, 2], rotation[1, 2]) > 1e-12:
        return [float(np.arctan2(rotation[1, 2], rotation[0, 2])), theta,
                float(np.arctan2(rotation[2, 1], -rotation[2, 0]))]
    if rotation[2, 2] > 0:  # theta = 0: only alpha + psi counts
        return [float(np.arctan2(rotation[1, 0], rotation[0, 0])), 0.0, 0.0]
    return [float(np.arctan2(-rotation[1, 0], -rotation[0, 0])), float(np.pi), 0.0]  # theta = pi


def cil_geometry(geometry) -> dict:
    """CIL's ``AcquisitionGeometry`` of our views (mm): the arguments of ``create_Cone3D_Flex``
    (every view; CIL 25 and later) and, where the views are one system turned about our z axis,
    of ``create_Cone3D`` with ``set_angles``; the panel for ``set_panel``.

    The panel's origin is ``top-left`` with ``detector_direction_y`` our ``-v`` (up), so CIL's
    pixel ``(horizontal h, vertical k)`` lies at ``detector + (h - (W-1)/2) du x - (k - (H-1)/2)
    dv y`` (CIL's ASTRA plugin): our rows and columns in our order. CIL angles turn the object:
    its system at angle ``theta`` is the one given turned by ``-theta`` about the axis, so its
    angles are ours negated.
    """
    rows, du, dv = rectangular_pixel_rows(geometry, "CIL")
    e_u, e_up = rows[:, 6:9] / du, -rows[:, 9:12] / dv
    description = {
        "units": "mm",
        "panel": {"num_pixels": [geometry.width, geometry.height], "pixel_size": [du, dv], "origin": "top-left"},
        "cone3d_flex": {"system": {"source_position_set": rows[:, 0:3].tolist(),
                                   "detector_position_set": rows[:, 3:6].tolist(),
                                   "detector_direction_x_set": e_u.tolist(), "detector_direction_y_set": e_up.tolist(),
                                   "volume_centre_position": [0.0, 0.0, 0.0]},
                        "dimension_labels": ["projection", "vertical", "horizontal"]},
        "projections": "stack as rendered (views, rows, columns), float32",
    }
    system = _turned_about_z(np.concatenate([rows[:, 0:6], e_u, e_up], axis=1), geometry.angles)
    if system is not None:
        description["cone3d"] = {"system": {"source_position": system[0:3], "detector_position": system[3:6],
                                            "detector_direction_x": system[6:9], "detector_direction_y": system[9:12],
                                            "rotation_axis_position": [0.0, 0.0, 0.0],
                                            "rotation_axis_direction": [0.0, 0.0, 1.0]},
                                 "angles": (-np.asarray(geometry.angles, dtype=np.float64)).tolist(),
                                 "angle_unit": "degree", "dimension_labels": ["angle", "vertical", "horizontal"]}
    return description


def _turned_about_z(rows: np.ndarray, angles) -> list[float] | None:
    """The view at angle 0 (12 numbers: two points, two directions) where every view's rows are it
    turned by the view's angle (degrees) about our z axis, else None."""
    if angles is None:
        return None
    turned_back = []
    for row, angle in zip(rows, np.radians(np.asarray(angles, dtype=np.float64))):
        c, s = np.cos(angle), np.sin(angle)
        back = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # Rz(-angle)
        turned_back.append((row.reshape(4, 3) @ back.T).ravel())
    turned_back = np.array(turned_back)
    if np.abs(turned_back - turned_back[0]).max() > 1e-9 * max(1.0, np.abs(rows).max()):
        return None
    return turned_back[0].tolist()


def astra_cone_vec_text(geometry) -> str:
    """ASTRA ``cone_vec`` rows in mm (one view a line, 17 digits: they read back exactly), with
    a header saying how to hand ASTRA the projections."""
    rows = cone_vec_rows(geometry.matrices, geometry.detector, geometry.pixel_size)
    buffer = io.StringIO()
    np.savetxt(buffer, rows, fmt="%.17g", header=(
        f"ASTRA cone_vec, mm, {geometry.views} views of a {geometry.width} x {geometry.height} detector: source, "
        "detector centre, u (column + 1), v (row + 1).\nProjections for ASTRA: stack.transpose(1, 0, 2) "
        "(rows, views, columns), rows in the order rendered; volume geometry in mm."))
    return buffer.getvalue()


def astra_cyl_cone_vec_rows(geometry) -> np.ndarray:
    """ASTRA ``cyl_cone_vec`` rows (V, 13), mm, of a cylindrical sweep: source, the detector's centre
    on the cylinder, ``u`` (the arc of one column, tangent there), ``v`` (one ASTRA row) and the
    radius. ASTRA puts its cylinder's axis at ``d + (u x v) R / (|u| |v|)``, so ``v`` points
    against our rows: ASTRA's row 0 is our last."""
    (du, dv), radius, width, height = geometry.pixel_size, geometry.detector_radius, geometry.width, geometry.height
    rows = []
    for matrix in geometry.matrices:
        frame, intrinsics = detector_intrinsics(matrix, geometry.pixel_size)
        column = (width - 1) / 2.0 - intrinsics[0, 2]  # ASTRA's centre column, from our principal point
        across, depth = cylinder_points(column, du, radius, frame["sdd"])
        gamma = column * du / radius
        centre = (frame["source"] + across * frame["e_u"] + depth * frame["normal"]
                  + ((height - 1) / 2.0 - intrinsics[1, 2]) * dv * frame["e_v"])
        tangent = du * (np.cos(gamma) * frame["e_u"] - np.sin(gamma) * frame["normal"])
        rows.append(np.concatenate([frame["source"], centre, tangent, -dv * frame["e_v"], [radius]]))
    return np.array(rows).reshape(-1, 13)


def astra_cyl_cone_vec_text(geometry) -> str:
    """``astra_cyl_cone_vec_rows`` as text (17 digits), with a header saying how to hand ASTRA the
    projections."""
    buffer = io.StringIO()
    np.savetxt(buffer, astra_cyl_cone_vec_rows(geometry), fmt="%.17g", header=(
        f"ASTRA cyl_cone_vec (ASTRA 2.4+), mm, {geometry.views} views of a {geometry.width} x {geometry.height} "
        "cylindrical detector: source, detector centre, u (column + 1, tangent), v (ASTRA row + 1), radius.\n"
        "Projections for ASTRA: stack[:, ::-1].transpose(1, 0, 2) (rows reversed, views, columns); volume "
        "geometry in mm."))
    return buffer.getvalue()


def _leap_npz(geometry) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **leap_modular_beam(geometry))
    return buffer.getvalue()


def _json_bytes(description: dict) -> bytes:
    # Python's float repr reads back to the same float64, so the numbers are exact
    return (json.dumps(description, indent=1) + "\n").encode("utf-8")


# file name -> its contents of a geometry (SceneError where the toolkit cannot take it)
EXPORTS = {
    ASTRA_FILE: lambda geometry: astra_cone_vec_text(geometry).encode("utf-8"),
    LEAP_FILE: _leap_npz,
    RTK_FILE: lambda geometry: rtk_geometry_xml(geometry).encode("utf-8"),
    TIGRE_FILE: lambda geometry: _json_bytes(tigre_geometry(geometry)),
    CIL_FILE: lambda geometry: _json_bytes(cil_geometry(geometry)),
}


# a cylindrical sweep's exports (the others' files would put its columns on a plane)
CURVED_EXPORTS = {
    ASTRA_CYL_FILE: lambda geometry: astra_cyl_cone_vec_text(geometry).encode("utf-8"),
    RTK_FILE: EXPORTS[RTK_FILE],
}


def toolkit_files(geometry) -> tuple[dict[str, bytes], dict[str, str]]:
    """File name -> contents of every toolkit geometry that fits ``geometry``, and file name ->
    why for those left out (RTK's XML needs a circular or helical sweep; LEAP, TIGRE and CIL perpendicular
    pixel axes of one size; a cylindrical detector gets ASTRA's cyl_cone_vec and RTK's XML only)."""
    files, left_out = {}, {}
    if geometry.cylindrical:
        left_out = {name: f"{name} describes a flat detector; this sweep's detector is cylindrical"
                    for name in EXPORTS if name not in CURVED_EXPORTS}
    for name, export in (CURVED_EXPORTS if geometry.cylindrical else EXPORTS).items():
        try:
            files[name] = export(geometry)
        except SceneError as exc:
            left_out[name] = str(exc)
    return files, left_out
