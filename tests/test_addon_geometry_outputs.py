"""The add-on's controls for the helical, ASTRA-vector and RTK geometries, motion blur, label layers,
DICOM and toolkit geometry outputs, and the inverse-square and heel-effect physics.

Each control is held to the engine input it must give (the scene dict), and renders through the
operator to what ``compute.render`` gives for the equivalent scene dict written here by hand; the
helix's source heights against the closed form, the DICOM file read back with pydicom. bpy from
PyPI with the add-on enabled (tests/blender_env.py); a 12 x 10 detector keeps renders quick.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import blender_env  # noqa: E402  (sets BLENDER_USER_* before bpy)
from test_addon_materials import RecordingLayout  # noqa: E402  (records what a panel draws)

bpy = blender_env.bpy

W, H, PIXEL_MM, VIEWS = 12, 10, 8.0, 4
SID, SDD = 800.0, 1200.0
# a helix of two turns in four views (180 degrees apart), one detector height of feed per turn
HELIX = {"type": "helical", "sid": SID, "sdd": SDD, "views": VIEWS, "arc": 720.0, "start_angle": 0.0,
         "pitch": 1.0, "start_z": -10.0, "detector": [W, H], "pixel_size": [PIXEL_MM, PIXEL_MM]}
LABEL_OUTPUTS = ("line_integral", "object_path_length", "label")


def mod(name):
    return blender_env.addon_module(name)


def helical_scene(scene, out_dir=None):
    """A 2 cm NURBS sphere under the helix of ``HELIX``, set through the panel's properties."""
    blender_env.nurbs_sphere(radius_m=0.02)
    props = blender_env.small_geometry(scene, width=W, height=H, pixel_mm=PIXEL_MM, views=VIEWS)
    props.geometry = "HELICAL"
    props.arc = np.radians(HELIX["arc"])
    props.pitch = HELIX["pitch"]
    props.start_z = HELIX["start_z"]
    if out_dir is not None:
        props.output_dir = str(out_dir)
    return props


def by_hand(scene, geometry: dict) -> dict:
    """The scene dict with ``geometry`` written here instead of the add-on's."""
    data = mod("addon.api").scene_dict(scene)
    return {**data, "geometry": geometry}


def compute_render(data: dict, outputs=("line_integral",)) -> dict:
    compute = mod("compute")
    return compute.render(compute.load_scene(data, allow_outside_paths=True), outputs=outputs)


def read_channels(folder, views=VIEWS) -> dict:
    read_exr = mod("compute.io.output").read_exr
    per_view = [read_exr(folder / f"view_{k:04d}.exr")[0] for k in range(views)]
    return {name: np.stack([channels[name] for channels in per_view]) for name in per_view[0]}


def geometry_of(scene) -> dict:
    return mod("addon.api").scene_dict(scene)["geometry"]


# --------------------------------------------------------------------------- engine input


def test_helical_controls_give_the_helical_fields(scene):
    props = helical_scene(scene)
    geometry = geometry_of(scene)
    assert geometry["type"] == "helical"
    assert geometry["pitch"] == 1.0 and geometry["start_z"] == -10.0 and "table_feed" not in geometry
    assert (geometry["sid"], geometry["sdd"], geometry["views"], geometry["arc"]) == (SID, SDD, VIEWS, 720.0)
    props.helical_feed = "TABLE_FEED"
    props.table_feed = 25.0
    geometry = geometry_of(scene)
    assert geometry["table_feed"] == 25.0 and "pitch" not in geometry
    props.isocenter = bpy.data.objects.new("Iso", None)  # about an object: the matrices, with the angles
    geometry = geometry_of(scene)
    assert geometry["type"] == "matrices" and geometry["angles"] == [0.0, 180.0, 360.0, 540.0]


def test_exposure_controls_give_the_motion_blur_fields(scene):
    blender_env.nurbs_sphere(radius_m=0.02)
    props = blender_env.small_geometry(scene, width=W, height=H, pixel_mm=PIXEL_MM, views=1)
    assert "exposure_time" not in geometry_of(scene)
    props.exposure_time = 2.5
    geometry = geometry_of(scene)
    assert geometry["exposure_time"] == 2.5 and "exposure_samples" not in geometry  # the engine's choice
    props.exposure_auto_samples = False
    props.exposure_samples = 6
    assert geometry_of(scene)["exposure_samples"] == 6


