"""Write ``sample_scenes/organ_phantom.json``: a thorax-like mesh phantom.

Run from anywhere::

    python sample_scenes/make_organ_phantom.py          # writes organ_phantom.json + organ_phantom/*.npy
    python -m xray_projector render sample_scenes/organ_phantom.json --out out/organ

The phantom (world coordinates in mm; the patient faces -y, so -y is anterior,
+y posterior, +x the patient's left, +z cranial):

=============  ============  ========  ==========================================
object         material      priority  role
=============  ============  ========  ==========================================
body           soft_tissue   0         ellipsoid 280 x 200 x 220 mm, holds the rest
liver          soft_tissue   1         right upper abdomen; overlaps the right lung
lung_right     lung          1         equal priority to the liver but listed after
lung_left      lung          1         it, so the liver wins where they overlap
myocardium     soft_tissue   2         tilted heart; overlaps the left lung and wins
blood_pool     blood         3         nested inside the myocardium
vertebra_1..5  bone          2         a spine of boxes with soft-tissue discs
sternum        bone          2         a thin box in front of the heart
vessel         contrast      4         a contrast-filled vessel running from the heart
                                       into the liver, overlapping both
=============  ============  ========  ==========================================

Overlap rule (docs/scene-format.md): a ray segment inside several objects
belongs to the one of highest priority; among equal priorities the object
listed first wins. Attenuation values are linear attenuation coefficients in
1/mm at 70 keV (docs/scene-format.md, "Materials").

Meshes with more than a few dozen vertices are stored as .npy files in
``organ_phantom/`` beside the JSON (about half the size of inline JSON);
the boxes are inline. The geometry is a circular trajectory, SID 800 mm,
SDD 1200 mm, 640 x 480 pixels of 0.75 mm, 8 views: it renders in seconds on
a CPU OpenCL device.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

try:
    from xray_projector.compute import load_scene
    from xray_projector.compute.shapes import primitives
    from xray_projector.compute.scene.model import FORMAT_NAME, FORMAT_VERSION
    from xray_projector.compute.scene.files import paper_geometry, write_scene_file
except ImportError as exc:  # pragma: no cover
    raise SystemExit(
        f"cannot import xray_projector ({exc}); run this with the project's virtualenv, "
        "where the repository root is importable as the package xray_projector"
    ) from None

MU_WATER = 0.01929  # 1/mm at 70 keV
MATERIALS = {
    "soft_tissue": {"mu": round(1.06 * MU_WATER, 6), "note": "1.06 x water"},
    "blood": {"mu": round(1.06 * MU_WATER, 6), "note": "1.06 x water"},
    "lung": {"mu": round(0.3 * MU_WATER, 6), "note": "inflated lung, 0.3 x water"},
    "bone": {"mu": round(0.2570 * 1.92 / 10.0, 6), "note": "cortical bone: mu/rho 0.2570 cm2/g x 1.92 g/cm3"},
    "contrast": {"mu": round(4.0 * MU_WATER, 6), "note": "iodinated contrast, 4 x water"},
}

BODY_CENTER = np.array([0.0, 0.0, 0.0])
BODY_RADII = np.array([140.0, 100.0, 110.0])
SUBDIVISIONS = 4  # icosphere level of the curved organs: 5120 triangles each


def rotation_taking_z_to(direction) -> np.ndarray:
    """A rotation whose third column (the local z axis) is ``direction``."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, d)
    if np.linalg.norm(axis) < 1e-12:
        return np.eye(3) if d[2] > 0 else primitives.rotation_about((1.0, 0.0, 0.0), 180.0)
    angle = np.degrees(np.arccos(np.clip(z @ d, -1.0, 1.0)))
    return primitives.rotation_about(axis, angle)


def organ(name, material, priority, mesh):
    vertices, triangles = mesh
    return {"name": name, "material": material, "priority": priority, "mesh": (vertices, triangles)}


