"""Scene file -> Blender objects (the reverse of ``api.export_scene``).

NURBS objects given by knot modes become NURBS surface objects (explicit
knot vectors have no Blender equivalent and are refused); keyed control nets
become keyframes on the control points (a Cycles modifier repeats a
``"time_mode": "cyclic"`` surface with its period). Meshes become mesh
objects; volumes Empties with an X-ray Volume File (``_volume_empty``; HU volumes take the add-on's
water and air). Materials become the objects' own X-ray materials (*Object Material* on): the add-on's
presets (``{"database", "density"}``) as presets, ``{"mu"}`` materials as custom ones with the file's
names; the
geometry becomes the scene's X-ray settings, and the imaging fields (spectrum, detector, noise,
rays per pixel, focal spot) its imaging settings; a field the panel cannot
hold is left out with a warning (logged, and added to ``warnings``). Scene-file times map to frames
by ``frame = frame_offset + time * time_scale`` (default: seconds at the
scene's frame rate, time 0 at frame 1).

Between keys Blender's animation curves interpolate differently from the
engine's cubic B-spline in time, so a sweep rendered from the .blend matches
the scene file at the keyed times only.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from ..compute.errors import SceneError
from ..compute.shapes.nurbs.surface import KNOT_MODES
from ..compute.shapes.volume import file_kind
from . import imaging, material_presets, setting_table

log = logging.getLogger(__name__)


def _load(path_or_dict, base_dir=None) -> tuple[dict, Path, object]:
    """The scene's JSON object, the folder of its data files and the engine's ``Scene`` of it, once the
    engine has read and checked it (``compute.load_scene``: its one-line message for a missing,
    malformed or refused file, before any object is created)."""
    import json

    from ..compute.loading import load_scene

    loaded = load_scene(path_or_dict, base_dir, allow_outside_paths=True)
    if isinstance(path_or_dict, dict):
        return path_or_dict, Path(base_dir) if base_dir else Path.cwd(), loaded
    path = Path(path_or_dict)
    return json.loads(path.read_text(encoding="utf-8")), path.parent, loaded


def _array(value, base: Path) -> np.ndarray:
    if isinstance(value, str):
        return np.load(base / value, allow_pickle=False)
    return np.asarray(value, dtype=np.float64)


def _surface_data(name: str, nu: int, nv: int):
    """A NURBS surface datablock with one nu x nv spline (made by extruding a row, as in the UI)."""
    data = bpy.data.curves.new(name, "SURFACE")
    spline = data.splines.new("NURBS")
    spline.points.add(nu - 1)
    ob = bpy.data.objects.new(name, data)
    return ob, data


def _grow_rows(ob, nv: int, view_layer):
    """Extrude the single row of ``ob`` to ``nv`` rows (Blender's Python API cannot size a surface)."""
    if nv == 1:
        return
    previous = view_layer.objects.active
    view_layer.objects.active = ob
    ob.select_set(True)
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        bpy.ops.curve.select_all(action="SELECT")
        for _ in range(nv - 1):
            bpy.ops.curve.extrude()
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
        ob.select_set(False)
        view_layer.objects.active = previous


def _panel_material(name: str, spec) -> dict:
    """The object properties that give the file's material ``name``: a preset (the add-on's own
    ``{"database", "density"}`` specs) or a custom μ; an error for other specs."""
    preset = material_presets.preset_of(spec) if isinstance(spec, dict) else None
    if preset is not None:
        identifier, density = preset
        return {"material": identifier, "use_density_override": density is not None, "density": density or 1.0}
    if isinstance(spec, dict) and set(spec) <= {"mu", "note"} and "mu" in spec:
        return {"material": material_presets.CUSTOM, "custom_mu": float(spec["mu"]), "custom_name": name}
    raise SceneError(
        f"material {name!r}: only {{'mu': ...}} materials and the add-on's presets ({{'database': ..., 'density': ...}} "
        f"of {', '.join(sorted({p.database for p in material_presets.PRESETS}))}) can be imported, found {spec!r}"
    )


def _settings_material(ob, values: dict):
    props = getattr(ob, "xray", None)
    if props is None:
        return
    for name, value in values.items():
        setattr(props, name, value)
    props.use_object_material = True  # the file's material is the object's own


def import_scene(path_or_dict, scene=None, *, base_dir=None, time_scale=None, frame_offset=1.0,
                 collection=None, set_geometry=True, set_imaging=True, warnings=None) -> list:
    """Create the file's objects in ``scene`` (default: the context scene); return them.

    ``warnings``, a list, receives one message per imaging field that was not carried over.
    """
    scene = scene or bpy.context.scene
    data, base, loaded = _load(path_or_dict, base_dir)
    mm = scene.unit_settings.scale_length * 1000.0
    fps = scene.render.fps / scene.render.fps_base
    scale = float(fps if time_scale is None else time_scale)
    collection = collection or scene.collection
    view_layer = scene.view_layers[0] if bpy.context.scene != scene else bpy.context.view_layer
    # every material's panel form first, so that a file the panel cannot hold creates no object
    materials = {name: _panel_material(name, spec) for name, spec in data.get("materials", {}).items()}
    created = []
    for index, obj in enumerate(data.get("objects", [])):
        name = obj.get("name", f"objects[{index}]")
        kind = obj.get("type", "mesh")
        material = obj.get("material")
        if material not in materials:
            raise SceneError(f"object {name!r}: material {material!r} is not in the file's materials")
        if kind == "mesh":
            vertices = _array(obj["vertices"], base) / mm
            triangles = _array(obj["triangles"], base).astype(np.int64)
            mesh = bpy.data.meshes.new(name)
            mesh.from_pydata(vertices.tolist(), [], triangles.tolist())
            mesh.update()
            ob = bpy.data.objects.new(name, mesh)
            collection.objects.link(ob)
        elif kind == "nurbs_surface":
            ob = _nurbs_object(obj, name, base, mm, scale, frame_offset, collection, view_layer)
        elif kind == "volume":
            ob = _volume_empty(obj, loaded.objects[index], name, base, mm, collection)
        else:
            raise SceneError(f"object {name!r}: unknown type {kind!r}")
        _settings_material(ob, materials[material])
        if getattr(ob, "xray", None) is not None:
            ob.xray.priority = int(obj.get("priority", 0))
        created.append(ob)
    if set_geometry and getattr(scene, "xray", None) is not None and "geometry" in data:
        _set_geometry(scene, data["geometry"], scale, frame_offset, base)
        scene.xray.i0 = float(data.get("i0", 1.0))
    if set_imaging and getattr(scene, "xray", None) is not None:
        for message in _set_imaging(scene.xray, data, base):
            log.warning("%s", message)
            if warnings is not None:
                warnings.append(message)
    return created


def _set_imaging(props, data: dict, base: Path) -> list:
    """Set the imaging properties from the file's imaging fields; return the warnings."""
    values, notes = imaging.imaging_settings(data, base)
    for name in imaging.IMAGING_SETTINGS:
        props.property_unset(name)  # what the file does not set is the default, as on export
    for name, value in values.items():
        setting_table.write(props, setting_table.SCENE_ROWS[name], value)  # degrees -> radians
    return notes


def _volume_empty(obj, volume, name, base, mm, collection):
    """An Empty placing ``volume`` (the engine's ``VolumeObject`` of ``obj``), as ``addon.extract`` reads
    one back: a NIfTI or DICOM file keeps its own affine and the Empty is the ``transform``; a .npy
    array's voxel axes become the Empty's axes, their lengths its *Voxel Size*."""
    path = (base / obj["values"]).absolute()
    is_npy = file_kind(path) == "npy"
    if not is_npy and ("affine" in obj or "spacing" in obj):
        raise SceneError(f"object {name!r}: a NIfTI or DICOM volume placed by 'affine' or 'spacing' instead of its "
                         "file's own affine cannot be an Empty (which moves the file's affine); give 'transform'")
    voxel_size = np.linalg.norm(volume.affine[:3, :3], axis=0)
    matrix = volume.affine @ np.diag([*(1.0 / voxel_size), 1.0]) if is_npy \
        else np.array(obj.get("transform", np.eye(4)), dtype=np.float64)
    gram = matrix[:3, :3].T @ matrix[:3, :3]
    if not np.allclose(gram, np.diag(np.diag(gram)), atol=1e-5 * np.abs(gram).max()):  # Blender keeps float32
        raise SceneError(f"object {name!r}: the volume's placement is sheared, which an Empty's location, "
                         "rotation and scale cannot hold")
    ob = bpy.data.objects.new(name, None)
    ob.empty_display_type = "CUBE"
    collection.objects.link(ob)
    world = matrix.copy()
    world[:3, 3] /= mm
    ob.matrix_world = Matrix(world.tolist())
    ob.xray.volume_file = str(path)
    ob.xray.volume_unit = volume.unit
    ob.xray.volume_air = volume.air is not None
    if is_npy:
        ob.xray.volume_voxel_size = voxel_size.tolist()
    return ob


def _nurbs_object(obj, name, base, mm, scale, frame_offset, collection, view_layer):
    if "knots_u" in obj or "knots_v" in obj:
        raise SceneError(f"object {name!r}: explicit knot vectors cannot be represented in Blender")
    cp = _array(obj["control_points"], base)
    if cp.ndim == 3:
        cp = cp[None]
    keys, nu, nv = cp.shape[:3]
    if cp.shape[3] == 3:
        cp = np.concatenate([cp, np.ones(cp.shape[:3] + (1,))], axis=3)
    order = obj["order"]
    modes = obj.get("knot_mode", ["uniform", "uniform"])
    if isinstance(modes, str):
        modes = [modes, modes]
    cyclic = obj.get("cyclic", [False, False])
    ob, data = _surface_data(name, nu, nv)
    collection.objects.link(ob)
    _grow_rows(ob, nv, view_layer)
    spline = ob.data.splines[0]
    if (spline.point_count_u, spline.point_count_v) != (nu, nv):
        raise SceneError(f"object {name!r}: could not build a {nu} x {nv} surface in Blender")
    (eu, bu), (ev, bv) = KNOT_MODES[(modes[0] or "uniform").lower()], KNOT_MODES[(modes[1] or "uniform").lower()]
    spline.use_endpoint_u, spline.use_bezier_u, spline.use_cyclic_u = eu, bu, bool(cyclic[0])
    spline.use_endpoint_v, spline.use_bezier_v, spline.use_cyclic_v = ev, bv, bool(cyclic[1])
    spline.order_u, spline.order_v = int(order[0]), int(order[1])
    if obj.get("grid"):
        spline.resolution_u = max(1, math.ceil(obj["grid"][0] / nu))
        spline.resolution_v = max(1, math.ceil(obj["grid"][1] / nv))
    else:
        spline.resolution_u = spline.resolution_v = 4  # display only; renders use the tolerance
    spline.use_smooth = True

    def blender_points(net):
        # Blender's point index is v * nu + u; co is (x, y, z, w) with Cartesian x, y, z
        flat = np.transpose(net, (1, 0, 2)).reshape(-1, 4).copy()
        flat[:, :3] /= mm
        return flat

    spline.points.foreach_set("co", blender_points(cp[0]).ravel())
    if keys > 1:
        times = [float(t) for t in obj["times"]]
        frames = [frame_offset + t * scale for t in times]
        nets = list(cp)
        cyclic_time = obj.get("time_mode", "clamp") == "cyclic"
        if cyclic_time:
            period = obj.get("period")
            if period is None:
                period = (times[-1] - times[0]) * keys / (keys - 1)
            frames.append(frame_offset + (times[0] + float(period)) * scale)
            nets.append(cp[0])
        _keyframe_points(data, spline, [blender_points(n) for n in nets], frames, cyclic_time)
    data.update_tag()
    return ob


def _keyframe_points(data, spline, nets, frames, cyclic):
    """Keyframes on every control point's co (one F-curve per point and component)."""
    count = len(spline.points)
    for p in range(count):
        spline.points[p].keyframe_insert("co", frame=frames[0])
    action = data.animation_data.action
    curves = {}
    for fc in action_fcurves(action, data):
        if fc.data_path.startswith("splines[0].points["):
            point = int(fc.data_path.split("points[")[1].split("]")[0])
            curves[(point, fc.array_index)] = fc
    for (point, component), fc in curves.items():
        values = [net[point, component] for net in nets]
        fc.keyframe_points.add(len(frames) - 1)
        for k, (frame, value) in enumerate(zip(frames, values)):
            kp = fc.keyframe_points[k]
            kp.co = (frame, float(value))
            kp.interpolation = "BEZIER"
        for kp in fc.keyframe_points:
            kp.handle_left_type = kp.handle_right_type = "AUTO_CLAMPED"
        if cyclic:
            fc.modifiers.new("CYCLES")
        fc.update()


def _type_settings(geometry: dict, base: Path) -> dict:
    """The settings of a geometry type's own fields (the table's ``geometry`` rows), files found beside
    the scene file; each row's setting is that of the field it writes."""
    values = {"geometry": geometry["type"].upper()}
    if values["geometry"] == "HELICAL":
        values["helical_feed"] = "TABLE_FEED" if "table_feed" in geometry else "PITCH"
    for row in setting_table.GEOMETRY_TYPE_ROWS:
        key = setting_table.geometry_key(row)
        if key in geometry and values["geometry"] in row.types:
            value = geometry[key]
            if row.kind == "path" and not isinstance(value, str):
                raise SceneError(f"geometry.{key}: the panel takes a file, not inline values; save them as a .npy "
                                 "file beside the scene")
            values[row.name] = str((base / value).absolute()) if row.kind == "path" else value
    return values


def action_fcurves(action, data) -> list:
    """The F-curves of ``action`` animating ``data`` (Blender 5.0 keeps them in the slot's channel bag)."""
    fcurves = getattr(action, "fcurves", None)
    if fcurves is not None:
        return list(fcurves)
    from bpy_extras.anim_utils import action_get_channelbag_for_slot  # Blender 5.0+

    bag = action_get_channelbag_for_slot(action, data.animation_data.action_slot)
    return list(bag.fcurves) if bag is not None else []


def _set_geometry(scene, geometry: dict, scale: float, frame_offset: float, base: Path):
    props = scene.xray
    values = {"detector": geometry["detector"], "pixel_size": geometry["pixel_size"]}
    if geometry.get("type") in ("circular", "helical"):
        values.update(
            sid=geometry["sid"],
            sdd=geometry["sdd"],
            views=int(geometry.get("views", 1)),
            arc=geometry.get("arc", 360.0),
            start_angle=geometry.get("start_angle", 0.0),
            principal_point=geometry.get("principal_point_offset", (0.0, 0.0)),
        )
    if geometry.get("type") in ("circular", "helical", "cone_vec", "rtk"):
        values.update(_type_settings(geometry, base))
    if float(geometry.get("exposure_time", 0.0)) > 0:
        values.update(exposure_time=float(geometry["exposure_time"]) * scale,
                      exposure_auto_samples="exposure_samples" not in geometry)
        if "exposure_samples" in geometry:
            values["exposure_samples"] = int(geometry["exposure_samples"])
    for name, value in values.items():
        setting_table.write(props, setting_table.SCENE_ROWS[name], value)  # degrees -> radians
    times = geometry.get("times")
    if times and len(set(times)) > 1:
        frames = [frame_offset + float(t) * scale for t in times]
        props.time_mode = "SWEEP"
        props.use_frame_range = True
        props.frame_start = frames[0]
        props.frame_end = frames[-1]
        scene.frame_start = int(math.floor(frames[0]))
        scene.frame_end = int(math.ceil(frames[-1]))
    else:
        props.time_mode = "CURRENT"
        frame = frame_offset + float(times[0] if times else 0.0) * scale
        scene.frame_set(int(math.floor(frame)), subframe=frame - math.floor(frame))
