"""compute.gradients.vjp against central finite differences of the float64 reference.

Each test draws a random cotangent (the weights of a loss sum(c * output)) and a random
direction in the parameters, and compares the directional derivative from the VJP with
(loss(+h) - loss(-h)) / 2h of compute/reference.py. The loss is piecewise smooth: it is
smooth as long as every ray keeps crossing the same triangles, so each difference also
checks that the crossings (ray, object, triangle) at +h and -h are identical, i.e. no
silhouette or triangle edge passed a ray within the step. h is 1e-5 mm (1e-5 of a time
step for times): far below the pixel spacing, far above float64 rounding of the depths.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from analytic import circular_geometry, matrices_geometry, scene_dict
from xray_projector.compute import SceneError, load_scene
from xray_projector.compute.geometry import circular_matrices
from xray_projector.compute.gradients import ParameterisedScene, move_rigidly, pose_center, pose_vjp, vjp
from xray_projector.compute.physics.absorption import expected_signal, flat_signal
from xray_projector.compute.physics.materials import attenuation_table
from xray_projector.compute.reference import reference_fragments, reference_render
from xray_projector.compute.scene.model import FORMAT_NAME, FORMAT_VERSION, Material
from xray_projector.compute.shapes import primitives
from xray_projector.compute.shapes.nurbs.basis import NurbsSurface, rational_grid
from xray_projector.compute.shapes.nurbs.library import ellipsoid_net

STEP = 1e-5
TOLERANCE = 1e-3
# the float64 reference on the host, and the OpenCL projector's backward kernel (PoCL here)
DEVICES = pytest.mark.parametrize("device", ["reference", None], ids=["reference", "opencl"])


# --------------------------------------------------------------------------- scenes


def _mesh_scene(out_of_view=True):
    """A box with a higher-priority sphere half inside it (overlap resolved by priority),
    and a sphere far beside the field of view."""
    box = primitives.box((-14.0, -10.0, -9.0), (12.0, 11.0, 10.0))
    ball = primitives.icosphere((8.0, 3.0, 2.0), 9.0, subdivisions=2)
    objects = [("box", "soft", 0, *box), ("ball", "bone", 5, *ball)]
    if out_of_view:
        objects.append(("far", "soft", 0, *primitives.icosphere((0.0, 400.0, 0.0), 5.0, subdivisions=1)))
    geometry = circular_geometry(detector=(26, 22), pixel_size=(2.0, 2.0), views=2, arc=90.0, start_angle=20.0)
    return load_scene(scene_dict(objects, {"soft": 0.02, "bone": 0.05}, geometry))


def _nurbs_dict(name, material, priority, net, times=None):
    entry = {"name": name, "type": "nurbs_surface", "material": material, "priority": priority,
             "control_points": np.asarray(net).tolist(), "order": [3, 3],
             "knot_mode": ["bezier", "endpoint+bezier"], "cyclic": [True, False], "grid": [16, 9]}
    if times is not None:
        entry["times"] = list(times)
    return entry


def _nurbs_scene(keys=1, geometry=None):
    """A rational ellipsoid (weights sqrt(2)/2) overlapping a mesh box of lower priority;
    with ``keys`` > 1 the ellipsoid's radii and centre change from key to key."""
    rng = np.random.default_rng(11)
    nets = [ellipsoid_net((2.0 + k, -1.0, 0.5 * k), (11.0 + 1.5 * k, 8.0 - k, 7.0 + 0.5 * k),
                          primitives.rotation_about((1.0, 2.0, 0.5), 20.0 + 10 * k)) for k in range(keys)]
    nets = np.stack(nets) if keys > 1 else nets[0]
    nets[..., :3] += rng.normal(scale=0.3, size=nets[..., :3].shape) * (np.arange(5) % 4 != 0)[:, None]  # poles stay
    box_v, box_t = primitives.box((-12.0, -9.0, -8.0), (4.0, 10.0, 8.0))
    data = scene_dict([("box", "soft", 0, box_v, box_t)], {"soft": 0.02, "bone": 0.05},
                      geometry or circular_geometry(detector=(26, 22), pixel_size=(2.0, 2.0), views=2, arc=90.0))
    data["objects"].append(_nurbs_dict("shell", "bone", 3, nets, times=list(range(keys)) if keys > 1 else None))
    data["format"], data["version"] = FORMAT_NAME, FORMAT_VERSION
    return load_scene(data)


