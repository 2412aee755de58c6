"""Reading a Blender scene: included objects, their shapes at given times, the views.

Pure ``bpy`` reading: nothing here renders. ``build_scene_dict`` returns a
dict in the scene-file format (docs/scene-format.md) that
``compute.load_scene`` accepts, plus the view bookkeeping the operator needs.

NURBS surfaces: ``evaluated_get`` alone gives keyframed control points but
misses shape keys, hooks and deform modifiers. Each surface therefore gets a
temporary copy whose splines are set to order 2, resolution 1 and no
endpoint/Bezier/cyclic flags: Blender's tessellation of that copy is exactly
its (deformed) control net. Weights come from the evaluated original.
Deform modifiers other than hooks that are not set to "Apply On Spline" act on
Blender's tessellated surface; here they act on the control points, which is
the same for affine deformations and an approximation otherwise.

Meshes: the evaluated, triangulated mesh in world space (modifiers and shape
keys included).

CT volumes: an Empty whose X-ray *Volume File* is set becomes a ``"volume"`` object that names the
file; the file's voxel-to-mm affine (NIfTI, DICOM; a .npy array: the *Voxel Size* from the
Empty's origin) is taken in the Empty's local frame, and the Empty's world matrix goes into the
object's ``transform``, so moving, turning or scaling the Empty moves the voxels. The file itself is
read by ``compute.load_scene`` (its reader names the object in every error).

Object coordinates are converted to mm with the scene's unit scale (``settings.mm_per_unit``);
the settings' lengths are millimetres already.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import bpy
import numpy as np

from ..compute.errors import SceneError
from ..compute.scene.model import FORMAT_NAME, FORMAT_VERSION
from ..compute.shapes.volume import file_kind
from . import imaging, material_presets
from .object_materials import MaterialTable, material_entry, part_materials, used_materials
from .shape_meshes import (CURVE_TYPES, MESH_TYPES, SUPPORTED, UNSUPPORTED_TYPES, encloses_volume, is_metaball_basis,
                           no_surface_message, split_by_material, unsupported_message, weld)
from .camera import lens_of
from .setting_table import GEOMETRY_TYPE_ROWS, applies, geometry_key
from .settings import FILE_GEOMETRIES, TRAJECTORIES, Settings, object_settings
from .timeline import set_frame

TMP_PREFIX = "__xray_projector_tmp__"
# with automatic exposure samples, the sub-frame times per view at which moving objects are keyed
EXPOSURE_KEYS = 8


class ExtractError(SceneError):
    """The Blender scene cannot be turned into a projector scene; the message names the object."""


@dataclass
class Extraction:
    """A scene dict plus the bookkeeping of its views."""

    scene: dict
    view_frames: list  # per view: the frame of an Every Frame render (int), else None
    base_views: int  # views per time set (Every Frame: per frame)
    warnings: list = field(default_factory=list)
    object_names: dict = field(default_factory=dict)  # scene-file name -> Blender object name
    # time -> {mesh object name: (n, 3) vertices} for meshes that move; empty when none does.
    # The scene dict holds every mesh at the first view time (scene files have static meshes).
    mesh_poses: dict = field(default_factory=dict)


def blend_path(path: str) -> Path:
    """``path`` with Blender's conventions: ``//`` is the .blend file's folder (the current folder for an
    unsaved file), ``~`` the home folder."""
    if path.startswith("//"):
        base = os.path.dirname(bpy.data.filepath) if bpy.data.filepath else os.getcwd()
        return Path(base) / path[2:]
    return Path(bpy.path.abspath(path)).expanduser()


# --------------------------------------------------------------------------- objects


def view_layer_of(scene):
    context_scene = getattr(bpy.context, "scene", None)
    if context_scene is not None and context_scene == scene and getattr(bpy.context, "view_layer", None):
        return bpy.context.view_layer
    return scene.view_layers[0]


def candidate_objects(scene, view_layer=None) -> list:
    """Objects of a projectable type (NURBS surfaces, meshes, curves, text, metaballs: each metaball
    family once) that are visible and renderable, each once."""
    view_layer = view_layer or view_layer_of(scene)
    found = []
    seen = set()
    for ob in view_layer.objects:
        projectable = ob.type in ("SURFACE", *MESH_TYPES) or is_volume(ob)
        if not projectable or ob.name.startswith(TMP_PREFIX) or not is_metaball_basis(ob):
            continue
        if not _rendered(ob, view_layer):
            continue
        key = ob.name_full
        if key in seen:
            continue
        seen.add(key)
        found.append(ob)
    return found


def is_volume(ob) -> bool:
    """An Empty that places a CT volume (its X-ray *Volume File* set)."""
    return ob.type == "EMPTY" and bool(object_settings(ob).volume_file)


def part_name(name: str, part, parts: int) -> str:
    """The scene-file name of one part of an object of ``parts`` parts (a spline's index, a material):
    the object's own name when it is whole. The label layers' channels carry these names."""
    return name if parts == 1 else f"{name}[{part}]"


def object_part_names(ob) -> list:
    """The scene-file names of ``ob``'s parts, from its data as stored (before modifiers), to list
    the label layers' render passes before a render."""
    if ob.type == "SURFACE":
        count = len(ob.data.splines)
        return [part_name(ob.name, index, count) for index in range(count)]
    if is_volume(ob):
        return [ob.name]
    materials = used_materials(ob)
    return [part_name(ob.name, material, len(materials)) for material in materials]


def _rendered(ob, view_layer) -> bool:
    return not ob.hide_render and ob.visible_get(view_layer=view_layer)


def included_objects(scene, view_layer=None) -> list:
    """Candidate objects whose X-ray "Include" is on (the default)."""
    return [ob for ob in candidate_objects(scene, view_layer) if object_settings(ob).include]


def spline_problem(spline) -> str | None:
    """Why Blender cannot build this NURBS spline, or None."""
    if spline.type != "NURBS":
        return f"is a {spline.type} spline; surfaces need NURBS splines"
    for axis, points, order, endpoint, bezier, cyclic in (
        ("U", spline.point_count_u, spline.order_u, spline.use_endpoint_u, spline.use_bezier_u, spline.use_cyclic_u),
        ("V", spline.point_count_v, spline.order_v, spline.use_endpoint_v, spline.use_bezier_v, spline.use_cyclic_v),
    ):
        if points < 2:
            return f"has {points} control point(s) along {axis}; at least 2 are needed"
        if points < order:
            return f"has order {order} along {axis} but only {points} points; the order may be at most the point count"
        if bezier and cyclic and points % (order - 1):
            return (
                f"is Bezier and cyclic along {axis} with order {order}: it needs a multiple of {order - 1} "
                f"points, found {points}"
            )
        if bezier and not cyclic and not endpoint and points <= order:
            return (
                f"is Bezier without endpoint along {axis} with order {order}: it needs more than {order} "
                f"points, found {points}"
            )
    return None


def _spline_label(ob, index: int) -> str:
    return f"object {ob.name!r}, spline {index}"


# --------------------------------------------------------------------------- sampling


class Sampler:
    """Samples included objects at scene times; restores the frame and removes temporaries on close."""

    def __init__(self, scene, objects, mm_per_unit: float, view_layer=None):
        self.scene = scene
        self.view_layer = view_layer or view_layer_of(scene)
        self.objects = list(objects)
        self.mm = float(mm_per_unit)
        self._frame = (scene.frame_current, scene.frame_subframe)
        self._temps: dict[str, tuple] = {}
        self._splines: dict[str, list] = {}
        try:
            for ob in self.objects:
                if ob.type == "SURFACE":
                    self._prepare_surface(ob)
        except BaseException:
            self.close()
            raise

    def _prepare_surface(self, ob):
        splines = list(ob.data.splines)
        if not splines:
            raise ExtractError(f"object {ob.name!r}: the surface has no splines")
        info = []
        for index, spline in enumerate(splines):
            problem = spline_problem(spline)
            if problem:
                raise ExtractError(f"{_spline_label(ob, index)} {problem}")
            info.append(
                {
                    "points": (spline.point_count_u, spline.point_count_v),
                    "order": (spline.order_u, spline.order_v),
                    "endpoint": (bool(spline.use_endpoint_u), bool(spline.use_endpoint_v)),
                    "bezier": (bool(spline.use_bezier_u), bool(spline.use_bezier_v)),
                    "cyclic": (bool(spline.use_cyclic_u), bool(spline.use_cyclic_v)),
                    "resolution": (spline.resolution_u, spline.resolution_v),
                    "material_index": spline.material_index,
                }
            )
        self._splines[ob.name] = info
        data = ob.data.copy()
        data.name = TMP_PREFIX + ob.data.name
        tmp = ob.copy()
        tmp.data = data
        tmp.name = TMP_PREFIX + ob.name
        self._temps[ob.name] = (tmp, data)
        for spline in data.splines:
            spline.order_u = spline.order_v = 2
            spline.resolution_u = spline.resolution_v = 1
            spline.use_endpoint_u = spline.use_endpoint_v = False
            spline.use_bezier_u = spline.use_bezier_v = False
            spline.use_cyclic_u = spline.use_cyclic_v = False
        self.scene.collection.objects.link(tmp)

    def set_time(self, time: float):
        set_frame(self.scene, time)
        return self.view_layer.depsgraph

    def sample(self, time: float) -> dict:
        """Per object name: ("nurbs", [nets (nu, nv, 4) per spline]), ("volume", world matrix (4, 4)) or
        ("mesh", vertices, triangles, each triangle's material index)."""
        depsgraph = self.set_time(time)
        out = {}
        for ob in self.objects:
            if ob.type == "SURFACE":
                out[ob.name] = ("nurbs", self._surface_nets(ob, depsgraph))
            elif is_volume(ob):
                out[ob.name] = ("volume", self.object_matrix(ob, depsgraph))
            else:
                out[ob.name] = ("mesh",) + self._mesh(ob, depsgraph)
        return out

    def _world(self, matrix, local: np.ndarray) -> np.ndarray:
        m = np.array(matrix, dtype=np.float64)
        return (local @ m[:3, :3].T + m[:3, 3]) * self.mm

    def _surface_nets(self, ob, depsgraph) -> list:
        tmp, _ = self._temps[ob.name]
        info = self._splines[ob.name]
        tmp_eval = tmp.evaluated_get(depsgraph)
        mesh = tmp_eval.to_mesh()
        try:
            count = len(mesh.vertices)
            co = np.empty(count * 3, dtype=np.float64)
            mesh.vertices.foreach_get("co", co)
        finally:
            tmp_eval.to_mesh_clear()
        expected = sum(i["points"][0] * i["points"][1] for i in info)
        if count != expected:
            raise ExtractError(
                f"object {ob.name!r}: its modifiers change the number of control points "
                f"({expected} points, {count} after modifiers); only deforming modifiers are supported"
            )
        world = self._world(tmp_eval.matrix_world, co.reshape(-1, 3))
        ob_eval = ob.evaluated_get(depsgraph)
        nets = []
        offset = 0
        for index, (spline, spec) in enumerate(zip(ob_eval.data.splines, info)):
            nu, nv = spec["points"]
            n = nu * nv
            if len(spline.points) != n:
                raise ExtractError(f"{_spline_label(ob, index)}: the evaluated spline has {len(spline.points)} points, expected {n}")
            weights = np.empty(n * 4, dtype=np.float64)
            spline.points.foreach_get("co", weights)
            # Blender's point index is v * nu + u; the tessellated copy lists u-major (u * nv + v).
            w = weights.reshape(nv, nu, 4)[..., 3].T
            if np.any(w <= 0):
                raise ExtractError(f"{_spline_label(ob, index)} has a control point weight <= 0")
            net = np.empty((nu, nv, 4))
            net[..., :3] = world[offset : offset + n].reshape(nu, nv, 3)
            net[..., 3] = w
            nets.append(net)
            offset += n
        return nets

    def _mesh(self, ob, depsgraph):
        """The evaluated mesh (of a mesh, curve, text or metaball) in world mm; curves' pieces welded."""
        ob_eval = ob.evaluated_get(depsgraph)
        mesh = ob_eval.to_mesh()
        try:
            mesh.calc_loop_triangles()
            nv = len(mesh.vertices)
            nt = len(mesh.loop_triangles)
            co = np.empty(nv * 3, dtype=np.float64)
            mesh.vertices.foreach_get("co", co)
            tri32 = np.empty(nt * 3, dtype=np.int32)
            mesh.loop_triangles.foreach_get("vertices", tri32)
            slots = np.empty(nt, dtype=np.int32)
            mesh.loop_triangles.foreach_get("material_index", slots)
        finally:
            ob_eval.to_mesh_clear()
        if nt == 0:
            raise ExtractError(no_surface_message(ob))
        vertices = self._world(ob_eval.matrix_world, co.reshape(-1, 3))
        triangles = tri32.astype(np.int64).reshape(-1, 3)
        if ob.type in CURVE_TYPES:
            return weld(vertices, triangles, slots)
        return vertices, triangles, slots

    def object_matrix(self, ob, depsgraph) -> np.ndarray:
        return np.array(ob.evaluated_get(depsgraph).matrix_world, dtype=np.float64)

    def close(self):
        for tmp, data in self._temps.values():
            try:
                bpy.data.objects.remove(tmp, do_unlink=True)
            except ReferenceError:
                pass
            try:
                if data.users == 0:
                    bpy.data.curves.remove(data)
            except ReferenceError:
                pass
        self._temps.clear()
        frame, subframe = self._frame
        set_frame(self.scene, frame + subframe)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --------------------------------------------------------------------------- times and views


def frame_range(scene, settings: Settings) -> tuple[float, float]:
    if settings.frame_range is not None:
        return float(settings.frame_range[0]), float(settings.frame_range[1])
    return float(scene.frame_start), float(scene.frame_end)


def view_schedule(scene, settings: Settings) -> tuple[np.ndarray, list, int]:
    """Per view: its time (frames, sub-frames allowed) and its frame (Every Frame) or None.

    Camera geometry with the current frame gives one view (all would be equal).
    """
    views = set_geometry(settings).views if settings.geometry in FILE_GEOMETRIES else int(settings.views)
    if settings.geometry == "CAMERA" and settings.time_mode == "CURRENT":
        views = 1
    if settings.time_mode == "CURRENT":
        now = scene.frame_current + scene.frame_subframe
        return np.full(views, float(now)), [None] * views, views
    start, end = frame_range(scene, settings)
    if settings.time_mode == "SWEEP":
        if views == 1:
            times = np.array([float(start)])
        else:
            times = start + (end - start) * np.arange(views) / (views - 1)
        return times, [None] * views, views
    first, last = math.ceil(start - 1e-9), math.floor(end + 1e-9)
    frames = list(range(int(first), int(last) + 1, int(settings.frame_step)))
    if not frames:
        raise ExtractError(f"the frame range {start:g}:{end:g} holds no whole frame")
    times = np.repeat(np.array(frames, dtype=np.float64), views)
    return times, [f for f in frames for _ in range(views)], views


def view_angles(settings: Settings, count: int) -> np.ndarray:
    from ..compute.geometry import circular_angles

    return circular_angles(count, settings.start_angle, settings.arc)


def camera_raster(scene, settings: Settings):
    """The detector of the "From Camera" geometry: the X-ray detector's pixels, the render's pixel aspect."""
    from .camera import Raster

    render = scene.render
    return Raster(int(settings.detector[0]), int(settings.detector[1]),
                  (float(render.pixel_aspect_x), float(render.pixel_aspect_y)))


def camera_views(scene, settings: Settings, poses: list) -> tuple:
    """(matrices (n, 3, 4), pixel size of the first) of a camera at each pose: (world matrix, lens)."""
    from .camera import projection

    raster = camera_raster(scene, settings)
    views = [projection(world, lens, raster, settings.sdd, settings.mm_per_unit) for world, lens in poses]
    return np.stack([matrix for matrix, _ in views]), views[0][1]


def circular_view_matrices(settings: Settings, angles: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Circular matrices about +z through each view's centre (mm)."""
    from ..compute.geometry import circular_matrices

    matrices = circular_matrices(
        settings.sid, settings.sdd, tuple(settings.detector), tuple(settings.pixel_size), angles,
        tuple(settings.principal_point),
    )
    return about_centers(matrices, centers)


def about_centers(matrices: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Matrices of a trajectory about the world origin moved to turn about each view's centre (mm)."""
    shifted = matrices.copy()
    shifted[:, :, 3] = matrices[:, :, 3] - np.einsum("vij,vj->vi", matrices[:, :, :3], centers)
    return shifted


def resolved_path(path: str) -> str:
    """A path setting as the scene dict holds it: absolute, so the dict loads from any working folder."""
    return str(blend_path(path).absolute())


def type_fields(settings: Settings, resolve=resolved_path) -> dict:
    """The scene file's geometry fields of a trajectory or file geometry: its type and the fields that
    describe one set of views (without detector, pixel size and times)."""
    if settings.geometry in TRAJECTORIES:
        fields = {
            "type": settings.geometry.lower(),
            "sid": float(settings.sid),
            "sdd": float(settings.sdd),
            "views": int(settings.views),
            "start_angle": float(settings.start_angle),
            "arc": float(settings.arc),
            "principal_point_offset": [float(settings.principal_point[0]), float(settings.principal_point[1])],
        }
    else:
        fields = {"type": settings.geometry.lower()}
    for row in GEOMETRY_TYPE_ROWS:
        key = geometry_key(row)
        value = getattr(settings, row.name)
        if key is not None and applies(row, settings) and value != row.omit:
            fields[key] = resolve(value) if row.kind == "path" else value
    return fields


def set_geometry(settings: Settings):
    """One set of views of a trajectory or file geometry, read by the engine from ``type_fields``
    (its rules and messages); a missing file is refused naming its control."""
    from ..compute.loading import read_geometry

    for row in GEOMETRY_TYPE_ROWS:
        if row.kind == "path" and applies(row, settings):
            path = Path(resolved_path(getattr(settings, row.name)))
            if not getattr(settings, row.name).strip() or not path.is_file():
                found = f"{path} does not exist" if getattr(settings, row.name).strip() else "none is chosen"
                raise ExtractError(f'geometry {settings.geometry}: the file of "{property_label(row)}" '
                                   f"(Geometry panel) is missing: {found}")
    data = {**type_fields(settings), "detector": [int(n) for n in settings.detector],
            "pixel_size": [float(d) for d in settings.pixel_size]}
    return read_geometry(data, f"geometry {settings.geometry}")


def property_label(row) -> str:
    """The panel's name of the scene property of ``row``."""
    return bpy.types.Scene.bl_rna.properties["xray"].fixed_type.properties[row.prop].name


# --------------------------------------------------------------------------- the scene dict


def auto_tolerance(settings: Settings, matrices: np.ndarray) -> float:
    """A tenth of a detector pixel at the isocentre (mm), as the engine's default."""
    from ..compute.geometry import Geometry
    from ..compute.shapes.nurbs.grid import tolerance_for_geometry

    description = {"type": "circular", "sid": settings.sid, "sdd": settings.sdd} if settings.geometry in TRAJECTORIES else {}
    geometry = Geometry(matrices, tuple(settings.detector), tuple(settings.pixel_size), description=description)
    return float(tolerance_for_geometry(geometry))


def _nurbs_entries(name: str, nets_by_time: list, info: list, times: list, materials: list, priority: int,
                   settings: Settings) -> list:
    """One scene object per spline, of the material name ``materials[index]``."""
    entries = []
    for index, (spec, material) in enumerate(zip(info, materials)):
        keyed = np.stack([nets[index] for nets in nets_by_time])  # (keys, nu, nv, 4)
        keys, key_times = _dedupe_keys(keyed, times)
        entry = {
            "name": part_name(name, index, len(info)),
            "type": "nurbs_surface",
            "material": material,
            "priority": priority,
            "control_points": keys,
            "order": [int(spec["order"][0]), int(spec["order"][1])],
            "cyclic": [bool(spec["cyclic"][0]), bool(spec["cyclic"][1])],
            "knot_mode": [_knot_mode(spec, 0), _knot_mode(spec, 1)],
            "times": [float(t) for t in key_times],
            "time_mode": "clamp",
        }
        if settings.sampling == "BLENDER":
            nu, nv = spec["points"]
            ru, rv = spec["resolution"]
            entry["grid"] = [int(nu * ru), int(nv * rv)]
        else:
            entry["tolerance_mm"] = float(settings.tolerance)
        entries.append(entry)
    return entries


def _knot_mode(spec: dict, axis: int) -> str:
    if spec["endpoint"][axis] and spec["bezier"][axis]:
        return "endpoint+bezier"
    if spec["endpoint"][axis]:
        return "endpoint"
    if spec["bezier"][axis]:
        return "bezier"
    return "uniform"


def _dedupe_keys(keyed: np.ndarray, times: list):
    """Drop keys equal to their predecessor at every point: a static surface keeps one key."""
    if len(keyed) > 1 and all(np.array_equal(keyed[0], k) for k in keyed[1:]):
        return keyed[:1], [times[0]]
    return keyed, list(times)


def build_scene_dict(scene, settings: Settings, objects=None, progress=None) -> Extraction:
    """Sample every included object at every view time; return the scene dict and its views.

    The objects' X-ray settings (include, material, priority) are read at the
    first view's time; the scene's frame is restored afterwards.
    ``progress(done, total)`` is called after each distinct time is sampled.
    """
    settings.check()
    times, view_frames, base_views = view_schedule(scene, settings)
    original = (scene.frame_current, scene.frame_subframe)
    first = float(np.min(times))
    try:
        set_frame(scene, first)
        return _build(scene, settings, objects, times, view_frames, base_views, progress)
    finally:
        set_frame(scene, original[0] + original[1])


def _build(scene, settings: Settings, objects, times, view_frames, base_views, progress=None) -> Extraction:
    view_layer = view_layer_of(scene)
    warnings: list = []
    objects = _objects_to_project(scene, view_layer, objects, warnings)
    camera = _source_camera(scene, settings)
    distinct = sorted(set(float(t) for t in times) | exposure_key_times(settings, times))
    materials = MaterialTable()
    with Sampler(scene, objects, settings.mm_per_unit, view_layer) as sampler:
        info = dict(sampler._splines)
        samples, cameras, centers = _sample_times(sampler, settings, camera, distinct, progress)
    matrices, settings = _view_matrices(scene, settings, camera, times, distinct, cameras, centers, base_views)
    if settings.sampling == "TOLERANCE" and not settings.tolerance > 0:
        settings = settings.replace(tolerance=auto_tolerance(settings, matrices))
    scene_objects, names, mesh_poses = _scene_objects(objects, materials, samples, info, distinct, settings, warnings)
    geometry = _geometry_field(settings, camera, times, matrices, base_views)
    data = _scene_data(scene, settings, materials.specs, scene_objects, geometry)
    return Extraction(
        scene=data, view_frames=view_frames, base_views=base_views, warnings=warnings,
        object_names=names, mesh_poses=mesh_poses,
    )


def _objects_to_project(scene, view_layer, objects, warnings: list) -> list:
    """``objects``, or the included objects of the view layer, less the curves, text and metaballs
    that enclose no volume (flat or without faces); those and the view layer's rendered objects of a
    type without a surface (volumes, point clouds, hair, grease pencil) are named in ``warnings``;
    an error when none is left."""
    unsupported = [] if objects is not None else [
        unsupported_message(ob) for ob in view_layer.objects
        if ob.type in UNSUPPORTED_TYPES and _rendered(ob, view_layer)
    ]
    objects = included_objects(scene, view_layer) if objects is None else list(objects)
    depsgraph = view_layer.depsgraph
    surfaceless = [ob for ob in objects if ob.type in CURVE_TYPES and not encloses_volume(ob, depsgraph)]
    left_out = [no_surface_message(ob) for ob in surfaceless] + unsupported
    warnings += [f"{message}: not projected" for message in left_out]
    objects = [ob for ob in objects if ob not in surfaceless]
    if not objects:
        left_out = "".join(f"; {message}" for message in left_out)
        raise ExtractError(
            f"nothing to project: no visible, renderable object of a projectable type ({SUPPORTED}) "
            f"has X-ray \"Include\" on{left_out}"
        )
    return objects


def _source_camera(scene, settings: Settings):
    """The camera of the "From Camera" geometry, None for the circular one."""
    if settings.geometry != "CAMERA":
        return None
    camera = settings.camera or scene.camera
    if camera is None:
        raise ExtractError("geometry \"From Camera\" needs a camera: set the scene camera or pick one")
    if camera.type != "CAMERA":
        raise ExtractError(f"object {camera.name!r} is not a camera")
    lens_of(camera)  # an orthographic or panoramic camera is refused before anything is sampled
    return camera


def _sample_times(sampler: Sampler, settings: Settings, camera, distinct: list, progress) -> tuple:
    """Per distinct time: the objects' samples, the camera's (world matrix, lens) (if any) and the isocentre (mm)."""
    samples = []
    cameras = []
    centers = []
    for t in distinct:
        samples.append(sampler.sample(t))
        if progress is not None:
            progress(len(samples), len(distinct))
        depsgraph = sampler.view_layer.depsgraph
        if camera is not None:
            cameras.append((sampler.object_matrix(camera, depsgraph), lens_of(camera.evaluated_get(depsgraph))))
        if settings.isocenter is not None and settings.geometry in TRAJECTORIES:
            centers.append(sampler.object_matrix(settings.isocenter, depsgraph)[:3, 3] * settings.mm_per_unit)
        else:
            centers.append(np.zeros(3))
    return samples, cameras, centers


def _view_matrices(scene, settings: Settings, camera, times, distinct: list, cameras: list, centers: list,
                   base_views: int) -> tuple:
    """One projection matrix per view, from the camera or the circular trajectory at the view's time,
    and the settings (from a camera: with the pixel size its lens gives at the SDD)."""
    index_of_time = {t: k for k, t in enumerate(distinct)}
    view_time_index = [index_of_time[float(t)] for t in times]
    if camera is not None:
        matrices, pixel_size = camera_views(scene, settings, [cameras[k] for k in view_time_index])
        return matrices, settings.replace(pixel_size=pixel_size)
    per_set = set_geometry(settings).matrices
    matrices = np.tile(per_set, (len(times) // base_views, 1, 1))
    return about_centers(matrices, np.stack([centers[k] for k in view_time_index])), settings


def _scene_objects(objects: list, materials: MaterialTable, samples: list, info: dict, distinct: list,
                   settings: Settings, warnings: list) -> tuple[list, dict, dict]:
    """The scene file's objects, scene-file name -> Blender name, and the poses of moving meshes.

    The X-ray materials (``addon.object_materials``) go into ``materials``.
    """
    scene_objects = []
    names = {}
    mesh_poses: dict = {}
    for ob in objects:
        priority = object_settings(ob).priority
        if ob.type == "SURFACE":
            nets_by_time = [sample[ob.name][1] for sample in samples]
            spline_materials = part_materials(ob, [spec["material_index"] for spec in info[ob.name]], materials)
            entries = _nurbs_entries(ob.name, nets_by_time, info[ob.name], distinct, list(spline_materials), priority,
                                     settings)
        elif is_volume(ob):
            entries = [_volume_entry(ob, materials, priority, samples, distinct, settings.mm_per_unit, warnings)]
        else:
            entries = _mesh_entries(ob, materials, priority, samples, distinct, mesh_poses, warnings)
        for entry in entries:
            names[entry["name"]] = ob.name
        scene_objects += entries
    return scene_objects, names, mesh_poses


def _mesh_entries(ob, materials: MaterialTable, priority: int, samples: list, distinct: list, mesh_poses: dict,
                  warnings: list) -> list:
    """The mesh at the first time, one scene object per X-ray material of its faces; a moving mesh
    also adds its poses to ``mesh_poses`` and a warning."""
    vertices, triangles, slots = samples[0][ob.name][1:]
    parts = split_by_material(ob, vertices, triangles, part_materials(ob, slots, materials))
    moves = _mesh_moves(ob, vertices, triangles, samples, distinct)
    if moves:
        warnings.append(
            f"mesh {ob.name!r} moves or deforms between the view times: renders pose it at each view's "
            f"time, but an exported scene file holds it at frame {distinct[0]:g} only (scene files have static meshes)"
        )
    entries = []
    for material, used, part_triangles in parts:
        name = part_name(ob.name, material, len(parts))
        if moves:
            for t, sample in zip(distinct, samples):
                mesh_poses.setdefault(t, {})[name] = sample[ob.name][1] if used is None else sample[ob.name][1][used]
        entries.append({
            "name": name,
            "type": "mesh",
            "material": material,
            "priority": priority,
            "vertices": vertices if used is None else vertices[used],
            "triangles": part_triangles,
        })
    return entries


def _volume_entry(ob, materials: MaterialTable, priority: int, samples: list, distinct: list, mm_per_unit: float,
                  warnings: list) -> dict:
    """The ``"volume"`` object of an Empty: its file, unit and materials, its world matrix (at the
    first time: volumes are static) as the ``transform`` of local mm to world mm."""
    s = object_settings(ob)
    matrix = samples[0][ob.name][1]
    if any(not np.array_equal(sample[ob.name][1], matrix) for sample in samples[1:]):
        warnings.append(f"volume {ob.name!r} moves between the view times: it is projected where it is at "
                        f"frame {distinct[0]:g} (volumes are static)")
    transform = matrix.copy()
    transform[:3, 3] *= mm_per_unit  # the voxels' mm are local lengths: only the placement is in Blender units
    entry = {"name": ob.name, "type": "volume", "values": resolved_path(s.volume_file), "unit": s.volume_unit,
             "priority": priority, "transform": transform.tolist()}
    names = [materials.add(name, spec, f"object {ob.name!r}") for name, spec in volume_materials(ob)]
    entry["material"] = names[0]
    if len(names) > 1:
        entry["air"] = names[1]
    if file_kind(Path(entry["values"])) == "npy":  # NIfTI and DICOM files carry their own affine
        entry["spacing"] = list(s.volume_voxel_size)
    return entry


def volume_materials(ob) -> list:
    """(name, spec) of a volume Empty's materials, its ``material`` first: for "mu" values its X-ray
    material (which they scale as across energies); for HU water (HU 0) and, with *Air at HU -1000*,
    air (HU -1000), which define the unit."""
    s = object_settings(ob)
    if s.volume_unit == "mu":
        return [material_entry(s, "object", ob.name)]
    water = ("water", material_presets.PRESET_BY_ID["WATER"].spec())
    return [water, ("air", {"database": "air"})] if s.volume_air else [water]


def _mesh_moves(ob, vertices, triangles, samples: list, distinct: list) -> bool:
    """Whether the mesh's vertices change after the first time; an error when its topology does."""
    moving = False
    for t, sample in zip(distinct[1:], samples[1:]):
        other, other_triangles = sample[ob.name][1], sample[ob.name][2]
        if other.shape != vertices.shape or not np.array_equal(other_triangles, triangles):
            raise ExtractError(
                f"mesh {ob.name!r} changes its topology between frames {distinct[0]:g} and {t:g} "
                "(a modifier adds or removes faces); the projector needs a fixed mesh"
            )
        if not np.array_equal(other, vertices):
            moving = True
    return moving


def _geometry_field(settings: Settings, camera, times, matrices: np.ndarray, base_views: int) -> dict:
    """The scene file's ``geometry``: the circular trajectory where it describes the views, else the matrices
    (with the gantry angle of each view when they come from the circular trajectory)."""
    turns_about_origin = settings.isocenter is None or settings.geometry in FILE_GEOMETRIES
    if camera is None and turns_about_origin and settings.time_mode != "EVERY_FRAME":
        # the same matrices, but the file keeps the trajectory or file (and the angles in the metadata)
        geometry = type_fields(settings)
    else:
        geometry = {"type": "matrices", "matrices": matrices.tolist()}
        angles = None if camera is not None else set_geometry(settings).angles
        if angles is not None:
            geometry["angles"] = np.tile(angles, len(times) // base_views).tolist()
    geometry.update(
        detector=[int(settings.detector[0]), int(settings.detector[1])],
        pixel_size=[float(settings.pixel_size[0]), float(settings.pixel_size[1])],
        times=[float(t) for t in times],
        **exposure_fields(settings),
    )
    return geometry


def exposure_key_times(settings: Settings, times) -> set:
    """The times, besides the views', at which the objects are sampled for motion blur: the exposure's
    ends and the engine's sub-frame times (with automatic samples, those of ``EXPOSURE_KEYS``), so
    the surfaces' time keys hold their poses over the exposure (between keys the engine interpolates)."""
    if not settings.exposure_time > 0:
        return set()
    from ..compute.geometry import exposure_offsets

    count = EXPOSURE_KEYS if settings.exposure_auto_samples else int(settings.exposure_samples)
    # exposure_offsets reads only these two of a Geometry: the engine's sub-frame rule, not a copy
    offsets = exposure_offsets(SimpleNamespace(exposure_time=settings.exposure_time, exposure_samples=count))
    offsets = np.concatenate([offsets, [-settings.exposure_time / 2, settings.exposure_time / 2]])
    return {float(t + offset) for t in set(float(t) for t in times) for offset in offsets}


def exposure_fields(settings: Settings) -> dict:
    """Motion blur within a view: the exposure in frames (scene time) and, unless automatic, its sub-frames."""
    if not settings.exposure_time > 0:
        return {}
    fields = {"exposure_time": float(settings.exposure_time)}
    if not settings.exposure_auto_samples:
        fields["exposure_samples"] = int(settings.exposure_samples)
    return fields


def _scene_data(scene, settings: Settings, materials: dict, scene_objects: list, geometry: dict) -> dict:
    """The scene dict: format, materials, objects, geometry, i0, the imaging fields and the Blender metadata."""
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "materials": materials,
        "objects": scene_objects,
        "geometry": geometry,
        "i0": float(settings.i0),
        # the CSV path is made absolute so the dict loads from any working folder
        **imaging.scene_fields(settings, resolve=resolved_path),
        "blender": {
            "scene": scene.name,
            "file": bpy.data.filepath,
            "time_unit": "frame",
            "fps": scene.render.fps / scene.render.fps_base,
            "time_mode": settings.time_mode,
            "geometry": settings.geometry,
            "mm_per_unit": settings.mm_per_unit,
        },
    }
