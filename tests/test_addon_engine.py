"""The X-ray Projector render engine with bpy from PyPI: F12 and animation renders through
Blender's own output, the passes, the camera, and the refusal of cameras without a point source.

The truth of every pixel is the closed-form chord along the ray that Blender's own
camera frame gives (``camera.data.view_frame(scene=scene)`` and the camera's world
matrix), independent of addon/camera.py's matrix.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import analytic  # noqa: E402
import blender_env  # noqa: E402  (sets BLENDER_USER_* before bpy)

bpy = blender_env.bpy

SPHERE_MU = 0.02  # 1/mm
BOX_MU = 0.05
TOLERANCE_MM = 0.001  # the NURBS chord tolerance
RADIUS_M = 0.03


def mod(name):
    return blender_env.addon_module(name)


def custom_material(ob, name: str, mu: float):
    ob.xray.material = "CUSTOM"
    ob.xray.custom_name = name
    ob.xray.custom_mu = mu


def camera_scene(scene, lens=90.0, fit="VERTICAL", shift=(0.06, -0.04), size=(64, 40), percentage=75,
                 aspect=(1.0, 1.25)):
    """A perspective camera at 0.8 m looking roughly along +y, every intrinsic off its default."""
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    scene.collection.objects.link(cam)
    cam.location = (0.01, -0.8, 0.02)
    cam.rotation_euler = (math.pi / 2 + 0.03, 0.0, 0.04)
    cam.data.lens = lens
    cam.data.sensor_width, cam.data.sensor_height = 30.0, 20.0
    cam.data.sensor_fit = fit
    cam.data.shift_x, cam.data.shift_y = shift
    scene.camera = cam
    render = scene.render
    render.engine = "XRAY_PROJECTOR"
    render.resolution_x, render.resolution_y = size
    render.resolution_percentage = percentage
    render.pixel_aspect_x, render.pixel_aspect_y = aspect
    scene.xray.sampling = "TOLERANCE"
    scene.xray.tolerance = TOLERANCE_MM  # stored in mm
    scene.xray.output_path_length = True
    return cam


def multilayer_exr(scene, path: str):
    settings = scene.render.image_settings
    settings.file_format = "OPEN_EXR_MULTILAYER"
    settings.color_depth = "32"
    settings.exr_codec = "ZIP"
    scene.render.filepath = path


def read_layers(path) -> tuple[dict, dict]:
    """A multilayer EXR's passes of the first view layer: {pass name: (H, W)} (row 0 the top), header."""
    exr_codec = mod("compute.io.exr_codec")
    with open(path, "rb") as handle:
        channels, header = exr_codec.decode(handle.read())
    passes = {}
    for name, array in channels.items():
        layer, pass_name, channel = name.split(".")
        if channel in ("X", "R"):
            passes[pass_name] = array
    return passes, header


def pixel_rays(scene, cam):
    """Origins (mm) and unit directions of every pixel centre's ray from Blender's camera frame, (H, W, 3)."""
    render = scene.render
    width = render.resolution_x * render.resolution_percentage // 100
    height = render.resolution_y * render.resolution_percentage // 100
    corners = [np.array(c) for c in cam.data.view_frame(scene=scene)]  # top right, bottom right, bottom left, top left
    top_right, bottom_right, bottom_left, top_left = corners
    fx = (np.arange(width) + 0.5) / width
    fy = (np.arange(height) + 0.5) / height  # from the top
    left = top_left[None, :] + fy[:, None] * (bottom_left - top_left)[None, :]
    right = top_right[None, :] + fy[:, None] * (bottom_right - top_right)[None, :]
    local = left[:, None, :] + fx[None, :, None] * (right - left)[:, None, :]
    world = np.array(cam.matrix_world)
    points = local @ world[:3, :3].T + world[:3, 3]
    origin = world[:3, 3]
    directions = points - origin
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    return np.broadcast_to(origin * 1000.0, directions.shape), directions


