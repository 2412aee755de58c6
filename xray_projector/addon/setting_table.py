"""Which Blender property holds each setting, how its value converts, and where the scene file keeps it.

One row per setting of ``addon.settings.Settings`` (``SCENE``), ``ObjectSettings``
(``OBJECT``) and ``MaterialSettings`` (``MATERIAL``: a Blender material's, which an object may
override) that a property holds. The defaults are declared once, in those
dataclasses (mm, degrees, keV); ``addon.properties`` takes its defaults from them
through this table (``addon.settings.property_default``), ``scene_settings`` reads
the properties with it (``read``) and ``import_scene`` writes them back with it (``write``). No ``bpy``
here, and no add-on import: every add-on module may read it.

``kind`` says how a property value becomes a setting value (``to_setting``) and back
(``to_property``):

- ``value``: as it is (enums, pointers); ``str``, ``bool``, ``int``: that type
- ``float``: a float property rounded to float32's 7 digits (``float7``)
- ``length``: millimetres as they are: the property has unit CAMERA (like a camera's sensor
  size), which Blender shows in mm whatever the scene's unit scale, so the physical value
  never depends on it (``addon.versioning`` converts files that stored Blender units);
  ``angle``: radians -> degrees
- ``float_pair``, ``length_pair``, ``length_triple``: a 2- or 3-vector property -> a tuple
- ``int_pair``: two int properties (``prop`` names both) -> a pair
- ``outputs``: one bool property per output (``prop`` names them, ``OUTPUTS`` order) -> the names switched on
- ``frame_range``: (use, start, end) properties -> (start, end) or None
- ``path``: a file path as text; ``//`` is the .blend file's folder, resolved when the scene dict is built

``field`` is where the scene file holds the setting (docs/scene-format.md; ``objects[]``:
in every object; ``blender.``: the metadata only); empty: nowhere.
``group`` is ``imaging`` for the settings ``addon.imaging`` turns into scene-file fields, and
``geometry`` for the fields of one geometry type: ``types`` names the types (the ``geometry``
setting's values) it applies to, ``when`` another setting's value it also needs, and
``addon.extract`` writes each such setting as the geometry field ``field`` names
(``geometry.<key>``), unless it is ``omit``; the Geometry panel shows it, for those types only
(``applies``). A new field of a geometry type is one row here (and its property and default).
"""

from __future__ import annotations

import math
from typing import NamedTuple

OUTPUTS = ("line_integral", "intensity", "path_length", "object_path_length", "label")
# the kinds of a vector property, read as a tuple of float7 components
VECTOR_KINDS = ("float_pair", "length_pair", "length_triple")
# scene.xray.lengths_version of a scene whose lengths are mm (0: Blender units, addon.versioning)
LENGTHS_VERSION = 1
# the properties that Fit to Objects chooses (or keeps); one set by hand stops the fit before each render
FITTED_PROPERTIES = ("geometry", "sid", "sdd", "pixel_size", "isocenter")


class Row(NamedTuple):
    name: str  # the Settings / ObjectSettings field
    prop: str | tuple  # the property (properties, for the composite kinds)
    kind: str
    field: str = ""
    group: str = ""
    types: tuple = ()  # group "geometry": the geometry types the setting belongs to
    when: tuple = ()  # group "geometry": (setting, value) that the setting needs besides its type
    omit: object = None  # group "geometry": the value that writes no field (the engine's default)


