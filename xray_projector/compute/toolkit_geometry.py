"""Geometries of other toolkits and scanners as our projection matrices (compute/geometry.py's
conventions): ASTRA ``cone_vec`` rows and RTK ``ThreeDCircularProjectionGeometry`` XML files.

ASTRA ``cone_vec``: one row of 12 numbers per view, the source ``s``, the detector centre ``d``
and the world vectors ``u`` (one column to the next) and ``v`` (one row to the next). Pixel
``(i, j)`` of a ``W x H`` detector has its centre at ``d + (i - (W-1)/2) u + (j - (H-1)/2) v``
(ASTRA's layout; our row 0 is ASTRA's detector row 0).

RTK: the frame ``TO_RTK`` maps ours to RTK's, RTK (x, y, z) = ours (x, z, -y), so RTK's rotation
axis y is our z. A projection's RTK matrix maps RTK world points to detector coordinates in mm;
the projection image's origin (the mm position of its pixel (0, 0)) and spacing turn those into
pixels, and RTK's rows run along its +y (our +z), so its row 0 is our last row: the projections
of a geometry read from RTK are ours with rows reversed, as ``fdk.rtk_projections`` makes them.
"""

from __future__ import annotations

import copy
import math
import threading
import xml.etree.ElementTree as ElementTree
from collections import OrderedDict
from pathlib import Path

import numpy as np

from .checks import load_npy
from .errors import SceneError
from .geometry import source_position

# Ours maps to RTK's fixed frame by the proper rotation (x, y, z) -> (x, z, -y).
TO_RTK = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

CONE_VEC_COLUMNS = 12

# --------------------------------------------------------------------------- files read once while unchanged

# A render asks for its geometry file several times (the add-on's view count, matrices and angles,
# its placement check, then load_scene), and a file of thousands of views is slow to parse: each
# file is parsed once while its path, inode (a file replaced by renaming), modification time and
# size stay the same. A few entries cover a user switching between files.
_PARSED_FILES: OrderedDict = OrderedDict()
_PARSED_FILES_KEPT = 4
_PARSED_FILES_LOCK = threading.Lock()


def _parsed_while_unchanged(parse, path: Path, label: str):
    """``parse(path, label)``, or a copy of what it gave for the same file unchanged since; errors
    are never kept, so a bad file is refused every time."""
    try:
        status = path.stat()
    except OSError:
        return parse(path, label)  # the parser's own error names the field
    key = (parse, str(path.resolve()), status.st_ino, status.st_mtime_ns, status.st_size)
    with _PARSED_FILES_LOCK:
        parsed = _PARSED_FILES.get(key)
        if parsed is not None:
            _PARSED_FILES.move_to_end(key)
    if parsed is None:
        parsed = parse(path, label)
        with _PARSED_FILES_LOCK:
            _PARSED_FILES[key] = parsed
            while len(_PARSED_FILES) > _PARSED_FILES_KEPT:
                _PARSED_FILES.popitem(last=False)
    return copy.deepcopy(parsed)  # callers may change what they get; the kept one stays as read


# --------------------------------------------------------------------------- ASTRA cone_vec


def cone_vec_matrices(vectors: np.ndarray, detector: tuple[int, int], where: str) -> np.ndarray:
    """(V, 3, 4) matrices of ASTRA ``cone_vec`` rows (V, 12) for a ``W x H`` detector.

    The world point of pixel ``(i, j, 1)`` relative to the source is ``B (i, j, 1)`` with
    ``B = [u, v, corner - s]`` (``corner`` the centre of pixel (0, 0)), so a point ``X`` lands on
    that pixel where ``B^-1 (X - s)`` is proportional to it: ``P = [B^-1 | -B^-1 s]``, with
    ``w > 0`` on the detector's side of the source.
    """
    width, height = detector
    matrices = []
    for view, row in enumerate(np.asarray(vectors, dtype=np.float64).reshape(-1, CONE_VEC_COLUMNS)):
        source, centre, u, v = row[0:3], row[3:6], row[6:9], row[9:12]
        corner = centre - (width - 1) / 2.0 * u - (height - 1) / 2.0 * v
        basis = np.stack([u, v, corner - source], axis=1)
        scale = max(np.linalg.norm(u), np.linalg.norm(v), np.linalg.norm(corner - source))
        if scale == 0.0 or abs(np.linalg.det(basis)) <= 1e-12 * scale**3:
            raise SceneError(f"{where}: view {view}: u and v are parallel or zero, or the detector plane passes "
                             "through the source")
        inverse = np.linalg.inv(basis)
        matrices.append(np.hstack([inverse, (-inverse @ source)[:, None]]))
    return np.array(matrices).reshape(-1, 3, 4)