def sphere_bounds(origins, directions, center_m):
    center = np.asarray(center_m) * 1000.0
    radius = RADIUS_M * 1000.0
    return (analytic.sphere_chord(origins, directions, center, radius - TOLERANCE_MM),
            analytic.sphere_chord(origins, directions, center, radius + TOLERANCE_MM))


def add_sphere(location):
    sphere = blender_env.nurbs_sphere(radius_m=RADIUS_M, location=location)
    custom_material(sphere, "sphere_stuff", SPHERE_MU)
    return sphere


def add_box(location, size_m):
    bpy.ops.mesh.primitive_cube_add(size=size_m, location=location)
    box = bpy.context.object
    box.name = "Box"
    custom_material(box, "box_stuff", BOX_MU)
    return box


def test_engine_is_registered_and_selectable(scene):
    engines = {getattr(engine, "bl_idname", None): getattr(engine, "bl_label", None)
               for engine in bpy.types.RenderEngine.__subclasses__()}
    assert engines.get("XRAY_PROJECTOR") == "X-ray Projector"
    scene.render.engine = "XRAY_PROJECTOR"
    assert scene.render.engine == "XRAY_PROJECTOR"
    # Blender's own output, format and lens panels show for it
    assert "XRAY_PROJECTOR" in bpy.types.RENDER_PT_format.COMPAT_ENGINES
    assert "XRAY_PROJECTOR" in bpy.types.DATA_PT_lens.COMPAT_ENGINES


def test_still_render_equals_the_chords_along_blenders_camera_rays(scene, tmp_path):
    sphere_at = (0.035, 0.0, 0.01)
    box_min, box_max = np.array([-0.09, -0.02, -0.03]), np.array([-0.03, 0.04, 0.03])
    add_sphere(sphere_at)
    add_box(tuple((box_min + box_max) / 2), 0.06)
    cam = camera_scene(scene)
    path = tmp_path / "still.exr"
    multilayer_exr(scene, str(path))
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    passes, header = read_layers(path)
    assert set(passes) == {"Combined", "Line Integral", "Path Length sphere_stuff", "Path Length box_stuff"}
    assert passes["Line Integral"].shape == (30, 48)  # 64 x 40 at 75 %
    origins, directions = pixel_rays(scene, cam)
    low, high = sphere_bounds(origins, directions, sphere_at)
    sphere = passes["Path Length sphere_stuff"]
    assert (low > 10).sum() > 30  # the sphere covers many pixels
    assert np.all(sphere >= low - 2e-3) and np.all(sphere <= high + 2e-3)
    box_truth = analytic.box_chord(origins, directions, box_min * 1000.0, box_max * 1000.0)
    box = passes["Path Length box_stuff"]
    assert (box_truth > 10).sum() > 30
    # rays within rounding of an edge may fall either side: compare where a nudge changes little
    nudged = analytic.box_chord(origins, directions + 1e-5, box_min * 1000.0, box_max * 1000.0)
    stable = np.abs(nudged - box_truth) < 0.01
    assert stable.sum() > 0.95 * stable.size
    assert np.abs(box - box_truth)[stable].max() < 2e-3
    line_integral = passes["Line Integral"]
    assert np.abs(line_integral - (SPHERE_MU * sphere + BOX_MU * box)).max() < 1e-5
    assert np.abs(passes["Combined"] - np.exp(-line_integral)).max() < 1e-6  # transmission, air white
    matrix = np.array([float(x) for x in header["X-ray Projection Matrix"].split()]).reshape(3, 4)
    u, v, w = matrix @ np.append(np.asarray(sphere_at) * 1000.0, 1.0)
    assert w > 0 and 0 <= u / w < 48 and 0 <= v / w < 30


