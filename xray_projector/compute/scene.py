"""The scene model and its JSON file format (docs/scene-format.md).

``load_scene`` turns a scene file (or the same structure as a dict) into a
``Scene``: materials, closed and outward-oriented objects, and the geometry of
every view. Every check happens here, once, so later stages can trust their
input; each message names the field or object at fault.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import SceneError
from .geometry import Geometry, circular_angles, circular_matrices

log = logging.getLogger(__name__)

FORMAT_NAME = "xray-projector-scene"
FORMAT_VERSION = 1
DEFAULT_ENERGY_KEV = 70.0  # where materials given by composition are evaluated


@dataclass(frozen=True)
class Material:
    """A material; ``mu`` is its linear attenuation in 1/mm at the scene's energy.

    ``spec`` (a ``compute.materials.MaterialSpec``) gives mu at any energy,
    for polychromatic imaging.
    """

    name: str
    mu: float
    spec: object = None


@dataclass
class Imaging:
    """How path lengths become detector images, when a scene asks for more
    than monochromatic, noise-free Lambert-Beer (docs/physics.md)."""

    spectrum: object  # compute.spectrum.Spectrum
    detector: object  # compute.absorption.Detector
    n0: float | None = None  # photons per pixel; None: noise-free
    seed: int = 0


@dataclass
class MeshObject:
    """A closed triangle mesh, oriented with outward normals."""

    name: str
    material: str
    priority: int
    vertices: np.ndarray  # (N, 3) float64, mm
    triangles: np.ndarray  # (M, 3) int64

    def mesh_at(self, time: float) -> tuple[np.ndarray, np.ndarray]:
        """Vertices and triangles at ``time`` (meshes are static)."""
        return self.vertices, self.triangles

    @property
    def is_static(self) -> bool:
        return True

    def bounds(self) -> np.ndarray:
        """(2, 3): the smallest and largest corner of a box holding the object at every time."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])


@dataclass
class Scene:
    materials: dict[str, Material]
    objects: list
    geometry: Geometry
    i0: float = 1.0
    source: str = "<dict>"  # where the scene came from, for messages and metadata
    energy_keV: float = DEFAULT_ENERGY_KEV
    imaging: Imaging | None = None
    rays_per_pixel: int = 1  # n: n x n rays per pixel, intensities averaged
    focal_spot: object = None  # compute.focal_spot.FocalSpot; None: a point source

    def material_names(self) -> list[str]:
        """Materials used by at least one object, in first-use order."""
        names: list[str] = []
        for obj in self.objects:
            if obj.material not in names:
                names.append(obj.material)
        return names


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

    energy = _finite_number(data.get("energy_keV", DEFAULT_ENERGY_KEV), f"{where}: field 'energy_keV'")
    if energy <= 0:
        raise SceneError(f"{where}: field 'energy_keV' must be positive, found {energy}")
    materials = _read_materials(_require(data, "materials", where, dict), where, energy, base)
    objects_data = _require(data, "objects", where, list)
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
        if kind == "mesh":
            objects.append(_read_mesh(obj, label, base, materials))
        elif kind == "nurbs_surface":
            from .nurbs_scene import read_nurbs_object

            objects.append(read_nurbs_object(obj, label, base, materials))
        else:
            raise SceneError(f"{label}: unknown type {kind!r} (known: mesh, nurbs_surface)")

    geometry = read_geometry(_require(data, "geometry", where, dict), f"{where}: geometry")
    i0 = _finite_number(data.get("i0", 1.0), f"{where}: field 'i0'")
    if i0 <= 0:
        raise SceneError(f"{where}: field 'i0' must be positive, found {i0}")
    rays = data.get("rays_per_pixel", 1)
    if isinstance(rays, bool) or not isinstance(rays, int) or not 1 <= rays <= 16:
        raise SceneError(f"{where}: field 'rays_per_pixel' must be an integer from 1 to 16, found {rays!r}")
    imaging = _read_imaging(data, where, base)
    from .focal_spot import focal_spot_from_spec

    focal_spot = focal_spot_from_spec(data.get("focal_spot"), f"{where}: field 'focal_spot'")
    scene = Scene(materials=materials, objects=objects, geometry=geometry, i0=i0, source=where,
                  energy_keV=energy, imaging=imaging, rays_per_pixel=rays, focal_spot=focal_spot)
    if any(obj_data.get("type") == "nurbs_surface" for obj_data in objects_data):
        from .nurbs_scene import apply_default_tolerance

        # Surfaces without their own tolerance get a tenth of a detector pixel at the isocentre.
        apply_default_tolerance(scene)
    return scene