class _Tessellated:
    """A NURBS object with other control points but the original's grid and triangles: the
    discretised model the gradients are of (a perturbed pole must not change the mesh)."""

    def __init__(self, obj, keyed):
        self.obj = obj
        self.name, self.material, self.priority = obj.name, obj.material, obj.priority
        self.surface = NurbsSurface(keyed, obj.surface.u, obj.surface.v, obj.surface.time)
        self.bu = obj.surface.u.basis_matrix(obj.grid.u)
        self.bv = obj.surface.v.basis_matrix(obj.grid.v)

    is_static = property(lambda self: self.surface.is_static)

    def mesh_at(self, time):
        samples = rational_grid(self.surface.net_at(time), self.bu, self.bv)
        return self.obj.topology.vertices(samples), self.obj.topology.triangles

    def bounds(self):
        return self.obj.bounds()


def _with_object(scene, index, obj):
    objects = list(scene.objects)
    objects[index] = obj
    return dataclasses.replace(scene, objects=objects)


def _rotate(points, center, rotation_vector):
    angle = np.linalg.norm(rotation_vector)
    if angle == 0:
        return points
    axis = rotation_vector / angle
    arm = points - center
    rotated = (arm * np.cos(angle) + np.cross(axis, arm) * np.sin(angle)
               + axis * (arm @ axis)[:, None] * (1 - np.cos(angle)))
    return center + rotated


def _posed(scene, index, pose):
    """The scene with object ``index`` moved rigidly by ``pose`` about its pose centre."""
    obj = scene.objects[index]
    center = pose_center(obj)
    move = lambda p: _rotate(p, center, pose[3:]) + pose[:3]
    if hasattr(obj, "surface"):
        keyed = obj.surface.keyed.copy()
        keyed[..., :3] = move(keyed[..., :3].reshape(-1, 3)).reshape(keyed[..., :3].shape)
        return _with_object(scene, index, _Tessellated(obj, keyed))
    return _with_object(scene, index, dataclasses.replace(obj, vertices=move(obj.vertices)))


# --------------------------------------------------------------------------- losses


def _crossings(scene, views):
    pixels = np.argwhere(np.ones((scene.geometry.height, scene.geometry.width)))[:, ::-1]
    found = []
    for v in views:
        hits = reference_fragments(scene, v, pixels)["hits"]
        found.append(np.stack([hits["ray"], hits["object"], hits["triangle"]]))
    return found


def _polychromatic(scene, views, output, table):
    paths = reference_render(scene, views)
    spectrum, detector = scene.imaging.spectrum, scene.imaging.detector
    lengths = np.stack([paths[f"path_length.{n}"] for n in scene.material_names()], axis=1)
    mean = np.stack([expected_signal(lengths[k], table, spectrum, detector)[0][0] for k in range(len(views))])
    ratio = mean / flat_signal(spectrum, detector)[0]
    return scene.i0 * ratio if output == "intensity" else -np.log(ratio)


def _loss(scene, cotangent, views, output, table=None):
    if scene.imaging is not None:
        values = _polychromatic(scene, views, output, table)
    else:
        values = reference_render(scene, views)[output]
    return float(np.sum(cotangent * values))


def _central_difference(make, cotangent, views, output="line_integral", tables=(None, None)):
    plus, minus = make(STEP), make(-STEP)
    for a, b in zip(_crossings(plus, views), _crossings(minus, views)):
        np.testing.assert_array_equal(a, b, "a ray changed triangles within the step: the difference is not smooth")
    return (_loss(plus, cotangent, views, output, tables[0]) - _loss(minus, cotangent, views, output, tables[1])) / (2 * STEP)


def _cotangent(scene, seed, views=None):
    g = scene.geometry
    count = g.views if views is None else len(views)
    return np.random.default_rng(seed).normal(size=(count, g.height, g.width))


def _agree(analytic, finite):
    assert abs(finite) > 1e-6, "the direction moves nothing: pick a better-conditioned case"
    assert abs(analytic - finite) <= TOLERANCE * abs(finite), (analytic, finite)


# --------------------------------------------------------------------------- tests


