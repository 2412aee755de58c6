"""Imaging settings in the add-on: properties -> scene-file fields -> compute.load_scene -> renders.

bpy from PyPI with the add-on enabled from a temporary extension repository
(tests/blender_env.py). Renders use a 6 x 5 detector and one small sphere so
they stay quick on a CPU OpenCL device.
"""

from __future__ import annotations

import json
import os
import sys
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import blender_env  # noqa: E402  (sets BLENDER_USER_* before bpy)

from xray_projector.compute.physics.materials import material_from_spec  # noqa: E402

bpy = blender_env.bpy

IMAGING_KEYS = ("spectrum", "energy_keV", "detector", "n0", "seed", "rays_per_pixel", "focal_spot")


def mod(name):
    return blender_env.addon_module(name)


def tiny(scene):
    """One 2 cm sphere seen whole by a 6 x 5 detector of 8 mm pixels, one view."""
    blender_env.nurbs_sphere(radius_m=0.02)
    return blender_env.small_geometry(scene, width=6, height=5, pixel_mm=8.0, views=1)


def imaging_fields(scene) -> dict:
    data = mod("addon.api").scene_dict(scene)
    return {key: data[key] for key in IMAGING_KEYS if key in data}


def write_csv(path):
    # Samples at bin centres of 1 keV bins, so rebinning keeps them exactly (compute.physics.spectrum).
    path.write_text("keV, photons\n30.5, 1\n31.5, 3\n32.5, 4\n", encoding="utf-8")
    return path


# --------------------------------------------------------------------------- extraction


def test_defaults_write_no_imaging_field(scene):
    tiny(scene)
    assert imaging_fields(scene) == {}
    assert mod("compute").load_scene(mod("addon.api").scene_dict(scene)).imaging is None


def test_detector_model_fields_and_loaded_imaging(scene, tmp_path):
    props = tiny(scene)
    props.imaging = "DETECTOR"
    assert imaging_fields(scene) == {"spectrum": 70.0}  # the defaults of the detector model add nothing

    props.energy_kev = 60.0
    props.detector_kind = "PHOTON_COUNTING"
    props.thresholds_kev = "20, 45.5 , 50keV,"  # spaces, a unit and a trailing comma are fine
    props.detector_efficiency = 0.8
    props.psf_sigma = 0.5
    props.use_noise = True
    props.n0 = 5000.0
    props.seed = 7
    props.electronic_noise = 2.5
    assert imaging_fields(scene) == {
        "spectrum": 60.0,
        "energy_keV": 60.0,
        "detector": {"kind": "photon_counting", "thresholds_keV": [20.0, 45.5, 50.0], "efficiency": 0.8,
                     "psf_sigma_px": 0.5, "electronic_noise": 2.5},
        "n0": 5000.0,
        "seed": 7,
    }
    loaded = mod("compute").load_scene(mod("addon.api").scene_dict(scene))
    imaging = loaded.imaging
    assert imaging.spectrum.energies_keV.tolist() == [60.0] and loaded.energy_keV == 60.0
    assert imaging.detector.kind == "photon_counting" and imaging.detector.thresholds_keV == (20.0, 45.5, 50.0)
    assert imaging.detector.efficiency == pytest.approx(0.8)
    assert (imaging.detector.psf_sigma_px, imaging.detector.electronic_noise) == (0.5, 2.5)
    assert (imaging.n0, imaging.seed) == (5000.0, 7)

    props.use_noise = False  # seed and electronic noise belong to the noise
    assert "n0" not in imaging_fields(scene) and "seed" not in imaging_fields(scene)
    assert "electronic_noise" not in imaging_fields(scene)["detector"]


