"""Panels in the Properties editor.

Object tab: "X-ray Material" for the projectable objects (its own material, when it overrides its
Blender materials', and the priority); Material tab: "X-ray", a Blender material's X-ray material. Output tab:
"X-ray Projector" with the Render button and sub-panels Geometry, Time,
Output, Imaging and Sampling.
"""

from __future__ import annotations

import bpy

from . import material_presets
from .setting_table import GEOMETRY_TYPE_ROWS, applies
from .settings import FILE_GEOMETRIES, TRAJECTORIES
from .preferences import draw_opencl_check


class _Properties:
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"


def _draw_material_fields(col, props, owner: str, energy_kev: float):
    """The X-ray material fields of ``props`` (an object's or a Blender material's) and its μ at the energy."""
    col.prop(props, "material")
    if props.material == material_presets.CUSTOM:
        col.prop(props, "custom_mu", text="μ (1/mm)")
        col.prop(props, "custom_name")
    else:
        row = col.row(heading="Density Override")
        row.prop(props, "use_density_override", text="")
        sub = row.row()
        sub.active = props.use_density_override
        sub.prop(props, "density", text="")
    try:
        name, spec = material_presets.resolve(
            props.material, props.custom_mu, props.use_density_override, props.density, owner, props.custom_name
        )
    except KeyError:
        return
    col.label(text=f"{material_presets.describe(spec, energy_kev)}  ({name})", icon="INFO")


class _ObjectPanel(_Properties):
    """A panel of an object's X-ray settings, switched by its *Include*."""

    bl_context = "object"

    def draw_header(self, context):
        self.layout.prop(context.object.xray, "include", text="")


def _settings_column(layout, ob):
    """An object panel's column and the object's X-ray settings (greyed out where not included)."""
    layout.use_property_split = True
    layout.use_property_decorate = True
    props = ob.xray
    layout.active = props.include
    return layout.column(), props


class XRAY_PROJECTOR_PT_object(_ObjectPanel, bpy.types.Panel):
    bl_label = "X-ray Material"

    @classmethod
    def poll(cls, context):
        from .shape_meshes import MESH_TYPES

        ob = context.object
        return ob is not None and ob.type in ("SURFACE", *MESH_TYPES)

    def draw(self, context):
        from .imaging import material_energy

        ob = context.object
        col, props = _settings_column(self.layout, ob)
        col.prop(props, "use_object_material")
        sub = col.column()
        sub.active = props.use_object_material
        _draw_material_fields(sub, props, ob.name, material_energy(context.scene.xray))
        if not props.use_object_material:
            col.label(text="Off: the X-ray settings of the object's Blender materials", icon="MATERIAL")
        col.prop(props, "priority")
        if ob.hide_render:
            col.label(text="Disabled in renders: not projected", icon="ERROR")


class XRAY_PROJECTOR_PT_volume(_ObjectPanel, bpy.types.Panel):
    """An Empty's CT volume (addon.extract: the file's voxels placed by the Empty's world matrix)."""

    bl_label = "X-ray Volume"

    @classmethod
    def poll(cls, context):
        return context.object is not None and context.object.type == "EMPTY"

    def draw(self, context):
        from ..compute.shapes.volume import file_kind
        from .extract import blend_path
        from .imaging import material_energy

        ob = context.object
        col, props = _settings_column(self.layout, ob)
        col.prop(props, "volume_file")
        col.prop(props, "volume_unit")
        if props.volume_unit == "hu":
            col.prop(props, "volume_air")
        else:  # the values scale across energies as this material does
            _draw_material_fields(col, props, ob.name, material_energy(context.scene.xray))
        sub = col.column()
        sub.active = file_kind(blend_path(props.volume_file)) == "npy"  # other files carry their own affine
        sub.prop(props, "volume_voxel_size")
        col.prop(props, "priority")
        if not props.volume_file:
            col.label(text="No file: not projected", icon="INFO")


class XRAY_PROJECTOR_PT_material(_Properties, bpy.types.Panel):
    bl_label = "X-ray"
    bl_context = "material"

    def draw_header_preset(self, context):
        from .presets import XRAY_PROJECTOR_PT_material_presets

        XRAY_PROJECTOR_PT_material_presets.draw_panel_header(self.layout)  # every material of the file, by name

    @classmethod
    def poll(cls, context):
        return getattr(context, "material", None) is not None

    def draw(self, context):
        from .imaging import material_energy

        layout = self.layout
        layout.use_property_split = True
        material = context.material
        _draw_material_fields(layout.column(), material.xray, material.name, material_energy(context.scene.xray))
        ob = getattr(context, "object", None)
        if ob is not None and getattr(ob, "xray", None) is not None and ob.xray.use_object_material:
            layout.label(text=f"Object {ob.name!r} overrides it (Object Material)", icon="INFO")


