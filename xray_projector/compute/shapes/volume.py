"""Voxel volumes (CT) as scene objects: the reader of ``"type": "volume"``.

A volume is a 3-D array of mu (1/mm) or HU over a voxel grid placed by an affine
(voxel index -> world mm). To the rasterizer it is the closed box of its voxels
(index -0.5 to n - 0.5 on each axis), so it takes part in the priorities like any
surface; where it owns a pixel's segment the resolve kernel integrates its values
along the ray (docs/projector.md, "Volumes").

Its values reach the detector as path lengths of scene materials (``path_terms``), so
spectral imaging needs nothing of its own: a ``"mu"`` volume is that much of its
material (mu at the scene's energy, scaled by the material across energies); a
``"hu"`` volume is ``mu = mu_water + HU / 1000 (mu_water - mu_air)`` at every energy,
i.e. ``1 + HU/1000`` mm of water and ``-HU/1000`` mm of air per mm of ray.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..checks import DataFolder, Field, Fields, FieldSet, load_npy, shown
from ..errors import SceneError
from ..geometry import point_box
from ..scene.model import OBJECT_FIELDS, read_material_and_priority
from .primitives import box

UNITS = ("mu", "hu")
HU_SCALE = 1e-3  # HU per unit contrast against water: mu = mu_w + HU * 1e-3 * (mu_w - mu_air)

VOLUME_FIELDS = FieldSet(
    "volume",
    Field("values", "the voxel values: a `.npy` file of a 3-D array indexed `[i, j, k]`, a NIfTI file "
                    "(`.nii`, `.nii.gz`; needs the nibabel package) or a folder of one DICOM series (one slice a "
                    "file, rescaled to HU or whatever the modality's unit is; pydicom)", required=True),
    Field("unit", '`"mu"` (1/mm at the scene\'s `energy_keV`, scaled across energies as `material`) or `"hu"` '
                  "(Hounsfield units: `material` is the water of HU 0, `air` the air of HU -1000)",
          required=True),
    Field("air", 'with `"unit": "hu"`: the material of HU -1000 (a key of `materials`); absent: vacuum (mu 0)'),
    Field("affine", "`4 x 4` rows mapping voxel `(i, j, k, 1)` to world mm (last row `0 0 0 1`); or give "
                    "`origin` and `spacing`; default for NIfTI and DICOM the files' own (patient mm)"),
    Field("origin", "world mm of voxel `(0, 0, 0)`'s centre (with `spacing`, instead of `affine`)",
          default=[0.0, 0.0, 0.0]),
    Field("spacing", "`[di, dj, dk]` voxel size in mm along the world axes (instead of `affine`)"),
    Field("transform", "`4 x 4` rows applied after the voxel-to-world affine (the file's, `affine` or `origin` and "
                       "`spacing`), e.g. a Blender object's world matrix in mm; last row `0 0 0 1`; absent: none"),
    Field("step_voxels", "ray-marching step as a fraction of the smallest voxel size, in (0, 1]", default=0.5),
    extends=OBJECT_FIELDS,
)


@dataclass
class VolumeObject:
    """A voxel volume: ``values`` (i, j, k) float32 in ``unit``, placed by ``affine``."""

    name: str
    material: str
    priority: int
    values: np.ndarray  # (ni, nj, nk) float32
    affine: np.ndarray  # (4, 4) float64: voxel index -> world mm
    unit: str
    air: str | None = None
    step_voxels: float = 0.5

    @property
    def extra_materials(self) -> tuple[str, ...]:
        """Materials besides ``material`` that the volume's path lengths go to (``Scene.material_names``)."""
        return (self.air,) if self.air else ()

    @property
    def is_static(self) -> bool:
        return True

    def mesh_at(self, time: float) -> tuple[np.ndarray, np.ndarray]:
        """The box of the voxels (their outer faces), outward."""
        vertices, triangles = voxel_box(self.values.shape)
        world = vertices @ self.affine[:3, :3].T + self.affine[:3, 3]
        if np.linalg.det(self.affine[:3, :3]) < 0:
            triangles = triangles[:, ::-1]
        return world, np.ascontiguousarray(triangles)

    def bounds(self) -> np.ndarray:
        vertices, _ = self.mesh_at(0.0)
        return point_box(vertices)

    @property
    def step_mm(self) -> float:
        return self.step_voxels * float(np.linalg.norm(self.affine[:3, :3], axis=0).min())

    def path_terms(self, materials: dict) -> list[tuple[str, float, float]]:
        """(material, scale, offset): per mm of ray owned by the volume, ``scale * value + offset``
        mm of that material (one or two terms)."""
        if self.unit == "mu":
            return [(self.material, 1.0 / materials[self.material].mu, 0.0)]
        terms = [(self.material, HU_SCALE, 1.0)]
        return terms + [(self.air, -HU_SCALE, 0.0)] if self.air else terms


