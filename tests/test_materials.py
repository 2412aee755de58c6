"""Materials database (compute/physics/materials.py) and spectra (compute/physics/spectrum.py)."""

import json

import numpy as np
import pytest

xraylib = pytest.importorskip("xraylib")

from xray_projector.compute.errors import SceneError
from xray_projector.compute.physics.materials import TISSUE_TABLE, attenuation_table, database_names, material_from_spec
from xray_projector.compute.physics.spectrum import Spectrum, load_spectrum_csv, spectrum_from_samples, spectrum_from_spec

# mu/rho at 70 keV in cm^2/g, total attenuation with coherent scattering (NIST XCOM values, docs/physics.md)
NIST_70KEV = {
    "water": 0.1929,
    "soft_tissue": 0.1916,
    "blood": 0.1921,
    "cortical_bone": 0.2570,
    "adipose": 0.1875,
}


@pytest.mark.parametrize("name, expected", sorted(NIST_70KEV.items()))
def test_tissue_mass_attenuation_matches_nist_at_70_kev(name, expected):
    material = material_from_spec(name, {"database": name})
    assert material.mass_attenuation(70.0) == pytest.approx(expected, rel=0.005)


def test_iodine_and_water_by_formula_match_nist():
    water = material_from_spec("w", {"composition": "H2O", "density": 1.0})
    iodine = material_from_spec("i", {"composition": "I", "density": 4.93})
    assert water.mu(70.0) == pytest.approx(0.01929, rel=0.005)  # 1/mm
    assert iodine.mass_attenuation(70.0) == pytest.approx(5.016, rel=0.005)
    assert iodine.mu(70.0) == pytest.approx(4.93 * 5.016 / 10, rel=0.005)


def test_compound_equals_xraylib_cs_total_cp_and_mixture_by_mass_fraction():
    energies = np.array([20.0, 33.0, 33.5, 70.0, 140.0])
    apatite = material_from_spec("ha", {"composition": "Ca10(PO4)6(OH)2", "density": 3.16})
    expected = [xraylib.CS_Total_CP("Ca10(PO4)6(OH)2", float(e)) for e in energies]
    np.testing.assert_allclose(apatite.mass_attenuation(energies), expected, rtol=1e-12)
    mixture = material_from_spec("mix", {"composition": {"H2O": 0.9, "NaCl": 0.1}, "density": 1.07})
    water, salt = (xraylib.CS_Total_CP(f, 70.0) for f in ("H2O", "NaCl"))
    assert mixture.mass_attenuation(70.0) == pytest.approx(0.9 * water + 0.1 * salt, rel=1e-12)


def test_icru44_composition_defaults_to_table_density_and_density_overrides():
    table = json.loads(TISSUE_TABLE.read_text())
    assert "ICRU Report 44" in table["source"]
    for entry in table["materials"].values():
        if "mass_fractions" in entry:
            assert sum(entry["mass_fractions"].values()) == pytest.approx(1.0, abs=1e-6)
    bone = material_from_spec("b", {"composition": "icru44:cortical_bone"})
    assert bone.density == 1.92
    dense = material_from_spec("b", {"database": "bone", "density": 2.0})
    assert dense.mu(70.0) == pytest.approx(bone.mu(70.0) * 2.0 / 1.92, rel=1e-12)
    assert {"blood", "soft_tissue", "cortical_bone", "adipose", "lung", "water", "air"} <= set(database_names())


def test_iodine_contrast_adds_concentration_times_iodine_mass_attenuation():
    energies = np.array([30.0, 40.0, 70.0])
    blood = material_from_spec("blood", {"database": "blood"})
    contrast = material_from_spec("lv", {"iodine_mg_per_ml": 10, "base": "blood"})
    iodine = np.array([xraylib.CS_Total(53, float(e)) for e in energies])
    np.testing.assert_allclose(contrast.mu(energies), blood.mu(energies) + 0.010 * iodine / 10.0, rtol=1e-12)
    assert contrast.density == pytest.approx(1.07)
    # iodine's K edge at 33.17 keV shows
    edge = material_from_spec("i", {"iodine_mg_per_ml": 5})
    water = material_from_spec("w", {"database": "water"})
    assert edge.mu(33.3) - water.mu(33.3) > 4 * (edge.mu(33.0) - water.mu(33.0))


def test_constant_mu_and_user_table_with_log_log_interpolation():
    constant = material_from_spec("c", {"mu": 0.02})
    np.testing.assert_array_equal(constant.mu([20, 70, 120]), [0.02, 0.02, 0.02])
    # a power law mu = a E^-3 is reproduced exactly between its table points
    rows = [[e, 50.0 * e**-3] for e in (20.0, 40.0, 80.0)]
    table = material_from_spec("t", {"table": rows})
    energies = np.array([20.0, 25.0, 33.0, 40.0, 57.0, 80.0])
    np.testing.assert_allclose(table.mu(energies), 50.0 * energies**-3, rtol=1e-12)
    single = material_from_spec("s", {"table": [[70.0, 0.03]]})
    assert single.mu(70.0) == pytest.approx(0.03)