def test_csv_spectrum_is_resolved_next_to_the_blend_file(scene, tmp_path):
    props = tiny(scene)
    props.imaging = "DETECTOR"
    props.spectrum_source = "CSV"
    csv = write_csv(tmp_path / "tube.csv")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scene.blend"))
    props = bpy.context.scene.xray
    props.spectrum_csv = "//tube.csv"
    fields = imaging_fields(bpy.context.scene)
    assert fields == {"spectrum": {"csv": str(csv), "bin_width_keV": 1.0}}
    loaded = mod("compute").load_scene(mod("addon.api").scene_dict(bpy.context.scene), base_dir="/")
    spectrum = loaded.imaging.spectrum
    assert spectrum.energies_keV == pytest.approx([30.5, 31.5, 32.5])
    assert spectrum.fractions == pytest.approx([1 / 8, 3 / 8, 4 / 8])
    assert loaded.imaging.detector.kind == "energy_integrating" and loaded.imaging.n0 is None

    # the exported scene file carries the fields and a copy of the spectrum beside it
    path = mod("addon.api").export_scene(bpy.context.scene, tmp_path / "out" / "exported.json")
    document = json.loads(path.read_text())
    assert document["spectrum"] == {"csv": "exported_data/tube.csv", "bin_width_keV": 1.0}
    assert (tmp_path / "out" / "exported_data" / "tube.csv").read_text() == csv.read_text()
    again = mod("compute").load_scene(path).imaging.spectrum
    assert np.array_equal(again.energies_keV, spectrum.energies_keV)

    props.spectrum_csv = "//missing.csv"
    with pytest.raises(mod("compute.errors").XrayError, match=r"spectrum: CSV file .*missing\.csv does not exist"):
        mod("addon.api").scene_dict(bpy.context.scene)


def test_tube_spectrum_focal_spot_and_rays_per_pixel_fields(scene):
    props = tiny(scene)
    props.rays_per_pixel = 3
    props.use_focal_spot = True
    props.focal_spot_size = (0.8, 0.4)  # mm
    props.focal_spot_shape = "GAUSSIAN"
    props.focal_spot_auto_samples = False
    props.focal_spot_samples = 4
    assert imaging_fields(scene) == {
        "rays_per_pixel": 3,
        "focal_spot": {"size_mm": [0.8, 0.4], "shape": "gaussian", "samples": 4},
    }
    props.use_focal_spot = False
    assert mod("compute").load_scene(mod("addon.api").scene_dict(scene)).rays_per_pixel == 3

    props.rays_per_pixel = 1
    props.imaging = "DETECTOR"
    props.spectrum_source = "TUBE"
    props.tube_filter_cu = 0.1
    assert imaging_fields(scene) == {
        "spectrum": {"tube": {"kvp": 120.0, "anode_angle_deg": 12.0, "filtration_mm": {"Al": 2.5, "Cu": 0.1}},
                     "bin_width_keV": 1.0},
    }
    props.tube_kvp, props.tube_filter_al, props.tube_filter_cu, props.bin_width_kev = 80.0, 0.0, 0.0, 0.5
    assert imaging_fields(scene)["spectrum"] == {
        "tube": {"kvp": 80.0, "anode_angle_deg": 12.0, "filtration_mm": {}}, "bin_width_keV": 0.5,
    }


def test_api_overrides_use_the_settings_names(scene):
    tiny(scene)
    data = mod("addon.api").scene_dict(scene, imaging="DETECTOR", use_noise=True, n0=100.0, seed=3,
                                       detector_kind="PHOTON_COUNTING", thresholds_kev=(30, 60))
    assert (data["n0"], data["seed"], data["detector"]["thresholds_keV"]) == (100.0, 3, [30.0, 60.0])


# --------------------------------------------------------------------------- renders


def render(scene, **overrides):
    result = mod("addon.api").render_scene(scene, write_files=False, update_images=False, **overrides)
    return result.arrays