SCENE = (
    Row("geometry", "geometry", "value", "geometry.type, blender.geometry"),
    Row("sid", "sid", "length", "geometry.sid"),
    Row("sdd", "sdd", "length", "geometry.sdd"),
    Row("detector", ("detector_width", "detector_height"), "int_pair", "geometry.detector"),
    Row("pixel_size", "pixel_size", "length_pair", "geometry.pixel_size"),
    Row("principal_point", "principal_point", "float_pair", "geometry.principal_point_offset"),
    Row("views", "views", "int", "geometry.views"),
    Row("arc", "arc", "angle", "geometry.arc"),
    Row("start_angle", "start_angle", "angle", "geometry.start_angle"),
    Row("isocenter", "isocenter", "value", "geometry.matrices"),
    # the fields of one geometry type (written by addon.extract.type_fields, shown by the Geometry panel)
    Row("detector_shape", "detector_shape", "value", "geometry.detector_shape", "geometry", ("CIRCULAR", "HELICAL"),
        omit="flat"),
    Row("detector_radius", "detector_radius", "length", "geometry.detector_radius", "geometry", ("CIRCULAR", "HELICAL"),
        when=("detector_shape", "cylindrical"), omit=0.0),
    Row("helical_feed", "helical_feed", "value", "geometry.pitch or geometry.table_feed", "geometry", ("HELICAL",)),
    Row("pitch", "pitch", "float", "geometry.pitch", "geometry", ("HELICAL",), when=("helical_feed", "PITCH")),
    Row("table_feed", "table_feed", "length", "geometry.table_feed", "geometry", ("HELICAL",),
        when=("helical_feed", "TABLE_FEED")),
    Row("start_z", "start_z", "length", "geometry.start_z", "geometry", ("HELICAL",)),
    Row("cone_vec_file", "cone_vec_file", "path", "geometry.vectors", "geometry", ("CONE_VEC",)),
    Row("cone_vec_unit", "cone_vec_unit", "float", "geometry.unit_mm", "geometry", ("CONE_VEC",)),
    Row("rtk_file", "rtk_file", "path", "geometry.file", "geometry", ("RTK",)),
    # motion blur within a view, for every geometry type
    Row("exposure_time", "exposure_time", "float", "geometry.exposure_time"),
    Row("exposure_auto_samples", "exposure_auto_samples", "bool", "geometry.exposure_samples"),
    Row("exposure_samples", "exposure_samples", "int", "geometry.exposure_samples"),
    Row("camera", "camera", "value", "geometry.matrices"),
    Row("time_mode", "time_mode", "value", "geometry.times, blender.time_mode"),
    Row("frame_range", ("use_frame_range", "frame_start", "frame_end"), "frame_range", "geometry.times"),
    Row("outputs", tuple(f"output_{name}" for name in OUTPUTS), "outputs"),
    Row("i0", "i0", "float", "i0"),
    Row("sampling", "sampling", "value", "objects[].tolerance_mm or objects[].grid"),
    Row("tolerance", "tolerance", "length", "objects[].tolerance_mm"),
    Row("output_dir", "output_dir", "value"),
    Row("file_naming", "file_naming", "value"),
    Row("overwrite", "overwrite", "bool"),
    Row("previews", "previews", "bool"),
    Row("write_files", "write_files", "bool"),
    # files made from a finished render folder (the engine's CLI commands dicom and export-geometry)
    Row("write_dicom", "write_dicom", "bool"),
    Row("dicom_channel", "dicom_channel", "value"),
    Row("dicom_frame_time", "dicom_frame_time", "float"),
    Row("export_toolkit_geometry", "export_toolkit_geometry", "bool"),
    # imaging: addon.imaging.scene_fields writes these, imaging_settings reads them back
    Row("imaging", "imaging", "value", "spectrum", "imaging"),
    Row("spectrum_source", "spectrum_source", "value", "spectrum", "imaging"),
    Row("energy_kev", "energy_kev", "float", "spectrum, energy_keV", "imaging"),
    Row("spectrum_csv", "spectrum_csv", "str", "spectrum.csv", "imaging"),
    Row("spectrum_lines", "spectrum_lines", "bool", "spectrum.continuum", "imaging"),
    Row("bin_width_kev", "bin_width_kev", "float", "spectrum.bin_width_keV", "imaging"),
    Row("tube_kvp", "tube_kvp", "float", "spectrum.tube.kvp", "imaging"),
    Row("tube_anode_angle", "tube_anode_angle", "angle", "spectrum.tube.anode_angle_deg", "imaging"),
    Row("tube_filter_al", "tube_filter_al", "float", "spectrum.tube.filtration_mm.Al", "imaging"),
    Row("tube_filter_cu", "tube_filter_cu", "float", "spectrum.tube.filtration_mm.Cu", "imaging"),
    Row("tube_cathode_side", "tube_cathode_side", "value", "spectrum.tube.cathode_side", "imaging"),
    Row("detector_kind", "detector_kind", "value", "detector.kind", "imaging"),
    # a string: parsed by check(), so a typo is a report, not a crash when the settings are read
    Row("thresholds_kev", "thresholds_kev", "str", "detector.thresholds_keV", "imaging"),
    Row("detector_efficiency", "detector_efficiency", "float", "detector.efficiency", "imaging"),
    Row("psf_sigma", "psf_sigma", "float", "detector.psf_sigma_px", "imaging"),
    Row("use_noise", "use_noise", "bool", "n0", "imaging"),
    Row("n0", "n0", "float", "n0", "imaging"),
    Row("seed", "seed", "int", "seed", "imaging"),
    Row("electronic_noise", "electronic_noise", "float", "detector.electronic_noise", "imaging"),
    Row("inverse_square", "inverse_square", "bool", "inverse_square", "imaging"),
    Row("use_scatter", "use_scatter", "bool", "scatter", "imaging"),
    Row("scatter_auto_cells", "scatter_auto_cells", "bool", "scatter.cell_px", "imaging"),
    Row("scatter_cell_px", "scatter_cell_px", "int", "scatter.cell_px", "imaging"),
    Row("scatter_multiple", "scatter_multiple", "bool", "scatter.multiple", "imaging"),
    Row("use_scatter_grid", "use_scatter_grid", "bool", "scatter.grid", "imaging"),
    Row("grid_ratio", "grid_ratio", "float", "scatter.grid.ratio", "imaging"),
    Row("grid_lines_per_cm", "grid_lines_per_cm", "float", "scatter.grid.lines_per_cm", "imaging"),
    Row("grid_primary_transmission", "grid_primary_transmission", "float", "scatter.grid.primary_transmission",
        "imaging"),
    Row("grid_penetrable", "grid_penetrable", "bool", "scatter.grid.strip_um", "imaging"),
    Row("grid_strip_um", "grid_strip_um", "float", "scatter.grid.strip_um", "imaging"),
    Row("grid_strip_material", "grid_strip_material", "value", "scatter.grid.strip_material", "imaging"),
    Row("grid_interspace", "grid_interspace", "value", "scatter.grid.interspace_material", "imaging"),
    Row("rays_per_pixel", "rays_per_pixel", "int", "rays_per_pixel", "imaging"),
    Row("use_focal_spot", "use_focal_spot", "bool", "focal_spot", "imaging"),
    Row("focal_spot_size", "focal_spot_size", "length_pair", "focal_spot.size_mm", "imaging"),
    Row("focal_spot_shape", "focal_spot_shape", "value", "focal_spot.shape", "imaging"),
    Row("focal_spot_samples", "focal_spot_samples", "int", "focal_spot.samples", "imaging"),
    Row("focal_spot_auto_samples", "focal_spot_auto_samples", "bool", "focal_spot.samples", "imaging"),
)