class XRAY_PROJECTOR_PT_main(_Properties, bpy.types.Panel):
    bl_label = "X-ray Projector"
    bl_context = "output"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        error = draw_opencl_check(layout)
        row = layout.row()
        row.scale_y = 1.4
        row.enabled = not error
        row.operator("xray_projector.render", icon="RENDER_STILL")
        layout.operator("xray_projector.export_scene", icon="EXPORT")
        from .extract import included_objects

        count = len(included_objects(context.scene))
        layout.label(text=f"{count} object(s) included", icon="OBJECT_DATA" if count else "ERROR")


class _Sub(_Properties):
    bl_context = "output"
    bl_parent_id = "XRAY_PROJECTOR_PT_main"


class XRAY_PROJECTOR_PT_geometry(_Sub, bpy.types.Panel):
    bl_label = "Geometry"

    def draw_header_preset(self, context):
        from .presets import XRAY_PROJECTOR_PT_geometry_presets

        XRAY_PROJECTOR_PT_geometry_presets.draw_panel_header(self.layout)

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        props = context.scene.xray
        col = layout.column()
        col.prop(props, "geometry")
        if props.geometry == "CIRCULAR":
            col.operator("xray_projector.fit_geometry", icon="SHADING_BBOX")
            if not props.geometry_set_by_user:
                col.label(text="Fitted to the objects at each render until set by hand", icon="INFO")
        if props.geometry == "CAMERA":
            col.prop(props, "camera")
            if props.camera is None and context.scene.camera is None:
                col.label(text="The scene has no camera", icon="ERROR")
        elif props.geometry in TRAJECTORIES:
            col.prop(props, "sid")
        if props.geometry not in FILE_GEOMETRIES:  # the file holds the distances
            col.prop(props, "sdd")
        sub = layout.column(align=True)
        sub.prop(props, "detector_width", text="Detector Width")
        sub.prop(props, "detector_height", text="Height")
        if props.geometry == "CAMERA":  # the camera's focal length, sensor and shift set the pixels' rays
            layout.label(text="Pixel size and principal point: the camera's lens, sensor and shift", icon="INFO")
        else:
            sub = layout.column(align=True)
            sub.prop(props, "pixel_size", index=0, text="Pixel Size U")
            sub.prop(props, "pixel_size", index=1, text="V")
            if props.geometry in TRAJECTORIES:
                sub = layout.column(align=True)
                sub.prop(props, "principal_point", index=0, text="Principal Point U (px)")
                sub.prop(props, "principal_point", index=1, text="V (px)")
        col = layout.column()
        if props.geometry not in FILE_GEOMETRIES:  # a file brings its own views
            col.prop(props, "views")
        if props.geometry in TRAJECTORIES:
            col.prop(props, "arc")
            col.prop(props, "start_angle")
            col.prop(props, "isocenter")
        for row in GEOMETRY_TYPE_ROWS:  # the fields of the chosen type only (setting_table.applies)
            if applies(row, props):
                col.prop(props, row.prop)
        layout.prop(props, "show_geometry_overlay")


class XRAY_PROJECTOR_PT_time(_Sub, bpy.types.Panel):
    bl_label = "Time"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        props = context.scene.xray
        layout.prop(props, "time_mode")
        if props.time_mode != "CURRENT":
            layout.prop(props, "use_frame_range")
            col = layout.column(align=True)
            if props.use_frame_range:
                col.prop(props, "frame_start", text="Frame Start")
                col.prop(props, "frame_end", text="End")
            else:
                col.label(text=f"Scene frames {context.scene.frame_start}–{context.scene.frame_end}")
        col = layout.column(heading="Motion Blur")
        col.prop(props, "exposure_time")
        if props.exposure_time > 0:
            col.prop(props, "exposure_auto_samples")
            if not props.exposure_auto_samples:
                col.prop(props, "exposure_samples")


class XRAY_PROJECTOR_PT_output(_Sub, bpy.types.Panel):
    bl_label = "Output"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        props = context.scene.xray
        col = layout.column(heading="Quantities", align=True)
        col.prop(props, "output_line_integral")
        col.prop(props, "output_intensity")
        col.prop(props, "output_path_length")
        col = layout.column(heading="Label Layers", align=True)
        col.prop(props, "output_object_path_length")
        col.prop(props, "output_label")
        if props.output_intensity:
            layout.prop(props, "i0")
        layout.prop(props, "write_files")
        col = layout.column()
        col.active = props.write_files
        col.prop(props, "output_dir")
        col.prop(props, "file_naming")
        col.prop(props, "overwrite")
        col.prop(props, "previews")
        col.prop(props, "export_toolkit_geometry")
        col.prop(props, "write_dicom")
        if props.write_dicom:
            col.prop(props, "dicom_channel")
            col.prop(props, "dicom_frame_time")
        layout.prop(props, "preview_view")
        col = layout.column(heading="Display")
        col.prop(props, "display_auto")
        sub = col.row()
        sub.active = not props.display_auto
        sub.prop(props, "display_window")


