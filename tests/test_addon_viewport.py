"""The live viewport preview and the geometry overlay with bpy from PyPI.

Background bpy has no window, so the preview is driven below the engine's callbacks: the
perspective matrix a 3D viewport has when it looks through a camera is Blender's own
``camera.calc_matrix_camera(depsgraph, x=W, y=H) @ matrix_world.inverted()``; the truth of
every pixel is the closed-form chord along the ray that Blender's camera frame gives
(``camera.data.view_frame(scene=scene)``), independent of addon/viewport.py's matrix. The
overlay's points are held to the engine's own projection matrices (the source is their null
vector, the detector corners project to the outer pixel corners) and to the SID.
The drawing itself (textures, shaders) needs Blender's GUI: tests/real_blender/test_viewport_gui.py.
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import analytic  # noqa: E402
import blender_env  # noqa: E402  (sets BLENDER_USER_* before bpy)

bpy = blender_env.bpy

UNIT_MM = 10.0  # unit scale 0.01: one Blender unit is 10 mm
RADIUS = 3.0  # Blender units: 30 mm
AUTO_TOLERANCE_MM = 0.1 * 0.75 * 800.0 / 1200.0  # a tenth of a default detector pixel at the isocenter
SIZE = (64, 48)


def mod(name):
    return blender_env.addon_module(name)


def sphere_through_camera(scene, location=(0.5, 1.0, -0.3)):
    """A NURBS sphere seen by a perspective camera 80 units away, unit scale 0.01."""
    scene.unit_settings.scale_length = 1.0 / (1000.0 / UNIT_MM)
    sphere = blender_env.nurbs_sphere(radius_m=RADIUS, location=location)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    scene.collection.objects.link(cam)
    cam.location = (1.0, -80.0, 2.0)
    cam.rotation_euler = (math.pi / 2 + 0.03, 0.0, 0.04)
    cam.data.lens = 120.0
    scene.camera = cam
    scene.render.resolution_x, scene.render.resolution_y = SIZE
    scene.render.resolution_percentage = 100
    return sphere, cam


def camera_view_perspective(cam, size=SIZE) -> np.ndarray:
    """The perspective matrix of a viewport looking through ``cam`` with the region's aspect."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    projection = np.array(cam.calc_matrix_camera(depsgraph, x=size[0], y=size[1]))
    return projection @ np.array(cam.matrix_world.inverted())


def frame_rays(scene, cam, size=SIZE):
    """Origins and unit directions (H, W, 3), mm, of every pixel centre's ray through Blender's camera frame."""
    width, height = size
    top_right, bottom_right, bottom_left, top_left = (np.array(c) for c in cam.data.view_frame(scene=scene))
    fx = (np.arange(width) + 0.5) / width
    fy = (np.arange(height) + 0.5) / height  # from the top
    left = top_left + fy[:, None] * (bottom_left - top_left)
    right = top_right + fy[:, None] * (bottom_right - top_right)
    local = left[:, None, :] + fx[None, :, None] * (right - left)[:, None, :]
    world = np.array(cam.matrix_world)
    directions = local @ world[:3, :3].T
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    return np.broadcast_to(world[:3, 3] * UNIT_MM, directions.shape), directions


def assert_sphere_chords(path, origins, directions, center_units):
    """Path lengths (mm) lie between the chords of spheres the tessellation tolerance smaller and larger."""
    center = np.asarray(center_units) * UNIT_MM
    inner = analytic.sphere_chord(origins, directions, center, RADIUS * UNIT_MM - AUTO_TOLERANCE_MM)
    outer = analytic.sphere_chord(origins, directions, center, RADIUS * UNIT_MM + AUTO_TOLERANCE_MM)
    slack = 1e-3 + 1e-6 * outer  # float32 rounding of the line integral
    assert outer.max() > 50.0  # the sphere is really in view
    assert (outer > 0).sum() > 150
    assert np.all(path >= inner - slack) and np.all(path <= outer + slack)
    assert np.all(path[outer == 0] == 0)  # the background is empty


def preview_of(scene):
    preview = mod("addon.viewport").Preview()
    preview.refresh(scene)
    assert preview.error is None
    return preview


