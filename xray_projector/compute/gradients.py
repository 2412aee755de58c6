"""Exact vector-Jacobian products of rendered projections (docs/gradients.md).

``vjp(scene, cotangent, wrt, views, output)`` returns the gradient of
``sum(cotangent * render(scene)[output])`` by the scene's vertices, NURBS control
points, rigid poses, attenuation coefficients and view times.

A pixel's line integral is ``sum_k dmu_k t_k`` over the crossings k of its ray, where
``t_k`` is the crossing's depth along the unit ray and ``dmu_k`` the resolved mu before
the crossing minus the one after it (after priorities). The geometry enters only
through the depths, and a depth moves with the three corners of its triangle as
``dt / dv_i = b_i n / (n . d)`` (b_i the crossing's barycentric coordinates, n the
triangle's normal, d the ray). The crossings, their weights and the per-vertex sums
come from the device projector (``opencl.projector.GradientProjector``, whose backward
kernel is kernels/gradient.cl) or from the float64 reference ray caster
(``reference.reference_fragments``); the derivative is exact wherever it exists (away
from rays through a silhouette edge, a set of measure zero). From the vertices the chain
goes through the tessellation to control points (``shapes.nurbs``), through a rigid
motion to the pose and through the time B-spline to the keyed nets and to each view's
time, all in numpy.
"""

from __future__ import annotations

import dataclasses
import operator

import numpy as np

from .errors import SceneError
from .opencl.cache import ContextCache
from .reference import reference_fragments, refuse_volumes
from .scene.model import MeshObject
from .shapes.nurbs.basis import rational_grid_vjp
from .shapes.primitives import rotation_about
from .shapes.nurbs.surface import NurbsObject

__all__ = ["WRT", "OUTPUTS", "REFERENCE", "vjp", "pose_center", "rotation_matrix", "move_rigidly", "pose_vjp", "ParameterisedScene"]

WRT = ("vertices", "control_points", "pose", "mu", "time")
OUTPUTS = ("line_integral", "intensity")


REFERENCE = "reference"  # vjp's device for the float64 host reference

_projectors = ContextCache("gradient projectors")  # by device; opencl.cache.release() drops them


def vjp(scene, cotangent, wrt=WRT, views=None, output="line_integral", device=None) -> dict:
    """Gradients of ``sum(cotangent * render(scene, outputs=(output,))[output][views])``.

    ``cotangent``: (views, H, W), one image per rendered view. ``wrt``: names of ``WRT``.
    Returns float64 arrays: ``vertices.<object>`` (N, 3) for mesh objects;
    ``control_points.<object>`` (keys, nu, nv, 4), points and weights of every keyed net,
    for NURBS objects; ``pose.<object>`` (6,): translation (mm) and rotation vector (rad)
    of a rigid motion about ``pose_center(object)``, at the identity; ``mu.<material>``
    by the material's mu at the scene energy (with a spectrum its mu at every energy
    scales with it: a density change); ``time`` (views,) by each view's time. An object
    that no weighted ray crosses gets exact zeros. ``output``: ``line_integral`` or
    ``intensity``, with imaging settings the noise-free expected signal of an
    energy-integrating detector without blur. ``device``: an OpenCL device (a spec as for
    ``render``, or None for the default device) whose projector finds the crossings and
    weighs them (``opencl.projector.GradientProjector``), or ``"reference"``: the float64
    reference ray caster on the host.
    """
    wanted = _check_wrt(wrt)
    views = _check_views(scene, views)
    cotangent = _check_cotangent(scene, cotangent, len(views))
    response = _Response(scene, output, "mu" in wanted)
    result = _zeros(scene, wanted, len(views))
    coefficient_grads = {}
    crossings = _reference_view if device == REFERENCE else _DeviceViews(scene, device)
    for position, view in enumerate(views):
        if not np.any(cotangent[position]):
            continue
        found = crossings(scene, view, cotangent[position], response)
        if "mu" in wanted:
            for name, lengths in found.paths.items():
                result[f"mu.{name}"] += float(np.sum(found.by_mu[response.index[name]] * lengths))
        for k, grad_vertices in found.vertex_grads.items():
            _chain_object(scene.objects[k], grad_vertices, found.time, position, wanted, result, coefficient_grads)
    for name, grad in coefficient_grads.items():
        obj = next(o for o in scene.objects if o.name == name)
        result[f"control_points.{name}"] = obj.surface.time.prefilter_vjp(grad)
    return result