def voxel_box(shape) -> tuple[np.ndarray, np.ndarray]:
    """The closed box of a voxel grid in index space, from -0.5 to n - 0.5 on each axis."""
    return box(np.full(3, -0.5), np.array(shape, dtype=np.float64) - 0.5)


def read_volume_object(obj: dict, label: str, folder: DataFolder, materials: dict) -> VolumeObject:
    """A ``"type": "volume"`` object of a scene file."""
    fields = Fields(obj, label, VOLUME_FIELDS, folder)  # a required field missing is an error naming it
    material, priority = read_material_and_priority(fields, materials)
    unit = fields.string("unit", UNITS)
    air = _air_material(fields, unit, materials)
    if unit == "mu" and not materials[material].mu > 0:
        raise SceneError(f"{fields.label('material')}: a \"mu\" volume's material needs mu > 0 at the scene's "
                         f"energy (it scales the values across energies), {shown(material)} has {materials[material].mu}")
    values, file_affine = _read_values(fields)
    affine = _read_affine(fields, file_affine)
    step = fields.number("step_voxels", minimum=0.0, maximum=1.0)
    if step <= 0:
        raise SceneError(f"{fields.label('step_voxels')} must be above 0, found {step}")
    fields.report_unused()
    return VolumeObject(obj.get("name"), material, priority, values, affine, unit, air, step)


def _air_material(fields: Fields, unit: str, materials: dict) -> str | None:
    air = fields.value("air")
    if air is None:
        return None
    if unit != "hu":
        raise SceneError(f"{fields.label('air')} applies to \"unit\": \"hu\" volumes only")
    if not isinstance(air, str) or air not in materials:
        raise SceneError(f"{fields.label('air')}: unknown material {shown(air)} (known: {', '.join(sorted(materials))})")
    return air


def file_kind(path: Path) -> str:
    """How a ``values`` path is read: ``"dicom"`` (a folder of one series), ``"nifti"`` (.nii, .nii.gz)
    or ``"npy"``; the first two carry their own voxel-to-mm affine."""
    if path.is_dir():
        return "dicom"
    return "nifti" if path.name.lower().endswith((".nii", ".nii.gz")) else "npy"


def _read_values(fields: Fields) -> tuple[np.ndarray, np.ndarray | None]:
    """The voxel array as float32 (i, j, k), and a NIfTI file's affine (None for .npy)."""
    label = fields.label("values")
    value = fields.value("values")
    if not isinstance(value, str):
        raise SceneError(f"{label} must be the path of a .npy or NIfTI file, found {shown(value)}")
    return read_volume_file(fields.folder.resolve(value, label), label)


def read_volume_file(path: Path, label: str) -> tuple[np.ndarray, np.ndarray | None]:
    """The voxel array of a ``values`` file as float32 (i, j, k), and its own affine (None for .npy);
    errors start with ``label``."""
    kind = file_kind(path)
    if kind == "dicom":
        values, affine = _read_dicom_series(path, label)
    elif kind == "nifti":
        values, affine = _read_nifti(path, label)
    else:
        values, affine = load_npy(path, label), None
    if values.ndim != 3 or min(values.shape) < 1:
        raise SceneError(f"{label}: {path.name} must hold a 3-D array, found shape {values.shape}")
    if not np.all(np.isfinite(values)):
        raise SceneError(f"{label}: {path.name} holds values that are not finite (NaN or infinity)")
    return np.ascontiguousarray(values, dtype=np.float32), affine