def cone_vec_rows(matrices: np.ndarray, detector: tuple[int, int], pixel_size) -> np.ndarray:
    """ASTRA ``cone_vec`` rows (V, 12), mm, of our matrices: the inverse of ``cone_vec_matrices``.

    ``P`` fixes each pixel's ray, not where the detector plane lies along the rays: with
    ``B = t M^-1`` (``t > 0``, so ``w = t`` on the detector) the plane is placed where ``|u|``
    is ``pixel_size[0]``.
    """
    width, height = detector
    matrices = np.asarray(matrices, dtype=np.float64).reshape(-1, 3, 4)
    rows = []
    # One call inverts every view's matrix: a 3x3 inverse costs its call (about 0.1 ms each on
    # the 2-core host), and each is the same LAPACK solve as alone.
    for matrix, inverse in zip(matrices, np.linalg.inv(matrices[:, :, :3])):
        basis = inverse * (pixel_size[0] / np.linalg.norm(inverse[:, 0]))
        source = source_position(matrix)
        centre = source + basis @ np.array([(width - 1) / 2.0, (height - 1) / 2.0, 1.0])
        rows.append(np.concatenate([source, centre, basis[:, 0], basis[:, 1]]))
    return np.array(rows).reshape(-1, CONE_VEC_COLUMNS)


def check_cone_vec_pixel_size(vectors: np.ndarray, pixel_size, where: str, tolerance: float = 1e-6) -> None:
    """Raise naming the first view whose ``|u|``, ``|v|`` differ from ``pixel_size`` (mm): the
    metadata, focal spot and heel effect place the detector by that pixel size."""
    lengths = np.linalg.norm(np.asarray(vectors).reshape(-1, 4, 3)[:, 2:], axis=2)  # (V, 2)
    bad = np.flatnonzero(np.any(np.abs(lengths - np.asarray(pixel_size)) > tolerance * np.asarray(pixel_size), axis=1))
    if bad.size:
        k = int(bad[0])
        raise SceneError(f"{where}: view {k}: |u| and |v| are {lengths[k, 0]:.9g} and {lengths[k, 1]:.9g} mm, "
                         f"but pixel_size is {list(pixel_size)}; they must agree")


def read_vector_table(path: Path, label: str) -> np.ndarray:
    """The rows of a .npy file or of a whitespace- or comma-separated text file (ASTRA
    ``cone_vec`` arrays as saved by ``numpy.save`` or ``numpy.savetxt``; ``#`` starts a comment),
    parsed once while the file is unchanged."""
    return _parsed_while_unchanged(_vector_table_from_file, path, label)


def _vector_table_from_file(path: Path, label: str) -> np.ndarray:
    if path.suffix.lower() == ".npy":
        return load_npy(path, label)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SceneError(f"{label}: cannot read {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise SceneError(f"{label}: {path.name} is neither a .npy file nor UTF-8 text") from None
    table = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].replace(",", " ").split()
        if line:
            try:
                table.append([float(x) for x in line])
            except ValueError:
                raise SceneError(f"{label}: {path.name} line {number} holds something other than numbers") from None
    if not table:
        raise SceneError(f"{label}: {path.name} holds no rows of numbers")
    if len({len(row) for row in table}) > 1:
        raise SceneError(f"{label}: {path.name} has rows of different lengths")
    return np.array(table, dtype=np.float64)


