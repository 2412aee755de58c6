"""The Blender add-on with bpy from PyPI: registration, properties, extraction, renders.

The add-on is enabled from a temporary extension repository (tests/blender_env.py);
every test starts from ``read_homefile(use_empty=True)``. Renders use small
detectors (48 x 40 pixels of 4 mm) so the suite stays fast on a CPU device.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import blender_env  # noqa: E402  (sets BLENDER_USER_* before bpy)

from xray_projector.compute.physics.materials import material_from_spec  # noqa: E402

bpy = blender_env.bpy

TOL = 1e-5


def mod(name):
    return blender_env.addon_module(name)


def compute_render(scene_or_path, views=None, outputs=("line_integral",)):
    compute = mod("compute")
    s = compute.load_scene(scene_or_path) if not hasattr(scene_or_path, "geometry") else scene_or_path
    return compute.render(s, outputs=outputs, views=views)


def read_views(folder: Path, count: int, channel="line_integral") -> np.ndarray:
    read_exr = mod("compute.io.output").read_exr
    return np.stack([read_exr(folder / f"view_{k:04d}.exr")[0][channel] for k in range(count)])


def sweep(scene, views=4, start=1.0, end=11.0):
    props = blender_env.small_geometry(scene, views=views)
    props.time_mode = "SWEEP"
    props.use_frame_range = True
    props.frame_start = start
    props.frame_end = end
    props.sampling = "BLENDER"
    return props


def every_frame_into_folders(scene, out_dir: Path):
    """A NURBS sphere, 2 views at every frame of 1 to 3, a folder per frame in ``out_dir``."""
    blender_env.nurbs_sphere()
    props = blender_env.small_geometry(scene, views=2)
    props.time_mode = "EVERY_FRAME"
    scene.frame_start, scene.frame_end = 1, 3
    props.file_naming = "FRAME_FOLDERS"
    props.output_dir = str(out_dir)
    return props


# --------------------------------------------------------------------------- animated spheres


def animate(ob, kind: str):
    """Animate a NURBS sphere between frames 1 and 11 by keyframes, a shape key or a hook."""
    sp = ob.data.splines[0]
    nu = sp.point_count_u
    if kind == "keyframes":
        for p in sp.points:
            p.keyframe_insert("co", frame=1)
        for p in sp.points:
            x, y, z, w = p.co
            p.co = (x * 1.4 + 0.01, y, z * 1.2, w)
            p.keyframe_insert("co", frame=11)
    elif kind == "shape_key":
        ob.shape_key_add(name="Basis")
        key = ob.shape_key_add(name="Stretch")
        for p in key.data:
            x, y, z = p.co
            p.co = (x * 1.5, y, z + 0.01)
        key.value = 0.0
        key.keyframe_insert("value", frame=1)
        key.value = 1.0
        key.keyframe_insert("value", frame=11)
    elif kind == "hook":
        empty = bpy.data.objects.new("Handle", None)
        bpy.context.scene.collection.objects.link(empty)
        hook = ob.modifiers.new("Hook", "HOOK")
        hook.object = empty
        top = [v * nu + (nu - 1) for v in range(sp.point_count_v)]  # the u = last row: one pole
        hook.vertex_indices_set(top)
        empty.location = (0.0, 0.0, 0.0)
        empty.keyframe_insert("location", frame=1)
        empty.location = (0.015, 0.0, 0.03)
        empty.keyframe_insert("location", frame=11)
    else:
        raise ValueError(kind)


def blender_tessellation(ob, mm: float):
    """A closed triangle mesh from Blender's own tessellation of a surface (to_mesh), in mm.

    Quads are split along the diagonal the engine uses (corner 1 to corner 3 of
    Blender's face order), coincident vertices (poles) are welded.
    """
    depsgraph = bpy.context.evaluated_depsgraph_get()
    ev = ob.evaluated_get(depsgraph)
    mesh = ev.to_mesh()
    try:
        co = np.empty(len(mesh.vertices) * 3)
        mesh.vertices.foreach_get("co", co)
        co = co.reshape(-1, 3)
        quads = np.array([tuple(p.vertices) for p in mesh.polygons])
        m = np.array(ev.matrix_world)
    finally:
        ev.to_mesh_clear()
    world = (co @ m[:3, :3].T + m[:3, 3]) * mm
    tris = np.concatenate([quads[:, [0, 1, 3]], quads[:, [1, 2, 3]]])
    _, first, inverse = np.unique(np.round(world / 1e-3).astype(np.int64), axis=0, return_index=True, return_inverse=True)
    tris = inverse.ravel()[tris]
    keep = (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])
    return world[first], tris[keep]


def independent_render(scene, ob, scene_dict):
    """Per view: pose the scene at the view's time, tessellate with Blender, project that mesh."""
    compute = mod("compute")
    geometry = scene_dict["geometry"]
    times = geometry["times"]
    material = scene_dict["objects"][0]["material"]
    out = []
    for k, t in enumerate(times):
        scene.frame_set(int(math.floor(t)), subframe=t - math.floor(t))
        vertices, triangles = blender_tessellation(ob, 1000.0)
        data = dict(scene_dict)
        data["objects"] = [{"name": ob.name, "material": material, "vertices": vertices, "triangles": triangles}]
        out.append(compute.render(compute.load_scene(data), views=[k])["line_integral"][0])
    scene.frame_set(1)
    return np.stack(out)


# --------------------------------------------------------------------------- registration


def test_register_unregister_twice(addon, monkeypatch):
    # The command line goes through Blender's API: spied on, each enable registers the
    # command once and each disable unregisters the handle that registration returned.
    command = mod("addon.cli").COMMAND
    calls = []
    register_cli, unregister_cli = bpy.utils.register_cli_command, bpy.utils.unregister_cli_command

    def register_spy(name, function):
        handle = register_cli(name, function)
        calls.append(("register", name, handle))
        return handle

    def unregister_spy(handle):
        calls.append(("unregister", handle))
        unregister_cli(handle)

    monkeypatch.setattr(bpy.utils, "register_cli_command", register_spy)
    monkeypatch.setattr(bpy.utils, "unregister_cli_command", unregister_spy)
    blender_env.disable()
    blender_env.enable()
    for _ in range(2):
        assert hasattr(bpy.types.Scene, "xray") and hasattr(bpy.types.Object, "xray")
        assert hasattr(bpy.types, "XRAY_PROJECTOR_OT_render")
        handle = calls[-1][2]
        assert calls[-1] == ("register", command, handle) and handle is not None
        blender_env.disable()
        assert not hasattr(bpy.types.Scene, "xray") and not hasattr(bpy.types.Object, "xray")
        assert not hasattr(bpy.types, "XRAY_PROJECTOR_OT_render")
        assert not hasattr(bpy.types, "XRAY_PROJECTOR_PT_main")
        assert calls[-1] == ("unregister", handle)
        blender_env.enable()
    assert bpy.ops.xray_projector.render.poll()


# --------------------------------------------------------------------------- defaults and properties


def test_defaults_need_no_setup(scene):
    api = mod("addon.api")
    s = api.settings_for(scene)
    assert (s.geometry, s.time_mode) == ("CIRCULAR", "CURRENT")
    assert (s.sid, s.sdd, s.detector, s.pixel_size) == (800.0, 1200.0, (640, 480), (0.75, 0.75))
    assert (s.views, s.arc, s.start_angle, s.principal_point) == (360, 360.0, 0.0, (0.0, 0.0))

    sphere = blender_env.nurbs_sphere()
    bpy.ops.mesh.primitive_cube_add(size=0.04, location=(0.1, 0, 0))
    cube = bpy.context.object
    bpy.ops.curve.primitive_nurbs_circle_add()  # a curve without bevel: included, but left out with a warning
    circle = bpy.context.object
    hidden = blender_env.nurbs_sphere(name="Hidden")
    hidden.hide_render = True
    excluded = blender_env.nurbs_sphere(name="Excluded")
    excluded.xray.include = False
    extract = mod("addon.extract")
    assert [o.name for o in extract.included_objects(scene)] == [sphere.name, cube.name, circle.name]

    objects_before, curves_before = len(bpy.data.objects), len(bpy.data.curves)
    data = api.scene_dict(scene, views=2)
    assert len(bpy.data.objects) == objects_before and len(bpy.data.curves) == curves_before  # temporaries gone
    assert not any(o.name.startswith(extract.TMP_PREFIX) for o in bpy.data.objects)
    assert [o["name"] for o in data["objects"]] == [sphere.name, cube.name]  # each object once
    assert data["materials"] == {"soft_tissue": {"database": "soft_tissue", "density": 1.0}}
    assert all(o["material"] == "soft_tissue" and o["priority"] == 0 for o in data["objects"])
    assert data["geometry"]["type"] == "circular" and data["geometry"]["sid"] == 800.0

    loaded = mod("compute").load_scene(data)
    vertices, _ = loaded.objects[0].mesh_at(1.0)
    radius = np.linalg.norm(vertices, axis=1)
    assert radius.max() == pytest.approx(50.0, abs=1e-4)  # a 0.05 m sphere is 50 mm
    cube_vertices, _ = loaded.objects[1].mesh_at(1.0)
    assert cube_vertices[:, 0].max() == pytest.approx(120.0, abs=1e-4)


def test_lengths_follow_the_unit_scale(scene):
    scene.unit_settings.scale_length = 0.001  # 1 Blender unit = 1 mm
    props = scene.xray
    props.sid, props.sdd = 800.0, 1200.0
    props.pixel_size = (0.75, 0.75)
    blender_env.nurbs_sphere(radius_m=50.0)
    api = mod("addon.api")
    s = api.settings_for(scene)
    assert (s.sid, s.sdd, s.pixel_size) == (800.0, 1200.0, (0.75, 0.75))
    loaded = mod("compute").load_scene(api.scene_dict(scene, views=1))
    vertices, _ = loaded.objects[0].mesh_at(1.0)
    assert np.linalg.norm(vertices, axis=1).max() == pytest.approx(50.0, abs=1e-4)


def test_object_properties_are_keyframeable(scene):
    ob = blender_env.nurbs_sphere()
    props = ob.xray
    props.material = "CUSTOM"
    props.custom_name = "tracer"
    props.custom_mu = 0.01
    props.keyframe_insert("custom_mu", frame=1)
    props.custom_mu = 0.03
    props.keyframe_insert("custom_mu", frame=11)
    props.priority = 2
    props.keyframe_insert("priority", frame=1)
    action = ob.animation_data.action
    if hasattr(action, "fcurves"):  # Blender 4.x
        fcurves = action.fcurves
    else:  # Blender 5.0+: the F-curves live in the slot's channel bag
        from bpy_extras.anim_utils import action_get_channelbag_for_slot

        fcurves = action_get_channelbag_for_slot(action, ob.animation_data.action_slot).fcurves
    paths = {fc.data_path for fc in fcurves}
    assert {"xray.custom_mu", "xray.priority"} <= paths
    api = mod("addon.api")
    scene.frame_set(11)
    data = api.scene_dict(scene, views=1)
    assert data["materials"] == {"tracer": {"mu": pytest.approx(0.03)}}
    assert data["objects"][0]["priority"] == 2
    bone = blender_env.nurbs_sphere(name="Bone", location=(0.2, 0, 0))
    bone.xray.material = "BONE"
    bone.xray.use_density_override = True
    bone.xray.density = 1.5
    data = api.scene_dict(scene, views=1)
    assert data["materials"]["bone_rho1p5"] == {"database": "cortical_bone", "density": 1.5}


# --------------------------------------------------------------------------- renders of animated surfaces


@pytest.mark.parametrize("kind", ["keyframes", "shape_key", "hook"])
def test_animated_sphere_operator_cli_api_agree(scene, kind, tmp_path):
    ob = blender_env.nurbs_sphere()
    animate(ob, kind)
    props = sweep(scene)
    api, cli = mod("addon.api"), mod("addon.cli")

    props.output_dir = str(tmp_path / "op")
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    by_operator = read_views(tmp_path / "op", 4)
    assert cli.main(["render", "--out", str(tmp_path / "cli")]) == 0
    by_cli = read_views(tmp_path / "cli", 4)
    by_api = api.render_scene(scene, write_files=False).arrays["line_integral"]

    path = api.export_scene(scene, tmp_path / "exported" / "scene.json")
    exported = compute_render(path)["line_integral"]
    data = json.loads(path.read_text())
    assert data["geometry"]["times"] == pytest.approx([1.0, 1 + 10 / 3, 1 + 20 / 3, 11.0])  # sub-frame times
    assert len(data["objects"]) == 1 and data["objects"][0]["type"] == "nurbs_surface"

    for name, result in (("operator", by_operator), ("cli", by_cli), ("api", by_api)):
        assert np.abs(result - exported).max() <= TOL, name

    independent = independent_render(scene, ob, api.scene_dict(scene))
    assert np.abs(exported - independent).max() <= TOL

    static = api.render_scene(scene, time_mode="CURRENT", write_files=False).arrays["line_integral"]
    assert np.abs(static[0] - by_api[0]).max() <= TOL  # view 0 is at frame 1
    assert np.abs(static[3] - by_api[3]).max() > 0.05  # the animation shows


def test_moving_mesh_is_posed_per_view(scene, tmp_path):
    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.03, segments=24, ring_count=12)
    ob = bpy.context.object
    ob.location = (0, 0, 0)
    ob.keyframe_insert("location", frame=1)
    ob.location = (0.02, 0, 0.01)
    ob.keyframe_insert("location", frame=11)
    sweep(scene)
    api = mod("addon.api")
    result = api.render_scene(scene, write_files=False)
    assert any("moves or deforms" in w for w in result.warnings)
    data = api.scene_dict(scene)
    compute = mod("compute")
    for k, t in enumerate(data["geometry"]["times"]):
        scene.frame_set(int(math.floor(t)), subframe=t - math.floor(t))
        depsgraph = bpy.context.evaluated_depsgraph_get()
        ev = ob.evaluated_get(depsgraph)
        me = ev.to_mesh()
        me.calc_loop_triangles()
        m = np.array(ev.matrix_world)
        co = np.array([tuple(v.co) for v in me.vertices]) @ m[:3, :3].T + m[:3, 3]
        tris = np.array([tuple(t.vertices) for t in me.loop_triangles])
        ev.to_mesh_clear()
        posed = dict(data)
        posed["objects"] = [{"name": ob.name, "material": "soft_tissue", "vertices": co * 1000, "triangles": tris}]
        expected = compute.render(compute.load_scene(posed), views=[k])["line_integral"][0]
        assert np.abs(result.arrays["line_integral"][k] - expected).max() <= TOL


