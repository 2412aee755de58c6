"""The heel effect (``"cathode_side"`` of a tube spectrum, and its approximation for CSV and
inline spectra, ``tube.AnodeHeel``) against SpekPy's off-axis spectra used directly: each
detector row's flat field and line integral from an energy integration over SpekPy's 0.25 keV
samples at that row's position (x along the anode-cathode axis, z = sdd), with SpekPy's own
inverse square taken out (the scene's ``inverse_square`` is that fall-off) and water's mu from
xraylib. Skipped without the optional package spekpy (the tube model's own
requirement).
"""

import numpy as np
import pytest
import xraylib

from analytic import circular_geometry, scene_dict
from xray_projector.compute import SceneError, load_scene, render
from xray_projector.compute.physics.tube import AnodeHeel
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


# --- the heel effect of a CSV or inline spectrum: tube.AnodeHeel, the anode's self-filtration

HEEL_KVP, HEEL_ANGLE, HEEL_SDD = 100.0, 12.0, 1000.0  # neither the kVp nor the angle is one the depth was fitted at


def spekpy_spectrum(offset_mm, kvp=HEEL_KVP, angle=HEEL_ANGLE, sdd=HEEL_SDD):
    tube = spekpy.Spek(kvp=kvp, th=angle, dk=0.25, x=offset_mm / 10.0, z=sdd / 10.0)
    tube.filter("Al", 2.5)
    energies, fluence = tube.get_spectrum()
    return energies, fluence * 0.25 * (1.0 + (offset_mm / sdd) ** 2)


def flat_and_water(energies, photons, water_mm=200.0):
    """Energy-weighted flat field and the line integral through ``water_mm`` of water."""
    flat = np.dot(energies, photons)
    return flat, -np.log(np.dot(energies * photons, np.exp(-water_mu(energies) * water_mm)) / flat)


@pytest.mark.parametrize("offset_mm", [-120.0, -60.0, 60.0, 120.0])
def test_anode_heel_approximation_follows_spekpy_off_axis_spectra(offset_mm):
    """The approximation's weights on SpekPy's central spectrum against SpekPy's own spectrum
    ``offset_mm`` towards the cathode (up to 6.8 degrees): flat field within 2.5 %, the line
    integral through 200 mm of water within 0.012 (docs/physics.md)."""
    energies, central = spekpy_spectrum(0.0)
    _, off_axis = spekpy_spectrum(offset_mm)
    weights = AnodeHeel(HEEL_ANGLE, "+v", HEEL_KVP).relative_photons(energies, [offset_mm], HEEL_SDD)[:, 0]
    flat0, _ = flat_and_water(energies, central)
    flat_model, water_model = flat_and_water(energies, central * weights)
    flat_true, water_true = flat_and_water(energies, off_axis)
    print(f"{offset_mm:+.0f} mm: flat {flat_model / flat0:.4f} (SpekPy {flat_true / flat0:.4f}), "
          f"200 mm water {water_model:.4f} (SpekPy {water_true:.4f})")
    assert flat_model / flat_true == pytest.approx(1.0, abs=0.025)
    assert water_model == pytest.approx(water_true, abs=0.012)
    assert abs(flat_true / flat0 - 1.0) > 0.02  # the effect being approximated is larger than the tolerance


def test_csv_spectrum_heel_rows_in_a_render(tmp_path):
    """A CSV of SpekPy's central spectrum with "cathode_side" renders rows whose flat fields and
    line integrals follow SpekPy's off-axis spectra within the approximation's tolerance."""
    energies, central = spekpy_spectrum(0.0, 120.0, 12.0, SDD)
    np.savetxt(tmp_path / "tube.csv", np.stack([energies, central], 1), delimiter=",", header="keV, photons")
    vertices, triangles = uv_sphere((0.0, 0.0, 0.0), 30.0, 24, 48)
    data = scene_dict([("ball", "water", 0, vertices, triangles)], {"water": {"composition": "H2O", "density": 1.0}},
                      circular_geometry(detector=DETECTOR, pixel_size=PIXEL, sid=SID, sdd=SDD))
    data["spectrum"] = {"csv": "tube.csv", "cathode_side": "+v", "anode_angle_deg": 12}
    out = render(load_scene(data, tmp_path), outputs=("line_integral", "counts", "path_length"))
    counts, line_integral = out["counts"][0].astype(np.float64), out["line_integral"][0].astype(np.float64)
    lengths = out["path_length.water"][0].astype(np.float64)
    offsets = (np.arange(DETECTOR[1]) - (DETECTOR[1] - 1) / 2) * PIXEL[1]
    flat0 = np.dot(energies, central)
    for row in (0, 5):
        row_energies, fluence = spekpy_spectrum(offsets[row], 120.0, 12.0, SDD)
        assert counts[row, 0] == pytest.approx(np.dot(row_energies, fluence) / flat0, rel=0.025)
        _, truth = flat_and_water(row_energies, fluence, lengths[row, 5])
        assert line_integral[row, 5] == pytest.approx(truth, abs=0.005)
    assert counts[0, 0] < 0.9 * counts[5, 0]  # the anode side is darker


@pytest.mark.parametrize("spectrum, fragment", [
    ({"energy_keV": 70, "cathode_side": "+v"}, "kVp"),
    ({"tube": {"kvp": 100}, "cathode_side": "+v"}, "tube's own"),
    ({"energies_keV": [40, 60], "photons": [1, 1], "anode_angle_deg": 10}, "cathode_side"),
    ({"energies_keV": [40, 60], "photons": [1, 1], "cathode_side": "up"}, "cathode_side"),
    ({"energies_keV": [40, 60], "photons": [1, 1], "cathode_side": "+u", "anode_angle_deg": 95}, "anode_angle_deg"),
])
def test_bad_heel_fields_are_one_line_errors(spectrum, fragment):
    vertices, triangles = uv_sphere((0.0, 0.0, 0.0), 30.0, 8, 16)
    data = scene_dict([("ball", "water", 0, vertices, triangles)], {"water": {"composition": "H2O", "density": 1.0}},
                      circular_geometry(detector=DETECTOR, pixel_size=PIXEL, sid=SID, sdd=SDD))
    data["spectrum"] = spectrum
    with pytest.raises(SceneError, match="spectrum") as info:
        load_scene(data)
    assert fragment in str(info.value) and "\n" not in str(info.value)