def build_objects() -> list[dict]:
    ellipsoid = primitives.ellipsoid
    heart_center = np.array([20.0, -25.0, 5.0])
    heart_rotation = primitives.rotation_about((0.0, 1.0, 0.0), 35.0) @ primitives.rotation_about((1.0, 0.0, 0.0), -20.0)
    liver_center = np.array([-50.0, -10.0, -50.0])
    vessel_start, vessel_end = heart_center, liver_center
    vessel_axis = vessel_end - vessel_start
    objects = [
        organ("body", "soft_tissue", 0, ellipsoid(BODY_CENTER, BODY_RADII, subdivisions=SUBDIVISIONS)),
        organ("liver", "soft_tissue", 1, ellipsoid(liver_center, (60.0, 55.0, 35.0), primitives.rotation_about((0, 0, 1), 15.0), subdivisions=SUBDIVISIONS)),
        organ("lung_right", "lung", 1, ellipsoid((-62.0, 8.0, 18.0), (48.0, 55.0, 62.0), subdivisions=SUBDIVISIONS)),
        organ("lung_left", "lung", 1, ellipsoid((62.0, 8.0, 18.0), (46.0, 55.0, 60.0), subdivisions=SUBDIVISIONS)),
        organ("myocardium", "soft_tissue", 2, ellipsoid(heart_center, (42.0, 36.0, 50.0), heart_rotation, subdivisions=SUBDIVISIONS)),
        organ("blood_pool", "blood", 3, ellipsoid(heart_center + [2.0, 0.0, 3.0], (28.0, 22.0, 34.0), heart_rotation, subdivisions=SUBDIVISIONS)),
    ]
    for k, z in enumerate(np.arange(-52.0, 53.0, 26.0)):  # five vertebrae, 20 mm tall, 6 mm discs
        objects.append(organ(f"vertebra_{k + 1}", "bone", 2, primitives.box((-15.0, 46.0, z - 10.0), (15.0, 74.0, z + 10.0))))
    objects.append(organ("sternum", "bone", 2, primitives.box((-10.0, -88.0, -35.0), (10.0, -80.0, 40.0))))
    objects.append(
        organ(
            "vessel",
            "contrast",
            4,
            ellipsoid(
                (vessel_start + vessel_end) / 2.0,
                (9.0, 9.0, 0.5 * np.linalg.norm(vessel_axis) + 15.0),
                rotation_taking_z_to(vessel_axis),
                subdivisions=SUBDIVISIONS,
            ),
        )
    )
    return objects


def inside_body(points: np.ndarray) -> np.ndarray:
    return np.sum(((points - BODY_CENTER) / BODY_RADII) ** 2, axis=1) < 1.0


def build_scene(objects: list[dict], data_folder: str, inline_limit: int = 64) -> tuple[dict, dict]:
    """The scene dict and the .npy arrays it refers to ({relative path: array})."""
    arrays: dict[str, np.ndarray] = {}
    # Meshes made from the same icosphere share one triangle list: store each distinct list once.
    distinct: list[np.ndarray] = []
    users: list[list[str]] = []
    for obj in objects:
        triangles = np.ascontiguousarray(obj["mesh"][1], dtype=np.int32)
        if len(obj["mesh"][0]) <= inline_limit:
            continue
        for k, known in enumerate(distinct):
            if np.array_equal(known, triangles):
                users[k].append(obj["name"])
                break
        else:
            distinct.append(triangles)
            users.append([obj["name"]])
    triangle_files = {}
    for k, (triangles, names) in enumerate(zip(distinct, users)):
        path = f"{data_folder}/{names[0]}_triangles.npy" if len(names) == 1 else f"{data_folder}/shared_triangles_{k}.npy"
        arrays[path] = triangles
        triangle_files.update({name: path for name in names})
    scene_objects = []
    for obj in objects:
        vertices, triangles = obj["mesh"]
        entry = {"name": obj["name"], "material": obj["material"], "priority": obj["priority"]}
        if len(vertices) <= inline_limit:
            entry["vertices"] = [[round(float(c), 9) for c in v] for v in vertices]
            entry["triangles"] = triangles.tolist()
        else:
            vertices_path = f"{data_folder}/{obj['name']}_vertices.npy"
            arrays[vertices_path] = np.ascontiguousarray(vertices, dtype=np.float64)
            entry["vertices"] = vertices_path
            entry["triangles"] = triangle_files[obj["name"]]
        scene_objects.append(entry)
    scene = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "description": "thorax-like organ phantom: nested and overlapping closed meshes with priorities, "
        "mu at 70 keV (written by sample_scenes/make_organ_phantom.py)",
        "materials": MATERIALS,
        "objects": scene_objects,
        "geometry": paper_geometry(8, start_angle=0.0, arc=360.0),
        "i0": 100000.0,
    }
    return scene, arrays


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE / "organ_phantom.json", help="scene file to write")
    args = parser.parse_args(argv)

    objects = build_objects()
    for obj in objects:
        if obj["name"] not in ("body", "vessel") and not np.all(inside_body(obj["mesh"][0])):
            worst = float(np.max(np.sum(((obj["mesh"][0] - BODY_CENTER) / BODY_RADII) ** 2, axis=1)))
            raise SystemExit(f"{obj['name']} sticks out of the body (ellipsoid value {worst:.3f} > 1)")
    folder = args.out.with_suffix("")
    scene, arrays = build_scene(objects, folder.name)
    write_scene_file(args.out, scene, arrays)

    loaded = load_scene(args.out)  # checks closure, orientation, materials and geometry
    triangles = sum(len(o.triangles) for o in loaded.objects)
    vertices = sum(len(o.vertices) for o in loaded.objects)
    print(f"wrote {args.out} and {len(arrays)} arrays in {folder}: {len(loaded.objects)} objects, "
          f"{vertices} vertices, {triangles} triangles")
    return 0


if __name__ == "__main__":
    sys.exit(main())