def test_noise_is_reproducible_per_seed(scene):
    props = tiny(scene)
    clean = render(scene)["line_integral"]
    props.imaging = "DETECTOR"
    props.use_noise = True
    props.n0 = 2000.0
    props.seed = 11
    first = render(scene)["line_integral"]
    second = render(scene)["line_integral"]
    assert first.shape == clean.shape == (1, 5, 6)
    assert np.array_equal(first, second)
    assert not np.array_equal(first, clean)
    assert np.abs(first - clean).max() < 0.2  # 2000 photons: a few per cent of noise
    props.seed = 12
    other = render(scene)["line_integral"]
    assert not np.array_equal(first, other)
    props.use_noise = False  # the noise-free detector model is Lambert-Beer again
    assert np.abs(render(scene)["line_integral"] - clean).max() < 1e-5


def test_cli_renders_the_imaging_settings_saved_in_the_blend_file(scene, tmp_path, capfd):
    props = tiny(scene)
    props.imaging = "DETECTOR"
    props.use_noise = True
    props.n0 = 500.0
    props.seed = 5
    expected = render(scene)["line_integral"]
    blend = tmp_path / "noisy.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    blender_env.reset()
    bpy.ops.wm.open_mainfile(filepath=str(blend))  # what `blender -b noisy.blend -c xray_projector ...` sees
    assert mod("addon.cli").main(["render", "--out", str(tmp_path / "out")]) == 0, capfd.readouterr().err
    channels, _ = mod("compute.io.output").read_exr(tmp_path / "out" / "view_0000.exr")
    assert np.array_equal(channels["line_integral"], expected[0])