@DEVICES
@pytest.mark.parametrize("output", ["line_integral", "intensity"])
def test_mesh_vertices_with_priorities(output, device):
    scene = _mesh_scene()
    cotangent = _cotangent(scene, 1)
    grads = vjp(scene, cotangent, wrt="vertices", output=output, device=device)
    views = range(scene.geometry.views)
    for index in (0, 1):
        obj = scene.objects[index]
        direction = np.random.default_rng(2 + index).normal(size=obj.vertices.shape)
        make = lambda h: _with_object(scene, index, dataclasses.replace(obj, vertices=obj.vertices + h * direction))
        _agree(float(np.sum(grads[f"vertices.{obj.name}"] * direction)),
               _central_difference(make, cotangent, views, output))
    assert not np.any(grads["vertices.far"]), "an object out of view has exactly zero gradient"
    assert np.any(grads["vertices.box"]) and np.any(grads["vertices.ball"])


@DEVICES
def test_mesh_pose_and_mu(device):
    scene = _mesh_scene()
    cotangent = _cotangent(scene, 3)
    grads = vjp(scene, cotangent, wrt=("pose", "mu"), device=device)
    views = range(scene.geometry.views)
    direction = np.array([0.3, -0.5, 0.8, 0.004, -0.007, 0.005])
    _agree(float(grads["pose.ball"] @ direction),
           _central_difference(lambda h: _posed(scene, 1, h * direction), cotangent, views))
    assert not np.any(grads["pose.far"])
    for name in ("soft", "bone"):
        def make(h, name=name):
            materials = dict(scene.materials)
            materials[name] = Material(name, scene.materials[name].mu + h)
            return dataclasses.replace(scene, materials=materials)
        _agree(grads[f"mu.{name}"], _central_difference(make, cotangent, views))


@DEVICES
def test_rational_nurbs_control_points_and_pose(device):
    scene = _nurbs_scene()
    shell = scene.objects[1]
    assert np.any(shell.surface.keyed[..., 3] != 1.0), "the surface is rational"
    cotangent = _cotangent(scene, 4)
    grads = vjp(scene, cotangent, wrt=("control_points", "pose"), device=device)
    views = range(scene.geometry.views)
    keyed = shell.surface.keyed
    direction = np.random.default_rng(5).normal(size=keyed.shape)
    direction[..., 3] *= 0.01  # weights near 1: a step of the size of the points' would be huge
    make = lambda h: _with_object(scene, 1, _Tessellated(shell, keyed + h * direction))
    _agree(float(np.sum(grads["control_points.shell"] * direction)), _central_difference(make, cotangent, views))
    pose = np.array([-0.4, 0.2, 0.6, 0.006, 0.003, -0.008])
    _agree(float(grads["pose.shell"] @ pose), _central_difference(lambda h: _posed(scene, 1, h * pose), cotangent, views))


def _moving_scene():
    matrices = circular_matrices(800.0, 1200.0, (26, 22), (2.0, 2.0), np.array([0.0, 50.0, 110.0]))
    return _nurbs_scene(keys=3, geometry=matrices_geometry(matrices, (26, 22), (2.0, 2.0), times=[0.3, 1.0, 1.65]))


@DEVICES
def test_time_variant_nurbs_control_points_and_time(device):
    scene = _moving_scene()
    shell = scene.objects[1]
    cotangent = _cotangent(scene, 6)
    grads = vjp(scene, cotangent, wrt=("control_points", "time"), device=device)
    views = range(scene.geometry.views)
    keyed = shell.surface.keyed
    assert keyed.shape[0] == 3 and grads["control_points.shell"].shape == keyed.shape
    direction = np.random.default_rng(7).normal(size=keyed.shape)
    direction[..., 3] *= 0.01
    make = lambda h: _with_object(scene, 1, _Tessellated(shell, keyed + h * direction))
    _agree(float(np.sum(grads["control_points.shell"] * direction)), _central_difference(make, cotangent, views))
    times = scene.geometry.times
    for view in range(3):
        def moved(h, view=view):
            shifted = np.array(times, dtype=np.float64)
            shifted[view] += h
            return dataclasses.replace(scene, geometry=dataclasses.replace(scene.geometry, times=shifted))
        _agree(grads["time"][view], _central_difference(moved, cotangent, views))


