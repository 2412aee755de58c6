"""The first click, units, Fit to Objects, the checks before tessellation, messages and the Blender CLI.

Truths: closed-form box chords (``analytic.box_chord``) of Blender's default 2 m cube, the bounding
boxes Blender gives projected with the engine's own matrices, a file saved by the code that stored
lengths in Blender units (tests/data/legacy_lengths.blend: unit scale 0.01, SID 40 units = 400 mm,
keyed to 50 units = 500 mm at frame 11), and the same scene at two unit scales.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import analytic  # noqa: E402
import blender_env  # noqa: E402  (sets BLENDER_USER_* before bpy)

bpy = blender_env.bpy
LEGACY = Path(__file__).parent / "data" / "legacy_lengths.blend"


def mod(name):
    return blender_env.addon_module(name)


def default_scene():
    """Blender's start-up scene: the 2 m cube at the origin, a camera and a light."""
    bpy.ops.wm.read_homefile()
    assert "Cube" in bpy.data.objects
    return bpy.context.scene


def projected(scene, matrices):
    """Per view: (u, v, w) of every included object's world bounding-box corner (mm)."""
    mm = scene.unit_settings.scale_length * 1000.0
    corners = []
    for ob in mod("addon.extract").included_objects(scene):
        world = np.array(ob.matrix_world)
        box = np.array([tuple(c) for c in ob.bound_box])
        corners.append((box @ world[:3, :3].T + world[:3, 3]) * mm)
    points = np.concatenate(corners)
    h = np.einsum("vij,nj->vni", matrices[:, :, :3], points) + matrices[:, None, :, 3]
    return h[..., 0] / h[..., 2], h[..., 1] / h[..., 2], h[..., 2]


def scene_matrices(scene, views):
    data = mod("addon.api").scene_dict(scene, views=views)
    return mod("compute.loading").read_geometry(data["geometry"], "test").matrices


# --------------------------------------------------------------------------- first click