def _read_nifti(path: Path, label: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        import nibabel
    except ImportError:
        raise SceneError(f"{label}: reading {path.name} needs the nibabel package (pip install nibabel), "
                         "or save the array as .npy") from None
    try:
        image = nibabel.load(str(path))
        return np.asarray(image.get_fdata(dtype=np.float32)), np.asarray(image.affine, dtype=np.float64)
    except Exception as exc:  # nibabel raises many kinds for a bad file: each is the file's fault
        raise SceneError(f"{label}: cannot read {path.name} as NIfTI: {exc}") from None


def _read_dicom_series(folder: Path, label: str) -> tuple[np.ndarray, np.ndarray]:
    """A folder of one DICOM series: its slices sorted along their normal, stacked as
    ``[column, row, slice]``, rescaled (slope, intercept); the affine from the slices' position,
    orientation and pixel spacing (patient mm)."""
    try:
        import pydicom
    except ImportError:
        raise SceneError(f"{label}: reading the DICOM series {folder.name} needs the pydicom package "
                         "(pip install pydicom), or save the array as .npy") from None
    files = sorted(p for p in folder.iterdir() if p.is_file())
    try:
        slices = [pydicom.dcmread(str(p)) for p in files]
        geometry = [(np.array(d.ImageOrientationPatient, dtype=np.float64), np.array(d.ImagePositionPatient, dtype=np.float64),
                     np.array(d.PixelSpacing, dtype=np.float64)) for d in slices]
        pixels = [d.pixel_array * float(getattr(d, "RescaleSlope", 1.0)) + float(getattr(d, "RescaleIntercept", 0.0))
                  for d in slices]
    except Exception as exc:  # pydicom raises many kinds for a bad file or a missing tag: each is the data's fault
        raise SceneError(f"{label}: cannot read {folder.name} as a DICOM series: {exc}") from None
    if not slices:
        raise SceneError(f"{label}: the folder {folder.name} holds no DICOM files")
    orientation, _, spacing = geometry[0]
    if any(not np.allclose(o, orientation) or not np.allclose(s, spacing) or p.shape != pixels[0].shape
           for (o, _, s), p in zip(geometry, pixels)):
        raise SceneError(f"{label}: the slices of {folder.name} differ in orientation, pixel spacing or size "
                         "(one series a folder)")
    along_row, along_column = orientation[:3], orientation[3:]
    normal = np.cross(along_row, along_column)
    order = np.argsort([position @ normal for _, position, _ in geometry])
    positions = np.array([geometry[k][1] for k in order])
    step = (positions[-1] - positions[0]) / max(1, len(positions) - 1) if len(positions) > 1 else normal * spacing[0]
    if len(positions) > 2 and not np.allclose(np.diff(positions, axis=0), step, atol=1e-3 * np.linalg.norm(step)):
        raise SceneError(f"{label}: the slices of {folder.name} are not equally spaced")
    affine = np.eye(4)
    # PixelSpacing is (between rows, between columns); a slice's pixel_array is [row, column]
    affine[:3, 0], affine[:3, 1], affine[:3, 2] = along_row * spacing[1], along_column * spacing[0], step
    affine[:3, 3] = positions[0]
    return np.stack([pixels[k].T for k in order], axis=-1), affine


def _read_affine(fields: Fields, file_affine: np.ndarray | None) -> np.ndarray:
    """voxel -> world (4, 4): the ``affine`` field, else ``origin`` + ``spacing``, else the file's;
    then ``transform``."""
    if fields.has("affine"):
        if fields.has("spacing") or fields.has("origin"):
            raise SceneError(f"{fields.where}: give either 'affine' or 'origin' and 'spacing', not both")
        affine = _homogeneous(fields, "affine")
    elif fields.has("spacing") or file_affine is None:
        spacing = _vector(fields, "spacing", positive=True)
        affine = np.diag([*spacing, 1.0])
        affine[:3, 3] = _vector(fields, "origin")
    else:
        fields.value("origin")
        affine = file_affine
    if fields.has("transform"):
        affine = _homogeneous(fields, "transform") @ affine
    if not abs(np.linalg.det(affine[:3, :3])) > 0:
        raise SceneError(f"{fields.where}: the volume's affine is singular (voxels of no volume)")
    return affine


def _homogeneous(fields: Fields, name: str) -> np.ndarray:
    """A 4 x 4 affine field (rows, the last ``0 0 0 1``)."""
    matrix = fields.array(name, np.float64, 4)
    if matrix.shape != (4, 4) or not np.array_equal(matrix[3], [0.0, 0.0, 0.0, 1.0]):
        raise SceneError(f"{fields.label(name)} must be 4 x 4 rows ending in [0, 0, 0, 1]")
    return matrix


def _vector(fields: Fields, name: str, positive: bool = False) -> np.ndarray:
    label = fields.label(name)
    value = fields.value(name)
    if value is None:
        raise SceneError(f"{fields.where}: missing field {name!r} (or give 'affine')")
    try:
        vector = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        vector = np.zeros(0)
    if vector.shape != (3,) or not np.all(np.isfinite(vector)) or (positive and not np.all(vector > 0)):
        kind = "positive numbers" if positive else "numbers"
        raise SceneError(f"{label} must be three {kind}, found {shown(value)}")
    return vector