def soft_tissue_mu(preview) -> float:
    (material,) = preview.scene.scene.materials.values()
    return material.mu


def test_camera_view_pixels_equal_the_chords_along_blenders_camera_rays(scene):
    sphere, cam = sphere_through_camera(scene)
    preview = preview_of(scene)
    line_integral = preview.view_image(camera_view_perspective(cam), SIZE, UNIT_MM)
    assert line_integral.shape == (SIZE[1], SIZE[0])
    origins, directions = frame_rays(scene, cam)
    assert_sphere_chords(line_integral / soft_tissue_mu(preview), origins, directions, sphere.location)


def test_a_frame_change_reads_the_scene_again_and_the_preview_follows(scene):
    sphere, cam = sphere_through_camera(scene)
    sphere.location = (0.5, 1.0, -0.3)
    sphere.keyframe_insert("location", frame=1)
    sphere.location = (-2.0, 1.0, 1.5)
    sphere.keyframe_insert("location", frame=9)
    preview = preview_of(scene)
    scene.frame_set(9)
    preview.note_updates(scene, bpy.context.evaluated_depsgraph_get())
    assert preview.stale
    preview.refresh(scene)
    line_integral = preview.view_image(camera_view_perspective(cam), SIZE, UNIT_MM)
    origins, directions = frame_rays(scene, cam)
    assert_sphere_chords(line_integral / soft_tissue_mu(preview), origins, directions, (-2.0, 1.0, 1.5))


def test_the_scene_is_kept_while_only_the_view_changes_and_read_again_for_a_setting(scene):
    _, cam = sphere_through_camera(scene)
    preview = preview_of(scene)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    first = preview.view_image(camera_view_perspective(cam), SIZE, UNIT_MM)
    cam.location.x += 3.0  # orbiting: the view, not the scene
    preview.note_updates(scene, depsgraph)
    assert not preview.stale
    moved = preview.view_image(camera_view_perspective(cam), SIZE, UNIT_MM)
    assert not np.array_equal(first, moved)
    scene.xray.i0 = 2.0
    preview.note_updates(scene, depsgraph)
    assert preview.stale


def test_a_cpu_preview_keeps_the_pixel_budget_and_the_region_aspect(scene):
    viewport = mod("addon.viewport")
    assert viewport.preview_size((1200, 900), on_gpu=False) == (256, 192)
    assert viewport.preview_size((700, 1400), on_gpu=False) == (128, 256)
    assert viewport.preview_size((200, 100), on_gpu=False) == (200, 100)
    assert viewport.preview_size((1200, 900), on_gpu=True) == (1200, 900)
    # the reduced image sees what the region sees: the same chords at its own pixel centres
    sphere, cam = sphere_through_camera(scene)
    preview = preview_of(scene)
    region = (640, 480)
    line_integral = preview.view_image(camera_view_perspective(cam, region), region, UNIT_MM)
    assert line_integral.shape == (192, 256)
    scene.render.resolution_x, scene.render.resolution_y = 256, 192
    origins, directions = frame_rays(scene, cam, (256, 192))
    assert_sphere_chords(line_integral / soft_tissue_mu(preview), origins, directions, sphere.location)


def test_views_the_preview_cannot_show_are_one_line_messages(scene):
    viewport = mod("addon.viewport")
    errors = mod("compute.errors")
    sphere, cam = sphere_through_camera(scene)
    preview = preview_of(scene)
    cam.data.type = "ORTHO"
    with pytest.raises(errors.XrayError, match="orthographic"):
        preview.view_image(camera_view_perspective(cam), SIZE, UNIT_MM)
    cam.data.type = "PERSP"
    cam.location = sphere.location  # the viewer inside the sphere
    with pytest.raises(errors.XrayError, match="object 'Sphere' reaches behind the source") as caught:
        preview.view_image(camera_view_perspective(cam), SIZE, UNIT_MM)
    assert "\n" not in str(caught.value) and str(caught.value).startswith(viewport.VIEW_SOURCE)
    sphere.xray.include = False  # nothing left to project
    preview.refresh(scene)
    assert preview.scene is None and "nothing to project" in preview.error
    with pytest.raises(errors.XrayError, match="nothing to project"):
        preview.view_image(camera_view_perspective(cam), SIZE, UNIT_MM)


