"""Motion blur within a view (geometry ``exposure_time``, ``exposure_samples``): a NURBS sphere
moving across the field during the exposure against the time average of its closed-form
transmission, exp(-mu * chord), over 400 sub-frames of the same motion, and the adaptive sample
count against the centre's travel on the detector.
"""

from __future__ import annotations

import numpy as np
import pytest

from analytic import pixel_rays, sphere_chord
from xray_projector.compute import load_scene, render
from xray_projector.compute.shapes.nurbs.library import ELLIPSOID_SPEC, ellipsoid_net
from xray_projector.compute.shapes.nurbs.surface import TimeModel

RADIUS, MU, SPEED = 15.0, 0.02, 40.0  # mm, 1/mm, mm per unit of scene time along +x
KEY_TIMES = list(np.linspace(-1.0, 1.0, 9))
EXPOSURE = 0.5  # at the view time 0.1 the ball moves from about x = -6 to x = 14
TOLERANCE_MM = 0.01


def moving_ball_scene(**exposure) -> dict:
    nets = [ellipsoid_net((SPEED * t, 0.0, 5.0), (RADIUS,) * 3) for t in KEY_TIMES]
    ball = {"name": "ball", "type": "nurbs_surface", "material": "water", "control_points": [n.tolist() for n in nets],
            "times": KEY_TIMES, "tolerance_mm": TOLERANCE_MM, **ELLIPSOID_SPEC}
    geometry = {"type": "circular", "sid": 800.0, "sdd": 1200.0, "detector": [48, 32], "pixel_size": [1.5, 1.5],
                "times": [0.1], **exposure}
    return {"format": "xray-projector-scene", "version": 1, "materials": {"water": {"mu": MU}}, "objects": [ball],
            "geometry": geometry}


def centre_at(t: float) -> np.ndarray:
    """The ball's centre as the keys' time model moves it (a rigid translation of the net)."""
    model = TimeModel(KEY_TIMES, "clamp", "interpolating")
    coefficients = model.prefilter(np.array([[SPEED * k, 0.0, 5.0] for k in KEY_TIMES]))
    taps, weights = model.taps(t)
    return weights @ coefficients[taps]


def blurred_bounds(o, d, times):
    """-ln of the mean transmission over ``times`` of balls a tessellation tolerance smaller and
    larger: the tessellated ball (vertices on the sphere, chords within ``tolerance_mm``) lies
    between them."""
    def line_integral(radius):
        chords = [sphere_chord(o, d, centre_at(t), radius) for t in times]
        return -np.log(np.mean([np.exp(-MU * c) for c in chords], axis=0))

    return line_integral(RADIUS - TOLERANCE_MM), line_integral(RADIUS)


def test_a_moving_ball_blurs_as_its_averaged_closed_form_transmission():
    scene = load_scene(moving_ball_scene(exposure_time=EXPOSURE, exposure_samples=64))
    blurred = render(scene)["line_integral"][0]
    o, d = pixel_rays(scene.geometry.matrices[0], 48, 32)
    low, high = blurred_bounds(o, d, 0.1 + EXPOSURE * ((np.arange(400) + 0.5) / 400 - 0.5))
    slack = 1e-3  # 64 sub-frames against 400, and float32
    assert np.all((blurred >= low - slack) & (blurred <= high + slack))
    still = render(load_scene(moving_ball_scene()))["line_integral"][0]
    low_still, high_still = blurred_bounds(o, d, [0.1])
    assert np.all((still >= low_still - 1e-4) & (still <= high_still + 1e-4))
    assert np.abs(blurred - still).max() > 0.1  # the blur is far larger than the tolerance


def test_the_sample_count_follows_the_travel_on_the_detector():
    scene = load_scene(moving_ball_scene(exposure_time=EXPOSURE))
    matrix = scene.geometry.matrices[0]
    ends = [matrix @ np.append(centre_at(0.1 + s * EXPOSURE / 2), 1.0) for s in (-1, 1)]
    travel = np.linalg.norm(ends[1][:2] / ends[1][2] - ends[0][:2] / ends[0][2])  # about 20 mm x 1.5 / 1.5 mm
    assert 15 < travel < 25
    # vertices nearer the source move farther on the detector than the centre, by at most r / (sid - r)
    assert np.ceil(travel) <= scene.geometry.exposure_samples <= np.ceil(travel * (1 + RADIUS / (800.0 - RADIUS))) + 1
    assert load_scene(moving_ball_scene()).geometry.exposure_samples == 1


@pytest.mark.parametrize("field, value, message", [("exposure_time", -1.0, "exposure_time"),
                                                   ("exposure_samples", 65, "exposure_samples")])
def test_bad_exposure_fields_are_refused_naming_them(field, value, message):
    from xray_projector.compute import SceneError

    with pytest.raises(SceneError, match=f"field '{message}'"):
        load_scene(moving_ball_scene(**{"exposure_time": EXPOSURE, field: value}))


def test_gradients_refuse_an_exposure_naming_the_field():
    from xray_projector.compute import SceneError
    from xray_projector.compute.gradients import vjp

    with pytest.raises(SceneError, match="geometry: field 'exposure_time': gradients are made for views at one time"):
        vjp(load_scene(moving_ball_scene(exposure_time=EXPOSURE)), np.ones((1, 32, 48)), wrt=("mu",))
