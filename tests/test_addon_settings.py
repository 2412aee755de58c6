"""One declaration per setting: the bpy property defaults, the dataclass defaults and the scene-file mapping agree.

``addon.settings.Settings`` / ``ObjectSettings`` declare the defaults, ``addon.setting_table`` maps each
setting to its property and scene-file field, ``addon.properties`` takes its defaults from them. These
tests hold every setting to that: each property is in the table (or one of the few without a setting),
a fresh scene reads back the dataclass defaults, and each mapped scene-file field carries the setting
out and back in.
"""

from __future__ import annotations

import dataclasses
import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))

import blender_env  # noqa: E402  (sets BLENDER_USER_* before bpy)

bpy = blender_env.bpy

# properties that hold no setting of their own: the start and end of the custom frame range (the setting
# is None until it is switched on), the view shown after a render and its display window, the geometry
# overlay's switch and the bookkeeping of addon.versioning and of the automatic fit
PROPERTY_ONLY = {"frame_start", "frame_end", "preview_view", "display_auto", "display_window", "lengths_version",
                 "geometry_set_by_user", "show_geometry_overlay"}
# settings that no scene property holds
SETTING_ONLY = {"frame_step", "device", "strategy", "mm_per_unit", "extra"}

DETECTOR = {"imaging": "DETECTOR"}
TUBE = {"imaging": "DETECTOR", "spectrum_source": "TUBE"}
NOISE = {"imaging": "DETECTOR", "use_noise": True}
SPOT = {"use_focal_spot": True}
SCATTER = {"imaging": "DETECTOR", "use_scatter": True}
GRID = {**SCATTER, "use_scatter_grid": True}
STRIPS = {**GRID, "grid_penetrable": True}
# setting -> (a value other than the default, the settings it needs to reach the file, the fields it gives)
IMAGING_EXAMPLES = {
    "imaging": ("DETECTOR", {}, {"spectrum": 70.0}),
    "spectrum_source": ("TUBE", DETECTOR, {"spectrum.tube.kvp": 120.0, "spectrum.bin_width_keV": 1.0}),
    "energy_kev": (60.0, DETECTOR, {"spectrum": 60.0, "energy_keV": 60.0}),
    "spectrum_csv": (None, {"imaging": "DETECTOR", "spectrum_source": "CSV"}, {"spectrum.csv": None}),
    "spectrum_lines": (True, {"imaging": "DETECTOR", "spectrum_source": "CSV"}, {"spectrum.continuum": False}),
    "bin_width_kev": (0.5, TUBE, {"spectrum.bin_width_keV": 0.5}),
    "tube_kvp": (90.0, TUBE, {"spectrum.tube.kvp": 90.0}),
    "tube_anode_angle": (15.0, TUBE, {"spectrum.tube.anode_angle_deg": 15.0}),
    "tube_filter_al": (1.5, TUBE, {"spectrum.tube.filtration_mm.Al": 1.5}),
    "tube_filter_cu": (0.25, TUBE, {"spectrum.tube.filtration_mm.Cu": 0.25}),
    "tube_cathode_side": ("-V", TUBE, {"spectrum.tube.cathode_side": "-v"}),
    "detector_kind": ("PHOTON_COUNTING", DETECTOR, {"detector.kind": "photon_counting"}),
    "thresholds_kev": ("25.0, 60.0", {**DETECTOR, "detector_kind": "PHOTON_COUNTING"},
                       {"detector.thresholds_keV": [25.0, 60.0]}),
    "detector_efficiency": (0.5, DETECTOR, {"detector.efficiency": 0.5}),
    "psf_sigma": (1.5, DETECTOR, {"detector.psf_sigma_px": 1.5}),
    "use_noise": (True, DETECTOR, {"n0": 1e5}),
    "n0": (2000.0, NOISE, {"n0": 2000.0}),
    "seed": (4, NOISE, {"seed": 4}),
    "electronic_noise": (2.0, NOISE, {"detector.electronic_noise": 2.0}),
    "inverse_square": (True, NOISE, {"inverse_square": True}),
    "use_scatter": (True, DETECTOR, {"scatter": {}}),
    "scatter_auto_cells": (False, SCATTER, {"scatter.cell_px": 16}),
    "scatter_cell_px": (8, {**SCATTER, "scatter_auto_cells": False}, {"scatter.cell_px": 8}),
    "use_scatter_grid": (True, SCATTER, {"scatter.grid.ratio": 10.0, "scatter.grid.lines_per_cm": 40.0}),
    "grid_ratio": (12.0, GRID, {"scatter.grid.ratio": 12.0}),
    "grid_lines_per_cm": (60.0, GRID, {"scatter.grid.lines_per_cm": 60.0}),
    "grid_primary_transmission": (0.5, GRID, {"scatter.grid.primary_transmission": 0.5}),
    "scatter_multiple": (False, SCATTER, {"scatter.multiple": False}),
    "grid_penetrable": (True, GRID, {"scatter.grid.strip_um": 30.0,
                                     "scatter.grid.strip_material": {"composition": "Pb", "density": 11.35},
                                     "scatter.grid.interspace_material": {"database": "air"}}),
    "grid_strip_um": (50.0, STRIPS, {"scatter.grid.strip_um": 50.0}),
    "grid_strip_material": ("TUNGSTEN", STRIPS, {"scatter.grid.strip_material": {"composition": "W", "density": 19.3}}),
    "grid_interspace": ("ALUMINIUM", STRIPS, {"scatter.grid.interspace_material": {"composition": "Al",
                                                                                  "density": 2.7}}),
    "rays_per_pixel": (2, {}, {"rays_per_pixel": 2}),
    "use_focal_spot": (True, {}, {"focal_spot.size_mm": [0.8, 0.8], "focal_spot.samples": "auto"}),
    "focal_spot_size": ((0.5, 0.25), SPOT, {"focal_spot.size_mm": [0.5, 0.25]}),
    "focal_spot_shape": ("GAUSSIAN", SPOT, {"focal_spot.shape": "gaussian"}),
    "focal_spot_samples": (5, {**SPOT, "focal_spot_auto_samples": False}, {"focal_spot.samples": 5}),
    "focal_spot_auto_samples": (False, SPOT, {"focal_spot.samples": 3}),
}
# geometry settings -> a value other than the default (mm, degrees)
GEOMETRY_EXAMPLES = {
    "sid": 500.0,
    "sdd": 1000.0,
    "detector": (7, 5),
    "pixel_size": (4.0, 2.0),
    "principal_point": (1.5, -0.5),
    "views": 3,
    "arc": 180.0,
    "start_angle": 10.0,
    "i0": 2.0,
}