@dataclasses.dataclass
class _ViewGradient:
    """One view's share: path lengths per material and what multiplies them in the
    derivative by mu (same shapes), the vertex gradients per object index, the view's time."""

    paths: dict
    by_mu: np.ndarray
    vertex_grads: dict
    time: float


def _reference_view(scene, view, image, response) -> _ViewGradient:
    pixels = np.argwhere(image != 0)[:, ::-1]  # (i, j): only weighted rays matter
    fragments = reference_fragments(scene, view, pixels)
    weights = image[fragments["pixels"][:, 1], fragments["pixels"][:, 0]]
    by_length, by_mu = response.sensitivities(fragments["line_integral"], fragments["path_length"], weights)
    return _ViewGradient(fragments["path_length"], by_mu, _vertex_gradients(scene, fragments, by_length, response),
                         fragments["time"])


class _DeviceViews:
    """Views through the device projector: its forward gives the path lengths, its backward
    kernel the per-vertex gradients of the packed meshes."""

    def __init__(self, scene, device):
        from .opencl.projector import GradientProjector

        self.projector = _projectors.get(str(device) if device is not None else None, (),
                                         lambda: GradientProjector(device=device, batch_views=1))
        self.prepared = self.projector.prepare(scene)

    def __call__(self, scene, view, image, response) -> _ViewGradient:
        shape = image.shape
        found = {}

        def sensitivity(rendered):
            line = rendered["line_integral"][0].astype(np.float64).ravel()
            paths = {name: rendered[f"path_length.{name}"][0].astype(np.float64).ravel() for name in response.names}
            found["paths"] = paths
            by_length, found["by_mu"] = response.sensitivities(line, paths, image.ravel())
            return by_length.reshape((-1, *shape))

        _, packed_grad = self.projector.backward_view(scene, view, sensitivity, self.prepared)
        grads = {int(k): packed_grad[first:first + count]
                 for k, first, count in self.prepared.packed.vertex_runs if np.any(packed_grad[first:first + count])}
        return _ViewGradient(found["paths"], found["by_mu"], grads, float(scene.geometry.times[view]))


def pose_center(obj) -> np.ndarray:
    """The point a pose's rotation turns about: the centre of the object's bounds (a box
    holding it at every time, so the same point for every view)."""
    low, high = obj.bounds()
    return 0.5 * (np.asarray(low, dtype=np.float64) + np.asarray(high, dtype=np.float64))


def rotation_matrix(rotation_vector) -> np.ndarray:
    """R(r) = exp([r]x): a turn by |r| radians about r."""
    r = np.asarray(rotation_vector, dtype=np.float64)
    angle = float(np.linalg.norm(r))
    return rotation_about(r, np.degrees(angle)) if angle > 0 else np.eye(3)


def move_rigidly(points, pose, center) -> np.ndarray:
    """``points`` (N, 3) moved by ``pose`` (tx, ty, tz, rotation vector) about ``center``:
    x -> c + R(r)(x - c) + t."""
    pose = np.asarray(pose, dtype=np.float64)
    return (np.asarray(points, dtype=np.float64) - center) @ rotation_matrix(pose[3:]).T + center + pose[:3]