# --------------------------------------------------------------------------- RTK XML

# per-projection parameters of RTK's XML, in the order of ThreeDCircularProjectionGeometry.AddProjection
RTK_PARAMETERS = ("SourceToIsocenterDistance", "SourceToDetectorDistance", "GantryAngle", "ProjectionOffsetX",
                  "ProjectionOffsetY", "OutOfPlaneAngle", "InPlaneAngle", "SourceOffsetX", "SourceOffsetY")
RTK_DEFAULTS = {"ProjectionOffsetX": 0.0, "ProjectionOffsetY": 0.0, "OutOfPlaneAngle": 0.0, "InPlaneAngle": 0.0,
                "SourceOffsetX": 0.0, "SourceOffsetY": 0.0}


def read_rtk_xml(path: Path, label: str) -> list[dict]:
    """Every projection of an RTK geometry file: its parameters (top-level values apply to every
    projection that does not give its own) and its ``Matrix`` if written (else None); parsed once
    while the file is unchanged."""
    return _parsed_while_unchanged(_rtk_projections_from_file, path, label)


def _rtk_projections_from_file(path: Path, label: str) -> list[dict]:
    try:
        root = ElementTree.parse(path).getroot()
    except OSError as exc:
        raise SceneError(f"{label}: cannot read {path}: {exc.strerror or exc}") from None
    except ElementTree.ParseError as exc:
        raise SceneError(f"{label}: {path.name} is not an XML file: {exc}") from None
    if root.tag != "RTKThreeDCircularGeometry":
        raise SceneError(f"{label}: {path.name} is not an RTK geometry (its root is <{root.tag}>, not "
                         "<RTKThreeDCircularGeometry>)")
    _refuse_cylindrical(root, label)
    shared = _rtk_values(root, {}, f"{label}: {path.name}")
    projections = []
    for k, element in enumerate(root.findall("Projection")):
        where = f"{label}: {path.name} projection {k}"
        _refuse_cylindrical(element, where)
        values = _rtk_values(element, shared, where)
        missing = [name for name in RTK_PARAMETERS if name not in values]
        if missing:
            raise SceneError(f"{where}: missing <{missing[0]}>")
        matrix = element.find("Matrix")
        projections.append({"parameters": values, "matrix": None if matrix is None else
                            _rtk_matrix_text(matrix.text, where)})
    if not projections:
        raise SceneError(f"{label}: {path.name} holds no <Projection>")
    return projections


def _refuse_cylindrical(element, where: str) -> None:
    radius = element.find("RadiusCylindricalDetector")
    if radius is not None and _rtk_number(radius.text, where, "RadiusCylindricalDetector") != 0.0:
        raise SceneError(f"{where}: a cylindrical detector (RadiusCylindricalDetector) is not supported; "
                         "only flat detectors")


def _rtk_values(element, shared: dict, where: str) -> dict:
    values = {**RTK_DEFAULTS, **shared}
    for name in RTK_PARAMETERS:
        child = element.find(name)
        if child is not None:
            values[name] = _rtk_number(child.text, where, name)
    return values


def _rtk_number(text, where: str, name: str) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise SceneError(f"{where}: <{name}> must be a number, found {text!r}") from None
    if not math.isfinite(value):
        raise SceneError(f"{where}: <{name}> must be finite, found {text!r}")
    return value


def _rtk_matrix_text(text, where: str) -> np.ndarray:
    try:
        matrix = np.array([float(x) for x in (text or "").split()], dtype=np.float64)
    except ValueError:
        raise SceneError(f"{where}: <Matrix> must hold 12 numbers") from None
    if matrix.size != 12 or not np.all(np.isfinite(matrix)):
        raise SceneError(f"{where}: <Matrix> must hold 12 finite numbers, found {matrix.size}")
    return matrix.reshape(3, 4)