def _read_imaging(data: dict, where: str, base: Path) -> Imaging | None:
    """The optional spectrum, detector and noise fields (docs/physics.md)."""
    if not any(key in data for key in ("spectrum", "detector", "n0", "seed")):
        return None
    from .absorption import detector_from_spec
    from .spectrum import spectrum_from_spec

    spectrum = spectrum_from_spec(data.get("spectrum", data.get("energy_keV", DEFAULT_ENERGY_KEV)), base,
                                  f"{where}: field 'spectrum'")
    try:
        detector = detector_from_spec(data.get("detector"))
    except SceneError as exc:
        raise SceneError(f"{where}: {exc}") from None
    n0 = data.get("n0")
    if n0 is not None:
        n0 = _finite_number(n0, f"{where}: field 'n0'")
        if n0 <= 0:
            raise SceneError(f"{where}: field 'n0' (photons per pixel) must be positive, found {n0}")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SceneError(f"{where}: field 'seed' must be a non-negative integer, found {seed!r}")
    return Imaging(spectrum, detector, n0, seed)


def _require(data: dict, key: str, where: str, kind: type):
    if key not in data:
        raise SceneError(f"{where}: missing field {key!r}")
    value = data[key]
    if not isinstance(value, kind):
        raise SceneError(f"{where}: field {key!r} must be a {kind.__name__}, found {type(value).__name__}")
    return value