def test_inverse_square_and_cathode_side_reach_the_imaging_fields(scene):
    blender_env.nurbs_sphere(radius_m=0.02)
    props = blender_env.small_geometry(scene, width=W, height=H, pixel_mm=PIXEL_MM, views=1)
    props.inverse_square = True
    props.tube_cathode_side = "+U"
    data = mod("addon.api").scene_dict(scene)
    assert "inverse_square" not in data and "spectrum" not in data  # they act only with the detector model
    props.imaging, props.use_noise, props.spectrum_source = "DETECTOR", True, "TUBE"
    data = mod("addon.api").scene_dict(scene)
    assert data["inverse_square"] is True
    assert data["spectrum"]["tube"]["cathode_side"] == "+u"
    loaded = mod("compute").load_scene(data)
    assert loaded.imaging.inverse_square
    assert loaded.imaging.spectral_weights.shape[1:] == (1, W)  # along u, one factor per column


def test_csv_rows_as_lines_keep_their_energies(scene, tmp_path):
    blender_env.nurbs_sphere(radius_m=0.02)
    props = blender_env.small_geometry(scene, width=W, height=H, pixel_mm=PIXEL_MM, views=1)
    csv = tmp_path / "lines.csv"
    csv.write_text("keV, photons\n40.0, 1\n80.0, 3\n", encoding="utf-8")
    props.imaging, props.spectrum_source, props.spectrum_csv = "DETECTOR", "CSV", str(csv)
    def load_scene(data):
        return mod("compute").load_scene(data, allow_outside_paths=True)

    binned = load_scene(mod("addon.api").scene_dict(scene)).imaging.spectrum
    assert len(binned.energies_keV) > 2  # a continuum sampled by the two rows, spread over 1 keV bins
    props.spectrum_lines = True
    data = mod("addon.api").scene_dict(scene)
    assert data["spectrum"] == {"csv": str(csv.absolute()), "continuum": False}
    lines = load_scene(data).imaging.spectrum
    assert lines.energies_keV.tolist() == [40.0, 80.0]
    assert lines.photons.tolist() == pytest.approx([1.0, 3.0])  # the rows as written


# --------------------------------------------------------------------------- renders


def test_helical_render_with_label_layers_dicom_and_toolkit_files(scene, tmp_path):
    props = helical_scene(scene, tmp_path / "op")
    props.output_object_path_length = True
    props.output_label = True
    props.write_dicom = True
    props.export_toolkit_geometry = True
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    rendered = read_channels(tmp_path / "op")
    expected = compute_render(by_hand(scene, HELIX), outputs=LABEL_OUTPUTS)
    assert set(rendered) == set(expected) == {"line_integral", "object_path_length.Sphere", "label"}
    for name, array in expected.items():
        assert np.array_equal(rendered[name], array), name
    inside = rendered["object_path_length.Sphere"] > 0
    assert inside.any() and (~inside).any()
    assert np.array_equal(rendered["label"], inside.astype(np.float32))  # the one object where its path is

    views = json.loads((tmp_path / "op" / "geometry.json").read_text())["views"]
    feed = HELIX["pitch"] * H * PIXEL_MM * SID / SDD  # mm per turn: one detector height at the isocentre
    heights = [HELIX["start_z"] + feed * k * 180.0 / 360.0 for k in range(VIEWS)]
    assert [view["source_position"][2] for view in views] == pytest.approx(heights, abs=1e-9)

    pydicom = pytest.importorskip("pydicom", reason="pydicom (requirements.txt) is not installed")
    ds = pydicom.dcmread(tmp_path / "op" / "projections.dcm")
    assert int(ds.NumberOfFrames) == VIEWS
    assert float(ds.DistanceSourceToDetector) == pytest.approx(SDD)
    assert float(ds.DistanceSourceToPatient) == pytest.approx(SID)
    assert [float(v) for v in ds.ImagerPixelSpacing] == [PIXEL_MM, PIXEL_MM]
    assert float(ds.FrameTime) == 100.0
    private = mod("compute.io.dicom").read_private_geometry(ds)
    assert np.array_equal(private["matrices"], np.array([view["matrix"] for view in views]))
    values = ds.pixel_array * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
    assert np.abs(values - rendered["line_integral"]).max() <= float(ds.RescaleSlope) / 2 + 1e-6

    for name in ("astra_cone_vec.txt", "leap_modular_beam.npz", "rtk_geometry.xml"):
        assert (tmp_path / "op" / name).is_file(), name