def test_photon_counting_windows_become_separate_images_and_exr_channels(scene, tmp_path):
    props = tiny(scene)
    props.imaging = "DETECTOR"
    props.spectrum_source = "CSV"
    props.spectrum_csv = str(write_csv(tmp_path / "tube.csv"))
    props.detector_kind = "PHOTON_COUNTING"
    props.thresholds_kev = "30, 32"
    props.output_intensity = props.output_path_length = True
    props.output_dir = str(tmp_path / "out")
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    names = {"line_integral.30-32keV", "line_integral.32keV+", "intensity.30-32keV", "intensity.32keV+",
             "path_length.soft_tissue"}
    assert names <= {image.name.removeprefix("X-ray ") for image in bpy.data.images}
    channels, _ = mod("compute.io.output").read_exr(tmp_path / "out" / "view_0000.exr")
    assert set(channels) == names and all(a.shape == (5, 6) for a in channels.values())
    # the soft tissue preset's μ(E) from the physics module: window 32 keV+ holds the 32.5 keV bin alone,
    # window 30-32 keV the 30.5 and 31.5 keV bins with 1 and 3 photons (write_csv)
    tissue = material_from_spec("soft_tissue", {"database": "soft_tissue", "density": 1.0})
    mu_30, mu_31, mu_32 = tissue.mu([30.5, 31.5, 32.5])
    length = channels["path_length.soft_tissue"].astype(np.float64)
    assert length.max() > 30  # the 2 cm sphere is seen
    low = -np.log((np.exp(-mu_30 * length) + 3 * np.exp(-mu_31 * length)) / 4)
    np.testing.assert_allclose(channels["line_integral.32keV+"], mu_32 * length, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(channels["line_integral.30-32keV"], low, rtol=1e-5, atol=1e-5)

    props.thresholds_kev = "30"  # one window keeps the plain names
    assert set(render(scene, outputs=("line_integral",))) == {"line_integral"}


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize("thresholds, message", [
    ("40,abc", r"photon-counting thresholds \(keV\): 'abc' is not a number in '40,abc'"),
    ("50, 40", r"photon-counting thresholds \(keV\) must increase from one to the next, found 50, 40"),
    (" , ", r"photon-counting thresholds \(keV\): a photon-counting detector needs at least one threshold"),
])
def test_bad_thresholds_are_reports_naming_the_field(scene, tmp_path, capfd, thresholds, message):
    props = tiny(scene)
    props.imaging = "DETECTOR"
    props.detector_kind = "PHOTON_COUNTING"
    props.thresholds_kev = thresholds
    props.output_dir = str(tmp_path)
    with pytest.raises(RuntimeError, match=message):  # an operator's ERROR report, in a script
        bpy.ops.xray_projector.render()
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.xray_projector.export_scene(filepath=str(tmp_path / "s.json"))
    capfd.readouterr()
    assert mod("addon.cli").main(["render", "--out", str(tmp_path / "cli")]) == 1
    err = capfd.readouterr().err
    assert err.startswith("xray_projector: error: photon-counting thresholds (keV)") and "Traceback" not in err
    assert not any(tmp_path.iterdir())


def test_other_bad_values_name_their_setting(scene, tmp_path):
    tiny(scene)
    api = mod("addon.api")
    errors = mod("compute.errors")
    for overrides, message in (
        ({"n0": 0.0, "use_noise": True}, r"photons per pixel \(n0\) must be positive"),
        ({"seed": -1, "use_noise": True}, "noise seed must be a non-negative integer"),
        ({"detector_efficiency": 1.5}, r"detector efficiency must lie in \(0, 1\]"),
        ({"spectrum_source": "CSV"}, "no CSV file is chosen"),
        ({"energy_kev": -5.0}, r"energy \(keV\) must be positive"),
    ):
        with pytest.raises(errors.XrayError, match=message):
            api.scene_dict(scene, imaging="DETECTOR", **overrides)
    with pytest.raises(errors.XrayError, match="rays per pixel must be an integer from 1 to 16"):
        api.scene_dict(scene, rays_per_pixel=17)
    with pytest.raises(errors.XrayError, match="focal spot samples must be an integer from 1 to 8"):
        api.scene_dict(scene, use_focal_spot=True, focal_spot_auto_samples=False, focal_spot_samples=9)
    api.scene_dict(scene, use_focal_spot=True, focal_spot_samples=9)  # Auto Samples: the count is not read


# --------------------------------------------------------------------------- the panel


class FakeLayout:
    """Stands in for UILayout: records the properties a panel draws (and checks they exist)."""

    def __init__(self, log):
        self.log = log
        self.use_property_split = self.use_property_decorate = self.active = self.enabled = True

    def column(self, *args, **kwargs):
        return FakeLayout(self.log)

    row = column

    def prop(self, data, name, **kwargs):
        assert name in data.bl_rna.properties, f"{type(data).__name__} has no property {name!r}"
        self.log.append(name)

    def label(self, **kwargs):
        self.log.append(kwargs.get("text", ""))


def drawn(scene) -> list:
    log = []
    bpy.types.XRAY_PROJECTOR_PT_imaging.draw(SimpleNamespace(layout=FakeLayout(log)), SimpleNamespace(scene=scene))
    return log


def test_panel_shows_only_the_relevant_fields(scene):
    props = scene.xray
    assert drawn(scene) == ["imaging", "energy_kev", "rays_per_pixel", "use_focal_spot"]  # the materials' energy
    props.imaging = "DETECTOR"
    assert drawn(scene) == ["imaging", "spectrum_source", "energy_kev", "detector_kind", "detector_efficiency",
                            "psf_sigma", "use_noise", "use_scatter", "rays_per_pixel", "use_focal_spot"]
    props.spectrum_source = "CSV"
    props.detector_kind = "PHOTON_COUNTING"
    props.use_noise = True
    props.use_focal_spot = True
    shown = drawn(scene)
    assert {"spectrum_csv", "bin_width_kev", "thresholds_kev", "n0", "seed", "electronic_noise",
            "focal_spot_size", "focal_spot_shape", "focal_spot_auto_samples"} <= set(shown)
    assert "focal_spot_samples" not in shown  # Auto Samples (the default) chooses the count
    assert "energy_kev" not in shown and "tube_kvp" not in shown
    props.spectrum_source = "TUBE"
    props.thresholds_kev = "40,abc"
    shown = drawn(scene)
    assert {"tube_kvp", "tube_anode_angle", "tube_filter_al", "tube_filter_cu", "bin_width_kev"} <= set(shown)
    assert any("'abc' is not a number" in text for text in shown)  # the typo is shown while typing


# --------------------------------------------------------------------------- import (the inverse)


def imported_fields(scene) -> dict:
    """``scene_fields`` of the scene's imaging properties, as an export would write them."""
    settings = mod("addon.settings").scene_settings(scene)
    return mod("addon.imaging").scene_fields(settings)


def export_reset_import(scene, path):
    """Export ``scene``, start from an empty scene, import the file; the file's imaging fields and the new scene."""
    path = mod("addon.api").export_scene(scene, path)
    document = json.loads(path.read_text(encoding="utf-8"))
    fresh = blender_env.reset()
    warnings = []
    mod("addon.import_scene").import_scene(path, fresh, warnings=warnings)
    assert warnings == []
    return {key: document[key] for key in IMAGING_KEYS if key in document}, fresh


def test_import_round_trip_tube_photon_counting_noise_focal_spot(scene, tmp_path):
    props = tiny(scene)
    props.imaging = "DETECTOR"
    props.spectrum_source = "TUBE"
    props.tube_kvp, props.tube_filter_al, props.tube_filter_cu, props.bin_width_kev = 90.0, 1.5, 0.1, 0.5
    props.tube_anode_angle = np.radians(15.0)
    props.detector_kind = "PHOTON_COUNTING"
    props.thresholds_kev = "20, 45.5, 60"
    props.detector_efficiency = 0.8
    props.psf_sigma = 0.7
    props.use_noise = True
    props.n0, props.seed, props.electronic_noise = 5000.0, 11, 2.5
    props.rays_per_pixel = 3
    props.use_focal_spot = True
    props.focal_spot_size = (0.8, 0.4)
    props.focal_spot_shape = "GAUSSIAN"
    props.focal_spot_auto_samples = False
    props.focal_spot_samples = 4
    exported, fresh = export_reset_import(scene, tmp_path / "tube.json")
    assert set(exported) == set(IMAGING_KEYS) - {"energy_keV"}  # every field is exercised
    assert imported_fields(fresh) == exported
    assert fresh.xray.imaging == "DETECTOR" and fresh.xray.spectrum_source == "TUBE"


def test_focal_spot_samples_follow_the_compute_default_and_auto_imports(scene, tmp_path):
    props = tiny(scene)
    props.use_focal_spot = True
    props.focal_spot_size = (2.0, 0.5)  # mm: a wide uniform spot, so the engine's count is above 1 x 1
    data = mod("addon.api").scene_dict(scene)
    assert data["focal_spot"]["samples"] == "auto"
    without_samples = {**data, "focal_spot": {k: v for k, v in data["focal_spot"].items() if k != "samples"}}  # the compute engine's own default
    load_scene = mod("compute").load_scene
    engine_default = load_scene(without_samples).focal_spot.samples
    assert load_scene(data).focal_spot.samples == engine_default
    assert max(engine_default) > 1

    exported, fresh = export_reset_import(scene, tmp_path / "auto.json")
    assert exported["focal_spot"]["samples"] == "auto"
    assert fresh.xray.focal_spot_auto_samples and imported_fields(fresh) == exported
    document = json.loads((tmp_path / "auto.json").read_text(encoding="utf-8"))
    document["focal_spot"]["samples"] = 5
    (tmp_path / "five.json").write_text(json.dumps(document), encoding="utf-8")
    fresh = blender_env.reset()
    mod("addon.import_scene").import_scene(tmp_path / "five.json", fresh)
    assert not fresh.xray.focal_spot_auto_samples and fresh.xray.focal_spot_samples == 5


def test_import_round_trip_monochromatic_energy_and_noise(scene, tmp_path):
    props = tiny(scene)
    props.imaging = "DETECTOR"
    props.energy_kev = 55.0
    props.use_noise = True
    props.n0 = 2e4
    exported, fresh = export_reset_import(scene, tmp_path / "mono.json")
    assert exported == {"spectrum": 55.0, "energy_keV": 55.0, "n0": 2e4}
    assert imported_fields(fresh) == exported


def test_import_round_trip_csv_spectrum_is_absolute_next_to_the_file(scene, tmp_path):
    props = tiny(scene)
    props.imaging = "DETECTOR"
    props.spectrum_source = "CSV"
    props.spectrum_csv = str(write_csv(tmp_path / "tube.csv"))
    props.bin_width_kev = 2.0
    exported, fresh = export_reset_import(scene, tmp_path / "out" / "csv.json")
    # the file names the copy relative to itself; the import makes that path absolute
    copy = tmp_path / "out" / "csv_data" / "tube.csv"
    assert exported == {"spectrum": {"csv": "csv_data/tube.csv", "bin_width_keV": 2.0}}
    assert fresh.xray.spectrum_csv == str(copy)
    assert imported_fields(fresh) == {"spectrum": {"csv": str(copy), "bin_width_keV": 2.0}}


def test_import_round_trip_defaults_reset_imaging_settings(scene, tmp_path):
    tiny(scene)
    exported, fresh = export_reset_import(scene, tmp_path / "plain.json")
    assert exported == {}
    # an import into a scene with other imaging settings leaves the file's (default) ones
    fresh.xray.imaging, fresh.xray.rays_per_pixel = "DETECTOR", 4
    mod("addon.import_scene").import_scene(tmp_path / "plain.json", fresh)
    assert imported_fields(fresh) == {}


def test_import_warns_about_fields_the_panel_cannot_hold(scene, tmp_path):
    tiny(scene)
    path = mod("addon.api").export_scene(scene, tmp_path / "s.json")
    document = json.loads(path.read_text(encoding="utf-8"))
    document.update(
        spectrum={"tube": {"kvp": 100, "filtration_mm": {"Al": 1.0, "Sn": 0.2}}, "bin_width_keV": 1.0},
        detector={"efficiency": 0.9, "psf_kernel": [[0, 1, 0], [1, 4, 1], [0, 1, 0]]},
        rays_per_pixel=2,
    )
    path.write_text(json.dumps(document), encoding="utf-8")
    fresh = blender_env.reset()
    warnings = []
    created = mod("addon.import_scene").import_scene(path, fresh, warnings=warnings)
    assert len(created) == 1
    assert len(warnings) == 2
    assert warnings[0].startswith("spectrum.tube.filtration_mm.Sn not carried over")
    assert warnings[1].startswith("detector.psf_kernel not carried over")
    assert imported_fields(fresh) == {
        "spectrum": {"tube": {"kvp": 100.0, "anode_angle_deg": 12.0, "filtration_mm": {"Al": 1.0}},
                     "bin_width_keV": 1.0},
        "detector": {"efficiency": 0.9},
        "rays_per_pixel": 2,
    }

    # an inline spectrum has no panel form: the detector model stays, at the default energy
    document["spectrum"] = {"energies_keV": [30, 40], "photons": [1, 2]}
    warnings = []
    mod("addon.import_scene").import_scene(document, blender_env.reset(), base_dir=tmp_path, warnings=warnings)
    assert warnings[0].startswith("spectrum not carried over: the panel takes a spectrum as a CSV file")
    assert imported_fields(bpy.context.scene)["spectrum"] == 70.0


def test_a_file_from_before_auto_samples_keeps_its_focal_spot_count(scene, tmp_path):
    props = tiny(scene)
    props.use_focal_spot = True
    props.focal_spot_samples = 5
    props.property_unset("focal_spot_auto_samples")  # as a file saved before the switch existed
    path = tmp_path / "old.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    reopened = bpy.context.scene
    assert not reopened.xray.focal_spot_auto_samples
    assert imaging_fields(reopened)["focal_spot"]["samples"] == 5
    reopened.xray.focal_spot_auto_samples = True  # switched on again: it stays on
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    assert imaging_fields(bpy.context.scene)["focal_spot"]["samples"] == "auto"