def pose_vjp(pose, grad_at_identity, center, identity_center) -> np.ndarray:
    """The gradient by ``pose`` of a motion ``move_rigidly(x, pose, center)``, from the
    gradient ``vjp`` gives for the moved object (at the identity, about ``identity_center``,
    its ``pose_center``).

    A change dp moves a moved point x' by dt + w x (x' - c - t) with w = R J_r(r) dr (J_r the
    rotation's right Jacobian); vjp's motion about c' is dt' + w x (x' - c') with the same w
    and dt' = dt + w x (c' - c - t). Hence d/dt = g_t' and d/dr = (R J_r)^T (g_w + (c' - c - t) x g_t').
    """
    pose = np.asarray(pose, dtype=np.float64)
    grad = np.asarray(grad_at_identity, dtype=np.float64)
    arm = np.asarray(identity_center, dtype=np.float64) - center - pose[:3]
    turn = rotation_matrix(pose[3:]) @ _right_jacobian(pose[3:])
    return np.concatenate([grad[:3], turn.T @ (grad[3:] + np.cross(arm, grad[:3]))])


def _right_jacobian(rotation_vector) -> np.ndarray:
    """J with R(r + dr) = R(r) exp([J dr]x) to first order."""
    r = np.asarray(rotation_vector, dtype=np.float64)
    angle = float(np.linalg.norm(r))
    k = _skew(r)
    if angle < 1e-6:  # the series: I - k/2 + k^2/6, exact to rounding this close to 0
        return np.eye(3) - 0.5 * k + (k @ k) / 6.0
    return np.eye(3) - (1.0 - np.cos(angle)) / angle**2 * k + (angle - np.sin(angle)) / angle**3 * (k @ k)


def _skew(v) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


# --------------------------------------------------------------------------- arguments


def _check_wrt(wrt) -> tuple:
    names = (wrt,) if isinstance(wrt, str) else tuple(wrt)
    unknown = [name for name in names if name not in WRT]
    if unknown or not names:
        raise ValueError(f"wrt: {', '.join(map(repr, unknown)) or 'nothing'} given; choose from {', '.join(WRT)}")
    return names


def _check_views(scene, views) -> list:
    count = scene.geometry.views
    if views is None:
        return list(range(count))
    chosen = [operator.index(v) for v in views]
    bad = [v for v in chosen if not 0 <= v < count]
    if bad:
        raise ValueError(f"views: {bad[0]} is out of range; the scene has {count} views")
    return chosen