@pytest.mark.parametrize("fit,aspect,shift", [("AUTO", (1.0, 1.0), (0.0, 0.0)), ("HORIZONTAL", (1.3, 1.0), (-0.1, 0.05))])
def test_sensor_fits_and_aspects(scene, tmp_path, fit, aspect, shift):
    sphere_at = (0.0, 0.05, 0.0)
    add_sphere(sphere_at)
    cam = camera_scene(scene, lens=70.0, fit=fit, shift=shift, size=(40, 50), percentage=100, aspect=aspect)
    path = tmp_path / "fit.exr"
    multilayer_exr(scene, str(path))
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    sphere = read_layers(path)[0]["Path Length sphere_stuff"]
    low, high = sphere_bounds(*pixel_rays(scene, cam), sphere_at)
    assert (low > 10).sum() > 20
    assert np.all(sphere >= low - 2e-3) and np.all(sphere <= high + 2e-3)


def test_animation_writes_each_frame_of_a_stepped_range(scene, tmp_path):
    sphere = add_sphere((0.0, 0.0, 0.0))
    for frame, x in ((1, -0.04), (5, 0.04)):
        sphere.location = (x, 0.0, 0.0)
        sphere.keyframe_insert("location", frame=frame)
    cam = camera_scene(scene, size=(48, 32), percentage=100, aspect=(1.0, 1.0))
    scene.frame_start, scene.frame_end, scene.frame_step = 1, 5, 2
    multilayer_exr(scene, str(tmp_path / "anim_##"))
    assert bpy.ops.render.render(animation=True) == {"FINISHED"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["anim_01.exr", "anim_03.exr", "anim_05.exr"]
    origins, directions = pixel_rays(scene, cam)
    for frame in (1, 3, 5):
        scene.frame_set(frame)
        center = tuple(sphere.matrix_world.translation)
        passes, header = read_layers(tmp_path / f"anim_{frame:02d}.exr")
        low, high = sphere_bounds(origins, directions, center)
        got = passes["Path Length sphere_stuff"]
        assert (low > 10).sum() > 20
        assert np.all(got >= low - 2e-3) and np.all(got <= high + 2e-3), frame
        assert float(header["X-ray Time"]) == frame


def test_blenders_overwrite_setting_keeps_existing_frames(scene, tmp_path):
    """Blender's own output rules apply to the engine's frames: Overwrite off skips a frame whose file exists."""
    add_sphere((0.0, 0.0, 0.0))
    camera_scene(scene, size=(16, 12), percentage=100, aspect=(1.0, 1.0))
    scene.xray.tolerance = 0.0  # automatic: this test checks files, not values
    scene.frame_start, scene.frame_end, scene.frame_step = 1, 3, 1
    multilayer_exr(scene, str(tmp_path / "keep_#"))
    scene.render.use_overwrite = False
    kept = tmp_path / "keep_2.exr"
    kept.write_bytes(b"an earlier render")
    assert bpy.ops.render.render(animation=True) == {"FINISHED"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep_1.exr", "keep_2.exr", "keep_3.exr"]
    assert kept.read_bytes() == b"an earlier render"
    assert read_layers(tmp_path / "keep_3.exr")[0]["Line Integral"].max() > 0.5


def test_single_layer_exr_and_png_hold_the_combined_image(scene, tmp_path):
    add_sphere((0.0, 0.0, 0.0))
    camera_scene(scene, size=(32, 24), percentage=100, aspect=(1.0, 1.0))
    scene.render.image_settings.file_format = "PNG"
    scene.view_settings.view_transform = "Standard"  # transmission 1 (air) stays white
    scene.render.filepath = str(tmp_path / "still.png")
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    image = bpy.data.images.load(str(tmp_path / "still.png"))
    pixels = np.empty(32 * 24 * 4, dtype=np.float32)
    image.pixels.foreach_get(pixels)
    grey = pixels.reshape(24, 32, 4)[..., 0]
    assert grey.max() > 0.99 and grey.min() < 0.8  # air white, the sphere darker


@pytest.mark.parametrize("kind,word", [("ORTHO", "orthographic"), ("PANO", "panoramic")])
def test_a_camera_without_a_point_source_is_refused(scene, tmp_path, kind, word):
    add_sphere((0.0, 0.0, 0.0))
    cam = camera_scene(scene)
    cam.data.type = kind
    multilayer_exr(scene, str(tmp_path / "refused.exr"))
    with pytest.raises(RuntimeError) as caught:
        bpy.ops.render.render(write_still=True)
    message = str(caught.value)
    assert "camera 'Cam'" in message and word in message and "Traceback" not in message
    assert len(message.strip().splitlines()) == 1
    # the sweep's From Camera geometry refuses it the same way
    scene.xray.geometry = "CAMERA"
    with pytest.raises(mod("addon.camera").CameraError, match=word):
        mod("addon.api").scene_dict(scene)


def test_no_camera_is_a_one_line_error(scene, tmp_path):
    add_sphere((0.0, 0.0, 0.0))
    scene.render.engine = "XRAY_PROJECTOR"
    multilayer_exr(scene, str(tmp_path / "none.exr"))
    with pytest.raises(RuntimeError) as caught:  # Blender's own check, before the engine runs
        bpy.ops.render.render(write_still=True)
    assert str(caught.value).strip() == "Error: Cannot render, no camera"


def test_detector_model_adds_the_counts_pass(scene, tmp_path):
    add_sphere((0.0, 0.0, 0.0))
    camera_scene(scene, size=(32, 24), percentage=100, aspect=(1.0, 1.0))
    scene.xray.imaging = "DETECTOR"
    path = tmp_path / "counts.exr"
    multilayer_exr(scene, str(path))
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    passes = read_layers(path)[0]
    assert {"Counts", "Line Integral", "Path Length sphere_stuff"} <= set(passes)
    counts, line_integral = passes["Counts"].astype(np.float64), passes["Line Integral"].astype(np.float64)
    assert line_integral.max() > 0.5
    # Lambert-Beer, noise-free: every pixel's counts are the unattenuated counts times exp(-line integral)
    flat = counts * np.exp(line_integral)
    assert np.abs(flat / flat.mean() - 1.0).max() < 1e-5
    assert np.abs(line_integral - SPHERE_MU * passes["Path Length sphere_stuff"]).max() < 1e-4


def test_passes_are_listed_for_the_compositor(scene):
    add_sphere((0.0, 0.0, 0.0))
    camera_scene(scene)
    scene.xray.output_intensity = True
    scene.use_nodes = True
    tree = scene.node_tree
    node = next(n for n in tree.nodes if n.type == "R_LAYERS")
    sockets = {socket.name for socket in node.outputs if socket.enabled}
    assert {"Image", "Line Integral", "Intensity", "Path Length sphere_stuff"} <= sockets


# two object names of Blender's longest (63 bytes) that differ only at their end
LONG_NAMES = ("Left femoral head and neck, segmented from the planning CT, A",
              "Left femoral head and neck, segmented from the planning CT, B")


def test_pass_names_over_blenders_limit_are_cut_to_distinct_names_ending_in_a_hash():
    """Blender keeps "<view layer>.<pass>.X" of a multilayer EXR in 64 bytes: 52 for a pass of
    "ViewLayer"; a longer name keeps its first bytes, "~" and 8 hex digits of the channel's SHA-256."""
    pass_name = mod("addon.engine").pass_name

    def shortened(channel, head):
        return f"{head}~{hashlib.sha256(channel.encode('utf-8')).hexdigest()[:8]}"

    assert pass_name("path_length.bone", "ViewLayer") == "Path Length bone"
    assert pass_name("line_integral.20-50keV", "ViewLayer") == "Line Integral 20-50keV"
    assert pass_name(f"path_length.{'m' * 40}", "ViewLayer") == f"Path Length {'m' * 40}"  # 52 bytes: kept whole
    heads = {f"object_path_length.{LONG_NAMES[0]}": f"Object Path Length {LONG_NAMES[0]}"[:43],
             f"object_path_length.{LONG_NAMES[1]}": f"Object Path Length {LONG_NAMES[1]}"[:43],
             f"path_length.{'m' * 41}": f"Path Length {'m' * 31}",  # 53 bytes: one too many
             f"path_length.x{'€' * 20}": f"Path Length x{'€' * 10}"}  # the 11th euro sign (3 bytes) cut: dropped
    names = {channel: pass_name(channel, "ViewLayer") for channel in heads}
    assert names == {channel: shortened(channel, head) for channel, head in heads.items()}
    assert len(set(names.values())) == len(heads)
    assert all(len(f"ViewLayer.{name}.X".encode("utf-8")) <= 64 for name in names.values())
    layer = "Heart study, contrast phase"  # a longer view layer leaves less room: 34 bytes
    channel = f"object_path_length.{LONG_NAMES[0]}"
    assert pass_name(channel, layer) == shortened(channel, "Object Path Length Left f")
    assert pass_name("line_integral", "L" * 60) == "Line Integral"  # under 16 bytes: Blender's own cut, not ours


def test_f12_passes_of_objects_with_long_names_are_listed_and_hold_each_objects_chords(scene, tmp_path):
    """update_render_passes (the compositor's sockets) and the filled result use the same names."""
    centers = ((0.035, 0.0, 0.0), (-0.035, 0.0, 0.0))
    for name, center in zip(LONG_NAMES, centers):
        add_sphere(center).name = name
        assert bpy.data.objects[name].name == name  # Blender kept the whole name
    cam = camera_scene(scene, size=(48, 32), percentage=100, aspect=(1.0, 1.0))
    scene.xray.output_object_path_length = True
    pass_name = mod("addon.engine").pass_name
    passes_of = {name: pass_name(f"object_path_length.{name}", scene.view_layers[0].name) for name in LONG_NAMES}
    scene.use_nodes = True
    node = next(n for n in scene.node_tree.nodes if n.type == "R_LAYERS")
    assert set(passes_of.values()) <= {socket.name for socket in node.outputs if socket.enabled}
    path = tmp_path / "long.exr"
    multilayer_exr(scene, str(path))
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    passes = read_layers(path)[0]
    origins, directions = pixel_rays(scene, cam)
    for name, center in zip(LONG_NAMES, centers):
        low, high = sphere_bounds(origins, directions, center)
        got = passes[passes_of[name]]
        assert (low > 10).sum() > 20
        assert np.all(got >= low - 2e-3) and np.all(got <= high + 2e-3), name

# --------------------------------------------------------------------------- seeing results


def dense_sweep(scene):
    """A dense sphere seen by the circular geometry: line integrals well above 1."""
    sphere = add_sphere((0.0, 0.0, 0.0))
    sphere.xray.custom_mu = 0.06  # 60 mm of it: a line integral of 3.6 at the centre
    props = blender_env.small_geometry(scene, views=2)
    props.write_files = False
    return props


def pixels_of(name: str) -> np.ndarray:
    return mod("addon.images").image_array(bpy.data.images[name])


def test_display_images_are_windowed_and_the_data_keep_true_values(scene):
    props = dense_sweep(scene)
    arrays = mod("addon.api").render_scene(scene).arrays["line_integral"]
    data = pixels_of("X-ray line_integral")
    assert np.array_equal(data, arrays[0]) and data.max() > 3.0  # true values, not clipped at 1
    shown = pixels_of("X-ray line_integral display")
    low, high = arrays[0].min(), arrays[0].max()
    assert np.abs(shown - (arrays[0] - low) / (high - low)).max() < 1e-6  # auto: the view's range
    props.display_auto = False
    props.display_window = (1.0, 2.0)
    shown = pixels_of("X-ray line_integral display")
    assert np.abs(shown - np.clip(arrays[0] - 1.0, 0.0, 1.0)).max() < 1e-6
    props.preview_view = 1  # stepping to another view windows it the same way
    assert np.array_equal(pixels_of("X-ray line_integral"), arrays[1])
    assert np.abs(pixels_of("X-ray line_integral display") - np.clip(arrays[1] - 1.0, 0.0, 1.0)).max() < 1e-6


def test_results_survive_save_and_reopen(scene, tmp_path):
    dense_sweep(scene)
    arrays = mod("addon.api").render_scene(scene).arrays["line_integral"]
    path = tmp_path / "saved.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    assert "X-ray line_integral" not in bpy.data.images
    bpy.ops.wm.open_mainfile(filepath=str(path))
    image = bpy.data.images["X-ray line_integral"]
    assert image.packed_file is not None and image.use_fake_user
    assert np.array_equal(pixels_of("X-ray line_integral"), arrays[0])  # float EXR: every bit kept
    assert "X-ray line_integral display" in bpy.data.images


def test_a_new_file_does_not_see_the_previous_files_results(scene):
    dense_sweep(scene)
    mod("addon.api").render_scene(scene)
    images = mod("addon.images")
    assert images.show_view(scene, 1)  # cached: stepping works in this file
    first_name = scene.name
    new_scene = blender_env.reset()
    assert new_scene.name == first_name  # the same name, as in an unsaved new file
    assert images.show_view(new_scene, 1) == []  # nothing of the previous file's render


# --------------------------------------------------------------------------- the placement checks (addon/placement.py)
def test_an_object_around_the_camera_is_refused_naming_the_camera(scene, tmp_path):
    add_sphere((0.0, 0.0, 0.0))
    cam = camera_scene(scene)
    add_box(tuple(cam.location), 0.2)  # the source inside the box
    multilayer_exr(scene, str(tmp_path / "refused.exr"))
    with pytest.raises(RuntimeError) as caught:
        bpy.ops.render.render(write_still=True)
    message = str(caught.value).strip()
    assert len(message.splitlines()) == 1 and "Traceback" not in message
    assert "object 'Box' reaches behind the source at frame 1 of camera 'Cam'" in message
    assert "move camera 'Cam' back" in message
    assert not (tmp_path / "refused.exr").exists()


def test_an_object_outside_the_camera_view_is_named_and_the_rest_renders(scene, tmp_path, caplog):
    sphere_at = (0.0, 0.0, 0.0)
    add_sphere(sphere_at)
    add_box((0.5, 0.0, 0.0), 0.06)  # 0.5 m to the side: the view is about 0.15 m wide there
    cam = camera_scene(scene)
    path = tmp_path / "partial.exr"
    multilayer_exr(scene, str(path))
    with caplog.at_level(logging.WARNING):
        assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    assert "object 'Box' lies off the detector or behind the source in 1 of 1 views (first: frame 1 of camera " \
           "'Cam')" in caplog.text
    passes, _ = read_layers(path)
    low, high = sphere_bounds(*pixel_rays(scene, cam), sphere_at)
    sphere = passes["Path Length sphere_stuff"]
    assert (low > 10).sum() > 30 and np.all(sphere >= low - 2e-3) and np.all(sphere <= high + 2e-3)
    assert not passes["Path Length box_stuff"].any()


def test_nothing_in_the_camera_view_warns_and_renders_air(scene, tmp_path, caplog):
    add_sphere((0.0, -1.5, 0.0))  # wholly behind the camera at y = -0.8, which looks along +y
    camera_scene(scene)
    path = tmp_path / "air.exr"
    multilayer_exr(scene, str(path))
    with caplog.at_level(logging.WARNING):
        assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    assert "nothing reaches the detector: 'Sphere' lie(s) off it or behind the source in every view; point " \
           "camera 'Cam' at them" in caplog.text
    passes, _ = read_layers(path)
    assert not passes["Line Integral"].any() and (passes["Combined"] == 1.0).all()
    # a sweep From Camera is refused by the same check: its images would all be blank
    scene.xray.geometry = "CAMERA"
    scene.xray.camera = scene.camera
    with pytest.raises(mod("addon.placement").PlacementError, match="point camera 'Cam' at them"):
        mod("addon.api").render_scene(scene, write_files=False)