def test_astra_vectors_and_rtk_files_replay_the_helix(scene, tmp_path):
    props = helical_scene(scene, tmp_path / "helix")
    props.export_toolkit_geometry = True
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    helix = read_channels(tmp_path / "helix")["line_integral"]
    for kind, prop, name in (("CONE_VEC", "cone_vec_file", "astra_cone_vec.txt"),
                             ("RTK", "rtk_file", "rtk_geometry.xml")):
        props.geometry = kind
        setattr(props, prop, str(tmp_path / "helix" / name))
        props.views = 1  # a file brings its own views
        geometry = geometry_of(scene)
        assert geometry["type"] == kind.lower() and len(geometry["times"]) == VIEWS
        props.output_dir = str(tmp_path / kind)
        assert bpy.ops.xray_projector.render() == {"FINISHED"}
        replayed = read_channels(tmp_path / kind)["line_integral"]
        # the same rays from rescaled matrices: float32 rounding apart
        assert np.abs(replayed - helix).max() < 1e-4, kind
        assert np.array_equal(replayed, compute_render(by_hand(scene, geometry))["line_integral"]), kind


def test_a_render_reads_its_geometry_file_once_and_draws_the_same_images(scene, tmp_path, monkeypatch):
    """The add-on asks for a file's view count, matrices and angles, checks placement, then loads the
    scene: one parse of the file per render, and the images of a render that parses it at every ask."""
    props = helical_scene(scene, tmp_path / "helix")
    props.export_toolkit_geometry = True
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    toolkit = mod("compute.toolkit_geometry")
    for kind, prop, name, parser in (("CONE_VEC", "cone_vec_file", "astra_cone_vec.txt", "_vector_table_from_file"),
                                     ("RTK", "rtk_file", "rtk_geometry.xml", "_rtk_projections_from_file")):
        props.geometry = kind
        setattr(props, prop, str(tmp_path / "helix" / name))
        props.views = 1  # a file brings its own views
        parsed, real = [], getattr(toolkit, parser)
        monkeypatch.setattr(toolkit, parser,
                            lambda path, label, real=real: parsed.append(path.name) or real(path, label))
        images = {}
        for kept in (0, 4):  # 0: nothing kept, every ask parses the file as before the cache
            monkeypatch.setattr(toolkit, "_PARSED_FILES_KEPT", kept)
            parsed.clear()
            props.output_dir = str(tmp_path / f"{kind}-{kept}")
            assert bpy.ops.xray_projector.render() == {"FINISHED"}
            images[kept] = read_channels(tmp_path / f"{kind}-{kept}")["line_integral"]
            assert set(parsed) == {name}, kind
            assert (len(parsed) > 1) if kept == 0 else (len(parsed) == 1), (kind, kept, parsed)
        assert np.array_equal(images[4], images[0]), kind