class XRAY_PROJECTOR_PT_sampling(_Sub, bpy.types.Panel):
    bl_label = "Sampling"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        props = context.scene.xray
        layout.prop(props, "sampling")
        if props.sampling == "TOLERANCE":
            layout.prop(props, "tolerance")


_spekpy: dict = {}


def spekpy_available() -> bool:
    """Whether the tube model's package can be imported (looked up once: panels redraw often)."""
    if "found" not in _spekpy:
        import importlib.util

        _spekpy["found"] = importlib.util.find_spec("spekpy") is not None
    return _spekpy["found"]


def _draw_spectrum(col, props):
    col.prop(props, "spectrum_source")
    source = props.spectrum_source
    if source == "MONOCHROMATIC":
        col.prop(props, "energy_kev")
        return
    if source == "CSV":
        col.prop(props, "spectrum_csv")
        col.prop(props, "spectrum_lines")
        if props.spectrum_lines:
            return  # lines keep their energies: no bins
    else:
        col.prop(props, "tube_kvp")
        col.prop(props, "tube_anode_angle")
        sub = col.column(align=True)
        sub.prop(props, "tube_filter_al")
        sub.prop(props, "tube_filter_cu")
        col.prop(props, "tube_cathode_side")
        if not spekpy_available():
            col.label(text="Needs the Python package spekpy", icon="ERROR")
    col.prop(props, "bin_width_kev")


def _draw_detector(col, props):
    col.prop(props, "detector_kind")
    if props.detector_kind == "PHOTON_COUNTING":
        col.prop(props, "thresholds_kev")
        from .imaging import parse_thresholds
        from .settings import SettingsError

        try:  # say what is wrong while typing, not only when the render stops
            parse_thresholds(props.thresholds_kev)
        except SettingsError as exc:
            col.label(text=str(exc), icon="ERROR")
    col.prop(props, "detector_efficiency")
    col.prop(props, "psf_sigma")


def _draw_noise(col, props):
    col.prop(props, "use_noise")
    if props.use_noise:
        col.prop(props, "n0")
        col.prop(props, "seed")
        col.prop(props, "electronic_noise")
        col.prop(props, "inverse_square")


def _draw_scatter(col, props):
    col.prop(props, "use_scatter")
    if not props.use_scatter:
        return
    col.prop(props, "scatter_auto_cells")
    if not props.scatter_auto_cells:
        col.prop(props, "scatter_cell_px")
    col.prop(props, "scatter_multiple")
    col.prop(props, "use_scatter_grid")
    if not props.use_scatter_grid:
        return
    for name in ("grid_ratio", "grid_lines_per_cm", "grid_penetrable"):
        col.prop(props, name)
    strips = ("grid_strip_um", "grid_strip_material", "grid_interspace")
    for name in strips if props.grid_penetrable else ("grid_primary_transmission",):
        col.prop(props, name)


class XRAY_PROJECTOR_PT_imaging(_Sub, bpy.types.Panel):
    bl_label = "Imaging"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        props = context.scene.xray
        layout.prop(props, "imaging")
        if props.imaging == "MONOCHROMATIC":
            layout.prop(props, "energy_kev")  # the presets' μ follow it
        else:
            _draw_spectrum(layout.column(), props)
            _draw_detector(layout.column(), props)
            _draw_noise(layout.column(), props)
            _draw_scatter(layout.column(), props)
        layout.prop(props, "rays_per_pixel")
        col = layout.column()
        col.prop(props, "use_focal_spot")
        if props.use_focal_spot:
            sub = col.column()
            sub.prop(props, "focal_spot_size")
            sub.prop(props, "focal_spot_shape")
            sub.prop(props, "focal_spot_auto_samples")
            if not props.focal_spot_auto_samples:
                sub.prop(props, "focal_spot_samples")


CLASSES = (
    XRAY_PROJECTOR_PT_object,
    XRAY_PROJECTOR_PT_volume,
    XRAY_PROJECTOR_PT_material,
    XRAY_PROJECTOR_PT_main,
    XRAY_PROJECTOR_PT_geometry,
    XRAY_PROJECTOR_PT_time,
    XRAY_PROJECTOR_PT_output,
    XRAY_PROJECTOR_PT_imaging,
    XRAY_PROJECTOR_PT_sampling,
)


register, unregister = bpy.utils.register_classes_factory(CLASSES)
