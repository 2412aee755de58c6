"""Benchmark scenes built from closed meshes.

``heart_meshes`` is the size of the paper's heart setup: 23 closed meshes
within a 15 cm region, about 460,000 triangles at the default resolution,
nested and overlapping with priorities vessel > blood pool > myocardium.
"""

from __future__ import annotations

from xray_projector.compute.shapes.primitives import ellipsoid, rotation_about
from xray_projector.compute.scene.files import paper_geometry

WATER_MU = 0.01929  # 1/mm at 70 keV
MATERIALS = {
    "myocardium": {"mu": 1.05 * WATER_MU},
    "blood": {"mu": 1.06 * WATER_MU},
    "contrast": {"mu": 4.0 * WATER_MU},
}

# (name, material, priority, centre mm, radii mm, rotation axis, angle deg)
HEART_PARTS = [
    ("myocardium", "myocardium", 0, (0, 0, 0), (62, 52, 70), (1, 1, 0), 25),
    ("left_ventricle", "blood", 1, (18, 8, -12), (24, 20, 38), (1, 1, 0), 25),
    ("right_ventricle", "blood", 1, (-22, -10, -8), (22, 16, 34), (1, 1, 0), 25),
    ("left_atrium", "blood", 1, (14, 14, 38), (20, 18, 16), (0, 0, 1), 10),
    ("right_atrium", "blood", 1, (-20, 4, 36), (20, 16, 18), (0, 0, 1), -10),
    ("aorta", "blood", 2, (6, 4, 62), (11, 11, 34), (1, 0, 0), 15),
    ("pulmonary_trunk", "blood", 2, (-12, -18, 58), (12, 12, 30), (1, 0, 0), -20),
    ("pulmonary_vein_1", "blood", 2, (32, 22, 46), (5, 5, 16), (0, 1, 0), 60),
    ("pulmonary_vein_2", "blood", 2, (30, 30, 30), (5, 5, 16), (0, 1, 0), 70),
    ("pulmonary_vein_3", "blood", 2, (-2, 34, 46), (5, 5, 16), (0, 1, 0), -60),
    ("pulmonary_vein_4", "blood", 2, (-4, 36, 30), (5, 5, 16), (0, 1, 0), -70),
    ("superior_vena_cava", "blood", 2, (-30, 8, 60), (8, 8, 22), (1, 0, 0), 5),
    ("inferior_vena_cava", "blood", 2, (-28, 10, 6), (8, 8, 20), (1, 0, 0), -5),
    ("lad", "contrast", 3, (14, -40, 0), (2.0, 2.0, 48), (1, 0, 0), 10),
    ("lcx", "contrast", 3, (46, 10, 18), (1.8, 1.8, 36), (0, 1, 0), 60),
    ("rca", "contrast", 3, (-46, -14, 10), (2.0, 2.0, 42), (0, 1, 0), -50),
    ("diagonal_1", "contrast", 3, (34, -30, -6), (1.4, 1.4, 26), (1, 1, 0), 40),
    ("diagonal_2", "contrast", 3, (26, -36, -26), (1.3, 1.3, 22), (1, 1, 0), 50),
    ("obtuse_marginal", "contrast", 3, (54, 0, -10), (1.3, 1.3, 24), (0, 1, 0), 20),
    ("posterior_descending", "contrast", 3, (0, 44, -30), (1.5, 1.5, 30), (1, 0, 0), -15),
    ("acute_marginal", "contrast", 3, (-50, -20, -20), (1.3, 1.3, 22), (0, 1, 0), -20),
    ("septal_1", "contrast", 3, (0, -14, -10), (1.0, 1.0, 20), (1, 1, 0), 30),
    ("conus_branch", "contrast", 3, (-30, -36, 30), (1.0, 1.0, 14), (0, 0, 1), 45),
]


def heart_meshes(resolution: int = 100) -> list[dict]:
    """23 mesh objects; each a UV ellipsoid of ~2*resolution^2 triangles."""
    objects = []
    for name, material, priority, center, radii, axis, angle in HEART_PARTS:
        vertices, triangles = ellipsoid(center, radii, rotation_about(axis, angle), resolution, resolution)
        objects.append(
            {"name": name, "type": "mesh", "material": material, "priority": priority,
             "vertices": vertices.tolist(), "triangles": triangles.tolist()}
        )
    return objects


def heart_scene_dict(resolution: int = 100, views: int = 1, detector=(640, 480)) -> dict:
    return {"format": "xray-projector-scene", "version": 1, "materials": MATERIALS,
            "objects": heart_meshes(resolution), "geometry": paper_geometry(views, detector)}
