"""The scene model: materials, objects, imaging settings and views, as ``load_scene`` makes them.

``FORMAT_NAME`` and ``FORMAT_VERSION`` name the scene-file format (docs/scene-format.md);
every writer and reader of scene files takes them from here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ..checks import Field, Fields, FieldSet, shown
from ..errors import SceneError
from ..geometry import Geometry, point_box

FORMAT_NAME = "xray-projector-scene"
FORMAT_VERSION = 1
DEFAULT_ENERGY_KEV = 70.0  # where materials given by composition are evaluated


@runtime_checkable
class SceneObject(Protocol):
    """What every stage after loading asks of a scene object (meshes and NURBS surfaces).

    Readers registered in ``loading.OBJECT_READERS`` return one. Beyond this, only device
    tessellation reads more of a kind it knows (a ``NurbsObject``'s surface and grid).
    """

    name: str
    material: str  # a key of Scene.materials
    priority: int  # the larger wins where objects overlap

    @property
    def is_static(self) -> bool:
        """True when ``mesh_at`` gives the same mesh at every time."""

    def mesh_at(self, time: float) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) float64 vertices in mm and (M, 3) int triangles, closed and outward, at ``time``."""

    def bounds(self) -> np.ndarray:
        """(2, 3): the smallest and largest corner of a box holding the object at every time."""


@dataclass(frozen=True)
class Material:
    """A material; ``mu`` is its linear attenuation in 1/mm at the scene's energy.

    ``spec`` (a ``compute.physics.materials.MaterialSpec``) gives mu at any energy,
    for polychromatic imaging.
    """

    name: str
    mu: float
    spec: object = None


@dataclass
class Imaging:
    """How path lengths become detector images, when a scene asks for more
    than monochromatic, noise-free Lambert-Beer (docs/physics.md)."""

    spectrum: object  # compute.physics.spectrum.Spectrum
    detector: object  # compute.physics.absorption.Detector
    n0: float | None = None  # photons per pixel; None: noise-free
    seed: int = 0
    inverse_square: bool = False  # n0 falls off as cos^3 of the ray's angle to the principal ray
    spectral_weights: object = None  # (bins, H or 1, W or 1) heel-effect factors per bin, or None
    scatter: object = None  # compute.physics.scatter.ScatterSettings: the scatter estimate, or None (off)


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
        return point_box(self.vertices)


@dataclass
class Scene:
    materials: dict[str, Material]
    objects: list[SceneObject]
    geometry: Geometry
    i0: float = 1.0
    source: str = "<dict>"  # where the scene came from, for messages and metadata
    energy_keV: float = DEFAULT_ENERGY_KEV
    imaging: Imaging | None = None
    rays_per_pixel: int = 1  # n: n x n rays per pixel, intensities averaged
    focal_spot: object = None  # compute.physics.focal_spot.FocalSpot; None: a point source

    def material_names(self) -> list[str]:
        """Materials used by at least one object, in first-use order."""
        names: list[str] = []
        for obj in self.objects:
            # a volume's HU also go to its air material (shapes/volume.py)
            for name in (obj.material, *getattr(obj, "extra_materials", ())):
                if name not in names:
                    names.append(name)
        return names


OBJECT_FIELDS = FieldSet(
    "object",
    Field("name", "a non-empty string, unique in the scene; default `objects[<index>]`. Messages and outputs use it"),
    Field("type", '`"mesh"`, `"nurbs_surface"` (see [NURBS surfaces](#nurbs-surfaces)) or `"volume"` (see '
                 '[Volumes](#volumes))', default="mesh"),
    Field("material", "a key of `materials`", required=True),
    Field("priority", "an integer (may be negative); see [Overlaps](#overlaps-and-priorities)", default=0),
)


def read_material_and_priority(fields: Fields, materials: dict) -> tuple[str, int]:
    """The fields every scene object has, besides its ``name`` and ``type`` (read by ``load_scene``)."""
    fields.value("name")
    fields.value("type")
    material = fields.value("material")
    if not isinstance(material, str):
        raise SceneError(f"{fields.label('material')} must be a material name, found {type(material).__name__}")
    if material not in materials:
        known = ", ".join(sorted(materials)) or "none defined"
        raise SceneError(f"{fields.where}: unknown material {shown(material)} (known: {known})")
    return material, fields.integer("priority")