def test_cylindrical_detector_renders_as_the_engine_does(scene, tmp_path):
    blender_env.nurbs_sphere(radius_m=0.02, location=(0.03, 0.0, 0.0))
    props = blender_env.small_geometry(scene, width=W, height=H, pixel_mm=PIXEL_MM, views=2)
    props.output_dir = str(tmp_path / "flat")
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    flat = read_channels(tmp_path / "flat", views=2)["line_integral"]
    props.detector_shape = "cylindrical"
    assert geometry_of(scene)["detector_shape"] == "cylindrical" and "detector_radius" not in geometry_of(scene)
    props.output_dir = str(tmp_path / "curved")
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    curved = read_channels(tmp_path / "curved", views=2)["line_integral"]
    circle = {"type": "circular", "sid": SID, "sdd": SDD, "views": 2, "detector": [W, H],
              "pixel_size": [PIXEL_MM, PIXEL_MM], "detector_shape": "cylindrical"}
    assert np.array_equal(curved, compute_render(by_hand(scene, circle))["line_integral"])
    # the fan is narrow (+-2.3 degrees), so the sphere's edge moves by a fraction of a pixel: the shape is used
    assert np.abs(curved - flat).max() > 1e-4
    props.detector_radius = 900.0
    assert geometry_of(scene)["detector_radius"] == 900.0
    props.detector_radius = 100.0  # below SDD / 2: the engine's rule, naming the field
    assert "detector_radius" in render_report(scene)
    props.detector_radius = 0.0
    props.isocenter = bpy.data.objects.new("Iso", None)
    assert '"Detector Shape"' in render_report(scene)
    assert mod("addon.viewport").preview_settings(scene).check().detector_shape == "flat"  # its own pinhole


def test_exposure_of_a_moving_sphere_renders_as_the_engine_does(scene, tmp_path):
    ob = blender_env.nurbs_sphere(radius_m=0.02)
    for point in ob.data.splines[0].points:
        point.keyframe_insert("co", frame=1)
    for point in ob.data.splines[0].points:
        x, y, z, w = point.co
        point.co = (x + 0.03, y, z, w)
        point.keyframe_insert("co", frame=11)
    props = blender_env.small_geometry(scene, width=W, height=H, pixel_mm=PIXEL_MM, views=1)
    scene.frame_set(6)
    props.output_dir = str(tmp_path / "blur")
    props.exposure_time = 4.0
    props.exposure_auto_samples = False
    props.exposure_samples = 5
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    blurred = read_channels(tmp_path / "blur", views=1)["line_integral"]
    data = mod("addon.api").scene_dict(scene)
    geometry = {**data["geometry"], "exposure_time": 4.0, "exposure_samples": 5}
    assert np.array_equal(blurred, compute_render(by_hand(scene, geometry))["line_integral"])
    sharp = compute_render(by_hand(scene, {k: v for k, v in geometry.items() if not k.startswith("exposure")}))
    assert np.abs(blurred - sharp["line_integral"]).max() > 0.01  # the sphere moves 12 mm in the exposure


def test_geometry_overlay_follows_the_helix(scene):
    helical_scene(scene)
    settings = mod("addon.settings").scene_settings(scene)
    drawn = mod("addon.overlay").sweep_overlay(settings, np.zeros(3), view=1)
    feed = HELIX["pitch"] * H * PIXEL_MM * SID / SDD
    heights = HELIX["start_z"] + feed * np.arange(VIEWS) / 2.0  # views 180 degrees apart
    assert drawn.source == pytest.approx([0.0, SID, heights[1]], abs=1e-9)  # at 180 degrees: +y
    assert drawn.source_path[:, 2] == pytest.approx(heights, abs=1e-9)
    middle = drawn.detector.mean(axis=0)
    assert np.linalg.norm(middle - drawn.source) == pytest.approx(SDD, rel=1e-9)


def test_a_user_geometry_preset_keeps_the_helix(scene):
    props = helical_scene(scene)
    props.helical_feed, props.table_feed, props.detector_shape = "TABLE_FEED", 42.0, "cylindrical"
    expected = geometry_of(scene)
    assert bpy.ops.xray_projector.geometry_preset_add(name="Helix Rig") == {"FINISHED"}
    path = Path(bpy.utils.user_resource("SCRIPTS", path="presets/xray_projector/geometry")) / "Helix_Rig.py"
    props.geometry, props.table_feed, props.start_z, props.detector_shape = "CIRCULAR", 1.0, 0.0, "flat"
    assert bpy.ops.script.execute_preset(filepath=str(path), menu_idname="XRAY_PROJECTOR_PT_geometry_presets") \
        == {"FINISHED"}
    assert geometry_of(scene) == expected
    assert bpy.ops.xray_projector.geometry_preset_add(name="Helix_Rig", remove_name=True) == {"FINISHED"}