def test_every_frame_renders_a_full_set_per_frame(scene, tmp_path):
    every_frame_into_folders(scene, tmp_path)
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    for frame in (1, 2, 3):
        folder = tmp_path / f"frame_{frame:04d}"
        names = sorted(p.name for p in folder.iterdir())
        assert names == [".xray_projector_sweep.json", "geometry.json", "preview_0000.png", "preview_0001.png", "view_0000.exr",
                         "view_0001.exr"]
        header = mod("compute.io.output").read_exr(folder / "view_0001.exr")[1]
        assert header["time"] == frame


def test_camera_geometry_matches_the_circular_one(scene):
    """The camera's lens, sensor and shift are the intrinsics: a 1200 mm lens on a sensor 48 pixels
    of 4 mm wide, shifted by (-1.5, -2) pixels, is the circular geometry with principal point (1.5, -2)."""
    blender_env.nurbs_sphere()
    props = blender_env.small_geometry(scene, views=1)
    props.principal_point = (7.0, 7.0)  # the circular geometry's: From Camera takes the camera's shift
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    scene.collection.objects.link(cam)
    cam.location = (0.0, -0.8, 0.0)
    cam.rotation_euler = (math.pi / 2, 0.0, 0.0)  # looks along +y, up is +z
    cam.data.lens = 1200.0
    cam.data.sensor_fit = "HORIZONTAL"
    cam.data.sensor_width = 48 * 4.0
    cam.data.shift_x, cam.data.shift_y = -1.5 / 48, -2.0 / 48  # in units of the fitted (48-pixel) side
    scene.camera = cam
    props.geometry = "CAMERA"
    api = mod("addon.api")
    data = api.scene_dict(scene)
    assert data["geometry"]["type"] == "matrices" and len(data["geometry"]["matrices"]) == 1
    got = np.array(data["geometry"]["matrices"][0])
    from_circular = mod("compute.geometry").circular_matrices(800.0, 1200.0, (48, 40), (4.0, 4.0), [0.0], (1.5, -2.0))[0]
    assert np.abs(got / got[2, 3] - from_circular / from_circular[2, 3]).max() < 1e-4  # float32 camera transform
    assert data["geometry"]["pixel_size"] == pytest.approx([4.0, 4.0])  # the sensor's pixel seen at the SDD
    camera_image = api.render_scene(scene, write_files=False).arrays["line_integral"]
    props.geometry = "CIRCULAR"
    props.principal_point = (1.5, -2.0)
    circular_image = api.render_scene(scene, write_files=False).arrays["line_integral"]
    assert np.abs(camera_image - circular_image).max() <= 1e-4


