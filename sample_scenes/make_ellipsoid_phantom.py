"""Write ellipsoid_phantom.json: a static phantom of exact rational NURBS quadrics.

Every object is an exact ellipsoid or sphere (rational quadratic, order 3 in
both directions, Bezier/endpoint knots, corner weights sqrt(2)/2; see
compute/shapes/nurbs/library.py), so its projections are known in closed form: the
path length of a ray through an ellipsoid is ``ellipsoid_chord`` there, and
the line integral of a pixel is the priority-resolved sum of mu * length.
The analytic parameters are written beside the scene in
ellipsoid_phantom_analytic.json (centre, radii, 3x3 rotation: a point x is
inside when |R^T (x - centre) / radii| < 1).

The objects are off-centre and rotated so a flipped axis or rotation
direction shows. One of them uses the seam form (9 points, endpoint +
Bezier around, first and last column coincide) instead of the cyclic one.

Usage: python sample_scenes/make_ellipsoid_phantom.py [output.json]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from xray_projector.compute.shapes.nurbs.library import (
    ELLIPSOID_SEAM_SPEC,
    ELLIPSOID_SPEC,
    ellipsoid_net,
    rotation_matrix,
)
from xray_projector.compute.scene.files import paper_geometry, write_scene_file

WATER_MU = 0.01929  # 1/mm at 70 keV

MATERIALS = {
    "water": {"mu": WATER_MU},
    "bone": {"mu": 0.2570 * 1.92 / 10.0},  # cortical bone, mu/rho 0.2570 cm^2/g, rho 1.92
    "fat": {"mu": 0.1875 * 0.95 / 10.0},  # adipose, 0.1875 cm^2/g, rho 0.95
    "blood": {"mu": WATER_MU * 1.06},
    "contrast": {"mu": WATER_MU * 4.0},
}

# name, material, priority, centre (mm), radii (mm), rotation (deg about x, y, z), cyclic form
OBJECTS = [
    ("body", "water", 0, (5.0, -8.0, 0.0), (110.0, 85.0, 90.0), (0.0, 0.0, 15.0), True),
    ("bone_sphere", "bone", 2, (40.0, 20.0, 10.0), (20.0, 20.0, 20.0), (0.0, 0.0, 0.0), True),
    ("fat_ellipsoid", "fat", 2, (-35.0, -10.0, -20.0), (30.0, 18.0, 25.0), (10.0, 20.0, 30.0), False),
    ("blood_ellipsoid", "blood", 2, (20.0, -40.0, -30.0), (15.0, 25.0, 12.0), (0.0, 0.0, 60.0), True),
    ("contrast_sphere", "contrast", 3, (-10.0, 45.0, 30.0), (8.0, 8.0, 8.0), (0.0, 0.0, 0.0), True),
]

GEOMETRY = paper_geometry(360, start_angle=0.0, arc=360.0)


def build() -> tuple[dict, dict]:
    objects = []
    analytic = []
    for name, material, priority, center, radii, angles, cyclic in OBJECTS:
        rotation = rotation_matrix(angles)
        net = ellipsoid_net(center, radii, rotation, cyclic=cyclic)
        spec = ELLIPSOID_SPEC if cyclic else ELLIPSOID_SEAM_SPEC
        objects.append(
            {
                "name": name,
                "type": "nurbs_surface",
                "material": material,
                "priority": priority,
                "order": spec["order"],
                "knot_mode": spec["knot_mode"],
                "cyclic": spec["cyclic"],
                "control_points": [net.tolist()],
            }
        )
        analytic.append(
            {
                "name": name,
                "material": material,
                "mu": MATERIALS[material]["mu"],
                "priority": priority,
                "center": list(center),
                "radii": list(radii),
                "rotation": rotation.tolist(),
                "rotation_deg_xyz": list(angles),
            }
        )
    scene = {
        "format": "xray-projector-scene",
        "version": 1,
        "description": "Static phantom of exact rational NURBS ellipsoids (closed-form projections); "
        "made by sample_scenes/make_ellipsoid_phantom.py",
        "materials": MATERIALS,
        "objects": objects,
        "geometry": GEOMETRY,
        "i0": 1.0,
    }
    return scene, {"objects": analytic, "rule": "inside: |R^T (x - centre) / radii| < 1; highest priority wins, then first listed"}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else Path(__file__).with_name("ellipsoid_phantom.json")
    scene, analytic = build()
    write_scene_file(out, scene)
    out.with_name(out.stem + "_analytic.json").write_text(json.dumps(analytic, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {out} ({len(scene['objects'])} objects) and {out.stem}_analytic.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