def test_import_sets_the_controls_of_each_geometry_type(scene, tmp_path):
    props = helical_scene(scene)
    props.helical_feed, props.table_feed = "TABLE_FEED", 30.0
    props.detector_shape, props.detector_radius = "cylindrical", 1000.0
    props.exposure_time, props.exposure_auto_samples, props.exposure_samples = 2.0, False, 3
    exported = mod("addon.api").scene_dict(scene)
    fresh = blender_env.reset()
    mod("addon.import_scene").import_scene(exported, fresh, time_scale=1.0, frame_offset=0.0)  # times are frames
    assert geometry_of(fresh) == exported["geometry"]
    vectors = tmp_path / "views.npy"
    np.save(vectors, np.array([[0.0, -SID, 0.0, 0.0, SDD - SID, 0.0, PIXEL_MM, 0, 0, 0, 0, -PIXEL_MM]]))
    data = {**exported, "geometry": {"type": "cone_vec", "vectors": "views.npy", "detector": [W, H],
                                     "pixel_size": [PIXEL_MM, PIXEL_MM]}}
    (tmp_path / "scene.json").write_text(json.dumps(data, default=lambda a: np.asarray(a).tolist()))
    fresh = blender_env.reset()
    mod("addon.import_scene").import_scene(tmp_path / "scene.json", fresh)
    assert fresh.xray.geometry == "CONE_VEC"
    assert geometry_of(fresh)["vectors"] == str(vectors.absolute())


def test_scatter_with_a_grid_renders_as_the_engine_does(scene, tmp_path):
    pytest.importorskip("xraylib", reason="the scatter estimate's cross sections come from xraylib")
    blender_env.nurbs_sphere(radius_m=0.02)
    props = blender_env.small_geometry(scene, width=W, height=H, pixel_mm=PIXEL_MM, views=1)
    props.output_dir = str(tmp_path / "scatter")
    props.imaging = "DETECTOR"
    props.use_scatter, props.use_scatter_grid, props.grid_ratio = True, True, 8.0
    props.scatter_auto_cells, props.scatter_cell_px = False, 4
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    rendered = read_channels(tmp_path / "scatter", views=1)
    data = mod("addon.api").scene_dict(scene)
    grid = {"ratio": 8.0, "lines_per_cm": 40.0, "primary_transmission": 0.7}
    expected = compute_render({**data, "scatter": {"cell_px": 4, "grid": grid}}, outputs=("line_integral",))
    assert set(rendered) == {"line_integral", "scatter"}
    for name in rendered:
        assert np.array_equal(rendered[name], expected[name]), name
    assert rendered["scatter"].max() > 0
    assert mod("addon.engine").expected_channels(scene)[-1] == "scatter"  # a render pass of F12 too
    primary = compute_render({key: value for key, value in data.items() if key != "scatter"})["line_integral"]
    assert (rendered["line_integral"] < primary).any()  # the scattered photons lower the line integral


def test_penetrable_grid_strips_and_first_order_only_render_as_the_engine_does(scene, tmp_path):
    pytest.importorskip("xraylib", reason="the scatter estimate's cross sections come from xraylib")
    blender_env.nurbs_sphere(radius_m=0.02)
    props = blender_env.small_geometry(scene, width=W, height=H, pixel_mm=PIXEL_MM, views=1)
    props.output_dir = str(tmp_path / "strips")
    props.imaging, props.use_scatter, props.scatter_multiple = "DETECTOR", True, False
    props.use_scatter_grid, props.grid_penetrable, props.grid_strip_um = True, True, 40.0
    props.grid_strip_material, props.grid_interspace = "TUNGSTEN", "ALUMINIUM"
    props.scatter_auto_cells, props.scatter_cell_px = False, 4
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    rendered = read_channels(tmp_path / "strips", views=1)
    data = mod("addon.api").scene_dict(scene)
    grid = {"ratio": 10.0, "lines_per_cm": 40.0, "strip_um": 40.0, "strip_material": {"composition": "W", "density": 19.3},
            "interspace_material": {"composition": "Al", "density": 2.7}}
    scatter = {"cell_px": 4, "multiple": False, "grid": grid}
    assert data["scatter"] == scatter
    expected = compute_render({**data, "scatter": scatter}, outputs=("line_integral",))
    for name in rendered:
        assert np.array_equal(rendered[name], expected[name]), name
    assert rendered["scatter"].max() > 0