def mod(name):
    return blender_env.addon_module(name)


def table():
    return mod("addon.setting_table")


def props_of(rows) -> set:
    found = set()
    for row in rows:
        found.update(row.prop if isinstance(row.prop, tuple) else (row.prop,))
    return found


def rna_names(group) -> set:
    return {p.identifier for p in group.bl_rna.properties} - {"rna_type", "name"}


def at(data: dict, path: str):
    for key in path.split("."):
        data = data[key]
    return data


def test_every_property_holds_one_setting_and_every_setting_has_its_property(scene):
    settings = mod("addon.settings")
    scene_rows, object_rows = table().SCENE, table().OBJECT
    assert rna_names(scene.xray) == props_of(scene_rows) | PROPERTY_ONLY
    assert {f.name for f in dataclasses.fields(settings.Settings)} == {row.name for row in scene_rows} | SETTING_ONLY
    ob = bpy.data.objects.new("Empty", None)
    assert rna_names(ob.xray) == props_of(object_rows)
    assert {f.name for f in dataclasses.fields(settings.ObjectSettings)} == {row.name for row in object_rows}
    material = bpy.data.materials.new("Bone")
    assert rna_names(material.xray) == props_of(table().MATERIAL)
    assert {f.name for f in dataclasses.fields(settings.MaterialSettings)} == {row.name for row in table().MATERIAL}
    assert len(scene_rows) == len(table().SCENE_ROWS) and len(object_rows) == len(table().OBJECT_ROWS)


def test_bpy_defaults_are_the_dataclass_defaults(scene):
    settings = mod("addon.settings")
    read = settings.scene_settings(scene)
    defaults = settings.Settings()
    assert read.mm_per_unit == 1000.0
    for row in table().SCENE:
        assert getattr(read, row.name) == getattr(defaults, row.name), row.name
    ob = bpy.data.objects.new("Empty", None)
    assert settings.object_settings(ob) == settings.ObjectSettings()
    material = bpy.data.materials.new("Bone")
    assert settings.material_settings(material) == settings.MaterialSettings()
    # and the declared defaults themselves, as Blender holds them (float32)
    for group, cls in ((scene.xray, settings.Settings), (ob.xray, settings.ObjectSettings),
                       (material.xray, settings.MaterialSettings)):
        for name, default in settings.property_defaults(cls).items():
            rna = group.bl_rna.properties[name]
            if rna.type == "POINTER":
                assert default is None, name
                continue
            held = tuple(rna.default_array) if getattr(rna, "is_array", False) else rna.default
            if rna.type == "FLOAT":
                assert held == pytest.approx(default, rel=1e-6), name
            else:
                assert held == default, name


