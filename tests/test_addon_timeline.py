"""Stepping a render's results with the timeline (addon/timeline.py) with bpy from PyPI.

A NURBS sphere moves along the central ray between frames (so the image is symmetric about the
detector's centre and its truth needs no sign convention of u and v): after a render of every
frame, ``scene.frame_set(f)`` shows frame f's view, whose pixels are the closed-form chords of the
sphere where Blender puts it at frame f; the render's own frame changes (the extraction's, the
render engine's animation) show nothing.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import analytic  # noqa: E402
import blender_env  # noqa: E402  (sets BLENDER_USER_* before bpy)

bpy = blender_env.bpy

RADIUS_M = 0.03
MU = 0.02  # 1/mm
SID, SDD = 800.0, 1200.0  # mm, the defaults
WIDTH, HEIGHT, PIXEL_MM = 9, 7, 8.0
TOLERANCE_MM = 0.001
DEPTHS_M = {1: -0.1, 2: 0.0, 3: 0.1}  # the sphere's y per frame: magnified differently at each


def mod(name):
    return blender_env.addon_module(name)


def moving_sphere(scene, views=1):
    sphere = blender_env.nurbs_sphere(radius_m=RADIUS_M)
    sphere.xray.material = "CUSTOM"
    sphere.xray.custom_name = "stuff"
    sphere.xray.custom_mu = MU
    for frame, y in DEPTHS_M.items():
        sphere.location = (0.0, y, 0.0)
        sphere.keyframe_insert("location", frame=frame)
    props = blender_env.small_geometry(scene, width=WIDTH, height=HEIGHT, pixel_mm=PIXEL_MM, views=views)
    props.geometry_set_by_user = True  # the defaults' SID and SDD, no automatic fit
    props.sampling = "TOLERANCE"
    props.tolerance = TOLERANCE_MM
    props.time_mode = "EVERY_FRAME"
    props.write_files = False
    scene.frame_start, scene.frame_end = 1, 3
    scene.frame_set(1)
    return sphere


def chords_at_angle_zero(center_m) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the chords (mm) through the sphere at ``center_m`` of every pixel at angle 0: the source at
    -y SID, the detector plane at SDD - SID, pixel centres symmetric about the central ray."""
    x = (np.arange(WIDTH) - (WIDTH - 1) / 2.0) * PIXEL_MM
    z = (np.arange(HEIGHT) - (HEIGHT - 1) / 2.0) * PIXEL_MM
    points = np.stack(np.broadcast_arrays(x[None, :], SDD - SID, z[:, None]), axis=-1)
    origin = np.array([0.0, -SID, 0.0])
    directions = points - origin
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    origins = np.broadcast_to(origin, directions.shape)
    center = np.asarray(center_m) * 1000.0
    radius = RADIUS_M * 1000.0
    return (analytic.sphere_chord(origins, directions, center, radius - TOLERANCE_MM),
            analytic.sphere_chord(origins, directions, center, radius + TOLERANCE_MM))


def shown_line_integral() -> np.ndarray:
    return mod("addon.images").image_array(bpy.data.images["X-ray line_integral"])


class FrameChanges:
    """Counts frame_change_post calls and the timeline's answers to them while installed."""

    def __init__(self, monkeypatch):
        self.changes, self.shown = 0, 0
        timeline = mod("addon.timeline")
        real = timeline.show_frame

        def counted(scene):
            self.shown += 1
            return real(scene)

        monkeypatch.setattr(timeline, "show_frame", counted)
        bpy.app.handlers.frame_change_pre.append(self.count)

    def count(self, *_args):
        self.changes += 1

    def remove(self):
        bpy.app.handlers.frame_change_pre.remove(self.count)


def test_each_frame_shows_its_own_view_with_that_frames_values(scene):
    sphere = moving_sphere(scene)
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    assert scene.frame_current == 1
    for frame in (3, 1, 2, 3):
        scene.frame_set(frame)
        assert scene.xray.preview_view == frame - 1
        assert bpy.data.images["X-ray line_integral"]["xray_time"] == frame
        low, high = chords_at_angle_zero(tuple(sphere.matrix_world.translation))  # Blender's own position
        assert (low > 10).sum() > 30  # the sphere covers most pixels
        shown = shown_line_integral()
        assert np.all(shown >= MU * low - 1e-4) and np.all(shown <= MU * high + 1e-4), frame
    # the frames' images differ: nearer the source the sphere is magnified more, out to the corner pixels
    scene.frame_set(1)
    near = shown_line_integral()
    scene.frame_set(3)
    assert near[0, 0] > 5 * shown_line_integral()[0, 0]


