"""Objects projected through their evaluated meshes: meshes, curves, text and metaballs.

Curves with a bevel or an extrusion (vessels), text and metaballs become triangles through
Blender's own evaluated mesh (``ob.evaluated_get(depsgraph).to_mesh()``, in ``addon.extract``'s
Sampler). Blender builds a curve's caps and sides as separate pieces whose shared vertices are
bit-identical copies, so those meshes are welded (``weld``) before the closedness check. A mesh
whose faces have different X-ray materials (``addon.object_materials``) is split into one closed
part per material (``split_by_material``); each part, and every curve, text or metaball mesh, is
checked closed here, with a message that names the object, the material and what to change.

No ``bpy`` import: objects come from the caller, meshes as arrays.
"""

from __future__ import annotations

import re

import numpy as np

from ..compute.errors import SceneError
from ..compute.shapes.mesh import orient_closed_mesh

MESH_TYPES = ("MESH", "CURVE", "FONT", "META")
CURVE_TYPES = ("CURVE", "FONT", "META")  # meshes that Blender builds from pieces: welded
SUPPORTED = "NURBS surfaces, meshes, curves with a bevel or extrusion, text, metaballs and Empties with an X-ray volume file"
# object types that render in Blender but enclose no volume the projector could cross
UNSUPPORTED_TYPES = {"VOLUME": "a volume", "POINTCLOUD": "a point cloud", "CURVES": "hair curves",
                     "GPENCIL": "grease pencil", "GREASEPENCIL": "grease pencil"}


class ShapeError(SceneError):
    """An object that cannot be projected as it is; the message names it and what to change."""


def is_metaball_basis(ob) -> bool:
    """Whether a metaball object carries its family's mesh: Blender gives it to the object whose name
    has no ".001"-style suffix ("Mball"), the others ("Mball.001") add their elements to it."""
    return ob.type != "META" or re.search(r"\.\d+$", ob.name) is None


def weld(vertices: np.ndarray, triangles: np.ndarray, material_indices: np.ndarray) -> tuple:
    """Merge bit-identical vertices and drop the triangles that collapse; returns all three arrays.

    The merged vertices keep the order of their first copies, so an animated curve keeps its triangles
    from frame to frame (``addon.extract`` refuses a mesh whose topology changes).
    """
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    welded = rank[inverse.reshape(-1)][triangles]
    unique = vertices[first[order]]
    keep = (welded[:, 0] != welded[:, 1]) & (welded[:, 1] != welded[:, 2]) & (welded[:, 0] != welded[:, 2])
    return unique, welded[keep], material_indices[keep]


def encloses_volume(ob, depsgraph) -> bool:
    """Whether a curve, text or metaball can enclose a volume: a curve or text needs a bevel or an
    extrusion (flat, its faces are a sheet), and each needs faces in its evaluated mesh."""
    if ob.type in ("CURVE", "FONT") and ob.data.extrude <= 0 and not _bevelled(ob.data):
        return False
    ob_eval = ob.evaluated_get(depsgraph)
    mesh = ob_eval.to_mesh()
    try:
        return len(mesh.polygons) > 0
    finally:
        ob_eval.to_mesh_clear()


def unsupported_message(ob) -> str:
    """Why an object of a type without a closed surface is not projected."""
    return (f"object {ob.name!r} is {UNSUPPORTED_TYPES[ob.type]}, which has no closed surface "
            f"(X-ray Projector projects {SUPPORTED})")


def _bevelled(curve) -> bool:
    return curve.bevel_object is not None if curve.bevel_mode == "OBJECT" else curve.bevel_depth > 0


def no_surface_message(ob) -> str:
    """Why an object encloses no volume (``encloses_volume``) or its mesh has no faces, and what to change."""
    label = f"object {ob.name!r}"
    if ob.type == "CURVE":
        return (f"{label}: the curve encloses no volume (no bevel or extrusion); give it a Bevel Depth or an "
                "Extrude (Object Data > Geometry) to project it")
    if ob.type == "FONT":
        return f"{label}: the text is flat; give it an Extrude (Object Data > Geometry) to project it"
    if ob.type == "META":
        return f"{label}: the metaball gives no surface (its elements may be too small or negative)"
    return f"{label}: the mesh has no faces; x-ray path lengths need a closed surface"


def open_surface_hint(ob) -> str:
    """What closes an open curve's mesh, '' for other objects."""
    if ob.type != "CURVE":
        return ""
    if _bevelled(ob.data):
        return "" if ob.data.use_fill_caps else "; enable Fill Caps (Object Data > Geometry > Bevel) to close its ends"
    return "; an extruded curve encloses a volume only when closed (Cyclic) and filled (Fill Mode Both)"


def split_by_material(ob, vertices: np.ndarray, triangles: np.ndarray, materials: list) -> list:
    """(material name, vertex indices, triangles into them) per X-ray material of the faces.

    ``materials``: each triangle's scene-file material name (an object array). One material keeps the mesh
    whole (unchecked, as the engine checks it) unless the object is a curve, text or metaball; every part
    of several is checked closed.
    """
    names = list(dict.fromkeys(materials.tolist()))
    if len(names) == 1 and ob.type == "MESH":
        return [(names[0], None, triangles)]
    parts = []
    for name in names:
        part = triangles[materials == name]
        used, local = np.unique(part, return_inverse=True)
        local = local.reshape(part.shape)
        _check_closed(ob, name, vertices[used], local, several=len(names) > 1)
        parts.append((name, used, local))
    return parts


def _check_closed(ob, material: str, vertices: np.ndarray, triangles: np.ndarray, several: bool) -> None:
    label = f"object {ob.name!r}, material {material!r}" if several else f"object {ob.name!r}"
    try:
        orient_closed_mesh(vertices, triangles, label)
    except SceneError as exc:
        hint = open_surface_hint(ob)
        if not hint and several:
            hint = "; each X-ray material's faces must enclose a volume of their own"
        raise ShapeError(f"{exc}{hint}") from None
