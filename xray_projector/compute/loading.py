"""Reading scene files (docs/scene-format.md): ``load_scene`` turns a scene file (or the same
structure as a dict) into a ``Scene``: materials, closed and outward-oriented objects, and the
geometry of every view. Every check happens while reading, once, so later stages can trust
their input; each message names the field or object at fault.

Objects are read by the reader registered for their ``"type"`` (``OBJECT_READERS``); this
module sits above the scene model, the shapes and the physics it reads into.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np

from .checks import DataFolder, Field, Fields, FieldSet, finite_number, numeric_array, rows, shown
from .errors import SceneError
from .geometry import (DETECTOR_SHAPES, LENGTH_RANGE_MM, Geometry, box_corners, check_circular_values,
                       check_in_front_of_the_source, check_scene_extent, check_views_finite, circular_angles,
                       circular_matrices, detector_offsets_mm, helical_matrices, helical_source_z, motion_pixels,
                       penumbra_px_per_mm)
from .physics.absorption import detector_from_spec
from .physics.focal_spot import focal_spot_from_spec
from .physics.materials import absorption_edges_keV, material_from_spec
from .physics.scatter import check_scatter_materials, scatter_from_spec
from .physics.spectrum import heel_weights, spectrum_from_spec
from .scene.model import DEFAULT_ENERGY_KEV, FORMAT_NAME, FORMAT_VERSION, OBJECT_FIELDS, Imaging, Material, Scene
from .shapes.mesh import read_mesh_object
from .shapes.nurbs.surface import NurbsObject, apply_default_tolerance, read_nurbs_object
from .shapes.volume import read_volume_object
from .toolkit_geometry import (CONE_VEC_COLUMNS, check_cone_vec_pixel_size, cone_vec_matrices, read_vector_table,
                               rtk_matrices)

# "type" of a scene object -> reader(obj, label, data folder, materials) -> scene object
OBJECT_READERS = {"mesh": read_mesh_object, "nurbs_surface": read_nurbs_object, "volume": read_volume_object}

log = logging.getLogger(__name__)

MAX_RAYS_PER_PIXEL = 16


SCENE_FIELDS = FieldSet(
    "top level",
    Field("format", f'the string `"{FORMAT_NAME}"`', required=True),
    Field("version", f"the integer `{FORMAT_VERSION}`", required=True),
    Field("materials", "an object mapping material names to material specs (below)", required=True),
    Field("objects", "a non-empty list of objects (below)", required=True),
    Field("geometry", "the projection geometry (below)", required=True),
    Field("i0", "unattenuated intensity per pixel, a positive number; `intensity = i0 * exp(-line_integral)`",
          default=1.0),
    Field("blender", "written by the Blender extension: the scene it came from (not read)"),
)
IMAGING_FIELDS = FieldSet(
    "imaging",
    Field("energy_keV", "monochromatic energy (keV) for materials given by composition", default=DEFAULT_ENERGY_KEV),
    Field("spectrum", "the x-ray spectrum: a number (keV) or an object ([Spectrum](#spectrum)); default the "
                      "`energy_keV`"),
    Field("detector", "the detector model ([Detector](#detector)); default an ideal energy-integrating one"),
    Field("n0", "photons per pixel of the unattenuated beam, positive; with it, Poisson noise is drawn"),
    Field("seed", "seed of the counter-based noise generator, a non-negative integer; each view and pixel draws "
                  "independently", default=0),
    Field("rays_per_pixel", f"`n` (1 to {MAX_RAYS_PER_PIXEL}): `n × n` rays per pixel at sub-pixel centres, "
                            "intensities averaged; the line integral is −ln of the mean transmission, path lengths "
                            "are means; with a spectrum or noise the rays' expected signals are averaged before noise "
                            "(docs/physics.md)", default=1),
    Field("focal_spot", "a finite focal spot ([Focal spot](#focal-spot)); absent or of size 0: a point source"),
    Field("inverse_square", "with `n0`: `true` makes the unattenuated beam fall off across the detector as cos³θ "
                            "(inverse square and obliquity; θ the ray's angle to the principal ray), `n0` being the "
                            "photons at the principal point. The flat field falls off alike, so line integrals and "
                            "intensities keep their expected values and only the noise grows towards the edges",
          default=False),
    Field("scatter", "a scatter estimate added to the primary before noise ([Scatter](#scatter)); absent: none"),
)
TOP_FIELDS = FieldSet("scene", *SCENE_FIELDS, *IMAGING_FIELDS)
def load_scene(path_or_dict, base_dir: str | Path | None = None, *, allow_outside_paths: bool = False,
               name: str | None = None) -> Scene:
    """Read and check a scene file or dict; raise ``SceneError`` naming the fault.

    Data files (.npy, CSV) named by the scene are found relative to ``base_dir`` (default: the
    scene file's folder, for a dict the current folder) and must lie inside it unless
    ``allow_outside_paths`` is true. Messages start with the file's path, or for a dict with
    ``name`` (default ``<dict>``; the add-on gives the Blender scene's name).
    """
    data, where, base = _scene_data(path_or_dict, base_dir, name)
    top = Fields(data, where, TOP_FIELDS, DataFolder(base, allow_outside_paths))
    for name, expected in (("format", FORMAT_NAME), ("version", FORMAT_VERSION)):
        found = top.value(name)
        if found != expected or isinstance(found, bool):
            raise SceneError(f"{top.label(name)} must be {expected!r}, found {shown(found)}")
    energy = top.number("energy_keV", positive=True)
    materials = _read_materials(top.items("materials", dict), where, energy, top.folder)
    objects_data = top.items("objects")
    if not objects_data:
        raise SceneError(f"{top.label('objects')} is empty: the scene has nothing to project")
    objects = _read_objects(objects_data, where, top.folder, materials)
    check_scene_extent(objects, where)
    geometry = read_geometry(top.items("geometry", dict), f"{where}: geometry", top.folder)
    if geometry.description.get("type") == "matrices":  # a circular trajectory's are right by construction
        orient_views(geometry, objects, f"{where}: geometry")
    check_in_front_of_the_source(objects, geometry, f"{where}: geometry")
    choose_exposure_samples(objects, geometry)
    i0 = top.number("i0", positive=True)
    rays = top.integer("rays_per_pixel", minimum=1, maximum=MAX_RAYS_PER_PIXEL)
    imaging = _read_imaging(top, energy, materials, geometry)
    focal_spot = _read_focal_spot(top, objects, geometry)
    top.value("blender")  # the add-on's record of the Blender scene it came from: accepted, not read
    top.report_unused()
    scene = Scene(materials=materials, objects=objects, geometry=geometry, i0=i0, source=where,
                  energy_keV=energy, imaging=imaging, rays_per_pixel=rays, focal_spot=focal_spot)
    if imaging is not None and imaging.scatter is not None:
        check_scatter_materials({n: materials[n] for n in scene.material_names()}, imaging.detector,
                                top.label("scatter"))
    if any(isinstance(obj, NurbsObject) for obj in objects):
        # Surfaces without their own tolerance get a tenth of a detector pixel at the isocentre.
        apply_default_tolerance(scene)
    return scene


def _scene_data(path_or_dict, base_dir, name: str | None = None) -> tuple[dict, str, Path]:
    """The scene's JSON object, the name messages use for it, and the folder of its data files."""
    if isinstance(path_or_dict, dict):
        return path_or_dict, name or "<dict>", Path(base_dir) if base_dir is not None else Path.cwd()
    path = Path(path_or_dict)
    where = str(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise SceneError(f"{where}: cannot read scene file: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise SceneError(f"{where}: the scene file is not UTF-8 text (byte {exc.start} is {exc.object[exc.start]:#04x}); "
                         "save it as UTF-8") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SceneError(f"{where}: not valid JSON: {exc.msg} at line {exc.lineno}, column {exc.colno}") from None
    except RecursionError:
        raise SceneError(f"{where}: not a readable scene: JSON nested too deeply") from None
    if not isinstance(data, dict):
        raise SceneError(f"{where}: the scene must be a JSON object, not {type(data).__name__}")
    return data, where, Path(base_dir) if base_dir is not None else path.parent


def _read_objects(objects_data: list, where: str, folder: DataFolder, materials: dict) -> list:
    """Each object by the reader of its ``"type"``; names are unique."""
    objects = []
    names = set()
    for index, obj in enumerate(objects_data):
        field_name = f"objects[{index}]"
        fields = Fields(obj, f"{where}: {field_name}", OBJECT_FIELDS)
        name = fields.value("name") if fields.has("name") else field_name
        if not isinstance(name, str) or not name:
            raise SceneError(f"{where}: {field_name}.name must be a non-empty string")
        if name in names:
            raise SceneError(f"{where}: object name {shown(name)} is used twice")
        names.add(name)
        label = f"{where}: object {shown(name)} ({field_name})"
        kind = fields.value("type")
        if not isinstance(kind, str) or kind not in OBJECT_READERS:
            raise SceneError(f"{label}: unknown type {shown(kind)} (known: {', '.join(OBJECT_READERS)})")
        objects.append(OBJECT_READERS[kind](obj, label, folder, materials))
    return objects


def _read_imaging(top: Fields, energy_keV: float, materials: dict, geometry: Geometry) -> Imaging | None:
    """The optional spectrum, detector and noise fields (docs/physics.md). A continuum's energy
    bins are split at the materials' and the detector converter's K and L edges and at its thresholds."""
    if not any(top.has(key) for key in ("spectrum", "detector", "n0", "seed", "inverse_square", "scatter")):
        return None
    detector = detector_from_spec(top.value("detector"), f"{top.where}: detector")
    spectrum_spec = top.value("spectrum") if top.has("spectrum") else energy_keV
    splits = absorption_edges_keV(materials) + detector.split_keV()
    spectrum = spectrum_from_spec(spectrum_spec, top.folder, top.label("spectrum"), splits)
    n0 = top.number("n0", positive=True, unit="photons per pixel")
    seed = top.integer("seed", minimum=0)
    inverse_square = top.flag("inverse_square")
    if inverse_square and n0 is None:
        log.warning("%s: the beam's fall-off changes only the noise, and without 'n0' the images are noise-free",
                    top.label("inverse_square"))
    scatter = scatter_from_spec(top.value("scatter"), top.label("scatter"), spectrum, detector)
    return Imaging(spectrum, detector, n0, seed, inverse_square, _heel_weights(spectrum, geometry, top.label("spectrum")),
                   scatter)


def _heel_weights(spectrum, geometry: Geometry, where: str):
    """(bins, H, 1) or (bins, 1, W) factors of the heel effect along the tube's cathode side, or None."""
    tube = spectrum.heel
    if tube is None:
        return None
    axis = 0 if tube.cathode_side[1] == "u" else 1
    offsets, sdd = detector_offsets_mm(geometry, axis, where)
    weights = heel_weights(spectrum, offsets if tube.cathode_side[0] == "+" else -offsets, sdd)
    return weights[:, None, :] if axis == 0 else weights[:, :, None]


def _read_focal_spot(top: Fields, objects, geometry: Geometry):
    """The optional focal spot; ``"samples": "auto"`` counts its strips from the scene's widest penumbra."""
    spec = top.value("focal_spot")
    if spec is not None and geometry.cylindrical:
        raise SceneError(f"{top.label('focal_spot')}: a focal spot on a cylindrical detector is not supported yet "
                         "(its samples move the source off the cylinder's axis); use a flat detector or a point source")
    scale = penumbra_px_per_mm(objects, geometry) if spec is not None else (0.0, 0.0)
    return focal_spot_from_spec(spec, top.label("focal_spot"), scale)


def _read_materials(data: dict, where: str, energy_keV: float, folder: DataFolder) -> dict[str, Material]:
    """Materials by mu (1/mm) or by composition, database name, iodine
    concentration or table (compute/physics/materials.py), evaluated at ``energy_keV``."""
    materials = {}
    for name, spec in data.items():
        full = material_from_spec(name, spec, where, folder)
        mu = full.mu_constant if full.kind == "constant" else float(full.mu([energy_keV])[0])
        materials[name] = Material(name=name, mu=mu, spec=full if full.kind != "constant" else None)
    return materials


def orient_views(geometry: Geometry, objects, where: str) -> list[int]:
    """Read a matrix that puts every object wholly behind the source as ``-P``; returns those views.

    ``P`` and ``-P`` are the same projective map (same pixels, same source) but ``-P`` turns
    the sign of ``w``, and the projector draws only what has ``w > 0`` (in front of the source):
    with every corner of every object's box at ``w < 0`` the view would be blank, while ``-P``
    has them all in front. Such a matrix (a calibration's sign, a negative scale) is negated
    in place with a warning naming the view. Views where some object is in front, or reaches
    across the source plane, are kept as given.
    """
    boxes = np.array([obj.bounds() for obj in objects], dtype=np.float64)  # (objects, 2, 3)
    corners = box_corners(boxes).reshape(-1, 3)
    homogeneous = np.concatenate([corners, np.ones((len(corners), 1))], axis=1)
    flipped = []
    for k, matrix in enumerate(geometry.matrices):
        w = homogeneous @ matrix[2]
        if np.all(w < 0):
            geometry.matrices[k] = -matrix
            flipped.append(k)
            log.warning("%s: view %d: every object is behind the source (w < 0) with this matrix; read as -P, "
                        "the same projection with the objects in front (docs/scene-format.md)", where, k)
    return flipped


MAX_VIEWS = 100_000
MAX_EXPOSURE_SAMPLES = 64
MAX_DETECTOR_SIDE = 32_768  # pixels along a row or a column; real flat panels have at most a few thousand
GEOMETRY_FIELDS = FieldSet(
    "geometry",
    Field("type", '`"circular"`, `"helical"`, `"matrices"`, `"cone_vec"` or `"rtk"`', required=True),
    Field("detector", f"`[W, H]`: pixel columns and rows, integers from 1 to {MAX_DETECTOR_SIDE}", required=True),
    Field("pixel_size", "`[du, dv]`: pixel pitch along a row (u) and a column (v), mm, positive", required=True),
    Field("times", "one scene time per view (a list of numbers); default all `0`. Objects that move are posed at "
                   "their view's time; static meshes ignore it"),
    Field("exposure_time", "scene time each view integrates over, centred on its time (motion blur); `>= 0`",
          default=0.0),
    Field("exposure_samples", f"sub-frame times sampled over the exposure (1 to {MAX_EXPOSURE_SAMPLES}), their signals "
                              "averaged; default one per pixel the farthest-moving vertex travels on the detector "
                              "during an exposure"),
)
CIRCULAR_FIELDS = FieldSet(
    "circular",
    Field("sid", "source-to-isocentre (rotation axis) distance, mm", required=True),
    Field("sdd", "source-to-detector distance, mm; `0 < sid < sdd`", required=True),
    Field("views", f"number of views, 1 to {MAX_VIEWS}", default=1),
    Field("start_angle", "angle of the first view, degrees", default=0.0),
    Field("arc", "angular range, degrees. A full circle (a multiple of 360) does not repeat its first view: step "
                 "`arc / views`. A shorter arc includes both ends: step `arc / (views - 1)`", default=360.0),
    Field("principal_point_offset", "`[du, dv]` in pixels: shift of the point where the central ray meets the "
                                    "detector", default=[0.0, 0.0]),
    Field("detector_shape", "`\"flat\"` or `\"cylindrical\"`: a curved detector as on clinical CT, its axis "
                            "parallel to the rotation axis through the source; column `i` at the fan angle `(i - u0) du / radius` "
                            "(`du` a pixel's arc length, `u0` the principal point's column), rows as on a flat one",
          default="flat"),
    Field("detector_radius", "cylindrical detectors: the cylinder's radius, mm; its axis lies `detector_radius` in "
                             "front of the detector's centre, through the source at the default, `sdd`"),
    extends=GEOMETRY_FIELDS,
)
HELICAL_FIELDS = FieldSet(
    "helical",
    Field("table_feed", "mm the source and detector rise along +z per turn (360 degrees) travelled, either sign; "
                        "give this or `pitch`", need="one of two"),
    Field("pitch", "the table feed over the detector's height at the isocentre (`H dv sid / sdd`), either sign; "
                   "give this or `table_feed`", need="one of two"),
    Field("start_z", "height of the source (and the central ray) at the first view, mm", default=0.0),
    extends=CIRCULAR_FIELDS,
)
MATRICES_FIELDS = FieldSet(
    "matrices",
    Field("matrices", f"a list of 3x4 matrices, one per view (at most {MAX_VIEWS}), in the conventions above; "
                      "finite, with an invertible left 3x3 block", required=True),
    Field("angles", "optional: the gantry angle of each view, degrees (a list of numbers, one per view); "
                    "recorded in the output files, not used to project"),
    extends=GEOMETRY_FIELDS,
)
CONE_VEC_FIELDS = FieldSet(
    "cone_vec",
    Field("vectors", f"ASTRA `cone_vec` rows of 12 numbers, one per view (at most {MAX_VIEWS}): source, detector "
                     "centre, `u` (one column to the next), `v` (one row to the next); inline, or the name of a "
                     ".npy file or of a text file of rows (spaces or commas, `#` comments)", required=True),
    Field("unit_mm", "length in mm of one unit of `vectors` (ASTRA geometries in voxel units: the voxel size); "
                     "`|u|` and `|v|` times it must equal `pixel_size`", default=1.0),
    Field("angles", "optional: the gantry angle of each view, degrees (one per view); recorded in the output "
                    "files, not used to project"),
    extends=GEOMETRY_FIELDS,
)
RTK_FIELDS = FieldSet(
    "rtk",
    Field("file", "an RTK `ThreeDCircularProjectionGeometry` XML file (as RTK's XML writer and "
                  "`rtksimulatedgeometry` write them), beside the scene", required=True),
    Field("detector_origin", "`[x, y]` mm: RTK's detector coordinates of its projection image's pixel (0, 0) "
                             "(the image origin); default the detector centred, `[-(W-1) du / 2, -(H-1) dv / 2]`"),
    extends=GEOMETRY_FIELDS,
)


def choose_exposure_samples(objects, geometry: Geometry) -> None:
    """An exposure without a sample count gets one sample per pixel that the farthest-moving
    vertex travels on the detector during it (``motion_pixels``), 1 to ``MAX_EXPOSURE_SAMPLES``."""
    if geometry.exposure_samples is None:
        travel = motion_pixels(objects, geometry)
        geometry.exposure_samples = int(min(MAX_EXPOSURE_SAMPLES, max(1, math.ceil(travel))))
        log.info("motion blur: %d sub-frame samples (the objects move up to %.3g pixels in an exposure)",
                 geometry.exposure_samples, travel)


def read_geometry(data: dict, where: str, folder: DataFolder | str | Path | None = None) -> Geometry:
    """The geometry of a scene file; data files it names are found in ``folder`` (default the
    current folder, any path allowed: ``DataFolder.of``)."""
    kind = data.get("type") if isinstance(data, dict) else None
    fieldset, read_views = GEOMETRY_READERS.get(kind if isinstance(kind, str) else "", (GEOMETRY_FIELDS, None))
    fields = Fields(data, where, fieldset, DataFolder.of(folder))
    if read_views is None:
        raise SceneError(f"{fields.label('type')} must be one of {', '.join(map(repr, GEOMETRY_READERS))}, "
                         f"found {shown(kind)}")
    fields.value("type")
    detector = fields.pair("detector", int, minimum=1, maximum=MAX_DETECTOR_SIDE)
    pixel_size = fields.pair("pixel_size")
    if min(pixel_size) <= 0:
        raise SceneError(f"{fields.label('pixel_size')} must be positive (mm), found {list(pixel_size)}")
    matrices, angles = read_views(fields, detector, pixel_size)
    check_views_finite(matrices, where)
    shape = _read_detector_shape(fields) if fieldset.name in ("circular", "helical") else {}
    times = _read_per_view(fields, "times", len(matrices), 0.0)
    exposure = fields.number("exposure_time", minimum=0.0, maximum=LENGTH_RANGE_MM[1])
    samples = fields.integer("exposure_samples", minimum=1, maximum=MAX_EXPOSURE_SAMPLES)
    fields.report_unused()
    return Geometry(matrices, detector, pixel_size, times, angles, description=dict(data), exposure_time=exposure,
                    exposure_samples=samples if exposure > 0 else 1, **shape)


def _read_detector_shape(fields: Fields) -> dict:
    """``detector_shape`` and ``detector_radius`` (mm, cylindrical only; default ``sdd``)."""
    shape = fields.string("detector_shape", choices=DETECTOR_SHAPES)
    radius = fields.number("detector_radius", minimum=LENGTH_RANGE_MM[0], maximum=LENGTH_RANGE_MM[1])
    if shape != "cylindrical":
        if radius is not None:
            raise SceneError(f"{fields.label('detector_radius')} needs \"detector_shape\": \"cylindrical\"")
        return {}
    sdd = fields.number("sdd")
    radius = sdd if radius is None else radius
    # a tighter cylinder's axis lies nearer the detector than the source, where the outer columns
    # of a wide detector curl round towards the objects
    if radius < 0.5 * sdd:
        raise SceneError(f"{fields.label('detector_radius')} must be at least sdd / 2 ({0.5 * sdd:g} mm), "
                         f"found {radius:g}")
    return {"detector_shape": shape, "detector_radius": radius}


def _read_matrix_views(fields: Fields, detector, pixel_size):
    matrices = _read_matrices(fields)
    return matrices, _read_per_view(fields, "angles", len(matrices), None)


def _read_circle(fields: Fields, pixel_size) -> tuple:
    """sid, sdd, the view angles and the principal point offset of a circular or helical trajectory."""
    sid = fields.number("sid")
    sdd = fields.number("sdd")
    if not 0 < sid < sdd:
        raise SceneError(f"{fields.where}: need 0 < sid < sdd, found sid={sid}, sdd={sdd}")
    views = fields.integer("views", minimum=1, maximum=MAX_VIEWS)
    angles = circular_angles(views, fields.number("start_angle"), fields.number("arc"))
    offset = fields.pair("principal_point_offset")
    check_circular_values(sid, sdd, pixel_size, offset, fields.label)
    return sid, sdd, angles, offset


def _read_circular_views(fields: Fields, detector, pixel_size):
    sid, sdd, angles, offset = _read_circle(fields, pixel_size)
    return circular_matrices(sid, sdd, detector, pixel_size, angles, offset), angles


def _read_helical_views(fields: Fields, detector, pixel_size):
    sid, sdd, angles, offset = _read_circle(fields, pixel_size)
    given = [name for name in ("table_feed", "pitch") if fields.value(name) is not None]
    if len(given) != 1:
        raise SceneError(f"{fields.where}: give exactly one of 'table_feed' and 'pitch' (mm per turn, or per "
                         f"detector height at the isocentre), found {given or 'neither'}")
    high = LENGTH_RANGE_MM[1]
    feed = fields.number("table_feed", minimum=-high, maximum=high)
    if feed is None:
        feed = fields.number("pitch", minimum=-high, maximum=high) * detector[1] * pixel_size[1] * sid / sdd
    start_z = fields.number("start_z", minimum=-high, maximum=high)
    source_z = helical_source_z(angles, start_z, feed)
    return helical_matrices(sid, sdd, detector, pixel_size, angles, source_z, offset), angles


def _read_cone_vec_views(fields: Fields, detector, pixel_size):
    label = fields.label("vectors")
    raw = fields.value("vectors")
    table = read_vector_table(fields.path("vectors"), label) if isinstance(raw, str) else \
        numeric_array(raw, label, f"a list of rows of {CONE_VEC_COLUMNS} numbers")
    vectors = rows(table, label, np.float64, CONE_VEC_COLUMNS)
    if len(vectors) > MAX_VIEWS:
        raise SceneError(f"{label} holds {len(vectors)} views, more than the {MAX_VIEWS} a scene may have")
    vectors = vectors * fields.number("unit_mm", positive=True)
    check_cone_vec_pixel_size(vectors, pixel_size, fields.where)
    return cone_vec_matrices(vectors, detector, fields.where), _read_per_view(fields, "angles", len(vectors), None)


def _read_rtk_views(fields: Fields, detector, pixel_size):
    width, height = detector
    centred = (-(width - 1) / 2.0 * pixel_size[0], -(height - 1) / 2.0 * pixel_size[1])
    origin = fields.pair("detector_origin") or centred
    matrices, angles = rtk_matrices(fields.path("file"), detector, pixel_size, origin, fields.label("file"))
    if len(matrices) > MAX_VIEWS:
        raise SceneError(f"{fields.label('file')} holds {len(matrices)} views, more than the {MAX_VIEWS} a scene "
                         "may have")
    return matrices, angles


# geometry "type" -> (its fields, reader(fields, detector, pixel_size) -> (matrices, angles or None))
GEOMETRY_READERS = {
    "circular": (CIRCULAR_FIELDS, _read_circular_views),
    "helical": (HELICAL_FIELDS, _read_helical_views),
    "matrices": (MATRICES_FIELDS, _read_matrix_views),
    "cone_vec": (CONE_VEC_FIELDS, _read_cone_vec_views),
    "rtk": (RTK_FIELDS, _read_rtk_views),
}


def _read_matrices(fields: Fields) -> np.ndarray:
    label = fields.label("matrices")
    raw = fields.items("matrices")
    if len(raw) > MAX_VIEWS:
        raise SceneError(f"{label} holds {len(raw)} views, more than the {MAX_VIEWS} a scene may have")
    matrices = numeric_array(raw, label, "a list of 3x4 matrices")
    if matrices.ndim != 3 or matrices.shape[1:] != (3, 4) or len(matrices) == 0:
        raise SceneError(f"{label} must have shape (views, 3, 4), found {matrices.shape}")
    if not np.all(np.isfinite(matrices)):
        raise SceneError(f"{label} holds NaN or infinite values")
    for k, m in enumerate(matrices):
        if abs(np.linalg.det(m[:, :3])) < 1e-12 * np.abs(m[:, :3]).max() ** 3:
            raise SceneError(f"{fields.where}: matrix of view {k} is singular (its left 3x3 block has no inverse)")
    return matrices


def _read_per_view(fields: Fields, name: str, views: int, absent: float | None) -> np.ndarray | None:
    """A list of one number per view; absent: every view ``absent`` (None: no array)."""
    values = fields.value(name)
    if values is None:
        return None if absent is None else np.full(views, absent)
    if not isinstance(values, list) or len(values) != views:
        raise SceneError(f"{fields.label(name)} must list one number per view ({views})")
    return np.array([finite_number(t, fields.label(name)) for t in values])
