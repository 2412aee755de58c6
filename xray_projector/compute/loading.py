"""Reading scene files (docs/scene-format.md): ``load_scene`` turns a scene file (or the same
structure as a dict) into a ``Scene``: materials, closed and outward-oriented objects, and the
geometry of every view. Every check happens while reading, once, so later stages can trust
their input; each message names the field or object at fault.

Objects are read by the reader registered for their ``"type"`` (``OBJECT_READERS``); this
module sits above the scene model, the shapes and the physics it reads into.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from .checks import finite_number, pair, require
from .errors import SceneError
from .geometry import Geometry, circular_angles, circular_matrices
from .physics.absorption import detector_from_spec
from .physics.focal_spot import focal_spot_from_spec
from .physics.materials import material_from_spec
from .physics.spectrum import spectrum_from_spec
from .scene.model import DEFAULT_ENERGY_KEV, FORMAT_NAME, FORMAT_VERSION, Imaging, Material, Scene
from .shapes.mesh import read_mesh_object
from .shapes.nurbs.surface import apply_default_tolerance, read_nurbs_object

# "type" of a scene object -> reader(obj, label, base folder, materials) -> scene object
OBJECT_READERS = {"mesh": read_mesh_object, "nurbs_surface": read_nurbs_object}

log = logging.getLogger(__name__)


def load_scene(path_or_dict, base_dir: str | Path | None = None) -> Scene:
    """Read and check a scene file or dict; raise ``SceneError`` naming the fault."""
    if isinstance(path_or_dict, dict):
        data = path_or_dict
        where = "<dict>"
        base = Path(base_dir) if base_dir is not None else Path.cwd()
    else:
        path = Path(path_or_dict)
        where = str(path)
        base = Path(base_dir) if base_dir is not None else path.parent
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise SceneError(f"{where}: cannot read scene file: {exc.strerror or exc}") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SceneError(f"{where}: not valid JSON: {exc.msg} at line {exc.lineno}, column {exc.colno}") from None
    if not isinstance(data, dict):
        raise SceneError(f"{where}: the scene must be a JSON object, not {type(data).__name__}")

    if data.get("format") != FORMAT_NAME:
        raise SceneError(f"{where}: field 'format' must be {FORMAT_NAME!r}, found {data.get('format')!r}")
    version = data.get("version")
    if version != FORMAT_VERSION:
        raise SceneError(f"{where}: field 'version' must be {FORMAT_VERSION}, found {version!r}")

    energy = finite_number(data.get("energy_keV", DEFAULT_ENERGY_KEV), f"{where}: field 'energy_keV'")
    if energy <= 0:
        raise SceneError(f"{where}: field 'energy_keV' must be positive, found {energy}")
    materials = _read_materials(require(data, "materials", where, dict), where, energy, base)
    objects_data = require(data, "objects", where, list)
    if not objects_data:
        raise SceneError(f"{where}: field 'objects' is empty: the scene has nothing to project")
    objects = []
    names = set()
    for index, obj in enumerate(objects_data):
        field_name = f"objects[{index}]"
        if not isinstance(obj, dict):
            raise SceneError(f"{where}: {field_name} must be an object")
        name = obj.get("name", field_name)
        if not isinstance(name, str) or not name:
            raise SceneError(f"{where}: {field_name}.name must be a non-empty string")
        if name in names:
            raise SceneError(f"{where}: object name {name!r} is used twice")
        names.add(name)
        label = f"{where}: object {name!r} ({field_name})"
        kind = obj.get("type", "mesh")
        if not isinstance(kind, str) or kind not in OBJECT_READERS:
            raise SceneError(f"{label}: unknown type {kind!r} (known: {', '.join(OBJECT_READERS)})")
        objects.append(OBJECT_READERS[kind](obj, label, base, materials))

    geometry = read_geometry(require(data, "geometry", where, dict), f"{where}: geometry")
    if geometry.angles is None:  # given as matrices (a circular trajectory's are right by construction)
        orient_views(geometry, objects, f"{where}: geometry")
    i0 = finite_number(data.get("i0", 1.0), f"{where}: field 'i0'")
    if i0 <= 0:
        raise SceneError(f"{where}: field 'i0' must be positive, found {i0}")
    rays = data.get("rays_per_pixel", 1)
    if isinstance(rays, bool) or not isinstance(rays, int) or not 1 <= rays <= 16:
        raise SceneError(f"{where}: field 'rays_per_pixel' must be an integer from 1 to 16, found {rays!r}")
    imaging = _read_imaging(data, where, base)
    focal_spot = focal_spot_from_spec(data.get("focal_spot"), f"{where}: field 'focal_spot'")
    scene = Scene(materials=materials, objects=objects, geometry=geometry, i0=i0, source=where,
                  energy_keV=energy, imaging=imaging, rays_per_pixel=rays, focal_spot=focal_spot)
    if any(obj_data.get("type") == "nurbs_surface" for obj_data in objects_data):
        # Surfaces without their own tolerance get a tenth of a detector pixel at the isocentre.
        apply_default_tolerance(scene)
    return scene


def _read_imaging(data: dict, where: str, base: Path) -> Imaging | None:
    """The optional spectrum, detector and noise fields (docs/physics.md)."""
    if not any(key in data for key in ("spectrum", "detector", "n0", "seed")):
        return None
    spectrum = spectrum_from_spec(data.get("spectrum", data.get("energy_keV", DEFAULT_ENERGY_KEV)), base,
                                  f"{where}: field 'spectrum'")
    try:
        detector = detector_from_spec(data.get("detector"))
    except SceneError as exc:
        raise SceneError(f"{where}: {exc}") from None
    n0 = data.get("n0")
    if n0 is not None:
        n0 = finite_number(n0, f"{where}: field 'n0'")
        if n0 <= 0:
            raise SceneError(f"{where}: field 'n0' (photons per pixel) must be positive, found {n0}")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SceneError(f"{where}: field 'seed' must be a non-negative integer, found {seed!r}")
    return Imaging(spectrum, detector, n0, seed)


def _read_materials(data: dict, where: str, energy_keV: float, base: Path) -> dict[str, Material]:
    """Materials by mu (1/mm) or by composition, database name, iodine
    concentration or table (compute/physics/materials.py), evaluated at ``energy_keV``."""
    materials = {}
    for name, spec in data.items():
        label = f"{where}: material {name!r}"
        if not isinstance(spec, dict):
            raise SceneError(f"{label} must be an object such as {{\"mu\": 0.01929}}")
        if set(spec) & {"composition", "database", "iodine_mg_per_ml", "table"}:
            full = material_from_spec(name, spec, where, base)
            materials[name] = Material(name=name, mu=float(full.mu([energy_keV])[0]), spec=full)
            continue
        if "mu" not in spec:
            raise SceneError(
                f"{label}: needs 'mu' (linear attenuation, 1/mm) or one of 'composition', 'database', "
                f"'iodine_mg_per_ml', 'table' (docs/physics.md)"
            )
        mu = finite_number(spec["mu"], f"{label}: field 'mu'")
        if mu < 0:
            raise SceneError(f"{label}: field 'mu' must not be negative, found {mu}")
        materials[name] = Material(name=name, mu=mu)
    return materials


def orient_views(geometry: Geometry, objects, where: str) -> list[int]:
    """Read a matrix that puts every object wholly behind the source as ``-P``; returns those views.

    ``P`` and ``-P`` are the same projective map (same pixels, same source) but ``-P`` turns
    the sign of ``w``, and the projector draws only what has ``w > 0`` (in front of the source):
    with every corner of every object's box at ``w < 0`` the view would be blank, while ``-P``
    has them all in front. Such a matrix (a calibration's sign, a negative scale) is negated
    in place with a warning naming the view. Views where some object is in front, or reaches
    across the source plane, are kept as given.
    """
    boxes = np.array([obj.bounds() for obj in objects], dtype=np.float64)  # (objects, 2, 3)
    pick = np.array([[(c >> axis) & 1 for axis in range(3)] for c in range(8)])
    corners = np.where(pick[None], boxes[:, 1][:, None, :], boxes[:, 0][:, None, :]).reshape(-1, 3)
    homogeneous = np.concatenate([corners, np.ones((len(corners), 1))], axis=1)
    flipped = []
    for k, matrix in enumerate(geometry.matrices):
        w = homogeneous @ matrix[2]
        if np.all(w < 0):
            geometry.matrices[k] = -matrix
            flipped.append(k)
            log.warning("%s: view %d: every object is behind the source (w < 0) with this matrix; read as -P, "
                        "the same projection with the objects in front (docs/scene-format.md)", where, k)
    return flipped


def read_geometry(data: dict, where: str) -> Geometry:
    kind = data.get("type")
    detector = pair(data.get("detector"), f"{where}: field 'detector'", int)
    if min(detector) < 1:
        raise SceneError(f"{where}: field 'detector' must be positive pixel counts, found {list(detector)}")
    pixel_size = pair(data.get("pixel_size"), f"{where}: field 'pixel_size'")
    if min(pixel_size) <= 0:
        raise SceneError(f"{where}: field 'pixel_size' must be positive (mm), found {list(pixel_size)}")
    if kind == "matrices":
        raw = data.get("matrices")
        try:
            matrices = np.array(raw, dtype=np.float64)
        except (TypeError, ValueError):
            raise SceneError(f"{where}: field 'matrices' must be a list of 3x4 matrices") from None
        if matrices.ndim != 3 or matrices.shape[1:] != (3, 4) or len(matrices) == 0:
            raise SceneError(f"{where}: field 'matrices' must have shape (views, 3, 4), found {matrices.shape}")
        if not np.all(np.isfinite(matrices)):
            raise SceneError(f"{where}: field 'matrices' holds NaN or infinite values")
        for k, m in enumerate(matrices):
            if abs(np.linalg.det(m[:, :3])) < 1e-12 * np.abs(m[:, :3]).max() ** 3:
                raise SceneError(f"{where}: matrix of view {k} is singular (its left 3x3 block has no inverse)")
        angles = None
    elif kind == "circular":
        sid = finite_number(data.get("sid"), f"{where}: field 'sid'")
        sdd = finite_number(data.get("sdd"), f"{where}: field 'sdd'")
        if not 0 < sid < sdd:
            raise SceneError(f"{where}: need 0 < sid < sdd, found sid={sid}, sdd={sdd}")
        views = data.get("views", 1)
        if isinstance(views, bool) or not isinstance(views, int) or views < 1:
            raise SceneError(f"{where}: field 'views' must be a positive integer, found {views!r}")
        start = finite_number(data.get("start_angle", 0.0), f"{where}: field 'start_angle'")
        arc = finite_number(data.get("arc", 360.0), f"{where}: field 'arc'")
        offset = pair(data.get("principal_point_offset", [0.0, 0.0]), f"{where}: field 'principal_point_offset'")
        angles = circular_angles(views, start, arc)
        matrices = circular_matrices(sid, sdd, detector, pixel_size, angles, offset)
    else:
        raise SceneError(f"{where}: field 'type' must be 'matrices' or 'circular', found {kind!r}")
    times = data.get("times")
    if times is None:
        times = np.zeros(len(matrices))
    else:
        if not isinstance(times, list) or len(times) != len(matrices):
            raise SceneError(f"{where}: field 'times' must list one time per view ({len(matrices)})")
        times = np.array([finite_number(t, f"{where}: field 'times'") for t in times])
    return Geometry(matrices, detector, pixel_size, times, angles, description=dict(data))
