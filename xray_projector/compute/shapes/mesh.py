"""Closed triangle meshes as scene objects: the reader of ``"type": "mesh"`` and the checks
that make every mesh closed and outward-oriented."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..checks import read_array
from ..errors import SceneError
from ..scene.model import MeshObject, check_material, check_priority

log = logging.getLogger(__name__)


def read_mesh_object(obj: dict, label: str, base: Path, materials: dict) -> MeshObject:
    """A ``"type": "mesh"`` object of a scene file: material, priority, vertices and triangles."""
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