def test_the_renders_own_frame_changes_show_nothing(scene, monkeypatch):
    moving_sphere(scene)
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    scene.frame_set(2)
    before = shown_line_integral()
    recorder = FrameChanges(monkeypatch)
    try:
        assert bpy.ops.xray_projector.render() == {"FINISHED"}  # the extraction samples frames 1, 2, 3
        extraction = (recorder.changes, recorder.shown)
        scene.render.engine = "XRAY_PROJECTOR"  # Ctrl+F12 steps Blender's frames 1..3
        cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
        scene.collection.objects.link(cam)
        cam.location, cam.rotation_euler = (0.0, -0.8, 0.0), (np.pi / 2, 0.0, 0.0)
        scene.camera = cam
        scene.render.resolution_x, scene.render.resolution_y = 16, 12
        scene.render.filepath = str(bpy.app.tempdir) + "timeline_####"
        scene.render.image_settings.file_format = "OPEN_EXR"
        recorder.changes = recorder.shown = 0
        assert bpy.ops.render.render(animation=True) == {"FINISHED"}
        animation = (recorder.changes, recorder.shown)
    finally:
        recorder.remove()
    assert extraction[0] >= 3 and extraction[1] == 0  # frames were set; the timeline showed nothing
    assert animation[0] >= 3 and animation[1] <= 1  # at most the frame Blender returns to afterwards
    assert scene.frame_current == 2 and scene.xray.preview_view == 1
    np.testing.assert_array_equal(shown_line_integral(), before)


def test_stepping_frames_keeps_the_angle_and_a_keyframed_shown_view_wins(scene):
    moving_sphere(scene, views=2)  # views 0, 1 at frame 1; 2, 3 at frame 2; 4, 5 at frame 3
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    scene.xray.preview_view = 1  # frame 1's second angle
    scene.frame_set(3)
    assert scene.xray.preview_view == 5
    assert bpy.data.images["X-ray line_integral"]["xray_view"] == 5
    scene.xray.preview_view = 0
    scene.keyframe_insert("xray.preview_view", frame=1)
    scene.xray.preview_view = 3
    scene.keyframe_insert("xray.preview_view", frame=3)
    for fcurve in mod("addon.import_scene").action_fcurves(scene.animation_data.action, scene):
        for key in fcurve.keyframe_points:
            key.interpolation = "CONSTANT"
    scene.frame_set(2)
    assert scene.xray.preview_view == 0 and bpy.data.images["X-ray line_integral"]["xray_view"] == 0
    scene.frame_set(3)
    assert scene.xray.preview_view == 3 and bpy.data.images["X-ray line_integral"]["xray_view"] == 3


@pytest.mark.parametrize("times,shown,frame,expected", [
    ([1.0, 1 + 10 / 3, 1 + 20 / 3, 11.0], 0, 4.0, 1),  # a sweep: the view nearest the frame
    ([1.0, 1 + 10 / 3, 1 + 20 / 3, 11.0], 3, 30.0, 3),  # past the end: the last view
    ([1.0, 1.0, 1.0], 2, 5.0, 2),  # Current Frame: every frame shows the view shown
    ([1.0, 1.0, 2.0, 2.0, 3.0, 3.0], 3, 1.0, 1),  # Every Frame: the same angle at frame 1
])
def test_the_view_for_a_frame(addon, times, shown, frame, expected):
    assert mod("addon.timeline").view_for_frame(times, shown, frame) == expected


def test_the_engines_animation_opens_as_an_image_sequence_stepped_by_frame(scene, tmp_path):
    from test_addon_engine import pixel_rays  # the rays of Blender's own camera frame

    sphere = moving_sphere(scene)
    scene.render.engine = "XRAY_PROJECTOR"
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    scene.collection.objects.link(cam)
    cam.location, cam.rotation_euler = (0.0, -0.6, 0.02), (np.pi / 2, 0.0, 0.0)
    cam.data.lens = 120.0
    scene.camera = cam
    render = scene.render
    render.resolution_x, render.resolution_y, render.resolution_percentage = 24, 16, 100
    render.filepath = str(tmp_path / "xray_###")
    render.image_settings.file_format = "OPEN_EXR"
    render.image_settings.color_depth = "32"
    assert bpy.ops.render.render(animation=True) == {"FINISHED"}
    image = bpy.data.images.load(str(tmp_path / "xray_001.exr"))
    image.source = "SEQUENCE"
    # background Blender has no Image Editor: an image texture's image user picks the frame, as the
    # editor's does, and evaluating it loads that frame's file into the image
    texture = bpy.data.textures.new("Sequence", type="IMAGE")
    texture.image = image
    user = texture.image_user
    user.frame_start, user.frame_duration = 1, 3
    covered = {}
    for frame in (2, 3, 1):
        scene.frame_set(frame)
        user.frame_current = frame
        texture.evaluate((0.0, 0.0, 0.0))
        pixels = np.empty(24 * 16 * 4, dtype=np.float32)
        image.pixels.foreach_get(pixels)
        transmission = pixels.reshape(16, 24, 4)[::-1, :, 0]  # row 0 the top
        origins, directions = pixel_rays(scene, cam)
        center = np.asarray(sphere.matrix_world.translation) * 1000.0
        low = analytic.sphere_chord(origins, directions, center, RADIUS_M * 1000.0 - TOLERANCE_MM)
        high = analytic.sphere_chord(origins, directions, center, RADIUS_M * 1000.0 + TOLERANCE_MM)
        assert (low > 10).sum() > 20
        assert np.all(transmission <= np.exp(-MU * low) + 1e-5) and np.all(transmission >= np.exp(-MU * high) - 1e-5)
        covered[frame] = float((low > 0).sum())
    assert covered[1] > covered[2] > covered[3]  # the sphere shrinks in the image as it moves away