# --------------------------------------------------------------------------- images and files


def test_images_are_right_side_up_non_colour_data(scene):
    blender_env.nurbs_sphere(radius_m=0.02, location=(0.0, 0.0, 0.04))  # above the centre
    blender_env.small_geometry(scene, views=1)
    api = mod("addon.api")
    result = api.render_scene(scene, write_files=False)
    array = result.arrays["line_integral"][0]
    rows = np.nonzero(array.max(axis=1) > 0)[0]
    assert rows.max() < array.shape[0] / 2  # the sphere is in the top half: row 0 is the top
    image = bpy.data.images["X-ray line_integral"]
    assert tuple(image.size) == (48, 40) and image.is_float and image.colorspace_settings.is_data
    pixels = np.empty(48 * 40 * 4, dtype=np.float32)
    image.pixels.foreach_get(pixels)
    pixels = pixels.reshape(40, 48, 4)
    assert np.nonzero(pixels[..., 0].max(axis=1) > 0)[0].min() >= 20  # Blender's row 0 is the bottom
    assert np.array_equal(pixels[::-1, :, 0], array)
    assert np.all(pixels[..., 3] == 1.0)
    images = mod("addon.images")
    assert np.array_equal(images.image_array(image), array)


def test_exr_files_carry_the_engines_channels_and_metadata(scene, tmp_path):
    blender_env.nurbs_sphere()
    props = blender_env.small_geometry(scene, views=4)
    props.output_intensity = props.output_path_length = True
    props.i0 = 1000.0
    props.output_dir = str(tmp_path)
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    read_exr = mod("compute.io.output").read_exr
    channels, header = read_exr(tmp_path / "view_0001.exr")
    assert set(channels) == {"line_integral", "intensity", "path_length.soft_tissue"}
    assert header["view"] == 1 and header["angle"] == pytest.approx(90.0) and header["time"] == 1.0
    assert header["i0"] == 1000.0 and "xray_projector" in header["software"]
    expected = mod("compute.geometry").circular_matrices(800.0, 1200.0, (48, 40), (4.0, 4.0), [90.0])[0]
    assert np.abs(np.asarray(header["projection_matrix"]) - expected).max() < 1e-9
    assert np.allclose(channels["intensity"], 1000.0 * np.exp(-channels["line_integral"]), rtol=1e-5)
    soft_tissue = material_from_spec("soft_tissue", {"database": "soft_tissue", "density": 1.0}).mu([70.0])[0]
    assert np.allclose(channels["path_length.soft_tissue"] * soft_tissue, channels["line_integral"], atol=1e-5)
    geometry = json.loads((tmp_path / "geometry.json").read_text())
    assert len(geometry["views"]) == 4
    assert (tmp_path / "preview_0003.png").exists()
    # the Blender images hold the same channels
    assert {i.name for i in bpy.data.images} >= {"X-ray line_integral", "X-ray intensity", "X-ray path_length.soft_tissue"}


