"""The rasterizer's two work units (kernels/rasterize.cl, ``ROW_SPANS``; the device rule
``draws_row_spans``): rows that find their covered span (CPU devices) and single pixel centres
(GPUs). The truth for each is the other: the same centres must be drawn, so the images are
bit-identical, for both strategies and for large triangles (drawn by whole work-groups in row
segments or centre by centre). Each unit is also pinned against closed forms elsewhere
(tests/test_projector.py's thin rod runs with the device's own unit)."""

from pathlib import Path

import numpy as np
import pytest

from analytic import circular_geometry, scene_dict
from bit_identity import OUTPUTS, assert_bit_identical
from xray_projector.compute import load_scene
from xray_projector.compute.opencl import projector as projector_module
from xray_projector.compute.opencl.projector import Projector
from xray_projector.compute.shapes.primitives import box

SAMPLES = Path(__file__).resolve().parent.parent / "sample_scenes"


def images_by_unit(monkeypatch, scene, views, **options):
    """The images of ``views`` drawn by row spans and by single centres, each from its own projector."""
    images = {}
    for spans in (True, False):
        asked = []
        monkeypatch.setattr(projector_module, "draws_row_spans", lambda device, spans=spans: asked.append(device) or spans)
        images[spans] = Projector(**options).render(scene, views=views, outputs=OUTPUTS)
        assert asked, "the projector did not ask the device rule for its work unit"
    return images[True], images[False]


@pytest.mark.parametrize("strategy", ["global", "local"])
def test_heart_phantom_is_the_same_by_row_spans_and_by_centres(opencl_device, monkeypatch, strategy):
    scene = load_scene(SAMPLES / "heart_phantom.json")
    spans, centres = images_by_unit(monkeypatch, scene, [0, 57, 111], device=opencl_device, strategy=strategy)
    assert spans["line_integral"].max() > 1.0
    assert_bit_identical(spans, centres)


@pytest.mark.parametrize("strategy", ["global", "local"])
def test_large_triangles_are_the_same_by_row_spans_and_by_centres(opencl_device, monkeypatch, strategy):
    """Two boxes of 12 triangles over most of a fine detector: every triangle is large (over 256
    centres), and the inner one's faces seen edge-on give long thin rows."""
    slab = box((-60.0, -45.0, -30.0), (60.0, 45.0, 30.0))
    core = box((-20.0, -20.0, -20.0), (20.0, 20.0, 20.0))
    objects = [("slab", "water", 0, *slab), ("core", "bone", 1, *core)]
    scene = load_scene(scene_dict(objects, {"water": 0.02, "bone": 0.05},
                                  circular_geometry(views=3, detector=(160, 120), pixel_size=(1.0, 1.0))))
    spans, centres = images_by_unit(monkeypatch, scene, None, device=opencl_device, strategy=strategy)
    # view 0 looks along y: the slab's 90 mm of water, the core's 40 mm of bone replacing 40 of them
    chord_through_centre = 90.0 * 0.02 + 40.0 * (0.05 - 0.02)
    assert spans["line_integral"][0, 60, 80] == pytest.approx(chord_through_centre, rel=1e-5)
    assert np.count_nonzero(spans["line_integral"]) > 0.5 * spans["line_integral"].size
    assert_bit_identical(spans, centres)
