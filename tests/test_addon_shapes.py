"""Curves, text and metaballs projected through their evaluated meshes (addon/shape_meshes.py).

bpy from PyPI with the add-on enabled (tests/blender_env.py). The truths: the closed-form chord of a
cylinder (a straight curve with a round bevel and caps) and the float64 reference ray caster
(compute/reference.py) over the object's evaluated mesh as Blender gives it.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import blender_env  # noqa: E402  (sets BLENDER_USER_* before bpy)
from analytic import circular_geometry, pixel_rays, scene_dict  # noqa: E402

from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.reference import reference_view  # noqa: E402

bpy = blender_env.bpy

HALF_LENGTH, RADIUS = 0.04, 0.012  # metres: the vessel, along x


def mod(name):
    return blender_env.addon_module(name)


def vessel(name="Vessel", caps=True, bevel=RADIUS):
    """A straight poly curve along x from -HALF_LENGTH to +HALF_LENGTH with a round bevel: a cylinder."""
    curve = bpy.data.curves.new(name, "CURVE")
    curve.dimensions = "3D"
    spline = curve.splines.new("POLY")
    spline.points.add(1)
    spline.points[0].co = (-HALF_LENGTH, 0.0, 0.0, 1.0)
    spline.points[1].co = (HALF_LENGTH, 0.0, 0.0, 1.0)
    curve.bevel_depth = bevel
    curve.bevel_resolution = 10
    curve.use_fill_caps = caps
    ob = bpy.data.objects.new(name, curve)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def one_view(scene, width=40, height=30, pixel_mm=2.3):
    props = blender_env.small_geometry(scene, width=width, height=height, pixel_mm=pixel_mm, views=1)
    props.output_path_length = True
    return props


def render(scene):
    result = mod("addon.api").render_scene(scene, write_files=False, update_images=False)
    return {name: array[0] for name, array in result.arrays.items()}, result.scene, result.warnings


def cylinder_chord(origins, directions, half_length, radius):
    """Chord of rays through the solid cylinder y² + z² <= r², |x| <= half_length (mm)."""
    o, d = origins.reshape(-1, 3), directions.reshape(-1, 3)
    a = d[:, 1] ** 2 + d[:, 2] ** 2
    b = 2 * (o[:, 1] * d[:, 1] + o[:, 2] * d[:, 2])
    c = o[:, 1] ** 2 + o[:, 2] ** 2 - radius ** 2
    disc = b * b - 4 * a * c
    root = np.sqrt(np.maximum(disc, 0.0))
    t0, t1 = (-b - root) / (2 * a), (-b + root) / (2 * a)
    with np.errstate(divide="ignore"):
        s0, s1 = (-half_length - o[:, 0]) / d[:, 0], (half_length - o[:, 0]) / d[:, 0]
    near = np.maximum(t0, np.minimum(s0, s1))
    far = np.minimum(t1, np.maximum(s0, s1))
    return np.where(disc > 0, np.maximum(far - near, 0.0), 0.0).reshape(origins.shape[:-1])


def evaluated_mesh_mm(ob):
    """The object's evaluated mesh as Blender gives it: world vertices in mm, triangles."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    ob_eval = ob.evaluated_get(depsgraph)
    mesh = ob_eval.to_mesh()
    mesh.calc_loop_triangles()
    matrix = np.array(ob_eval.matrix_world)
    vertices = np.array([matrix[:3, :3] @ v.co + matrix[:3, 3] for v in mesh.vertices]) * 1000.0
    triangles = np.array([t.vertices[:] for t in mesh.loop_triangles])
    ob_eval.to_mesh_clear()
    return vertices, triangles


def test_a_bevelled_curve_with_caps_is_the_cylinder(scene):
    ob = vessel()
    one_view(scene)
    images, compute_scene, _ = render(scene)
    geometry = compute_scene.geometry
    origins, directions = pixel_rays(geometry.matrices[0], geometry.width, geometry.height)
    r_mm, half_mm = RADIUS * 1000.0, HALF_LENGTH * 1000.0
    chord = cylinder_chord(origins, directions, half_mm, r_mm)
    # the bevel is a polygon inscribed in the circle: its sides lie up to r (1 - cos(pi / n)) inside it
    vertices, _ = evaluated_mesh_mm(ob)
    ring = vertices[np.isclose(vertices[:, 0], vertices[:, 0].min())]
    sides = len(np.unique(np.round(np.arctan2(ring[:, 2], ring[:, 1]), 9)))
    sagitta = r_mm * (1 - np.cos(np.pi / sides))
    # rays well inside the silhouette and away from the caps' rims: the chord is off by at most 2 sagittas
    # over the cosine of the ray's slope through the wall (|z| <= 0.8 r: 1 / 0.6)
    at_axis = origins + directions * (-origins[..., 1:2] / directions[..., 1:2])
    inside = (np.abs(at_axis[..., 2]) < 0.8 * r_mm) & (np.abs(at_axis[..., 0]) < half_mm - 3.0)
    assert inside.sum() > 50 and sides >= 20
    path = images["path_length.soft_tissue"]
    assert np.abs(path[inside] - chord[inside]).max() <= 2 * sagitta / 0.6 + 1e-3
    assert np.abs(path[inside] - chord[inside]).max() > 0  # the tessellation is visible: not a tautology
    assert path[chord == 0].max() == 0.0