# --------------------------------------------------------------------------- cancelling


def test_cancel_keeps_the_whole_files_of_finished_views_and_no_partial_file(scene, tmp_path, capfd):
    blender_env.nurbs_sphere()
    props = blender_env.small_geometry(scene, views=4)
    props.output_dir = str(tmp_path / "out")
    assert bpy.ops.xray_projector.render(cancel_after=2) == {"CANCELLED"}
    # each view's file is written as it is done: the sweep's record, the two finished views, whole, nothing else
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [".xray_projector_sweep.json", "view_0000.exr", "view_0001.exr"]
    full = compute_render(mod("addon.api").scene_dict(scene), views=[0, 1])["line_integral"]
    np.testing.assert_array_equal(read_views(tmp_path / "out", 2), full)
    assert "cancelled after 2 of 4 views; kept 2 files of finished views" in capfd.readouterr().out

    job_module = mod("addon.job")
    job = job_module.RenderJob(scene, overwrite=True).prepare()
    assert job.step(1) is True
    assert "kept 1 files of finished views" in job.cancel()
    assert [p.name for p in job.written] == ["view_0000.exr"]


def test_cancel_keeps_completed_frames_only(scene, tmp_path, capfd):
    every_frame_into_folders(scene, tmp_path)
    assert bpy.ops.xray_projector.render(cancel_after=3) == {"CANCELLED"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame_0001"]
    assert len(list((tmp_path / "frame_0001").iterdir())) == 6  # 2 views, 2 previews, geometry.json, the record
    assert not any(p.name.endswith(".tmp") for p in tmp_path.rglob("*"))
    out = capfd.readouterr().out
    assert "cancelled after 3 of 6 views; kept 5 files of finished views" in out


# --------------------------------------------------------------------------- errors are reports


def cancelled(match: str, **kw):
    """Run the operator; an ERROR report raises RuntimeError in scripts (Blender's rule)."""
    with pytest.raises(RuntimeError, match=match):
        bpy.ops.xray_projector.render(**kw)


def test_nothing_included_is_a_clear_report(scene, tmp_path, capfd):
    cancelled("nothing to project")
    ob = blender_env.nurbs_sphere()
    ob.xray.include = False
    cli = mod("addon.cli")
    assert cli.main(["render", "--out", str(tmp_path)]) == 1
    assert "nothing to project" in capfd.readouterr().err
    with pytest.raises(mod("compute.errors").XrayError, match="nothing to project"):
        mod("addon.api").render_scene(scene, write_files=False)


def test_command_line_prints_progress_and_keeps_no_image(scene, tmp_path, capfd, monkeypatch):
    blender_env.nurbs_sphere()
    blender_env.small_geometry(scene, views=3)
    job_module = mod("addon.job")
    jobs = []

    class RecordedJob(job_module.RenderJob):  # the CLI's job, kept to read its results afterwards
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            jobs.append(self)

    monkeypatch.setattr(job_module, "RenderJob", RecordedJob)
    scene.xray.output_path_length = True  # a second channel in every file, not kept in memory
    assert mod("addon.cli").main(["render", "--out", str(tmp_path / "cli")]) == 0
    err = capfd.readouterr().err
    assert "xray_projector: reading the scene at view time 1/1" in err and "xray_projector: rendering view 3/3" in err
    (job,) = jobs
    assert job.results == {} and job._window is not None  # no image kept: the previews come from the files
    channels, _ = mod("compute.io.output").read_exr(tmp_path / "cli" / "view_0000.exr")
    assert any(name.startswith("path_length.") for name in channels)
    assert len(list((tmp_path / "cli").glob("view_*.exr"))) == 3


def test_a_render_whose_images_cannot_fit_in_memory_is_refused_with_advice(scene, tmp_path, monkeypatch):
    blender_env.nurbs_sphere()
    blender_env.small_geometry(scene, views=4)  # 4 views of 48 x 40 float32: 30 kB per output
    job_module = mod("addon.job")
    monkeypatch.setattr(job_module, "available_memory", lambda: 20_000)
    with pytest.raises(job_module.MemoryBudgetError, match=r"4 views of 48x40 pixels with 1 output\(s\) need"):
        mod("addon.api").render_scene(scene, write_files=False)
    with pytest.raises(job_module.MemoryBudgetError, match="render from the command line .* keeps no image"):
        mod("addon.api").render_scene(scene, out_dir=tmp_path / "api")
    # the command line keeps no image of the views it has written: it renders within that budget
    assert mod("addon.cli").main(["render", "--out", str(tmp_path / "cli")]) == 0
    assert len(list((tmp_path / "cli").glob("view_*.exr"))) == 4
    monkeypatch.setattr(job_module, "available_memory", lambda: 10**9)
    assert mod("addon.api").render_scene(scene, write_files=False).arrays["line_integral"].shape == (4, 40, 48)


def test_invalid_settings_are_clear_reports(scene, tmp_path, capfd):
    ob = blender_env.nurbs_sphere()
    props = blender_env.small_geometry(scene, views=2)
    props.output_dir = str(tmp_path)
    props.sid = 1500.0  # beyond the detector (SDD 1200 mm)
    cancelled(r"SID \(1500 mm\) must be less than SDD \(1200 mm\)")
    props.sid = 800.0

    ob.data.splines[0].order_v = 4  # 8 cyclic Bezier points need a multiple of order - 1 = 3
    cancelled("object 'Sphere', spline 0 is Bezier and cyclic along V with order 4")
    assert mod("addon.cli").main(["render", "--out", str(tmp_path)]) == 1
    assert "'Sphere'" in capfd.readouterr().err
    ob.data.splines[0].order_v = 3

    bpy.ops.mesh.primitive_plane_add(size=0.05)  # an open surface
    cancelled("'Plane'.*not closed")
    bpy.data.objects.remove(bpy.data.objects["Plane"])

    props.views = 1
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    cancelled("already exists")  # the files exist now
    assert mod("addon.cli").main(["render", "--out", str(tmp_path), "--frames", "x:y"]) == 2


def test_no_opencl_platform_is_reported_with_the_fix(scene, capfd, monkeypatch):
    import pyopencl

    preferences = mod("addon.preferences")
    monkeypatch.setattr(pyopencl, "get_platforms", lambda: [])  # a machine without an OpenCL driver
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logger = logging.getLogger(blender_env.ADDON_MODULE)
    logger.addHandler(handler)
    try:
        devices, error = preferences.probe(force=True)
        assert devices == [] and error.startswith("No OpenCL platform found") and "Install an OpenCL driver" in error
        assert any("No OpenCL platform found" in r.getMessage() for r in records)  # in the log
        records.clear()
        preferences.probe(force=True)  # probed again (panels do as they draw): logged once only
        assert not any("No OpenCL platform found" in r.getMessage() for r in records)
        blender_env.nurbs_sphere()
        blender_env.small_geometry(scene, views=1)
        cancelled(r"No OpenCL platform found\. Install an OpenCL driver")
    finally:
        logger.removeHandler(handler)
        monkeypatch.undo()
        preferences.probe(force=True)


# --------------------------------------------------------------------------- scene files and sample scenes


def test_import_export_round_trip_of_the_ellipsoid_phantom(scene, tmp_path):
    root = blender_env.ROOT / "sample_scenes"
    importer = mod("addon.import_scene")
    objects = importer.import_scene(root / "ellipsoid_phantom.json", scene)
    assert [o.type for o in objects] == ["SURFACE"] * 5
    blender_env.small_geometry(scene, views=2)
    scene.xray.pixel_size = (6.0, 6.0)
    api = mod("addon.api")
    path = api.export_scene(scene, tmp_path / "phantom.json")
    data = json.loads(path.read_text())
    original = json.loads((root / "ellipsoid_phantom.json").read_text())
    assert data["materials"] == original["materials"]
    assert [(o["name"], o["priority"]) for o in data["objects"]] == [(o["name"], o["priority"]) for o in original["objects"]]
    compute = mod("compute")
    ours = compute.load_scene(path)
    theirs = compute.load_scene(root / "ellipsoid_phantom.json")
    import dataclasses

    theirs = dataclasses.replace(theirs, geometry=ours.geometry)
    for a, b in zip(ours.objects, theirs.objects):
        b.set_tolerance(a.tolerance_mm)
    diff = np.abs(compute.render(ours)["line_integral"] - compute.render(theirs)["line_integral"]).max()
    assert diff < 1e-4  # Blender stores control points in float32


def test_sample_blend_files_render(addon, tmp_path):
    api = mod("addon.api")
    for name in ("heart_phantom.blend", "ellipsoid_phantom.blend"):
        bpy.ops.wm.open_mainfile(filepath=str(blender_env.ROOT / "sample_scenes" / name))
        scene = bpy.context.scene
        assert len(mod("addon.extract").included_objects(scene)) in (23, 5)
        result = api.render_scene(
            scene, views=2, detector=(64, 48), pixel_size=(7.5, 7.5), write_files=False, update_images=False
        )
        assert result.arrays["line_integral"].max() > 1.0
    blender_env.reset()


# --------------------------------------------------------------------------- UI code paths (no window in background mode)


class FakeLayout:
    """Stands in for UILayout: checks every property and operator a panel names."""

    def __init__(self, log):
        self.log = log
        self.use_property_split = self.use_property_decorate = self.active = self.enabled = True
        self.scale_y = 1.0

    def _child(self, *args, **kwargs):
        return FakeLayout(self.log)

    row = column = box = split = _child

    def prop(self, data, name, **kwargs):
        assert name in data.bl_rna.properties, f"{type(data).__name__} has no property {name!r}"
        self.log.append(name)

    def operator(self, idname, **kwargs):
        module, name = idname.split(".")
        assert hasattr(getattr(bpy.ops, module), name), idname
        self.log.append(idname)

    def label(self, **kwargs):
        self.log.append(kwargs.get("text", ""))


def test_panels_draw_every_property_they_name(scene):
    from types import SimpleNamespace

    ob = blender_env.nurbs_sphere()
    drawn = []
    for panel_name in ("XRAY_PROJECTOR_PT_object", "XRAY_PROJECTOR_PT_main", "XRAY_PROJECTOR_PT_geometry",
                       "XRAY_PROJECTOR_PT_time", "XRAY_PROJECTOR_PT_output", "XRAY_PROJECTOR_PT_sampling"):
        panel = getattr(bpy.types, panel_name)
        for variant in range(2):
            ob.xray.material = "CUSTOM" if variant else "BONE"
            scene.xray.geometry = "CAMERA" if variant else "CIRCULAR"
            scene.xray.time_mode = "SWEEP" if variant else "CURRENT"
            scene.xray.use_frame_range = bool(variant)
            fake = SimpleNamespace(layout=FakeLayout(drawn))
            context = SimpleNamespace(object=ob, scene=scene)
            if hasattr(panel, "draw_header"):
                panel.draw_header(fake, context)
            panel.draw(fake, context)
    assert {"include", "material", "custom_mu", "priority", "sid", "sdd", "views", "time_mode", "output_dir",
            "tolerance", "xray_projector.render"} <= set(drawn)
    assert "1 object(s) included" in drawn
    prefs = bpy.context.preferences.addons[blender_env.ADDON_MODULE].preferences
    fake = SimpleNamespace(layout=FakeLayout(drawn), device=prefs.device, bl_rna=prefs.bl_rna)
    type(prefs).draw(fake, bpy.context)
    assert "device" in drawn


def test_modal_render_steps_one_view_at_a_time_and_esc_cancels(scene, tmp_path, capfd):
    from types import MethodType, SimpleNamespace

    blender_env.nurbs_sphere()
    props = blender_env.small_geometry(scene, views=3)
    operators = mod("addon.operators")
    job_module = mod("addon.job")
    cls = operators.XRAY_PROJECTOR_OT_render
    reports = []

    def fake_operator(folder):
        props.output_dir = str(folder)
        fake = SimpleNamespace(_timer=None, report=lambda kind, text: reports.append((kind, text)))
        fake._job = job_module.RenderJob(scene).prepare()
        for name in ("_cleanup", "_status", "_finish_report"):
            setattr(fake, name, MethodType(getattr(cls, name), fake))
        context = SimpleNamespace(window_manager=bpy.context.window_manager, workspace=None, screen=None)
        return fake, context

    timer = SimpleNamespace(type="TIMER", value="NOTHING")
    esc = SimpleNamespace(type="ESC", value="PRESS")
    fake, context = fake_operator(tmp_path / "done")
    states = [cls.modal(fake, context, timer) for _ in range(3)]
    assert states == [{"RUNNING_MODAL"}, {"RUNNING_MODAL"}, {"FINISHED"}]
    assert len(list((tmp_path / "done").glob("view_*.exr"))) == 3
    assert reports[-1][0] == {"INFO"} and "rendered 3 views" in reports[-1][1]

    fake, context = fake_operator(tmp_path / "cancelled")
    assert cls.modal(fake, context, SimpleNamespace(type="MOUSEMOVE", value="NOTHING")) == {"PASS_THROUGH"}
    assert cls.modal(fake, context, timer) == {"RUNNING_MODAL"}
    assert cls.modal(fake, context, esc) == {"CANCELLED"}
    assert reports[-1] == ({"WARNING"}, "X-ray render cancelled after 1 of 3 views; kept 1 files of finished "
                                        f"views in {tmp_path / 'cancelled'}")
    assert sorted(p.name for p in (tmp_path / "cancelled").iterdir()) == [".xray_projector_sweep.json", "view_0000.exr"]
    assert bpy.ops.xray_projector.render.poll()  # the cancelled job no longer holds back a new render


def test_preferences_device_and_cli_export(scene, tmp_path):
    prefs = bpy.context.preferences.addons[blender_env.ADDON_MODULE].preferences
    preferences = mod("addon.preferences")
    devices, error = preferences.probe(force=True)
    assert error is None and devices
    prefs.device = devices[0].spec
    assert mod("addon.api").settings_for(scene).device == devices[0].spec
    prefs.device = "AUTO"
    assert mod("addon.api").settings_for(scene).device is None
    blender_env.nurbs_sphere()
    blender_env.small_geometry(scene, views=2)
    cli = mod("addon.cli")
    assert cli.main(["export", "--out", str(tmp_path / "s.json")]) == 0
    assert mod("compute").load_scene(tmp_path / "s.json").geometry.views == 2
    assert cli.main(["devices"]) == 0
    assert cli.main([]) == 2


def test_shown_view_switches_and_large_results_come_back_from_exr(scene, tmp_path, monkeypatch):
    blender_env.nurbs_sphere(radius_m=0.02, location=(0.03, 0.0, 0.0))  # off the axis: views differ
    props = blender_env.small_geometry(scene, views=4)
    props.output_dir = str(tmp_path)
    images = mod("addon.images")
    result = mod("addon.api").render_scene(scene, write_files=True)
    image = bpy.data.images["X-ray line_integral"]
    assert np.array_equal(images.image_array(image), result.arrays["line_integral"][0])
    props.preview_view = 2
    assert np.array_equal(images.image_array(image), result.arrays["line_integral"][2])
    assert image["xray_view"] == 2 and image["xray_angle"] == pytest.approx(180.0)
    monkeypatch.setattr(images, "KEEP_BYTES", 0)
    props.overwrite = True
    props.preview_view = 0
    mod("addon.api").render_scene(scene, out_dir=str(tmp_path))
    # too large to keep: another view comes back from its file, so the file's values are shown
    output = mod("compute.io.output")
    channels, _ = output.read_exr(tmp_path / "view_0003.exr")
    np.testing.assert_array_equal(channels["line_integral"], result.arrays["line_integral"][3])
    marked = {name: array + 1.0 for name, array in channels.items()}
    output.write_exr(tmp_path / "view_0003.exr", marked, {}, overwrite=True)
    props.preview_view = 3
    assert np.array_equal(images.image_array(image), marked["line_integral"])
    assert image["xray_view"] == 3