def rtk_projection_matrix(parameters: dict) -> np.ndarray:
    """RTK's 3x4 matrix of one projection (RTK world to detector mm), as RTK builds it:
    ``T(so - po) Mag(-sdd, -sid) T(-so) Rz(-in_plane) Rx(-out_of_plane) Ry(-gantry)``
    (ITK's Euler3DTransform order), angles in degrees."""
    p = parameters
    sid, sdd = p["SourceToIsocenterDistance"], p["SourceToDetectorDistance"]
    gantry, out_of_plane, in_plane = (math.radians(p[name]) for name in ("GantryAngle", "OutOfPlaneAngle",
                                                                          "InPlaneAngle"))
    source_x, source_y = p["SourceOffsetX"], p["SourceOffsetY"]
    rotation = np.eye(4)
    rotation[:3, :3] = _rotation(2, -in_plane) @ _rotation(0, -out_of_plane) @ _rotation(1, -gantry)
    source_shift = np.eye(4)
    source_shift[:2, 3] = (-source_x, -source_y)
    magnify = np.array([[-sdd, 0.0, 0.0, 0.0], [0.0, -sdd, 0.0, 0.0], [0.0, 0.0, 1.0, -sid]])
    detector_shift = np.array([[1.0, 0.0, source_x - p["ProjectionOffsetX"]],
                               [0.0, 1.0, source_y - p["ProjectionOffsetY"]], [0.0, 0.0, 1.0]])
    return detector_shift @ magnify @ source_shift @ rotation


def _rotation(axis: int, angle: float) -> np.ndarray:
    """The right-handed rotation by ``angle`` (radians) about coordinate axis ``axis``."""
    c, s = math.cos(angle), math.sin(angle)
    first, second = [(1, 2), (2, 0), (0, 1)][axis]
    rotation = np.eye(3)
    rotation[first, first] = rotation[second, second] = c
    rotation[first, second], rotation[second, first] = -s, s
    return rotation


def rtk_to_pixel_matrix(rtk_matrix: np.ndarray, detector: tuple[int, int], pixel_size, origin) -> np.ndarray:
    """Our matrix of an RTK one: our world into RTK's (``TO_RTK``), detector mm into pixels of
    the RTK projection image (``origin`` the mm position of its pixel (0, 0)), its rows reversed
    into ours, and the sign turned so that ``w > 0`` in front of the source (RTK's third row is
    the negative depth)."""
    height = detector[1]
    du, dv = pixel_size
    to_pixels = np.array([[1.0 / du, 0.0, -origin[0] / du],
                          [0.0, -1.0 / dv, height - 1 + origin[1] / dv], [0.0, 0.0, 1.0]])
    world = np.eye(4)
    world[:3, :3] = TO_RTK
    return -(to_pixels @ rtk_matrix @ world)


def rtk_matrices(path: Path, detector: tuple[int, int], pixel_size, origin,
                 label: str) -> tuple[np.ndarray, np.ndarray]:
    """Our matrices and the gantry angles (degrees) of an RTK geometry file; a written
    ``Matrix`` that disagrees with its projection's parameters is refused naming it."""
    matrices, angles = [], []
    for k, projection in enumerate(read_rtk_xml(path, label)):
        parameters = projection["parameters"]
        if parameters["SourceToDetectorDistance"] == 0.0:
            raise SceneError(f"{label}: {path.name} projection {k}: SourceToDetectorDistance 0 is RTK's parallel "
                             "beam, which is not supported")
        rtk_matrix = rtk_projection_matrix(parameters)
        written = projection["matrix"]
        if written is not None and np.abs(written - rtk_matrix).max() > 1e-6 * np.abs(rtk_matrix).max():
            raise SceneError(f"{label}: {path.name} projection {k}: its <Matrix> disagrees with its parameters")
        matrices.append(rtk_to_pixel_matrix(rtk_matrix, detector, pixel_size, origin))
        angles.append(parameters["GantryAngle"])
    return np.array(matrices), np.array(angles)