def test_each_conversion_matches_its_property_unit(scene):
    """Lengths are CAMERA properties (mm whatever the unit scale), angles ANGLE ones (radians), nothing else
    has a unit."""
    units = {"length": ("CAMERA",), "length_pair": ("CAMERA",), "length_triple": ("CAMERA",), "angle": ("ROTATION",)}
    ob = bpy.data.objects.new("Empty", None)
    for group, rows in ((scene.xray, table().SCENE), (ob.xray, table().OBJECT)):
        for row in rows:
            for prop in row.prop if isinstance(row.prop, tuple) else (row.prop,):
                rna = group.bl_rna.properties[prop]
                assert getattr(rna, "unit", "NONE") in units.get(row.kind, ("NONE",)), (row.name, prop)
                assert (rna.subtype == "ANGLE") == (row.kind == "angle"), (row.name, prop)


def test_default_imaging_settings_write_no_field():
    imaging = mod("addon.imaging")
    assert imaging.scene_fields(mod("addon.settings").Settings()) == {}
    assert imaging.imaging_settings({}) == ({}, [])


@pytest.mark.parametrize("name", sorted(IMAGING_EXAMPLES))
def test_each_imaging_setting_reaches_its_scene_file_field_and_comes_back(name, tmp_path):
    settings, imaging = mod("addon.settings"), mod("addon.imaging")
    value, context, expected = IMAGING_EXAMPLES[name]
    path = tmp_path / "spectrum.csv"
    path.write_text("keV, photons\n30.5, 1\n31.5, 3\n", encoding="utf-8")
    if name == "spectrum_csv":
        value, expected = str(path.absolute()), {"spectrum.csv": str(path.absolute())}
    elif context.get("spectrum_source") == "CSV":
        context = {**context, "spectrum_csv": str(path.absolute())}
    row = table().SCENE_ROWS[name]
    assert row.group == "imaging"
    for path in row.field.split(", "):
        assert any(key == path or key.startswith(path + ".") for key in expected), (name, path)
    s = settings.Settings().replace(**context, **{name: value}).check()
    assert getattr(s, name) != getattr(settings.Settings(), name)
    fields = imaging.scene_fields(s)
    for path, field_value in expected.items():
        assert at(fields, path) == field_value, (name, path)
    values, notes = imaging.imaging_settings(fields)
    assert notes == []
    assert values[name] == value


def test_imaging_table_rows_are_the_examples_and_the_imported_properties():
    rows = [row for row in table().SCENE if row.group == "imaging"]
    assert {row.name for row in rows} == set(IMAGING_EXAMPLES)
    assert mod("addon.imaging").IMAGING_SETTINGS == tuple(row.prop for row in rows)


def test_each_geometry_setting_reaches_its_scene_file_field_and_comes_back(scene):
    st, settings = table(), mod("addon.settings")
    blender_env.nurbs_sphere(radius_m=0.02)
    rows = [row for row in st.SCENE if row.name in GEOMETRY_EXAMPLES]
    assert {row.name for row in rows} == set(GEOMETRY_EXAMPLES)
    for row in rows:
        value = GEOMETRY_EXAMPLES[row.name]
        if row.kind == "int_pair":
            for prop, v in zip(row.prop, value):
                setattr(scene.xray, prop, v)
        else:
            setattr(scene.xray, row.prop, st.to_property(row.kind, value))
    read = settings.scene_settings(scene)
    for name, value in GEOMETRY_EXAMPLES.items():
        assert getattr(read, name) == pytest.approx(value), name
        assert getattr(read, name) != getattr(settings.Settings(), name), name
    data = mod("addon.api").scene_dict(scene)
    for row in rows:
        held = at(data, row.field)
        value = GEOMETRY_EXAMPLES[row.name]
        assert (tuple(held) if isinstance(held, list) else held) == pytest.approx(value), row.name
    fresh = blender_env.reset()
    mod("addon.import_scene").import_scene(data, fresh)
    again = settings.scene_settings(fresh)
    for name, value in GEOMETRY_EXAMPLES.items():
        assert getattr(again, name) == pytest.approx(value), name
