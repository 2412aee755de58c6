"""A far-away object must not cost the rest of the scene its digits (issue 13, item 5), and a scene
too wide for float64 to keep them is refused at load."""

from __future__ import annotations

import numpy as np
import pytest

from analytic import circular_geometry, scene_dict
from xray_projector.compute import SceneError, load_scene
from xray_projector.compute.opencl.projector import Projector
from xray_projector.compute.shapes.primitives import box, uv_sphere

GEOMETRY = circular_geometry(detector=(64, 48), pixel_size=(2.0, 2.0), views=3, start_angle=20.0)
UNIT_SCENE = [
    ("ball", "water", 0, *uv_sphere((5.0, -3.0, 2.0), 30.0, 16, 32)),
    ("block", "bone", 1, *box((-20.0, -10.0, -25.0), (10.0, 15.0, 5.0))),
]
MATERIALS = {"water": 0.02, "bone": 0.05}


def path_lengths(objects, depth_precision):
    scene = load_scene(scene_dict(objects, MATERIALS, GEOMETRY))
    out = Projector(depth_precision=depth_precision).render(scene, outputs=("path_length",))
    return np.stack([out["path_length.water"], out["path_length.bone"]])


def far_cube(z):
    return ("far", "water", 0, *box((-1.0, -1.0, z - 1.0), (1.0, 1.0, z + 1.0)))


@pytest.mark.parametrize("depth_precision", ["double", "float"])
@pytest.mark.parametrize("z", [1e6, 1e8, 9.9e8])
def test_a_far_cube_outside_the_views_leaves_the_image_as_it_was(z, depth_precision):
    """Up to float32 rounding of the paths themselves (two units in the last place of the longest);
    before, the scene's depths were measured from the centre of the whole scene's box: at 1e6 mm
    they changed by 1.8e-3 mm, at 1e8 mm by 0.19 mm."""
    alone = path_lengths(UNIT_SCENE, depth_precision)
    with_cube = path_lengths(UNIT_SCENE + [far_cube(z)], depth_precision)
    change = float(np.abs(with_cube - alone).max())
    print(f"cube at z = {z:g} mm ({depth_precision} depth): paths change by {change:.3g} mm at most")
    assert alone.max() > 50.0
    assert change <= 2 * np.spacing(np.float32(alone.max()))


def test_a_scene_wider_than_float64_keeps_is_refused_naming_the_objects():
    with pytest.raises(SceneError, match=r"objects 'ball' and 'far' span 1e\+14 mm along z"):
        load_scene(scene_dict(UNIT_SCENE + [far_cube(1e14)], MATERIALS, GEOMETRY))


def test_one_stray_vertex_far_away_is_refused_naming_its_object():
    """A closed tetrahedron whose fourth corner went to 1e30 mm (before: an all-zero image, exit 0)."""
    needle = ("needle", "water", 0, [[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 1e30]],
              [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    with pytest.raises(SceneError, match="object 'needle' spans 1e\\+30 mm along z; a scene must fit in 1e\\+09 mm"):
        load_scene(scene_dict(UNIT_SCENE + [needle], MATERIALS, GEOMETRY))