def _imaging_scene():
    box_v, box_t = primitives.box((-12.0, -9.0, -8.0), (6.0, 10.0, 8.0))
    ball_v, ball_t = primitives.icosphere((5.0, 2.0, 1.0), 8.0, subdivisions=2)
    data = scene_dict([("box", "soft", 0, box_v, box_t), ("ball", "bone", 2, ball_v, ball_t)],
                      {"soft": {"table": [[30.0, 0.04], [100.0, 0.017]]},
                       "bone": {"table": [[30.0, 0.25], [100.0, 0.04]]}},
                      circular_geometry(detector=(24, 20), pixel_size=(2.0, 2.0), views=2, arc=90.0), i0=3.0)
    data["spectrum"] = {"energies_keV": [35.0, 55.0, 80.0], "photons": [1.0, 2.0, 1.5]}
    return load_scene(data)


@DEVICES
@pytest.mark.parametrize("output", ["intensity", "line_integral"])
def test_polychromatic_vertices_and_mu(output, device):
    scene = _imaging_scene()
    names = scene.material_names()
    table = attenuation_table({n: scene.materials[n].spec for n in names}, scene.imaging.spectrum.energies_keV)
    assert np.ptp(table[0]) > 0, "mu depends on the energy"
    cotangent = _cotangent(scene, 8)
    grads = vjp(scene, cotangent, wrt=("vertices", "mu"), output=output, device=device)
    views = range(scene.geometry.views)
    ball = scene.objects[1]
    direction = np.random.default_rng(9).normal(size=ball.vertices.shape)
    make = lambda h: _with_object(scene, 1, dataclasses.replace(ball, vertices=ball.vertices + h * direction))
    _agree(float(np.sum(grads["vertices.ball"] * direction)),
           _central_difference(make, cotangent, views, output, (table, table)))
    for m, name in enumerate(names):
        # mu at the scene energy moved by h: mu at every energy scales by (1 + h / mu)
        scale = lambda h: table * np.where(np.arange(len(names)) == m, 1 + h / scene.materials[name].mu, 1.0)[:, None]
        _agree(grads[f"mu.{name}"], _central_difference(lambda h: scene, cotangent, views, output,
                                                          (scale(STEP), scale(-STEP))))


def test_views_subset_and_bad_arguments():
    scene = _mesh_scene(out_of_view=False)
    full = _cotangent(scene, 10)
    only_second = vjp(scene, full[1:], wrt="pose", views=[1], device="reference")
    masked = full.copy()
    masked[0] = 0.0
    np.testing.assert_allclose(only_second["pose.ball"], vjp(scene, masked, wrt="pose", device="reference")["pose.ball"], rtol=1e-12)
    with pytest.raises(ValueError, match="cotangent"):
        vjp(scene, full[:1], wrt="pose")
    with pytest.raises(ValueError, match="wrt"):
        vjp(scene, full, wrt="colour")
    with pytest.raises(ValueError, match="output"):
        vjp(scene, full, wrt="pose", output="path_length")


def test_pose_vjp_away_from_the_identity():
    """The gradient by a pose p of x -> c + R(p)(x - c) + t, carried from vjp's identity
    gradient of the moved object, against central differences in p."""
    scene = _mesh_scene(out_of_view=False)
    ball = scene.objects[1]
    center = np.array([1.0, -2.0, 0.5])
    pose = np.array([2.0, -1.5, 1.0, 0.15, -0.1, 0.2])
    moved = lambda p: _with_object(scene, 1, dataclasses.replace(ball, vertices=_rotate(ball.vertices, center, p[3:])
                                                                  + p[:3]))
    np.testing.assert_allclose(move_rigidly(ball.vertices, pose, center), moved(pose).objects[1].vertices, atol=1e-12)
    cotangent = _cotangent(scene, 12)
    at_pose = moved(pose)
    grad = pose_vjp(pose, vjp(at_pose, cotangent, wrt="pose", device="reference")["pose.ball"], center,
                    pose_center(at_pose.objects[1]))
    direction = np.array([0.2, 0.7, -0.4, 0.006, 0.004, -0.003])
    _agree(float(grad @ direction), _central_difference(lambda h: moved(pose + h * direction), cotangent, range(2)))


