"""ASTRA reconstructs a sphere from our projections and the exported geometry
(compute/reconstruction/toolkits.py, docs/scene-format.md, "Geometry for reconstruction toolkits").

astra-toolbox's PyPI wheel loads without a GPU once its CUDA runtime libraries are installed, but
its 3D cone-beam algorithms are CUDA-only, so this reconstructs the central plane of a circular
sweep with its 2D CPU ``CGLS``: the detector row through the principal point sees the plane
``z = 0`` as a fan beam, whose ``fanflat_vec`` rows (source, that row's centre, ``u``; x and y
only) come from the exported ``astra_cone_vec.txt``. A sphere off the axis in x and y must come
back as a disc of its mu at its place: a wrong sign, swap or offset in the export moves it.
"""

from __future__ import annotations

import numpy as np
import pytest

astra = pytest.importorskip("astra", reason="astra-toolbox not installed (optional; its wheel needs "
                            "nvidia-cuda-runtime-cu12 and nvidia-cufft-cu12)")

from analytic import circular_geometry, scene_dict  # noqa: E402
from xray_projector.compute import load_scene, render  # noqa: E402
from xray_projector.compute.reconstruction.toolkits import ASTRA_FILE, toolkit_files  # noqa: E402
from xray_projector.compute.shapes.primitives import uv_sphere  # noqa: E402

CENTRE, RADIUS, MU = np.array([14.0, -9.0, 0.0]), 25.0, 0.02
DETECTOR, PIXEL = (192, 5), (0.75, 0.75)  # the middle row, 2, looks along z = 0
VOXELS, VOXEL_MM = 100, 1.0


def fan_rows(cone_vec_text: str) -> np.ndarray:
    """``fanflat_vec`` rows of the central detector row: its centre is the detector centre."""
    rows = np.loadtxt(cone_vec_text.splitlines())
    assert np.allclose(rows[:, [2, 5, 8]], 0.0, atol=1e-9)  # source, centre and u in the plane z = 0
    return rows[:, [0, 1, 3, 4, 6, 7]]


def test_astra_cgls_reconstructs_the_sphere_at_its_place():
    geometry = circular_geometry(detector=DETECTOR, pixel_size=PIXEL, sid=400.0, sdd=600.0, views=120)
    vertices, triangles = uv_sphere(tuple(CENTRE), RADIUS, 64, 128)
    scene = load_scene(scene_dict([("ball", "water", 0, vertices, triangles)], {"water": MU}, geometry))
    sinogram = render(scene, outputs=("line_integral",))["line_integral"][:, (DETECTOR[1] - 1) // 2, :]
    files, _ = toolkit_files(scene.geometry)

    half = VOXELS * VOXEL_MM / 2
    volume = astra.create_vol_geom(VOXELS, VOXELS, -half, half, -half, half)
    projections = astra.create_proj_geom("fanflat_vec", DETECTOR[0], fan_rows(files[ASTRA_FILE].decode()))
    projector = astra.create_projector("line_fanflat", projections, volume)
    data = astra.data2d.create("-sino", projections, sinogram.astype(np.float64))
    result = astra.data2d.create("-vol", volume)
    config = astra.astra_dict("CGLS")
    config.update(ProjectorId=projector, ProjectionDataId=data, ReconstructionDataId=result)
    algorithm = astra.algorithm.create(config)
    try:
        astra.algorithm.run(algorithm, 60)
        image = astra.data2d.get(result)
    finally:
        astra.algorithm.delete(algorithm)
        astra.data2d.delete([data, result])
        astra.projector.delete(projector)

    # ASTRA's 2D volume: columns along +x from minx, rows from maxy down
    centres = (np.arange(VOXELS) + 0.5) * VOXEL_MM - half
    x, y = np.meshgrid(centres, centres[::-1])
    r = np.hypot(x - CENTRE[0], y - CENTRE[1])
    inside, outside = r < RADIUS - 3 * VOXEL_MM, (r > RADIUS + 3 * VOXEL_MM) & (np.hypot(x, y) < half - 5)
    assert np.mean(image[inside]) == pytest.approx(MU, rel=0.02)
    assert abs(np.mean(image[outside])) < 0.01 * MU
    weights = np.clip(image, 0.0, None) * (r < RADIUS + 3 * VOXEL_MM)
    centroid = [np.sum(weights * axis) / np.sum(weights) for axis in (x, y)]
    np.testing.assert_allclose(centroid, CENTRE[:2], atol=0.1 * VOXEL_MM)