# --------------------------------------------------------------------------- errors and panels


def render_report(scene) -> str:
    """The one-line report of a render refused by the operator."""
    with pytest.raises(RuntimeError) as caught:
        bpy.ops.xray_projector.render()
    message = str(caught.value)
    assert "Traceback" not in message
    return message


def test_bad_controls_are_one_line_errors_naming_them(scene, tmp_path):
    blender_env.nurbs_sphere(radius_m=0.02)
    props = blender_env.small_geometry(scene, width=W, height=H, pixel_mm=PIXEL_MM, views=1)
    props.output_dir = str(tmp_path / "out")
    props.geometry = "CONE_VEC"
    assert '"Vectors File"' in render_report(scene) and "none is chosen" in render_report(scene)
    props.cone_vec_file = str(tmp_path / "missing.npy")
    assert "missing.npy does not exist" in render_report(scene)
    props.geometry = "CIRCULAR"
    props.write_dicom = True
    props.dicom_channel = "intensity"
    assert '"DICOM Output"' in render_report(scene)
    props.output_intensity = True
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "projections.dcm").write_bytes(b"")  # refused before anything is rendered
    assert "projections.dcm already exists" in render_report(scene)
    assert not (tmp_path / "out" / "view_0000.exr").exists()
    props.write_files = False
    assert '"DICOM" (Output panel)' in render_report(scene) and "Write Files" in render_report(scene)


def test_dicom_with_a_cylindrical_detector_is_refused_before_rendering(scene, tmp_path):
    """DICOM's tags and matrices describe flat detectors: the refusal comes before any view."""
    blender_env.nurbs_sphere(radius_m=0.02)
    props = blender_env.small_geometry(scene, width=W, height=H, pixel_mm=PIXEL_MM, views=1)
    props.output_dir = str(tmp_path / "out")
    props.write_dicom, props.detector_shape = True, "cylindrical"
    message = render_report(scene)
    assert '"DICOM" (Output panel) is for flat detectors' in message and '"Detector Shape"' in message, message
    assert not (tmp_path / "out" / "view_0000.exr").exists()
    props.detector_shape = "flat"
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    assert (tmp_path / "out" / "projections.dcm").is_file()


def drawn(scene, panel: str) -> list:
    log = []
    getattr(bpy.types, panel).draw(SimpleNamespace(layout=RecordingLayout(log)), SimpleNamespace(scene=scene))
    return log


