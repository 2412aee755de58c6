"""The heel effect (``"cathode_side"`` of a tube spectrum) against SpekPy's off-axis spectra
used directly: each detector row's flat field and line integral from an energy integration over
SpekPy's 0.25 keV samples at that row's position (x along the anode-cathode axis, z = sdd),
with SpekPy's own inverse square taken out (the scene's ``inverse_square`` is that fall-off) and
water's mu from xraylib. Skipped without the optional package spekpy (the tube model's own
requirement).
"""

import numpy as np
import pytest
import xraylib

from analytic import circular_geometry, scene_dict
from xray_projector.compute import load_scene, render
from xray_projector.compute.shapes.primitives import uv_sphere

spekpy = pytest.importorskip("spekpy")

SID, SDD = 800.0, 1200.0
DETECTOR, PIXEL = (10, 6), (16.0, 60.0)  # six rows: 150 mm to either side, 7 degrees off the axis
TUBE = {"kvp": 120, "anode_angle_deg": 12, "filtration_mm": {"Al": 2.5}, "cathode_side": "+v"}
WATER = xraylib.CompoundParser("H2O")


def water_mu(energies):
    return np.array([sum(w * xraylib.CS_Total(z, float(e)) for z, w in zip(WATER["Elements"], WATER["massFractions"]))
                     for e in energies]) / 10.0


def spekpy_row(offset_mm):
    """Energies and photons at ``offset_mm`` towards the cathode, on the detector plane, without SpekPy's inverse square."""
    tube = spekpy.Spek(kvp=120, th=12, dk=0.25, x=offset_mm / 10.0, z=SDD / 10.0)
    tube.filter("Al", 2.5)
    energies, fluence = tube.get_spectrum()
    return energies, fluence * (1.0 + (offset_mm / SDD) ** 2)


def test_heel_effect_rows_follow_spekpy_off_axis_spectra():
    vertices, triangles = uv_sphere((0.0, 0.0, 0.0), 30.0, 24, 48)
    data = scene_dict([("ball", "water", 0, vertices, triangles)], {"water": {"composition": "H2O", "density": 1.0}},
                      circular_geometry(detector=DETECTOR, pixel_size=PIXEL, sid=SID, sdd=SDD))
    data["spectrum"] = {"tube": TUBE, "bin_width_keV": 1.0}
    scene = load_scene(data)
    out = render(scene, outputs=("line_integral", "counts", "path_length"))
    counts, line_integral = out["counts"][0].astype(np.float64), out["line_integral"][0].astype(np.float64)
    lengths = out["path_length.water"][0].astype(np.float64)
    offsets = (np.arange(DETECTOR[1]) - (DETECTOR[1] - 1) / 2) * PIXEL[1]  # rows: +v is down, towards the cathode

    e0, f0 = spekpy_row(0.0)
    central = np.dot(e0, f0)
    assert lengths[:, 0].max() == 0 and lengths[2, 5] > 40 and lengths[3, 5] > 40
    for row in (0, 2, 3, 5):
        energies, fluence = spekpy_row(offsets[row])
        # vacuum (column 0): the flat field of this row relative to the central ray's, energy-weighted
        assert counts[row, 0] == pytest.approx(np.dot(energies, fluence) / central, rel=2e-4)
        # through the ball: the line integral of this row's own spectrum
        truth = -np.log(np.dot(energies * fluence, np.exp(-water_mu(energies) * lengths[row, 5]))
                        / np.dot(energies, fluence))
        assert line_integral[row, 5] == pytest.approx(truth, abs=2e-4)
    print("heel: flat field per row", np.round(counts[:, 0], 4), "line integral per row through the ball",
          np.round(line_integral[:, 5], 4))
    # the anode side (row 0) gets fewer photons than the cathode side (row 5), and a harder beam
    assert counts[0, 0] < 0.97 * counts[5, 0]
    central_only = render(load_scene({**data, "spectrum": {"tube": {k: v for k, v in TUBE.items() if k != "cathode_side"},
                                                           "bin_width_keV": 1.0}}), outputs=("line_integral",))
    assert line_integral[2, 5] < central_only["line_integral"][0][2, 5] - 1e-3
