"""Write ct_phantom.json: a small CT volume in HU with a surface object of higher priority inside.

The volume (64 x 64 x 40 voxels of 2 mm, int16 HU in ct_phantom/hu.npy) is a chest-like slab:
soft tissue (40 HU) in an elliptic cylinder, two lungs (-800 HU), a spine (700 HU), air
(-1000 HU) around. A contrast-filled ball (a mesh of priority 1, mu four times water's) sits in
it: inside the ball its material replaces the volume's (docs/scene-format.md, "Volumes").
HU become mu of the water and air materials (70 keV, docs/physics.md's values).

Usage: python sample_scenes/make_ct_phantom.py [output.json]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from xray_projector.compute.scene.files import paper_geometry, write_scene_file
from xray_projector.compute.scene.model import FORMAT_NAME, FORMAT_VERSION
from xray_projector.compute.shapes.primitives import icosphere

WATER_MU, AIR_MU = 0.01929, 2.1e-5  # 1/mm at 70 keV
SHAPE, VOXEL = (64, 64, 40), 2.0
BALL = ((15.0, -10.0, 5.0), 8.0)  # centre (mm), radius (mm)


def hounsfield() -> tuple[np.ndarray, list[float]]:
    """The HU volume and voxel (0, 0, 0)'s centre (mm), centred on the origin."""
    origin = [-(n - 1) / 2 * VOXEL for n in SHAPE]
    x, y, z = np.meshgrid(*(o + np.arange(n) * VOXEL for o, n in zip(origin, SHAPE)), indexing="ij")
    hu = np.full(SHAPE, -1000, dtype=np.int16)
    hu[(x / 55.0) ** 2 + (y / 40.0) ** 2 <= 1.0] = 40
    for side in (-1.0, 1.0):
        hu[((x - side * 25.0) / 18.0) ** 2 + (y / 22.0) ** 2 + (z / 30.0) ** 2 <= 1.0] = -800
    hu[x**2 + (y + 28.0) ** 2 <= 8.0**2] = 700
    return hu, origin


def main(out: Path) -> None:
    hu, origin = hounsfield()
    vertices, triangles = icosphere(*BALL, subdivisions=3)
    scene = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "materials": {"water": {"mu": WATER_MU}, "air": {"mu": AIR_MU}, "contrast": {"mu": 4.0 * WATER_MU}},
        "objects": [
            {"name": "chest", "type": "volume", "values": "ct_phantom/hu.npy", "unit": "hu", "material": "water",
             "air": "air", "origin": origin, "spacing": [VOXEL] * 3},
            {"name": "bolus", "material": "contrast", "priority": 1, "vertices": vertices.tolist(),
             "triangles": triangles.tolist()},
        ],
        "geometry": paper_geometry(views=8, detector=(256, 192), arc=360.0),
    }
    write_scene_file(out, scene, {"ct_phantom/hu.npy": hu})
    print(f"wrote {out}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent / "ct_phantom.json")