def test_attenuation_table_shape_order_and_values():
    materials = {
        "bone": material_from_spec("bone", {"database": "cortical_bone"}),
        "water": material_from_spec("water", {"composition": "H2O", "density": 1.0}),
        "fixed": material_from_spec("fixed", {"mu": 0.5}),
    }
    energies = np.array([40.0, 70.0, 100.0])
    table = attenuation_table(materials, energies)
    assert table.shape == (3, 3)
    np.testing.assert_allclose(table[1], materials["water"].mu(energies))
    np.testing.assert_array_equal(table[2], 0.5)
    assert np.all(table[0] > table[1])


@pytest.mark.parametrize(
    "spec, fragments",
    [
        ({"composition": "Xq2O", "density": 1.0}, ["'bad'", "'composition'", "Xq2O"]),
        ({"composition": {"H": 0.5, "Zz": 0.5}, "density": 1.0}, ["'bad'", "'composition'", "Zz"]),
        ({"composition": {"H": 0.5, "O": 0.2}, "density": 1.0}, ["'bad'", "sum to 1"]),
        ({"composition": "H2O", "density": -1.0}, ["'bad'", "'density'", "positive"]),
        ({"composition": "H2O"}, ["'bad'", "'density'", "required"]),
        ({"database": "unobtainium"}, ["'bad'", "'database'", "unobtainium"]),
        ({"composition": "icru44:kidney"}, ["'bad'", "'composition'", "kidney"]),
        ({"table": []}, ["'bad'", "'table'", "empty"]),
        ({"table": [[60.0, 0.02], [60.0, 0.03]]}, ["'bad'", "'table'", "distinct"]),
        ({"table": [[60.0, -0.02]]}, ["'bad'", "'table'", "negative"]),
        ({"mu": -0.1}, ["'bad'", "'mu'"]),
        ({"mu": 0.1, "database": "blood"}, ["'bad'", "'mu'", "'database'"]),
        ({"iodine_mg_per_ml": -3}, ["'bad'", "'iodine_mg_per_ml'"]),
        ({}, ["'bad'", "needs one of"]),
    ],
)
def test_bad_material_specs_name_material_and_field(spec, fragments):
    with pytest.raises(SceneError) as info:
        material_from_spec("bad", spec, where="scene.json")
    for fragment in fragments:
        assert fragment in str(info.value)
    assert str(info.value).startswith("scene.json: material 'bad'")


def test_energies_outside_a_user_table_are_an_error():
    table = material_from_spec("tab", {"table": [[30.0, 0.05], [90.0, 0.017]]})
    with pytest.raises(SceneError, match=r"material 'tab': field 'table' covers 30 to 90 keV"):
        attenuation_table({"tab": table}, [20.0, 70.0])
    with pytest.raises(SceneError, match="material 'water'.*800 keV"):
        material_from_spec("water", {"database": "water"}).mu(5000.0)


# --------------------------------------------------------------------------- spectra


def test_monochromatic_spectrum():
    spectrum = Spectrum.monochromatic(70)
    assert spectrum.bins == 1 and spectrum.mean_energy == 70.0
    assert spectrum_from_spec(70).energies_keV.tolist() == [70.0]
    assert spectrum_from_spec({"energy_keV": 60}).energies_keV.tolist() == [60.0]
    with pytest.raises(SceneError, match="positive"):
        Spectrum.monochromatic(-5)


def test_csv_spectrum_is_read_and_rebinned_conserving_photons(tmp_path):
    energies = np.arange(10.25, 90.0, 0.5)
    photons = np.exp(-0.5 * ((energies - 50) / 15) ** 2) * 1e4
    path = tmp_path / "tube.csv"
    path.write_text("# simulated tube\nenergy_keV,photons\n" + "".join(f"{e},{n}\n" for e, n in zip(energies, photons)))
    raw = load_spectrum_csv(path, None)
    assert raw.bins == len(energies)
    for width in (1.0, 2.0, 5.0):
        binned = load_spectrum_csv(path, width)
        assert binned.photons.sum() == pytest.approx(photons.sum(), rel=1e-12)
        assert binned.mean_energy == pytest.approx(raw.mean_energy, rel=1e-9)
        assert np.all(np.diff(binned.edges_keV) == pytest.approx(width))
        inside = (binned.energies_keV >= binned.edges_keV[:-1]) & (binned.energies_keV <= binned.edges_keV[1:])
        assert np.all(inside)
    assert spectrum_from_spec({"csv": "tube.csv", "bin_width_keV": 2}, base_dir=tmp_path).bins == 40


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "no data rows"),
        ("# only a comment\n\n", "no data rows"),
        ("keV,photons\n", "no data rows"),
        ("20,5\n30,abc\n", "line 2"),
        ("20,5\n30\n", "line 2: expected two columns"),
        ("20,5\n-30,5\n", "line 2: energy must be positive"),
        ("20,5\n30,-1\n", "line 2: photon number must not be negative"),
        ("20,0\n30,0\n", "no photons"),
        ("20,1\n20,2\n", "appears twice"),
    ],
)
def test_malformed_spectrum_files_are_clear_errors(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(SceneError, match=message) as info:
        load_spectrum_csv(path)
    assert "bad.csv" in str(info.value)


def test_missing_spectrum_file_and_bad_bin_width(tmp_path):
    with pytest.raises(SceneError, match="cannot read spectrum file"):
        load_spectrum_csv(tmp_path / "missing.csv")
    with pytest.raises(SceneError, match="bin width"):
        spectrum_from_samples([20, 30], [1, 1], 0.0)