MATERIAL = (
    Row("material", "material", "value", "objects[].material, materials.<name>.database"),
    Row("custom_mu", "custom_mu", "float", "materials.<name>.mu"),
    Row("custom_name", "custom_name", "str", "objects[].material"),
    Row("use_density_override", "use_density_override", "bool", "materials.<name>.density"),
    Row("density", "density", "float", "materials.<name>.density"),
)

OBJECT = (
    Row("include", "include", "bool"),
    Row("use_object_material", "use_object_material", "bool", "objects[].material"),
    *MATERIAL,
    Row("priority", "priority", "int", "objects[].priority"),
    Row("volume_file", "volume_file", "path", "objects[].values"),
    Row("volume_unit", "volume_unit", "value", "objects[].unit"),
    Row("volume_voxel_size", "volume_voxel_size", "length_triple", "objects[].spacing"),
    Row("volume_air", "volume_air", "bool", "objects[].air"),
)

SCENE_ROWS = {row.name: row for row in SCENE}
OBJECT_ROWS = {row.name: row for row in OBJECT}
IMAGING_PROPERTIES = tuple(row.prop for row in SCENE if row.group == "imaging")
GEOMETRY_TYPE_ROWS = tuple(row for row in SCENE if row.group == "geometry")


def geometry_key(row: Row) -> str | None:
    """The geometry field a geometry-type row writes (``geometry.<key>``); None for a choice between fields."""
    prefix, _, key = row.field.partition(".")
    return key if prefix == "geometry" and key.isidentifier() else None