def test_with_control_points_keeps_the_triangles():
    scene = _nurbs_scene()
    shell = scene.objects[1]
    keyed = shell.surface.keyed + np.random.default_rng(13).normal(scale=0.2, size=shell.surface.keyed.shape) * [1, 1, 1, 0]
    moved = shell.with_control_points(keyed)
    vertices, triangles = moved.mesh_at(0.0)
    truth, truth_triangles = _Tessellated(shell, keyed).mesh_at(0.0)
    np.testing.assert_array_equal(triangles, truth_triangles)
    np.testing.assert_allclose(vertices, truth, rtol=0, atol=1e-12)


def test_parameterised_scene_combines_shape_pose_and_mu():
    """ParameterisedScene (what the torch binding calls): vertices and control points
    moved by a pose on top, and mu, against central differences of its own scenes."""
    scene = _nurbs_scene()
    box, shell = scene.objects
    rng = np.random.default_rng(14)
    values = {("vertices", "box"): box.vertices + rng.normal(scale=0.3, size=box.vertices.shape),
              ("pose", "box"): np.array([1.0, -0.5, 0.3, 0.05, 0.02, -0.04]),
              ("control_points", "shell"): shell.surface.keyed * [1.02, 0.98, 1.0, 1.0],
              ("pose", "shell"): np.array([-0.8, 0.4, 0.2, -0.03, 0.06, 0.01]),
              ("mu", "bone"): np.array(0.045)}
    parameters = ParameterisedScene(scene)
    cotangent = _cotangent(scene, 15)
    grads = parameters.gradients(values, cotangent, device="reference")
    assert set(grads) == set(values)
    directions = {key: rng.normal(size=np.shape(value)) for key, value in values.items()}
    directions[("control_points", "shell")][..., 3] *= 0.01
    directions[("pose", "box")][3:] *= 0.01
    directions[("pose", "shell")][3:] *= 0.01
    for key, direction in directions.items():
        moved = lambda h, key=key: parameters.scene_with({**values, key: values[key] + h * direction})
        _agree(float(np.sum(grads[key] * direction)), _central_difference(moved, cotangent, range(2)))
    with pytest.raises(ValueError, match=r"vertices\['shell'\]: not a mesh object"):
        parameters.check("vertices", "shell", (3, 3))
    with pytest.raises(ValueError, match=r"pose\['box'\]: shape \(3,\), expected \(6,\)"):
        parameters.check("pose", "box", (3,))


def test_device_gradients_are_deterministic_and_match_the_reference():
    """The backward kernel's records summed in (triangle, pixel) order: two runs give the
    same bits; and the device's crossings give the reference's gradients."""
    scene = _moving_scene()
    cotangent = _cotangent(scene, 16)
    first = vjp(scene, cotangent, wrt=("control_points", "time", "pose"))
    second = vjp(scene, cotangent, wrt=("control_points", "time", "pose"))
    truth = vjp(scene, cotangent, wrt=("control_points", "time", "pose"), device="reference")
    for key in first:
        np.testing.assert_array_equal(first[key], second[key])
        np.testing.assert_allclose(first[key], truth[key], rtol=1e-5, atol=1e-5 * np.max(np.abs(truth[key])))


def test_unsupported_imaging_is_refused_naming_the_field():
    scene = _imaging_scene()
    cotangent = _cotangent(scene, 17)
    with pytest.raises(SceneError, match="field 'rays_per_pixel'"):
        vjp(dataclasses.replace(scene, rays_per_pixel=2), cotangent, wrt="mu", device="reference")
    blurred = dataclasses.replace(scene.imaging, detector=dataclasses.replace(scene.imaging.detector, psf_sigma_px=1.0))
    with pytest.raises(SceneError, match="field 'psf_sigma_px'"):
        vjp(dataclasses.replace(scene, imaging=blurred), cotangent, wrt="mu", device="reference")


def test_device_gradient_refuses_a_view_drawn_in_tiles():
    """A view whose fragments exceed the append buffer's budget is drawn in tiles, which the
    backward kernel does not follow: a one-line DeviceError naming the view, not a wrong gradient."""
    from xray_projector.compute import DeviceError
    from xray_projector.compute.opencl.projector import GradientProjector

    scene = _mesh_scene(out_of_view=False)
    projector = GradientProjector(batch_views=1, max_fragments=256, min_fragments=64)
    with pytest.raises(DeviceError, match="view 1: .* tiles"):
        projector.backward_view(scene, 1, lambda rendered: np.zeros((2, 22, 26)), projector.prepare(scene))
