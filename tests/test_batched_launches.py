"""Views drawn side by side in one launch per stage (compute/opencl/projector.py, issue 17).

The truth is the same render with one view per launch, the way every view was drawn before
(and still is when redrawn): each view has its own regions of the projected vertices, list
heads, append buffer, large-triangle list and sort scratch, so the images must be bit-identical
and every view must draw the same fragments, for moving and static objects, large triangles,
cylindrical detectors, launches of unequal size and views that overflow their pools.
"""

from pathlib import Path

import pytest

from analytic import circular_geometry, scene_dict
from bit_identity import OUTPUTS, assert_bit_identical
from xray_projector.compute import load_scene
from xray_projector.compute.opencl.projector import Projector
from xray_projector.compute.shapes.primitives import box, uv_sphere

SAMPLES = Path(__file__).resolve().parent.parent / "sample_scenes"


class LaunchCounting(Projector):
    """A projector drawing at most ``per_launch`` views side by side (None: as many as fit),
    recording how many each first-pass launch drew."""

    per_launch = None

    def _slots_per_launch(self, packed, targets, sizes, n):
        chosen = super()._slots_per_launch(packed, targets, sizes, n)
        chosen = chosen if self.per_launch is None else min(chosen, self.per_launch)
        self.launches = getattr(self, "launches", []) + [chosen]
        return chosen


def side_by_side_and_alone(scene, views=None, per_launch=None, **options):
    """Images and per-view fragment counts drawn ``per_launch`` views to a launch, and one by one."""
    results = {}
    for limit in (per_launch, 1):
        projector = LaunchCounting(**options)
        projector.side_by_side = True  # the device rule draws views one by one on a CPU device
        projector.per_launch = limit
        images = projector.render(scene, views=views, outputs=OUTPUTS)
        results[limit] = (images, [v.fragments for v in projector.stats.views], projector.launches)
    return results[per_launch], results[1]


@pytest.fixture(scope="module")
def mesh_scene():
    sphere = uv_sphere((10.0, 0.0, 0.0), 30.0, 24, 48)
    slab = box((-20.0, -15.0, -25.0), (25.0, 15.0, 25.0))  # 12 triangles, each over the large threshold
    objects = [("ball", "bone", 1, *sphere), ("slab", "water", 0, *slab)]
    return load_scene(scene_dict(objects, {"water": 0.02, "bone": 0.05},
                                 circular_geometry(views=7, detector=(64, 48), pixel_size=(3.0, 3.0))))


def assert_same_render(together, alone):
    (images, fragments, launches), (single_images, single_fragments, _) = together, alone
    assert max(launches) > 1, "no launch drew several views: nothing compared"
    assert min(fragments) > 0
    assert fragments == single_fragments
    assert_bit_identical(images, single_images)


@pytest.mark.parametrize("device_tessellation", [False, True], ids=["host NURBS", "device NURBS"])
def test_moving_nurbs_views_side_by_side_equal_views_alone(opencl_device, device_tessellation):
    """The heart phantom: every view at its own time, so each slot projects its own moving block
    (tessellated on the device, all the batch's times in one launch per stage, or on the host)."""
    scene = load_scene(SAMPLES / "heart_phantom.json")
    together, alone = side_by_side_and_alone(scene, [0, 13, 14, 15, 100], device=opencl_device, batch_views=5,
                                             device_tessellation=device_tessellation)
    assert together[0]["line_integral"].max() > 1.0
    assert_same_render(together, alone)


def test_static_meshes_with_large_triangles_side_by_side_equal_views_alone(opencl_device, mesh_scene):
    """Seven views in batches of four, at most three to a launch: launches of 3, 1, 3 views."""
    together, alone = side_by_side_and_alone(mesh_scene, None, per_launch=3, device=opencl_device, batch_views=4)
    assert together[2] == [3, 3]
    assert together[0]["path_length.water"].max() > 30.0
    assert_same_render(together, alone)


def test_cylindrical_views_side_by_side_equal_views_alone(opencl_device):
    geometry = circular_geometry(views=4, detector=(64, 48), pixel_size=(3.0, 3.0), detector_shape="cylindrical")
    scene = load_scene(scene_dict([("ball", "bone", 1, *uv_sphere((10.0, 0.0, 0.0), 30.0, 24, 48))], {"bone": 0.05},
                                  geometry))
    together, alone = side_by_side_and_alone(scene, None, device=opencl_device, batch_views=4)
    assert_same_render(together, alone)


def test_views_overflowing_their_pools_side_by_side_are_redrawn_the_same(opencl_device, mesh_scene):
    """Pools far too small for the first pass: every view overflows and is redrawn alone, some in
    bands of rows; the side-by-side first pass must not have left anything behind."""
    options = dict(device=opencl_device, batch_views=7, min_fragments=16, initial_fragments_per_pixel=0.01,
                   max_fragments=6000)
    together, alone = side_by_side_and_alone(mesh_scene, None, **options)
    assert_same_render(together, alone)