def applies(row: Row, settings) -> bool:
    """Whether the geometry-type setting ``row`` belongs to the geometry of ``settings`` (a ``Settings``
    or the scene's properties: the names are the same)."""
    if settings.geometry not in row.types:
        return False
    return not row.when or getattr(settings, row.when[0]) == row.when[1]


def float7(value: float, scale: float = 1.0) -> float:
    """A float property (stored as float32) times ``scale``, rounded to float32's 7 digits.

    So a pixel of 0.75 mm reads 0.75, not 0.75000000298, and a 360 degree arc stays a full circle.
    """
    return float(f"{float(value) * scale:.7g}")


def read(props, row: Row):
    """The setting of ``row`` from the property group ``props``."""
    if row.kind == "int_pair":
        return tuple(int(getattr(props, name)) for name in row.prop)
    if row.kind == "outputs":
        return tuple(name for name, prop in zip(OUTPUTS, row.prop) if getattr(props, prop))
    if row.kind == "frame_range":
        use, start, end = (getattr(props, name) for name in row.prop)
        return (float7(start), float7(end)) if use else None
    return to_setting(row.kind, getattr(props, row.prop))


def write(props, row: Row, value) -> None:
    """Set the property (properties, for a pair of ints) of ``row`` to the setting value ``value``."""
    if row.kind == "int_pair":
        for name, number in zip(row.prop, value):
            setattr(props, name, int(number))
        return
    if row.kind in ("outputs", "frame_range"):
        raise ValueError(f"setting {row.name!r} is written property by property")
    setattr(props, row.prop, to_property(row.kind, value))


def to_setting(kind: str, value):
    """A single property's value as a setting value (mm, degrees)."""
    if kind == "value":
        return value
    if kind in ("str", "path", "bool", "int"):
        return {"str": str, "path": str, "bool": bool, "int": int}[kind](value)
    if kind in ("float", "length"):
        return float7(value)
    if kind == "angle":
        return float7(math.degrees(value))
    if kind in VECTOR_KINDS:
        return tuple(float7(component) for component in value)
    raise ValueError(f"setting kind {kind!r} has no single property")


def to_property(kind: str, value):
    """The inverse of ``to_setting``: a setting value as the property's value."""
    if kind == "angle":
        return math.radians(value)
    if kind in VECTOR_KINDS:
        return tuple(value)
    return value


def property_defaults(row: Row, default) -> dict:
    """Property name -> its default, from the setting's ``default``.

    A frame range gives only its switch: the start and end of an unset range are the properties' own.
    """
    if row.kind == "int_pair":
        return dict(zip(row.prop, default))
    if row.kind == "outputs":
        return {prop: name in default for name, prop in zip(OUTPUTS, row.prop)}
    if row.kind == "frame_range":
        return {row.prop[0]: default is not None}
    return {row.prop: to_property(row.kind, default)}