def _finite_number(value, label: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SceneError(f"{label} must be a number, found {value!r}")
    if not math.isfinite(value):
        raise SceneError(f"{label} must be finite, found {value!r}")
    return float(value)


def _read_materials(data: dict, where: str, energy_keV: float, base: Path) -> dict[str, Material]:
    """Materials by mu (1/mm) or by composition, database name, iodine
    concentration or table (compute/materials.py), evaluated at ``energy_keV``."""
    materials = {}
    for name, spec in data.items():
        label = f"{where}: material {name!r}"
        if not isinstance(spec, dict):
            raise SceneError(f"{label} must be an object such as {{\"mu\": 0.01929}}")
        if set(spec) & {"composition", "database", "iodine_mg_per_ml", "table"}:
            from .materials import material_from_spec

            full = material_from_spec(name, spec, where, base)
            materials[name] = Material(name=name, mu=float(full.mu([energy_keV])[0]), spec=full)
            continue
        if "mu" not in spec:
            raise SceneError(
                f"{label}: needs 'mu' (linear attenuation, 1/mm) or one of 'composition', 'database', "
                f"'iodine_mg_per_ml', 'table' (docs/physics.md)"
            )
        mu = _finite_number(spec["mu"], f"{label}: field 'mu'")
        if mu < 0:
            raise SceneError(f"{label}: field 'mu' must not be negative, found {mu}")
        materials[name] = Material(name=name, mu=mu)
    return materials


def read_array(value, label: str, base: Path, dtype, columns: int) -> np.ndarray:
    """An (n, columns) array given inline or as a path to a .npy file beside the scene."""
    if isinstance(value, str):
        path = base / value
        try:
            array = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise SceneError(f"{label}: cannot read {path}: {exc}") from None
    else:
        try:
            array = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise SceneError(f"{label} must be a list of [{', '.join('xyz'[:columns] if columns == 3 else 'ijk')}] rows") from None
    if array.ndim != 2 or array.shape[1] != columns or len(array) == 0:
        raise SceneError(f"{label} must have shape (n, {columns}) with n > 0, found {array.shape}")
    if not np.all(np.isfinite(array)):
        bad = int(np.argwhere(~np.isfinite(array))[0][0])
        raise SceneError(f"{label}: row {bad} is not finite (NaN or infinity)")
    if np.issubdtype(dtype, np.integer):
        if not np.all(array == np.round(array)):
            raise SceneError(f"{label} must hold integers")
        array = array.astype(np.int64)
    return array.astype(dtype)


def check_material(material, label: str, materials: dict) -> str:
    if not isinstance(material, str):
        raise SceneError(f"{label}: field 'material' must be a material name")
    if material not in materials:
        known = ", ".join(sorted(materials)) or "none defined"
        raise SceneError(f"{label}: unknown material {material!r} (known: {known})")
    return material


def check_priority(value, label: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise SceneError(f"{label}: field 'priority' must be an integer, found {value!r}")
    return value


def _read_mesh(obj: dict, label: str, base: Path, materials: dict) -> MeshObject:
    for key in ("material", "vertices", "triangles"):
        if key not in obj:
            raise SceneError(f"{label}: missing field {key!r}")
    material = check_material(obj["material"], label, materials)
    priority = check_priority(obj.get("priority", 0), label)
    vertices = read_array(obj["vertices"], f"{label}: field 'vertices'", base, np.float64, 3)
    triangles = read_array(obj["triangles"], f"{label}: field 'triangles'", base, np.int64, 3)
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        raise SceneError(
            f"{label}: field 'triangles' indexes vertex {int(triangles.max() if triangles.max() >= len(vertices) else triangles.min())}, "
            f"but there are {len(vertices)} vertices"
        )
    triangles = orient_closed_mesh(vertices, triangles, label)
    return MeshObject(obj.get("name"), material, priority, vertices, triangles)


def orient_closed_mesh(vertices: np.ndarray, triangles: np.ndarray, label: str) -> np.ndarray:
    """Check that the mesh is closed and return it with outward orientation.

    Closed means every directed edge a->b is matched by as many b->a: that is
    what makes every generic ray cross the surface an even number of times
    with alternating entry and exit. An inside-out mesh (negative signed
    volume) is flipped with a notice.
    """
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    edges = edges[edges[:, 0] != edges[:, 1]]  # collapsed triangles add no boundary
    forward = edges[:, 0] * (len(vertices) + 1) + edges[:, 1]
    backward = edges[:, 1] * (len(vertices) + 1) + edges[:, 0]
    keys, counts = np.unique(forward, return_counts=True)
    back_keys, back_counts = np.unique(backward, return_counts=True)
    if not (np.array_equal(keys, back_keys) and np.array_equal(counts, back_counts)):
        unmatched = np.setxor1d(keys, back_keys).size + int(
            np.sum(counts[np.isin(keys, back_keys)] != back_counts[np.isin(back_keys, keys)])
        )
        raise SceneError(
            f"{label}: the mesh is not closed or not consistently oriented "
            f"({unmatched} edges without an opposite twin); x-ray path lengths need closed surfaces"
        )
    volume = signed_volume(vertices, triangles)
    if volume < 0:
        log.warning("%s: mesh is inside out (signed volume %.6g mm^3); flipping its triangles", label, volume)
        triangles = triangles[:, ::-1].copy()
    elif volume == 0:
        raise SceneError(f"{label}: the mesh encloses no volume")
    return triangles


def signed_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Volume enclosed by the mesh, positive for outward normals (mm^3)."""
    centre = vertices.mean(axis=0)
    a, b, c = (vertices[triangles[:, k]] - centre for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _pair(value, label: str, kind=float) -> tuple:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise SceneError(f"{label} must be a pair [a, b], found {value!r}")
    numbers = tuple(_finite_number(v, label) for v in value)
    if kind is int:
        if not all(n == int(n) for n in numbers):
            raise SceneError(f"{label} must hold integers, found {value!r}")
        numbers = tuple(int(n) for n in numbers)
    return numbers


def read_geometry(data: dict, where: str) -> Geometry:
    kind = data.get("type")
    detector = _pair(data.get("detector"), f"{where}: field 'detector'", int)
    if min(detector) < 1:
        raise SceneError(f"{where}: field 'detector' must be positive pixel counts, found {list(detector)}")
    pixel_size = _pair(data.get("pixel_size"), f"{where}: field 'pixel_size'")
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
        sid = _finite_number(data.get("sid"), f"{where}: field 'sid'")
        sdd = _finite_number(data.get("sdd"), f"{where}: field 'sdd'")
        if not 0 < sid < sdd:
            raise SceneError(f"{where}: need 0 < sid < sdd, found sid={sid}, sdd={sdd}")
        views = data.get("views", 1)
        if isinstance(views, bool) or not isinstance(views, int) or views < 1:
            raise SceneError(f"{where}: field 'views' must be a positive integer, found {views!r}")
        start = _finite_number(data.get("start_angle", 0.0), f"{where}: field 'start_angle'")
        arc = _finite_number(data.get("arc", 360.0), f"{where}: field 'arc'")
        offset = _pair(data.get("principal_point_offset", [0.0, 0.0]), f"{where}: field 'principal_point_offset'")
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
        times = np.array([_finite_number(t, f"{where}: field 'times'") for t in times])
    return Geometry(matrices, detector, pixel_size, times, angles, description=dict(data))
