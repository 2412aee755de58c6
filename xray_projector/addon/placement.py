"""Where the objects lie relative to the source and the detector: Fit to Objects, and the checks
a render makes before anything is tessellated.

**Checks** (``check_placement``) read the scene dict's points, cheap next to tessellation: a
mesh's vertices (with its triangles: exact, through the engine's own
``compute.geometry.find_object_behind_the_source``) and a NURBS surface's control points, whose
convex hull holds the surface. An object reaching behind the source is refused naming the view
and the control to change. An object whose hull projects wholly off the detector, or lies wholly
behind the source (the projector culls it), is reported in a warning naming the views; when no
object reaches the detector in any view, an error (the images would be blank). A surface whose
control points straddle the source plane is left to the engine's exact check after tessellation.

**Fit to Objects** (``fit_geometry``) sets SID, SDD and the pixel size of the circular geometry
from the included objects' evaluated bounding boxes over the render's frames, relative to the
isocenter (an Empty is added at the boxes' centre when no Isocenter object is set and the
objects lie off the world origin). It keeps the detector's pixel count (what the user chose for
resolution and cost) and the SDD/SID ratio, puts the source ``SOURCE_DISTANCE`` times the larger
of the objects' radius about the rotation axis and their half-height away (the nearest point then
lies at least 3 radii in front of it), and scales the pixel size so the objects fill the detector at every angle of any arc, with
``MARGIN`` left free: the physical detector grows with the objects, which a fixed pixel size
could not give for objects larger than the detector (Blender's 2 m default cube).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import bpy
import numpy as np

from ..compute.errors import SceneError
from ..compute.geometry import find_object_behind_the_source
from .errors import SettingsError
from .extract import blend_path, included_objects, is_volume, view_layer_of, view_schedule
from .settings import FILE_GEOMETRIES, TRAJECTORIES, object_settings, scene_settings
from .timeline import set_frame

MARGIN = 0.1  # of the detector's half-size left free around the fitted objects
SOURCE_DISTANCE = 4.0  # SID in radii of the objects about the rotation axis
DEFAULT_MAGNIFICATION = 1.5  # SDD / SID when the settings give none above 1 (the defaults' 1200 / 800)
FIT_TIMES = 64  # at most this many of the render's view times are sampled for the boxes
ISOCENTER_NAME = "X-ray Isocenter"
FIT_HINT = "or use Fit to Objects (Geometry panel)"


class PlacementError(SceneError):
    """An object lies where the projector cannot image it; the message names the object and the fix."""


# --------------------------------------------------------------------------- checks


@dataclass
class Hull:
    """An object's points per time (mm): a mesh's vertices with its triangles, or the control points
    of a NURBS surface (``triangles`` None). ``times`` None: static."""

    name: str
    points: list  # (n, 3) arrays, one per entry of ``times``
    times: list | None
    triangles: np.ndarray | None = None

    @property
    def is_static(self) -> bool:
        return self.times is None

    def at(self, time: float) -> np.ndarray:
        return self.points[0] if self.times is None else self.points[self.times.index(float(time))]

    def bounds(self) -> np.ndarray:
        every = np.concatenate(self.points)
        return np.stack([every.min(axis=0), every.max(axis=0)])

    def mesh_at(self, time: float):
        """What ``find_object_behind_the_source`` reads (meshes only)."""
        return self.at(time), self.triangles


def hulls_of(extraction) -> list:
    """One ``Hull`` per mesh and NURBS object of an ``extract.Extraction``, named by its Blender object
    (volumes: ``volume_hulls``, once their files are read)."""
    hulls = []
    for entry in extraction.scene["objects"]:
        name = extraction.object_names.get(entry["name"], entry["name"])
        if entry["type"] == "volume":
            continue
        if entry["type"] == "mesh":
            poses = {t: pose[entry["name"]] for t, pose in extraction.mesh_poses.items() if entry["name"] in pose}
            points, times = ([np.asarray(entry["vertices"])], None) if not poses else (list(poses.values()), list(poses))
            hulls.append(Hull(name, points, times, np.asarray(entry["triangles"])))
        else:
            keys = np.asarray(entry["control_points"])[..., :3].reshape(len(entry["times"]), -1, 3)
            hulls.append(Hull(name, list(keys), None if len(keys) == 1 else [float(t) for t in entry["times"]]))
    return hulls


def has_volumes(extraction) -> bool:
    return any(entry["type"] == "volume" for entry in extraction.scene["objects"])


def volume_hulls(scene, extraction) -> list:
    """The box of each voxel volume of the loaded ``scene`` as a ``Hull`` (a volume's box needs its
    file's shape and affine, which only ``load_scene`` reads)."""
    from ..compute.shapes.volume import VolumeObject

    return [Hull(extraction.object_names.get(obj.name, obj.name), [obj.mesh_at(0.0)[0]], None, obj.mesh_at(0.0)[1])
            for obj in scene.objects if isinstance(obj, VolumeObject)]


def _view_label(geometry, view: int, settings) -> str:
    if settings.geometry == "CAMERA":  # the camera's views are frames (F12: the current one)
        return f"frame {float(geometry.times[view]):g} of camera {_camera_name(settings)!r}"
    if geometry.angles is None:
        return f"view {view}"
    return f"view {view} (angle {float(geometry.angles[view]):g}°)"


def _camera_name(settings) -> str:
    return getattr(settings.camera, "name", "the scene camera")


def _behind_message(hull: Hull, geometry, view: int, settings) -> str:
    matrix = geometry.matrices[view]
    depth = hull.at(float(geometry.times[view])) @ matrix[2, :3] + matrix[2, 3]
    if settings.geometry in TRAJECTORIES:
        needed = settings.sid - float(depth.min())  # the circular matrices' w is the depth in mm
        fix = f"increase SID above {needed:.4g} mm (SDD with it) {FIT_HINT}"
    elif settings.geometry in FILE_GEOMETRIES:
        fix = "the geometry file places the source: move the object away from it"
    else:
        fix = (f"the camera is the X-ray source: move camera {_camera_name(settings)!r} back (Object > Transform "
               "> Location) or the object wholly in front of it")
    return f"object {hull.name!r} reaches behind the source at {_view_label(geometry, view, settings)}: {fix}"


def _nothing_seen_message(names: str, settings) -> str:
    if settings.geometry == "CAMERA":
        fix = (f"point camera {_camera_name(settings)!r} at them (Object > Transform > Location, Rotation) or widen "
               "its view (Camera > Lens > Focal Length: shorter)")
    else:
        fix = f"move them into the field of view, enlarge the detector (Width, Height, Pixel Size) {FIT_HINT}"
    return f"nothing reaches the detector: {names} lie(s) off it or behind the source in every view; {fix}"


def _misses_detector(points: np.ndarray, matrix: np.ndarray, detector) -> bool:
    """Whether the hull of ``points`` is wholly behind the source (the projector culls it) or projects wholly
    off the detector; False when undecided here (some points behind, some in front)."""
    h = points @ matrix[:, :3].T + matrix[:, 3]
    if (h[:, 2] <= 0).all():
        return True
    if not (h[:, 2] > 0).all():
        return False
    u, v = h[:, 0] / h[:, 2], h[:, 1] / h[:, 2]
    width, height = detector
    return bool(u.max() < -0.5 or u.min() > width - 0.5 or v.max() < -0.5 or v.min() > height - 0.5)


def check_placement(hulls: list, geometry, settings, blank_allowed: bool = False) -> list:
    """Raise ``PlacementError`` for a mesh reaching behind the source or, unless ``blank_allowed``, nothing on
    the detector at all; return warnings for objects off the detector (or wholly behind the source) in some
    views, and with ``blank_allowed`` for an image of nothing (the render engine: a frame of an animation
    whose objects have left the camera's view is air, not a failed render)."""
    meshes = [hull for hull in hulls if hull.triangles is not None]
    found = find_object_behind_the_source(meshes, geometry) if meshes else None
    if found is not None:
        raise PlacementError(_behind_message(meshes[found[0]], geometry, found[1], settings))
    off: dict = {hull.name: [] for hull in hulls}
    for view, matrix in enumerate(geometry.matrices):
        for hull in hulls:
            if _misses_detector(hull.at(float(geometry.times[view])), matrix, geometry.detector):
                off[hull.name].append(view)
    views = len(geometry.matrices)
    if all(len(missed) == views for missed in off.values()):
        message = _nothing_seen_message(", ".join(repr(name) for name in off), settings)
        if not blank_allowed:
            raise PlacementError(message)
        return [f"{message}; the image shows air only"]
    return [f"object {name!r} lies off the detector or behind the source in {len(missed)} of {views} views "
            f"(first: {_view_label(geometry, missed[0], settings)}); it is missing from those images"
            for name, missed in off.items() if missed]


# --------------------------------------------------------------------------- Fit to Objects


def _sample_times(scene, settings) -> list:
    times = sorted(set(float(t) for t in view_schedule(scene, settings)[0]))
    if len(times) <= FIT_TIMES:
        return times
    return [times[round(k)] for k in np.linspace(0, len(times) - 1, FIT_TIMES)]


def _corners_and_centers(scene, settings, objects) -> tuple:
    """World box corners of ``objects`` (mm, (n, 3)) and the isocenter at each corner's time."""
    view_layer = view_layer_of(scene)
    original = (scene.frame_current, scene.frame_subframe)
    corners, centers = [], []
    local_boxes = {ob.name: _volume_corners(ob, settings.mm_per_unit) for ob in objects if is_volume(ob)}
    try:
        for time in _sample_times(scene, settings):
            set_frame(scene, time)
            depsgraph = view_layer.depsgraph
            center = np.zeros(3)
            if settings.isocenter is not None:
                center = np.array(settings.isocenter.evaluated_get(depsgraph).matrix_world.translation)
            for ob in objects:
                evaluated = ob.evaluated_get(depsgraph)
                world = np.array(evaluated.matrix_world)
                box = local_boxes.get(ob.name)
                if box is None:
                    box = np.array([tuple(c) for c in evaluated.bound_box])
                corners.append(box @ world[:3, :3].T + world[:3, 3])
                centers.append(np.broadcast_to(center, (8, 3)))
    finally:
        set_frame(scene, original[0] + original[1])
    mm = settings.mm_per_unit
    return np.concatenate(corners) * mm, np.concatenate(centers) * mm


def _volume_corners(ob, mm_per_unit: float) -> np.ndarray:
    """A volume Empty's voxel box in its local frame (Blender units; its own cube is only a handle):
    the file's voxels placed by its own affine or, for a .npy array, by the *Voxel Size*."""
    from ..compute.shapes.volume import read_volume_file, voxel_box

    s = object_settings(ob)
    values, affine = read_volume_file(blend_path(s.volume_file), f"object {ob.name!r}: field 'values'")
    if affine is None:
        affine = np.diag([*s.volume_voxel_size, 1.0])
    corners = voxel_box(values.shape)[0]
    return (corners @ affine[:3, :3].T + affine[:3, 3]) / mm_per_unit


def _round_up(value: float) -> float:
    """``value`` rounded up to three significant digits (readable in the panel, never smaller)."""
    step = 10.0 ** (math.floor(math.log10(value)) - 2)
    return float(f"{math.ceil(value / step - 1e-9) * step:.3g}")


def fitted_values(relative: np.ndarray, settings) -> dict:
    """SID, SDD and pixel size (mm) that image points ``relative`` to the isocenter (mm) whole at every
    angle about the z axis (see the module docstring)."""
    radius = float(np.hypot(relative[:, 0], relative[:, 1]).max())
    height = float(np.abs(relative[:, 2]).max())
    radius = max(radius, 1e-6)
    magnification = settings.sdd / settings.sid if settings.sdd > settings.sid else DEFAULT_MAGNIFICATION
    # from the larger of radius and half-height: a tall thin object keeps a moderate cone angle too
    sid = _round_up(SOURCE_DISTANCE * max(radius, height))
    sdd = _round_up(magnification * sid)
    half_u = sdd * radius / math.sqrt(sid**2 - radius**2)  # the tangent from the source to the radius
    half_v = sdd * height / (sid - radius)  # the top at the nearest depth
    (width, height_px), (du, dv) = settings.detector, settings.pixel_size
    free_u = width / 2.0 - abs(settings.principal_point[0])
    free_v = height_px / 2.0 - abs(settings.principal_point[1])
    if min(free_u, free_v) < 1.0:
        raise SettingsError(f"Fit to Objects: the Principal Point Offset {tuple(settings.principal_point)} leaves "
                            "no detector on one side of the central ray; reduce it")
    scale = max(half_u / (free_u * du), half_v / (free_v * dv)) / (1.0 - MARGIN)
    return {"sid": sid, "sdd": sdd, "pixel_size": (_round_up(du * scale), _round_up(dv * scale))}


def _isocenter_for(scene, settings, corners: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """The isocenter per corner; an Empty at the boxes' centre replaces the world origin when the objects
    lie off it by more than a tenth of their size."""
    if settings.isocenter is not None:
        return centers
    low, high = corners.min(axis=0), corners.max(axis=0)
    middle = (low + high) / 2.0
    if np.linalg.norm(middle) <= 0.1 * np.linalg.norm(high - low):
        return centers
    empty = bpy.data.objects.get(ISOCENTER_NAME)
    if empty is None or empty.type != "EMPTY":
        empty = bpy.data.objects.new(ISOCENTER_NAME, None)
        scene.collection.objects.link(empty)
    empty.location = tuple(middle / settings.mm_per_unit)
    scene.xray.isocenter = empty
    return np.broadcast_to(middle, corners.shape)


def fit_geometry(scene, user: bool = True) -> str:
    """Fit the circular geometry to the included objects; returns the report. ``user``: the fit was asked
    for (the geometry counts as set); False: the automatic fit of a render, repeated while nothing is set."""
    settings = scene_settings(scene)
    if settings.geometry != "CIRCULAR":
        raise SettingsError("Fit to Objects places the Circular geometry; with From Camera move the camera instead")
    objects = included_objects(scene)
    if not objects:
        raise SettingsError("Fit to Objects: no visible, renderable NURBS surface or mesh object has X-ray "
                            "\"Include\" on")
    corners, centers = _corners_and_centers(scene, settings, objects)
    centers = _isocenter_for(scene, settings, corners, centers)
    values = fitted_values(corners - centers, settings)
    props = scene.xray
    props.sid, props.sdd, props.pixel_size = values["sid"], values["sdd"], values["pixel_size"]
    props.geometry_set_by_user = user
    du, dv = values["pixel_size"]
    return (f"X-ray: geometry fitted to {len(objects)} object(s): SID {values['sid']:g} mm, SDD {values['sdd']:g} mm, "
            f"pixel size {du:g} x {dv:g} mm")


def auto_fit(scene) -> str | None:
    """Before a render: fit the geometry when the user never set it (``geometry_set_by_user``)."""
    props = getattr(scene, "xray", None)
    if props is None or props.geometry_set_by_user or props.geometry != "CIRCULAR" or not included_objects(scene):
        return None  # nothing to fit: the render reports what is missing
    return fit_geometry(scene, user=False)