def test_geometry_panel_shows_the_fields_of_the_chosen_type(scene):
    props = scene.xray
    type_props = {"helical_feed", "pitch", "table_feed", "start_z", "cone_vec_file", "cone_vec_unit", "rtk_file",
                  "detector_shape", "detector_radius"}
    shown = {"CIRCULAR": {"detector_shape"}, "HELICAL": {"detector_shape", "helical_feed", "pitch", "start_z"},
             "CONE_VEC": {"cone_vec_file", "cone_vec_unit"}, "RTK": {"rtk_file"}}
    for kind, expected in shown.items():
        props.geometry = kind
        assert set(drawn(scene, "XRAY_PROJECTOR_PT_geometry")) & type_props == expected, kind
    props.geometry = "HELICAL"
    props.helical_feed = "TABLE_FEED"
    assert {"table_feed", "start_z"} <= set(drawn(scene, "XRAY_PROJECTOR_PT_geometry"))
    assert "pitch" not in drawn(scene, "XRAY_PROJECTOR_PT_geometry")
    props.detector_shape = "cylindrical"
    assert "detector_radius" in drawn(scene, "XRAY_PROJECTOR_PT_geometry")
    props.geometry = "RTK"
    assert not {"sid", "sdd", "views"} & set(drawn(scene, "XRAY_PROJECTOR_PT_geometry"))  # the file holds them
    output = drawn(scene, "XRAY_PROJECTOR_PT_output")
    assert {"output_object_path_length", "output_label", "write_dicom", "export_toolkit_geometry"} <= set(output)
    assert "dicom_channel" not in output
    props.write_dicom = True
    assert "dicom_channel" in drawn(scene, "XRAY_PROJECTOR_PT_output")
    props.imaging, props.use_scatter, props.use_scatter_grid = "DETECTOR", True, True
    imaging = drawn(scene, "XRAY_PROJECTOR_PT_imaging")
    assert {"scatter_auto_cells", "scatter_multiple", "grid_ratio", "grid_lines_per_cm", "grid_penetrable",
            "grid_primary_transmission"} <= set(imaging)
    assert "scatter_cell_px" not in imaging  # Auto Cells (the default) chooses them
    assert not {"grid_strip_um", "grid_strip_material", "grid_interspace"} & set(imaging)  # opaque strips
    props.grid_penetrable = True
    imaging = drawn(scene, "XRAY_PROJECTOR_PT_imaging")
    assert {"grid_strip_um", "grid_strip_material", "grid_interspace"} <= set(imaging)
    assert "grid_primary_transmission" not in imaging  # the strips give it


# --------------------------------------------------------------------------- files saved before these controls

NEW_PROPERTIES = ("helical_feed", "pitch", "table_feed", "start_z", "cone_vec_file", "cone_vec_unit", "rtk_file",
                  "exposure_time", "exposure_auto_samples", "exposure_samples", "output_object_path_length",
                  "output_label", "write_dicom", "dicom_channel", "dicom_frame_time", "export_toolkit_geometry",
                  "tube_cathode_side", "inverse_square", "use_scatter", "scatter_auto_cells", "scatter_cell_px",
                  "use_scatter_grid", "grid_ratio", "grid_lines_per_cm", "grid_primary_transmission", "spectrum_lines",
                  "detector_shape", "detector_radius", "scatter_multiple", "grid_penetrable", "grid_strip_um",
                  "grid_strip_material", "grid_interspace")


def test_a_file_saved_before_these_controls_renders_as_before(scene, tmp_path):
    blender_env.nurbs_sphere(radius_m=0.02)
    props = blender_env.small_geometry(scene, width=W, height=H, pixel_mm=PIXEL_MM, views=2)
    props.imaging, props.use_noise, props.spectrum_source = "DETECTOR", True, "TUBE"
    before = mod("addon.api").scene_dict(scene)
    for name in NEW_PROPERTIES:
        props.property_unset(name)  # as a file saved before these properties existed
    path = tmp_path / "old.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    reopened = bpy.context.scene
    after = mod("addon.api").scene_dict(reopened)
    for data in (before, after):
        data["blender"].pop("file")
    as_text = [json.dumps(data, default=lambda array: np.asarray(array).tolist(), sort_keys=True)
               for data in (before, after)]
    assert as_text[1] == as_text[0]
    assert "inverse_square" not in after and "cathode_side" not in after["spectrum"]["tube"]
    assert after["geometry"]["type"] == "circular" and "exposure_time" not in after["geometry"]


def test_dicom_without_pydicom_is_refused_before_rendering(scene, tmp_path, monkeypatch):
    """The DICOM file is written after the whole sweep: a Blender whose Python lacks pydicom
    hears so before any view is drawn, not after."""
    blender_env.nurbs_sphere(radius_m=0.02)
    props = blender_env.small_geometry(scene, width=W, height=H, pixel_mm=PIXEL_MM, views=1)
    props.output_dir = str(tmp_path / "out")
    props.write_dicom = True
    monkeypatch.setitem(sys.modules, "pydicom", None)  # import pydicom raises ImportError
    message = render_report(scene)
    assert '"DICOM" (Output panel): DICOM output needs pydicom' in message, message
    assert "Python that runs Blender" in message, message
    assert not (tmp_path / "out" / "view_0000.exr").exists()
