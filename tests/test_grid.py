"""The anti-scatter grid's penetrable strips (compute/physics/grid.py, kernels/grid.cl; docs/physics.md,
"Septal penetration"): the closed form against a Monte Carlo of photons through a pitch, its geometric
limit, the device's float closed form, the scene fields and the scatter estimate through them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from test_scatter import THIN_BALL, thin_ball, water_ball_scene
from xray_projector.compute import load_scene, render
from xray_projector.compute.errors import SceneError
from xray_projector.compute.physics.grid import strip_transmission, strips_of
from xray_projector.compute.physics.materials import material_from_spec

GRID = strips_of(ratio=10.0, lines_per_cm=60.0, strip_um=30.0)  # a typical grid (Day & Dance 1983's range)
LEAD = material_from_spec("lead", {"composition": "Pb", "density": 11.35})
AIR = material_from_spec("air", {"database": "air"})
PROBE = Path(__file__).parent / "kernels" / "grid_probe.cl"


def monte_carlo_transmission(tan_across: float, mu_strip: float, mu_space: float, count: int, seed: int) -> tuple:
    """Photons at random entry positions in a pitch: each one's exact path through the strips (the
    crossings of its straight line with every strip face it passes), its mean transmission and standard error."""
    rng = np.random.default_rng(seed)
    entry = rng.uniform(0.0, GRID.pitch, count)
    shift = GRID.height * abs(tan_across)
    first, last = np.floor(entry / GRID.pitch), np.floor((entry + shift) / GRID.pitch)
    lead = np.zeros(count)
    for k in range(int(last.max() - first.min()) + 1):  # the strip [k p, k p + t) of each photon's k-th pitch
        start = (first + k) * GRID.pitch
        inside = np.minimum(entry + shift, start + GRID.thickness) - np.maximum(entry, start)
        lead += np.where(first + k <= last, np.maximum(inside, 0.0), 0.0)
    path = GRID.height * np.sqrt(1.0 + tan_across**2)
    lead_path = np.where(shift > 0, lead / max(shift, 1e-300), (np.mod(entry, GRID.pitch) < GRID.thickness)) * path
    passed = np.exp(-mu_strip * lead_path - mu_space * (path - lead_path))
    return passed.mean(), passed.std() / np.sqrt(count)


@pytest.mark.parametrize("energy_keV", [30.0, 60.0, 100.0])
@pytest.mark.parametrize("tan_across", [0.0, 0.004, 0.03, 0.08, 0.25])
def test_the_closed_form_equals_a_monte_carlo_through_a_pitch(energy_keV, tan_across):
    mu_strip, mu_space = float(LEAD.mu([energy_keV])[0]), float(AIR.mu([energy_keV])[0])
    mean, error = monte_carlo_transmission(tan_across, mu_strip, mu_space, 400_000, seed=int(energy_keV))
    closed = float(strip_transmission(tan_across, mu_strip, mu_space, GRID))
    assert abs(closed - mean) < 4 * error + 1e-6, (closed, mean, error)


def test_normal_incidence_passes_the_interspace_and_what_crosses_a_strip_lengthwise():
    mu_strip, mu_space = 5.7, 0.01
    expected = (GRID.interspace * np.exp(-mu_space * GRID.height)
                + GRID.thickness * np.exp(-mu_strip * GRID.height)) / GRID.pitch
    assert float(strip_transmission(0.0, mu_strip, mu_space, GRID)) == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("tan_across", [0.0, 0.02, 0.05, 0.09, 0.2])
def test_thin_opaque_strips_are_the_geometric_grid(tan_across):
    thin = strips_of(ratio=10.0, lines_per_cm=60.0, strip_um=1e-4)
    opaque = float(strip_transmission(tan_across, 1e9, 0.0, thin))
    assert opaque == pytest.approx(max(0.0, 1.0 - 10.0 * tan_across), abs=1e-5)


def test_the_device_closed_form_equals_numpy(opencl_queue):
    import pyopencl as cl

    from xray_projector.compute.opencl.device import enqueue_copy, kernel, new_buffer

    rng = np.random.default_rng(5)
    tan = np.concatenate([[0.0, 1e-5, 0.004], rng.uniform(-0.3, 0.3, 61)])
    secant = np.sqrt(1.0 + tan**2 + rng.uniform(0.0, 0.05, tan.size))
    mu_strip, mu_space = rng.uniform(0.5, 40.0, tan.size), rng.uniform(0.0, 0.05, tan.size)
    photons = np.stack([tan, secant, mu_strip, mu_space], axis=1).astype(np.float32)
    mf = cl.mem_flags
    out = np.empty(tan.size, np.float32)
    out_buf = new_buffer(opencl_queue.context, mf.WRITE_ONLY, out.nbytes)
    photon_buf = new_buffer(opencl_queue.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=photons)
    strips = np.array([GRID.pitch, GRID.thickness, GRID.height, 0.0], np.float32)
    kernel(opencl_queue.context, (str(PROBE),), "grid_probe")(opencl_queue, (tan.size,), None, out_buf, photon_buf,
                                                               strips)
    enqueue_copy(opencl_queue, out, out_buf)
    reference = strip_transmission(*photons[:, [0, 2, 3]].astype(np.float64).T, GRID, secant=photons[:, 1])
    np.testing.assert_allclose(out, reference, rtol=2e-4, atol=2e-6)


def grid_scene(grid: dict, multiple: bool = False) -> dict:
    return water_ball_scene(spectrum=60.0, scatter={"grid": grid, "multiple": multiple})


def test_penetrable_strips_give_the_primary_transmission_at_normal_incidence():
    scene = load_scene(grid_scene({"ratio": 10, "lines_per_cm": 60, "strip_um": 30}))
    expected = float(strip_transmission(0.0, LEAD.mu([60.0])[0], AIR.mu([60.0])[0], GRID))
    assert scene.imaging.scatter.primary_transmission == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("multiple", [False, True])
def test_scatter_behind_thin_opaque_strips_is_the_geometric_grids(multiple, opencl_device):
    """The device sum and the multiple-scatter shares with penetrable strips, at the opaque thin limit,
    against the geometric model of primary transmission 1 (the scatter output is per primary passed)."""
    geometric = {"ratio": 10, "lines_per_cm": 60, "primary_transmission": 1.0}
    # 3 um strips of mu 1000/mm: a photon crossing them at any angle goes through h t / p = 30 um of them,
    # e^-30; no larger mu: the float closed form's differences of F lose mu h eps p / (h tan a) of the exponent
    thin = {"ratio": 10, "lines_per_cm": 60, "strip_um": 3.0, "strip_material": {"mu": 1000.0},
            "interspace_material": {"mu": 0.0}}
    images = [render(load_scene(grid_scene(g, multiple)), outputs=("scatter",))["scatter"] for g in (geometric, thin)]
    # photons grazing a strip's corner (a path below 1/mu through it) pass: ~2 tan(a) / (mu p) of those arriving,
    # 0.4 % at tan 0.3, of the little the geometric grid passes towards the detector's edge
    np.testing.assert_allclose(images[1], images[0], rtol=2e-3, atol=2e-3 * images[0].max())


def test_penetration_passes_more_scatter_than_opaque_strips_of_the_same_interspace(opencl_device):
    opaque = {"ratio": 10, "lines_per_cm": 60, "strip_um": 30, "strip_material": {"mu": 1e6}}
    lead = {"ratio": 10, "lines_per_cm": 60, "strip_um": 30}
    scatter = [render(load_scene(grid_scene(g)), outputs=("scatter",))["scatter"].mean() for g in (opaque, lead)]
    assert scatter[1] > 1.05 * scatter[0]


def test_single_scatter_of_a_thin_ball_behind_lead_strips_equals_the_closed_form(opencl_device):
    """tests/test_scatter.py's optically thin ball, behind 30 um lead strips of ratio 6: each receiving
    pixel's Compton photons pass with the numpy closed form at their energy, the Rayleigh ones at 60 keV,
    at the pixel's angle across the strips to its focal direction (the scatter output is per primary
    passed, so over the strips' normal-incidence transmission)."""
    import xraylib

    setup, strips = THIN_BALL, strips_of(ratio=6.0, lines_per_cm=60.0, strip_um=30.0)
    scene, volume, per_mm = thin_ball({"cell_px": 33, "multiple": False, "grid": {
        "ratio": 6.0, "lines_per_cm": 60.0, "strip_um": 30.0}})
    scatter = render(load_scene(scene), outputs=("intensity",))["scatter"][0]
    primary = float(strip_transmission(0.0, LEAD.mu([60.0])[0], AIR.mu([60.0])[0], strips))
    width, height = setup.detector
    for row, column in ((115, 214), (115, 280), (16, 148), (49, 247), (115, 16)):  # off the ball's own cell
        offset = np.array([column + 0.5 - width / 2, 0.0, -(row + 0.5 - height / 2)]) * setup.pixel_mm
        offset[1] = setup.sdd - setup.sid  # from the ball's centre to the pixel, the source at y = -sid
        r = np.linalg.norm(offset)
        cos = offset[1] / r
        focal = offset + np.array([0.0, setup.sid, 0.0])
        tan_across = offset[0] / offset[1] - focal[0] / focal[1]
        secant = r * np.linalg.norm(focal) / (offset @ focal)
        theta, scattered = np.arccos(cos), 60.0 / (1.0 + 60.0 / 510.99895 * (1.0 - cos))
        passed = [float(strip_transmission(tan_across, LEAD.mu([e])[0], AIR.mu([e])[0], strips, secant))
                  for e in (scattered, 60.0)]
        dmu = sum(k * (xraylib.DCS_Compt(z, 60.0, theta) * scattered / 60.0 * passed[0]
                       + xraylib.DCS_Rayl(z, 60.0, theta) * passed[1]) for z, k in per_mm)
        expected = volume * (setup.sdd / setup.sid) ** 2 * dmu * setup.pixel_mm**2 * cos / r**2 / primary
        assert scatter[row, column] == pytest.approx(expected, rel=0.01), (row, column, tan_across)


@pytest.mark.parametrize("grid, multiple, field", [
    ({"ratio": 10, "lines_per_cm": 60, "strip_um": 200}, False, "strip_um"),
    ({"ratio": 10, "lines_per_cm": 60, "strip_um": 30, "primary_transmission": 0.7}, False, "primary_transmission"),
    ({"ratio": 10, "lines_per_cm": 60, "strip_um": 30, "strip_material": {"density": 3}}, False, "strip_material"),
    ({"ratio": 20, "lines_per_cm": 60}, True, "ratio"),
])
def test_bad_grid_fields_are_refused_naming_them(grid, multiple, field):
    with pytest.raises(SceneError, match=field) as error:
        load_scene(grid_scene(grid, multiple))
    assert "\n" not in str(error.value)


def test_a_ratio_above_the_tables_is_read_for_the_first_order_alone():
    scene = load_scene(grid_scene({"ratio": 20, "lines_per_cm": 60}, multiple=False))
    assert scene.imaging.scatter.grid.ratio == 20