def test_an_open_bevel_asks_for_fill_caps(scene):
    vessel(caps=False)
    one_view(scene)
    errors = mod("compute.errors")
    with pytest.raises(errors.XrayError, match=r"^object 'Vessel': the mesh is not closed .*enable Fill Caps"):
        mod("addon.api").scene_dict(scene)


def test_a_curve_without_bevel_is_named_and_left_out(scene):
    vessel(name="Path", bevel=0.0)
    one_view(scene)
    errors = mod("compute.errors")
    with pytest.raises(errors.XrayError, match=r"nothing to project: .*curves with a bevel or extrusion.*"
                                               r"object 'Path': the curve encloses no volume .*Bevel Depth"):
        mod("addon.api").scene_dict(scene)
    blender_env.nurbs_sphere(radius_m=0.02)
    _, compute_scene, warnings = render(scene)
    assert [o.name for o in compute_scene.objects] == ["Sphere"]
    assert any(w.startswith("object 'Path': the curve encloses no volume") and "not projected" in w for w in warnings)


@pytest.mark.parametrize("kind", ["metaball", "text"])
def test_metaballs_and_text_match_the_reference_of_their_evaluated_mesh(scene, kind):
    if kind == "metaball":
        data = bpy.data.metaballs.new("Blob")
        data.resolution = 0.004
        for x, radius in ((-0.01, 0.02), (0.015, 0.015)):
            element = data.elements.new()
            element.co, element.radius = (x, 0.0, 0.0), radius
    else:
        data = bpy.data.curves.new("Label", "FONT")
        data.body = "Xo"
        data.size = 0.05
        data.extrude = 0.006
    ob = bpy.data.objects.new("Shape", data)
    ob.location = (-0.01, 0.0, -0.01)
    scene.collection.objects.link(ob)
    one_view(scene, width=48, height=36, pixel_mm=1.7)
    images, compute_scene, _ = render(scene)
    vertices, triangles = evaluated_mesh_mm(ob)
    if kind == "text":  # Blender builds the letters' caps and sides as pieces with copied vertices: weld them
        vertices, inverse = np.unique(vertices, axis=0, return_inverse=True)
        triangles = inverse.reshape(-1)[triangles]
    geometry = circular_geometry(detector=(48, 36), pixel_size=(1.7, 1.7), views=1)
    truth = load_scene(scene_dict([("shape", "m", 0, vertices.tolist(), triangles.tolist())], {"m": 0.02}, geometry))
    reference = reference_view(truth, 0)["path_length.m"]
    assert reference.max() > 10.0  # the shape is seen
    np.testing.assert_allclose(images["path_length.soft_tissue"], reference, atol=2e-3)


def test_an_animated_bevel_is_posed_at_each_view_time(scene):
    ob = vessel()
    curve = ob.data
    curve.keyframe_insert("bevel_depth", frame=1)
    curve.bevel_depth = 2 * RADIUS
    curve.keyframe_insert("bevel_depth", frame=11)
    props = one_view(scene)
    props.views = 2
    props.time_mode = "SWEEP"
    props.use_frame_range = True
    props.frame_start, props.frame_end = 1.0, 11.0
    props.arc = 0.0  # both views from the same side: only the time differs
    result = mod("addon.api").render_scene(scene, write_files=False, update_images=False)
    assert any("moves or deforms" in w and "'Vessel'" in w for w in result.warnings)
    widest = result.arrays["path_length.soft_tissue"].max(axis=(1, 2))
    # the central ray crosses the tube across its diameter, near the axis: 2 r at each view's time
    np.testing.assert_allclose(widest, [2000 * RADIUS, 4000 * RADIUS], rtol=0.02)


def test_an_object_of_a_type_without_surface_is_named(scene):
    smoke = bpy.data.objects.new("Smoke", bpy.data.volumes.new("Smoke"))
    scene.collection.objects.link(smoke)
    one_view(scene)
    errors = mod("compute.errors")
    with pytest.raises(errors.XrayError, match=r"nothing to project: .*; object 'Smoke' is a volume, which has no "
                                               r"closed surface"):
        mod("addon.api").scene_dict(scene)
    blender_env.nurbs_sphere(radius_m=0.02)
    _, compute_scene, warnings = render(scene)
    assert [o.name for o in compute_scene.objects] == ["Sphere"]
    assert [w for w in warnings if "Smoke" in w] == [
        "object 'Smoke' is a volume, which has no closed surface (X-ray Projector projects NURBS surfaces, meshes, "
        "curves with a bevel or extrusion, text, metaballs and Empties with an X-ray volume file): not projected"]


def test_flat_text_is_named_and_left_out(scene):
    label = bpy.data.curves.new("Label", "FONT")
    label.body = "L"
    label.size = 0.02
    scene.collection.objects.link(bpy.data.objects.new("Label", label))
    blender_env.nurbs_sphere(radius_m=0.02)
    one_view(scene)
    _, compute_scene, warnings = render(scene)
    assert [o.name for o in compute_scene.objects] == ["Sphere"]
    assert "object 'Label': the text is flat; give it an Extrude (Object Data > Geometry) to project it: " \
           "not projected" in warnings