def test_default_scene_renders_on_the_first_click(addon, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # an unsaved file's "//xray/" is the current folder
    scene = default_scene()
    assert not scene.xray.geometry_set_by_user
    bpy.ops.xray_projector.render(views=2)
    props = scene.xray
    assert props.sid > 1000.0 * np.sqrt(2.0)  # the fit put the source outside the cube's reach
    assert not props.geometry_set_by_user  # fitted again at the next render
    geometry = mod("compute.geometry")
    width, height = props.detector_width, props.detector_height
    matrices = geometry.circular_matrices(props.sid, props.sdd, (width, height), tuple(props.pixel_size),
                                          np.array([0.0, 180.0]), (0.0, 0.0))
    loaded = mod("compute").load_scene(mod("addon.api").scene_dict(scene, views=1))
    mu = loaded.materials[loaded.objects[0].material].mu  # the cube's preset (soft tissue)
    read_exr = mod("compute.io.output").read_exr
    for view, matrix in enumerate(matrices):
        image = read_exr(tmp_path / "xray" / f"view_{view:04d}.exr")[0]["line_integral"]
        o, d = analytic.pixel_rays(matrix, width, height)
        chord = analytic.box_chord(o, d, np.full(3, -1000.0), np.full(3, 1000.0)).reshape(height, width)
        nudged = analytic.box_chord(o, d + 1e-4, np.full(3, -1000.0), np.full(3, 1000.0)).reshape(height, width)
        clear = np.abs(chord - nudged) < 1e-3  # away from the cube's edges
        assert clear.sum() > 0.3 * clear.size
        assert np.abs(image - mu * chord)[clear].max() < 2e-5 * mu * 2000.0
        centre = image[height // 2 - 1:height // 2 + 1, width // 2 - 1:width // 2 + 1]
        assert centre == pytest.approx(2000.0 * mu, rel=1e-5)  # the central rays cross 2000 mm of cube


def test_the_same_physical_scene_at_unit_scale_1_and_0_001_gives_the_same_image(scene):
    images = []
    for scale in (1.0, 0.001):
        blender_env.reset()
        sc = bpy.context.scene
        sc.unit_settings.scale_length = scale
        blender_env.nurbs_sphere(radius_m=0.05 / scale, location=(0.01 / scale, 0.0, 0.0))
        props = sc.xray
        props.sid, props.sdd, props.pixel_size = 800.0, 1200.0, (4.0, 4.0)  # mm, whatever the scale
        props.detector_width, props.detector_height, props.views = 48, 40, 2
        s = mod("addon.api").settings_for(sc)
        assert (s.sid, s.sdd, s.pixel_size) == (800.0, 1200.0, (4.0, 4.0))
        images.append(mod("addon.api").render_scene(sc, write_files=False).arrays["line_integral"])
    assert images[0].max() > 1.5  # 100 mm of soft tissue at the centre
    assert np.abs(images[0] - images[1]).max() < 1e-5


# --------------------------------------------------------------------------- Fit to Objects


def test_fit_keeps_every_object_on_the_detector_and_well_in_front_of_the_source(scene):
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(3.0, 1.0, 0.5))
    blender_env.nurbs_sphere(radius_m=0.5, location=(2.0, -0.5, 0.0))
    props = scene.xray
    props.detector_width, props.detector_height = 64, 48
    bpy.ops.xray_projector.fit_geometry()
    assert props.geometry_set_by_user  # asked for: later renders keep it
    assert props.isocenter is not None and props.isocenter.name == "X-ray Isocenter"
    # the middle of the boxes: x 1.5..3.5, y -1..1.5, z -0.5..1 (Blender's box of the surface is a little larger)
    assert np.array(props.isocenter.location) == pytest.approx((2.5, 0.25, 0.25), abs=2e-3)
    u, v, w = projected(scene, scene_matrices(scene, views=36))
    assert w.min() > 0.5 * props.sid  # every corner well in front of the source
    assert u.min() >= -0.5 and u.max() <= 63.5 and v.min() >= -0.5 and v.max() <= 47.5
    # and the detector is used: at some view the objects reach most of its half-width
    assert max(31.5 - u.min(), u.max() - 31.5) > 0.6 * 32


def test_auto_fit_runs_only_until_the_user_sets_the_geometry(addon, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    scene = default_scene()
    props = scene.xray
    props.write_files = False
    props.detector_width, props.detector_height = 32, 24
    bpy.ops.xray_projector.render(views=1)
    fitted = props.sid
    assert fitted != 800.0
    bpy.data.objects["Cube"].scale = (2.0, 2.0, 2.0)
    bpy.ops.xray_projector.render(views=1)
    assert props.sid == pytest.approx(2 * fitted, rel=0.01)  # followed the objects
    props.sid = 7000.0  # by hand
    assert props.geometry_set_by_user
    bpy.ops.xray_projector.render(views=1)
    assert props.sid == 7000.0


# --------------------------------------------------------------------------- checks before tessellation


@pytest.fixture()
def no_tessellation(monkeypatch):
    """Fails a test that reaches the engine's loader (where objects are tessellated)."""
    calls = []
    compute = mod("compute")
    monkeypatch.setattr(compute, "load_scene", lambda *a, **k: calls.append(a) or pytest.fail("tessellated"))
    return calls


def test_an_object_behind_the_source_is_refused_before_tessellation(scene, no_tessellation):
    bpy.ops.mesh.primitive_cube_add(size=2.0)
    props = scene.xray
    props.sid = 800.0  # set by hand: no automatic fit
    props.detector_width, props.detector_height, props.views = 32, 24, 2
    with pytest.raises(RuntimeError) as caught:
        bpy.ops.xray_projector.render()
    message = str(caught.value)
    # the cube's near face lies 1000 mm from the isocenter, on the source's side
    assert "object 'Cube' reaches behind the source at view 0 (angle 0°): increase SID above 1000 mm" in message
    assert "Fit to Objects" in message
    assert no_tessellation == []


def test_a_surface_wholly_behind_the_source_in_every_view_is_refused_before_tessellation(scene, no_tessellation):
    blender_env.nurbs_sphere(radius_m=0.05, location=(0.0, -1.0, 0.0))  # 200 mm behind the source at view 0
    props = scene.xray
    props.sid = 800.0
    props.detector_width, props.detector_height, props.views = 32, 24, 1
    with pytest.raises(RuntimeError, match="nothing reaches the detector: 'Sphere' lie.s. off it or behind the "
                                           "source in every view"):
        bpy.ops.xray_projector.render()
    assert no_tessellation == []


def test_objects_off_the_detector_are_reported(scene, tmp_path):
    props = blender_env.small_geometry(scene, views=1)  # 48 x 40 pixels of 4 mm: 128 x 107 mm at the isocenter
    props.write_files = False
    blender_env.nurbs_sphere(radius_m=0.02, location=(1.0, 0.0, 0.0), name="Far")
    with pytest.raises(RuntimeError, match="nothing reaches the detector: 'Far' lie.s. off it or behind the "
                                           "source in every view"):
        bpy.ops.xray_projector.render()
    blender_env.nurbs_sphere(radius_m=0.02, name="Near")
    job = mod("addon.job").RenderJob(scene, update_images=False).prepare()
    assert job.warnings == ["object 'Far' lies off the detector or behind the source in 1 of 1 views (first: "
                            "view 0 (angle 0°)); it is missing from those images"]
    props.views = 4
    scene.objects["Far"].location = (0.0, 0.0, 1.0)  # 1 m above the isocenter: above the detector at every view
    job = mod("addon.job").RenderJob(scene, update_images=False).prepare()
    assert job.warnings == ["object 'Far' lies off the detector or behind the source in 4 of 4 views (first: "
                            "view 0 (angle 0°)); it is missing from those images"]


# --------------------------------------------------------------------------- old files


def test_a_file_saved_with_lengths_in_blender_units_keeps_its_geometry(addon, tmp_path):
    bpy.ops.wm.open_mainfile(filepath=str(LEGACY))
    scene = bpy.context.scene
    assert scene.unit_settings.scale_length == pytest.approx(0.01)
    scene.frame_set(1)
    s = mod("addon.settings").scene_settings(scene)
    assert (s.sid, s.sdd, s.pixel_size, s.tolerance, s.focal_spot_size) == (
        400.0, 600.0, (0.5, 0.4), 0.002, (0.8, 0.6))
    scene.frame_set(11)  # the keyframes were converted too
    assert mod("addon.settings").scene_settings(scene).sid == 500.0
    assert scene.xray.lengths_version == 1 and scene.xray.geometry_set_by_user
    again = tmp_path / "saved_again.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(again))
    bpy.ops.wm.open_mainfile(filepath=str(again))
    scene = bpy.context.scene
    scene.frame_set(1)
    assert mod("addon.settings").scene_settings(scene).sid == 400.0  # not converted twice
    blender_env.reset()


@pytest.mark.parametrize("name", ["heart_phantom", "ellipsoid_phantom"])
def test_the_sample_blend_files_keep_the_geometry_of_their_scene_files(addon, name):
    root = blender_env.ROOT / "sample_scenes"
    bpy.ops.wm.open_mainfile(filepath=str(root / f"{name}.blend"))
    geometry = json.loads((root / f"{name}.json").read_text())["geometry"]
    s = mod("addon.settings").scene_settings(bpy.context.scene)
    assert (s.sid, s.sdd) == (pytest.approx(geometry["sid"]), pytest.approx(geometry["sdd"]))
    assert s.pixel_size == pytest.approx(tuple(geometry["pixel_size"]))
    assert bpy.context.scene.xray.geometry_set_by_user
    blender_env.reset()


# --------------------------------------------------------------------------- messages


def test_reports_name_objects_and_controls_not_scene_file_locations(scene, tmp_path, capfd):
    bpy.ops.mesh.primitive_plane_add(size=0.05)
    props = blender_env.small_geometry(scene, views=1)
    props.output_dir = str(tmp_path)
    with pytest.raises(RuntimeError) as caught:
        bpy.ops.xray_projector.render()
    message = str(caught.value)
    assert "object 'Plane'" in message and "not closed" in message
    for internal in ("<dict>", "objects[", "blender:", "<unsaved>"):
        assert internal not in message
    bpy.data.objects.remove(bpy.data.objects["Plane"])
    blender_env.nurbs_sphere()
    bpy.ops.xray_projector.render()
    with pytest.raises(RuntimeError) as caught:
        bpy.ops.xray_projector.render()
    assert 'tick "Overwrite" (Output panel)' in str(caught.value) and "--" not in str(caught.value)
    capfd.readouterr()
    assert mod("addon.cli").main(["render", "--out", str(tmp_path)]) == 1
    assert "--overwrite" in capfd.readouterr().err  # the command line names its flag


# --------------------------------------------------------------------------- the Blender command line


@pytest.mark.parametrize("argv, says", [
    (["--frames", "5:1"], "ends before it starts"),
    (["--outputs", "foo"], "unknown output 'foo'"),
    (["--views", "0"], "at least 1"),
    (["--frames", "1:3", "--time-mode", "current"], "--frames needs --time-mode sweep or every-frame"),
])
def test_bad_command_line_arguments_exit_2(scene, tmp_path, capfd, argv, says):
    blender_env.nurbs_sphere()
    blender_env.small_geometry(scene, views=1)
    assert mod("addon.cli").main(["render", "--out", str(tmp_path / "out"), *argv]) == 2
    assert says in capfd.readouterr().err
    assert not (tmp_path / "out").exists()


def test_frames_with_a_current_frame_scene_render_every_frame_and_say_so(scene, tmp_path, capfd):
    blender_env.nurbs_sphere()
    blender_env.small_geometry(scene, views=1)
    assert mod("addon.cli").main(["render", "--out", str(tmp_path), "--frames", "2:3", "--no-preview"]) == 0
    assert "rendering every frame" in capfd.readouterr().err
    record = json.loads((tmp_path / "geometry.json").read_text())
    assert [view["time"] for view in record["views"]] == [2.0, 3.0]


@pytest.mark.parametrize("mode", ["current", "sweep", "every_frame", "isocenter"])
def test_the_angle_is_recorded_in_every_time_mode(scene, tmp_path, mode):
    blender_env.nurbs_sphere()
    props = blender_env.small_geometry(scene, views=2)
    props.start_angle = np.radians(30.0)
    props.output_dir = str(tmp_path)
    scene.frame_start, scene.frame_end = 1, 2
    if mode == "isocenter":
        props.isocenter = bpy.data.objects.new("Iso", None)
        scene.collection.objects.link(props.isocenter)
    else:
        props.time_mode = mode.upper()
    bpy.ops.xray_projector.render()
    expected = {"current": [30, 210], "sweep": [30, 210], "every_frame": [30, 210, 30, 210], "isocenter": [30, 210]}
    angles = expected[mode]
    record = json.loads((tmp_path / "geometry.json").read_text())
    assert [view["angle"] for view in record["views"]] == pytest.approx(angles)
    read_exr = mod("compute.io.output").read_exr
    assert [read_exr(tmp_path / f"view_{k:04d}.exr")[1]["angle"] for k in range(len(angles))] == pytest.approx(angles)
    image = bpy.data.images["X-ray line_integral"]
    assert image["xray_angle"] == pytest.approx(angles[scene.xray.preview_view])


def test_hashes_in_the_output_folder_become_the_frame_and_an_empty_folder_is_refused(scene, tmp_path):
    blender_env.nurbs_sphere()
    props = blender_env.small_geometry(scene, views=1)
    scene.frame_set(7)
    props.output_dir = str(tmp_path / "xray_###")
    bpy.ops.xray_projector.render()
    assert (tmp_path / "xray_007" / "view_0000.exr").is_file()
    props.output_dir = ""
    with pytest.raises(RuntimeError, match=r'the output "Folder" \(Output panel\) is empty'):
        bpy.ops.xray_projector.render()


def test_the_status_bar_names_the_view_being_rendered(addon):
    from types import SimpleNamespace

    texts = []
    operator = SimpleNamespace(_job=SimpleNamespace(done=3, total=360))  # 3 views done: the 4th is rendering
    context = SimpleNamespace(workspace=SimpleNamespace(status_text_set=texts.append))
    mod("addon.operators").XRAY_PROJECTOR_OT_render._status(operator, context)
    assert texts == ["X-ray: rendering view 4 of 360  (Esc: cancel)"]


def test_the_log_shows_engine_lines_without_scene_file_locations(addon):
    import logging

    root = logging.getLogger(blender_env.ADDON_MODULE)
    handler = next(h for h in root.handlers if getattr(h, "_xray_projector", False))  # the add-on's own
    record = logging.LogRecord(f"{blender_env.ADDON_MODULE}.compute.loading", logging.WARNING, __file__, 1,
                               "%s: chord tolerance %g mm not met",
                               ("<dict>: object 'SurfSphere' (objects[0])", 5e-05), None)
    assert handler.filter(record)
    assert handler.format(record) == "X-ray Projector: WARNING: object 'SurfSphere': chord tolerance 5e-05 mm not met"


def test_fit_of_a_tall_thin_object_keeps_it_on_the_detector_with_a_moderate_cone(scene):
    bpy.ops.mesh.primitive_cylinder_add(radius=0.01, depth=2.0)  # 20 mm wide, 2 m tall
    props = scene.xray
    props.detector_width, props.detector_height = 32, 64
    bpy.ops.xray_projector.fit_geometry()
    assert props.isocenter is None  # centred on the origin already
    u, v, w = projected(scene, scene_matrices(scene, views=8))
    assert u.min() >= -0.5 and u.max() <= 31.5 and v.min() >= -0.5 and v.max() <= 63.5
    assert w.min() > 0.9 * props.sid  # the source 4 half-heights away, not 4 radii
    assert max(31.5 - v.min(), v.max() - 31.5) > 0.6 * 32


def test_a_surface_around_the_source_is_left_to_the_engines_check_whose_report_names_the_controls(scene):
    blender_env.nurbs_sphere(radius_m=0.05, location=(0.0, -0.8, 0.0))  # the source at its centre at view 0
    props = scene.xray
    props.sid = 800.0
    props.detector_width, props.detector_height, props.views, props.pixel_size = 16, 12, 1, (8.0, 8.0)
    with pytest.raises(RuntimeError) as caught:
        bpy.ops.xray_projector.render()
    message = str(caught.value).strip()  # Blender's "Error: " and a newline around the report
    assert message.startswith("Error: scene 'Scene': geometry: view 0: object 'Sphere' reaches behind the source")
    assert message.endswith("increase SID or use Fit to Objects (Geometry panel)")