def _check_cotangent(scene, cotangent, views: int) -> np.ndarray:
    array = np.asarray(cotangent, dtype=np.float64)
    shape = (views, scene.geometry.height, scene.geometry.width)
    if array.shape != shape:
        raise ValueError(f"cotangent: shape {array.shape}, the rendered output's is (views, H, W) = {shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError("cotangent: holds NaN or infinite values")
    return array


def _zeros(scene, wanted, views: int) -> dict:
    result = {}
    for obj in scene.objects:
        if "vertices" in wanted and isinstance(obj, MeshObject):
            result[f"vertices.{obj.name}"] = np.zeros(np.shape(obj.vertices))
        if "control_points" in wanted and isinstance(obj, NurbsObject):
            result[f"control_points.{obj.name}"] = np.zeros(obj.surface.keyed.shape)
        if "pose" in wanted:
            result[f"pose.{obj.name}"] = np.zeros(6)
    if "mu" in wanted:
        for name in scene.material_names():
            result[f"mu.{name}"] = 0.0
    if "time" in wanted:
        result["time"] = np.zeros(views)
    return result


# --------------------------------------------------------------------------- the output per ray


class _Response:
    """How a pixel's output moves with its per-material path lengths."""

    def __init__(self, scene, output: str, want_mu: bool):
        if output not in OUTPUTS:
            raise ValueError(f"output: {output!r}; choose from {', '.join(OUTPUTS)}")
        if scene.rays_per_pixel != 1 or scene.focal_spot is not None:
            field = "rays_per_pixel" if scene.rays_per_pixel != 1 else "focal_spot"
            raise SceneError(f"{scene.source}: field {field!r}: gradients are made for one ray per pixel "
                             "from a point source")
        if scene.geometry.exposure_time > 0:
            raise SceneError(f"{scene.source}: geometry: field 'exposure_time': gradients are made for views at "
                             "one time each (no motion blur)")
        if scene.geometry.cylindrical:
            raise SceneError(f"{scene.source}: geometry: field 'detector_shape': gradients are made for flat "
                             "detectors (one matrix per view)")
        refuse_volumes(scene, "the gradient")
        self.output = output
        self.i0 = float(scene.i0)
        self.names = scene.material_names()
        self.index = {name: m for m, name in enumerate(self.names)}
        self.mu = np.array([scene.materials[name].mu for name in self.names], dtype=np.float64)
        self.spectrum = None
        if scene.imaging is not None:
            self._read_imaging(scene, want_mu)

    def _read_imaging(self, scene, want_mu: bool) -> None:
        from .physics.materials import attenuation_table

        imaging = scene.imaging
        detector = imaging.detector
        if detector.channels != 1 or detector.psf_sigma_px > 0:
            field = "thresholds_keV" if detector.channels != 1 else "psf_sigma_px"
            raise SceneError(f"{scene.source}: detector: field {field!r}: gradients are made for an "
                             "energy-integrating detector without blur")
        self.spectrum = imaging.spectrum
        response, _ = detector.response(imaging.spectrum)
        self.photons = imaging.spectrum.fractions * response[0]  # detected signal per bin, unattenuated
        self.table = attenuation_table({n: scene.materials[n].spec or scene.materials[n] for n in self.names},
                                       imaging.spectrum.energies_keV)
        if want_mu and np.any(self.mu == 0):
            name = self.names[int(np.argmax(self.mu == 0))]
            raise SceneError(f"{scene.source}: material {name!r}: mu is 0 at the scene energy, so its "
                             "gradient by mu is not defined")

    def sensitivities(self, line, path_lengths: dict, weights):
        """(materials, rays) arrays from the rays' line integrals, path lengths per material
        and cotangent weights: the weighted output's derivative by each material's path
        length, and what multiplies the path length in the derivative by mu."""
        lengths = np.stack([path_lengths[name] for name in self.names])
        if self.spectrum is None:
            per_line = weights * (-self.i0 * np.exp(-line) if self.output == "intensity" else 1.0)
            return self.mu[:, None] * per_line[None, :], np.broadcast_to(per_line, lengths.shape)
        per_bin = self.photons[:, None] * np.exp(-(self.table.T @ lengths))  # (bins, rays)
        signal = per_bin.sum(axis=0)
        by_length = -(self.table @ per_bin)  # d signal / d L_m
        if self.output == "intensity":
            by_length *= self.i0 / self.photons.sum()
        else:
            by_length /= -signal  # line integral -ln(signal / flat)
        by_length *= weights[None, :]
        # a density scale s_m multiplies mu_m(E): d/ds = L_m d/dL_m; per unit mu at the scene energy
        return by_length, by_length / self.mu[:, None]


# --------------------------------------------------------------------------- crossings to vertices


def _vertex_gradients(scene, fragments, by_length, response) -> dict:
    """{object index: (N, 3)}: each crossing's depth derivative, weighted by the jump of
    the output's sensitivity across it, summed per vertex of the object's mesh at the
    view's time. Sums are ``np.add.at`` in a fixed order: the result is deterministic."""
    hits = fragments["hits"]
    ray, owner = hits["ray"], hits["owner"]
    if not len(ray):
        return {}
    first = np.r_[True, ray[1:] != ray[:-1]]
    before = np.where(first, -1, np.r_[-1, owner[:-1]])
    material = np.array([response.index[o.material] for o in scene.objects], dtype=np.int64)

    def sensitivity(owners):
        values = by_length[material[np.maximum(owners, 0)], ray]
        return np.where(owners >= 0, values, 0.0)

    jump = sensitivity(before) - sensitivity(owner)  # d output / d depth of each crossing
    source = fragments["source"]
    grads = {}
    for k in np.unique(hits["object"]):
        mine = hits["object"] == k
        vertices, triangles = scene.objects[k].mesh_at(fragments["time"])
        vertices = np.asarray(vertices, dtype=np.float64)
        corners = vertices[np.asarray(triangles)[hits["triangle"][mine]]]  # (hits, 3, 3)
        direction = fragments["direction"][ray[mine]]
        point = source + hits["depth"][mine, None] * direction
        normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        area = np.einsum("ij,ij->i", normal, normal)
        share = jump[mine] / np.einsum("ij,ij->i", normal, direction)
        grad = np.zeros_like(vertices)
        for i in range(3):
            # barycentric coordinate of the crossing opposite corner i
            b = np.einsum("ij,ij->i", normal, np.cross(corners[:, (i + 1) % 3] - point,
                                                       corners[:, (i + 2) % 3] - point)) / area
            np.add.at(grad, np.asarray(triangles)[hits["triangle"][mine], i], (share * b)[:, None] * normal)
        grads[int(k)] = grad
    return grads


# --------------------------------------------------------------------------- vertices to parameters


def _chain_object(obj, grad_vertices, time, position, wanted, result, coefficient_grads) -> None:
    """Add one view's vertex gradient of ``obj`` to the requested parameters."""
    if "vertices" in wanted and isinstance(obj, MeshObject):
        result[f"vertices.{obj.name}"] += grad_vertices
    if "pose" in wanted:
        vertices, _ = obj.mesh_at(time)
        arm = np.asarray(vertices, dtype=np.float64) - pose_center(obj)
        result[f"pose.{obj.name}"] += np.concatenate([grad_vertices.sum(axis=0),
                                                      np.cross(arm, grad_vertices).sum(axis=0)])
    if isinstance(obj, NurbsObject) and ("control_points" in wanted or "time" in wanted):
        surface = obj.surface
        grid = obj.grid
        grad_net = rational_grid_vjp(surface.net_at(time), surface.u.basis_matrix(grid.u),
                                     surface.v.basis_matrix(grid.v), obj.topology.vertices_vjp(grad_vertices))
        if "control_points" in wanted:
            grad = coefficient_grads.setdefault(obj.name, np.zeros(surface.coefficients.shape))
            idx, weights = surface.time.taps(time)
            np.add.at(grad, idx, weights[:, None, None, None] * grad_net[None])
        if "time" in wanted and not surface.is_static:
            idx, rates = surface.time.tap_rates(time)
            net_rate = np.einsum("k,kijc->ijc", rates, surface.coefficients[idx])
            result["time"][position] += float(np.sum(grad_net * net_rate))


# --------------------------------------------------------------------------- scenes as functions


class ParameterisedScene:
    """A scene as a function of parameter values, and the gradients by those values: what
    a binding to an autodiff framework needs (xray_projector/torch.py).

    Values are ``{(kind, name): float64 array}``: ``("vertices", mesh object)`` (N, 3);
    ``("control_points", NURBS object)`` (keys, nu, nv, 4), keeping the object's grid and
    triangles; ``("pose", object)`` (6,), the object moved by ``move_rigidly`` about
    ``pose_center`` of the scene's object, after its vertices or control points;
    ``("mu", material)`` (scene without imaging settings).
    """

    KINDS = ("vertices", "control_points", "pose", "mu")

    def __init__(self, scene):
        self.scene = scene
        self.objects = {obj.name: obj for obj in scene.objects}
        self.centers = {obj.name: pose_center(obj) for obj in scene.objects}

    def check(self, kind: str, name: str, shape) -> None:
        """A ValueError naming the parameter unless ``kind``/``name`` exists with ``shape``."""
        if kind not in self.KINDS:
            raise ValueError(f"{kind!r}: not a parameter kind; choose from {', '.join(self.KINDS)}")
        if kind == "mu":
            if name not in self.scene.materials:
                raise ValueError(f"mu: no material {name!r} in the scene")
            if self.scene.imaging is not None:
                raise ValueError(f"mu[{name!r}]: a scene with imaging settings takes mu from the material's spectrum")
            expected = ()
        else:
            obj = self.objects.get(name)
            if obj is None:
                raise ValueError(f"{kind}: no object {name!r} in the scene")
            if kind == "vertices" and not isinstance(obj, MeshObject):
                raise ValueError(f"vertices[{name!r}]: not a mesh object")
            if kind == "control_points" and not isinstance(obj, NurbsObject):
                raise ValueError(f"control_points[{name!r}]: not a NURBS object")
            expected = {"vertices": lambda: np.shape(obj.vertices), "pose": lambda: (6,),
                        "control_points": lambda: obj.surface.keyed.shape}[kind]()
        if tuple(shape) != tuple(expected):
            raise ValueError(f"{kind}[{name!r}]: shape {tuple(shape)}, expected {tuple(expected)}")

    def scene_with(self, values: dict):
        """The scene with ``values`` in place."""
        objects = [self._object_with(obj, values) for obj in self.scene.objects]
        materials = dict(self.scene.materials)
        for (kind, name), value in values.items():
            if kind == "mu":
                materials[name] = dataclasses.replace(materials[name], mu=float(value))
        return dataclasses.replace(self.scene, objects=objects, materials=materials)

    def _object_with(self, obj, values):
        pose = values.get(("pose", obj.name))
        if isinstance(obj, MeshObject):
            vertices = values.get(("vertices", obj.name), obj.vertices)
            if pose is not None:
                vertices = move_rigidly(vertices, pose, self.centers[obj.name])
            return obj if vertices is obj.vertices else dataclasses.replace(obj, vertices=vertices)
        if isinstance(obj, NurbsObject):
            keyed = values.get(("control_points", obj.name), obj.surface.keyed)
            if pose is not None:
                keyed = np.array(keyed, dtype=np.float64)
                keyed[..., :3] = move_rigidly(keyed[..., :3].reshape(-1, 3), pose,
                                              self.centers[obj.name]).reshape(keyed[..., :3].shape)
            return obj if keyed is obj.surface.keyed else obj.with_control_points(keyed)
        if ("pose", obj.name) in values:
            raise ValueError(f"pose[{obj.name!r}]: only mesh and NURBS objects can be moved")
        return obj

    def gradients(self, values: dict, cotangent, views=None, output="line_integral", device=None) -> dict:
        """{(kind, name): gradient} of ``sum(cotangent * output)`` of ``scene_with(values)``
        (``device`` as for ``vjp``)."""
        scene = self.scene_with(values)
        kinds = {kind for kind, _ in values}
        found = vjp(scene, cotangent, wrt=tuple(k for k in self.KINDS if k in kinds), views=views, output=output,
                    device=device)
        moved = {obj.name: obj for obj in scene.objects}
        grads = {}
        for kind, name in values:
            pose = values.get(("pose", name))
            if kind == "mu":
                grads[(kind, name)] = np.asarray(found[f"mu.{name}"], dtype=np.float64)
            elif kind == "pose":
                grads[(kind, name)] = pose_vjp(pose, found[f"pose.{name}"], self.centers[name],
                                               pose_center(moved[name]))
            else:
                grad = found[f"{kind}.{name}"].copy()
                if pose is not None:  # x = c + R (v - c) + t: v's gradient is R^T g
                    grad[..., :3] = grad[..., :3] @ rotation_matrix(pose[3:])
                grads[(kind, name)] = grad
        return grads