# --------------------------------------------------------------------------- the geometry overlay


def overlay_settings(**changes):
    settings = mod("addon.settings")
    base = settings.Settings(sid=700.0, sdd=1100.0, detector=(40, 30), pixel_size=(1.5, 2.0),
                             principal_point=(3.0, -2.0), views=12, start_angle=20.0, arc=200.0)
    return base.replace(**changes)


def test_the_overlay_is_where_the_engine_projects_from_and_onto(scene):
    overlay = mod("addon.overlay")
    extract = mod("addon.extract")
    settings = overlay_settings()
    center = np.array([15.0, -8.0, 4.0])
    drawn = overlay.sweep_overlay(settings, center, view=5)
    angle = mod("compute.geometry").circular_angles(12, 20.0, 200.0)[5]
    matrix = extract.circular_view_matrices(settings, np.array([angle]), center[None])[0]
    # the source is the matrix's null vector, at SID from the isocenter
    assert np.allclose(matrix @ np.append(drawn.source, 1.0), 0.0, atol=1e-9)
    assert np.linalg.norm(drawn.source - center) == pytest.approx(700.0, rel=1e-12)
    # the corners project to the outer corners of the first and last pixels, at SDD along the principal ray
    projected = np.column_stack([drawn.detector, np.ones(4)]) @ matrix.T
    pixels = projected[:, :2] / projected[:, 2:]
    assert np.allclose(pixels, [[-0.5, -0.5], [39.5, -0.5], [39.5, 29.5], [-0.5, 29.5]], atol=1e-9)
    axis = matrix[2, :3] / np.linalg.norm(matrix[2, :3])
    assert np.allclose((drawn.detector - drawn.source) @ axis, 1100.0)
    # the frame is 40 x 1.5 by 30 x 2 mm
    assert np.linalg.norm(drawn.detector[1] - drawn.detector[0]) == pytest.approx(60.0)
    assert np.linalg.norm(drawn.detector[3] - drawn.detector[0]) == pytest.approx(60.0)


def test_the_trajectory_is_the_sid_circle_over_the_arc(scene):
    overlay = mod("addon.overlay")
    settings = overlay_settings()
    center = np.array([15.0, -8.0, 4.0])
    drawn = overlay.sweep_overlay(settings, center, view=0)
    radii = np.linalg.norm(drawn.source_path - center, axis=1)
    assert np.allclose(radii, 700.0, rtol=1e-12)
    assert np.allclose(drawn.source_path[:, 2], center[2])  # about +z through the isocenter
    # from the start angle to its end (at 0 degrees the source is at -y)
    start, end = drawn.source_path[0] - center, drawn.source_path[-1] - center
    assert np.allclose(start, 700.0 * np.array([math.sin(math.radians(20.0)), -math.cos(math.radians(20.0)), 0.0]))
    assert np.allclose(end, 700.0 * np.array([math.sin(math.radians(220.0)), -math.cos(math.radians(220.0)), 0.0]))
    # without a principal point offset the detector's middle is on the central ray, SDD - SID
    # beyond the isocenter, opposite the source
    centred = overlay.sweep_overlay(settings.replace(principal_point=(0.0, 0.0)), center, view=0)
    beyond = -(centred.source_path - center) * (1100.0 - 700.0) / 700.0
    assert np.allclose(centred.detector_path - center, beyond)
    full = overlay.sweep_overlay(settings.replace(arc=360.0, start_angle=0.0), center, view=0)
    assert np.allclose(full.source_path[0], full.source_path[-1])  # a full circle closes


def test_the_overlay_switch_and_its_handler_register_cleanly(scene):
    overlay = mod("addon.overlay")
    assert scene.xray.show_geometry_overlay is False  # off by default
    scene.xray.show_geometry_overlay = True
    drawn = overlay.scene_overlay(scene)  # the scene's settings: the defaults, about the world origin
    assert np.linalg.norm(drawn.source) == pytest.approx(800.0)
    handle = overlay._handle
    assert handle is not None
    blender_env.disable()
    try:
        assert overlay._handle is None
        with pytest.raises(ValueError):  # unregister removed it: Blender no longer knows the handle
            bpy.types.SpaceView3D.draw_handler_remove(handle, "WINDOW")
    finally:
        blender_env.enable()
    assert mod("addon.overlay")._handle is not None


def test_from_camera_the_overlay_is_the_cameras_source_and_the_detector_at_sdd(scene):
    overlay = mod("addon.overlay")
    extract = mod("addon.extract")
    settings_module = mod("addon.settings")
    _, cam = sphere_through_camera(scene)
    scene.xray.geometry = "CAMERA"
    scene.xray.sdd = 900.0  # mm
    scene.xray.detector_width, scene.xray.detector_height = 50, 40
    bpy.context.view_layer.update()  # the camera's world matrix, as it is when a viewport draws
    drawn = overlay.scene_overlay(scene)
    # the engine's own matrix for this camera, from the render's extraction
    settings = settings_module.scene_settings(scene)
    (matrix,) = np.array(extract.build_scene_dict(scene, settings.replace(views=1)).scene["geometry"]["matrices"])
    assert np.allclose(drawn.source, np.array(cam.location) * UNIT_MM)
    assert np.allclose(matrix @ np.append(drawn.source, 1.0), 0.0, atol=1e-9)
    projected = np.column_stack([drawn.detector, np.ones(4)]) @ matrix.T
    assert np.allclose(projected[:, :2] / projected[:, 2:], [[-0.5, -0.5], [49.5, -0.5], [49.5, 39.5], [-0.5, 39.5]])
    # at SDD along the camera's view axis (its local -z)
    axis = -np.array(cam.matrix_world)[:3, 2]
    axis /= np.linalg.norm(axis)
    assert np.allclose((drawn.detector - drawn.source) @ axis, 900.0)
    assert len(drawn.source_path) == 0 and len(overlay.overlay_segments(drawn)["trajectory"]) == 0


def test_after_a_failed_reading_any_change_reads_the_scene_again(scene):
    sphere, cam = sphere_through_camera(scene)
    sphere.xray.include = False
    preview = mod("addon.viewport").Preview()
    preview.refresh(scene)
    assert preview.scene is None and not preview.stale
    sphere.xray.include = True  # the fix
    preview.note_updates(scene, bpy.context.evaluated_depsgraph_get())
    assert preview.stale
    preview.refresh(scene)
    line_integral = preview.view_image(camera_view_perspective(cam), SIZE, UNIT_MM)
    origins, directions = frame_rays(scene, cam)
    assert_sphere_chords(line_integral / soft_tissue_mu(preview), origins, directions, sphere.location)


class StatsEngine:
    """The engine's side of ``view_draw``'s error path: what it writes into the viewport's status."""

    def __init__(self):
        self.stats = []

    def update_stats(self, stats, info):
        self.stats.append((stats, info))


def test_view_draw_shows_a_problem_as_one_status_line_and_draws_nothing(scene):
    from types import SimpleNamespace

    viewport = mod("addon.viewport")
    sphere, cam = sphere_through_camera(scene)
    engine = StatsEngine()
    viewport.preview_of(engine).refresh(scene)
    cam.data.type = "ORTHO"
    context = SimpleNamespace(region=SimpleNamespace(width=SIZE[0], height=SIZE[1]),
                              region_data=SimpleNamespace(perspective_matrix=camera_view_perspective(cam)))
    depsgraph = SimpleNamespace(scene=scene)
    viewport.view_draw(engine, context, depsgraph)
    # one status line and no drawing (a texture in background bpy would fail and say so in a second line)
    ((stats, info),) = engine.stats
    assert stats == "" and "orthographic" in info and "\n" not in info


def test_looking_away_shows_air_without_a_warning_at_each_redraw(scene):
    import logging

    _, cam = sphere_through_camera(scene)
    preview = preview_of(scene)
    cam.rotation_euler.z += math.pi  # the sphere behind the viewer
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logger = logging.getLogger(blender_env.ADDON_MODULE)
    logger.addHandler(handler)
    try:
        line_integral = preview.view_image(camera_view_perspective(cam), SIZE, UNIT_MM)
    finally:
        logger.removeHandler(handler)
    assert line_integral.shape == (SIZE[1], SIZE[0]) and not line_integral.any()
    assert records == []
