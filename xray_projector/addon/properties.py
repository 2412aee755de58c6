"""Blender properties: per Blender material (``material.xray``), per object (``ob.xray``) and per
scene (``scene.xray``).

Lengths are stored in millimetres with unit CAMERA, as a camera's sensor size
is: Blender shows and edits them in mm whatever the scene's unit system and
scale, so the physical geometry never changes with the unit scale
(``addon.versioning`` converts files that stored Blender units). Angles are stored in radians
(subtype ANGLE). Every property is animatable (Blender's default). The defaults
come from ``addon.settings`` (``_SCENE_DEFAULTS`` below); ``addon.setting_table``
maps each property to its setting.
"""

import math

import bpy
from bpy.props import (
    BoolProperty,
    EnumProperty,
    FloatProperty,
    FloatVectorProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from . import material_presets, setting_table
from .settings import MaterialSettings, ObjectSettings, Settings, property_defaults

# The defaults are the dataclass defaults of addon.settings (lengths in mm), angles converted to
# radians by addon.setting_table; the properties without a setting of their own
# (the frame range's start and end, the shown view, the geometry overlay's switch) declare theirs here.
_SCENE_DEFAULTS = property_defaults(Settings)
_OBJECT_DEFAULTS = property_defaults(ObjectSettings)
_MATERIAL_DEFAULTS = property_defaults(MaterialSettings)

# Keep the enum item list alive: Blender keeps pointers into these strings.
_MATERIAL_ITEMS = material_presets.enum_items()

# Blender 4.5 warns when a path property is set to a "//" (blend-relative) path unless the
# property says it supports them; older versions know no such option and refuse it.
_PATH_OPTIONS = {"ANIMATABLE", "PATH_SUPPORTS_BLEND_RELATIVE"} if bpy.app.version >= (4, 5, 0) else {"ANIMATABLE"}


def _length_set(self, context):
    """A length set in this session is in mm: the file needs no conversion (``addon.versioning``)."""
    self.lengths_version = setting_table.LENGTHS_VERSION


def _mark_geometry_set(self, context):
    """The user (or an import) chose the geometry: renders no longer fit it automatically."""
    _length_set(self, context)
    self.geometry_set_by_user = True


def _camera_poll(self, obj):
    return obj.type == "CAMERA"


def _preview_view_update(self, context):
    from . import images, overlay

    images.show_view(context.scene, self.preview_view)
    overlay.redraw_viewports()  # the geometry overlay draws the shown view


def _display_update(self, context):
    from . import images

    images.redisplay(context.scene)


def _overlay_update(self, context):
    from . import overlay

    overlay.redraw_viewports()


def _switch_object_material_on(self, context):
    # editing an object's own material means it should win over its Blender materials'
    if not self.use_object_material:
        self.use_object_material = True


def _material_properties(defaults: dict, update=None) -> dict:
    """The X-ray material properties of a Blender material, and of an object that overrides its."""
    return {
        "material": EnumProperty(
            name="Material",
            description="X-ray material of the interior; the presets' μ follows the scene's energy or spectrum",
            items=_MATERIAL_ITEMS,
            default=defaults["material"],
            update=update,
        ),
        "custom_mu": FloatProperty(
            name="μ",
            description="Linear attenuation coefficient of a custom material, in 1/mm, the same at every energy",
            default=defaults["custom_mu"],
            min=0.0,
            soft_max=1.0,
            precision=5,
            step=0.1,
            update=update,
        ),
        "custom_name": StringProperty(
            name="Name",
            description="Material name of a custom material (the same name is one material); "
            "empty: custom_<object or material name>",
            default=defaults["custom_name"],
            update=update,
        ),
        "use_density_override": BoolProperty(
            name="Density Override",
            description="Replace the preset's density; μ scales with it",
            default=defaults["use_density_override"],
            update=update,
        ),
        "density": FloatProperty(
            name="Density",
            description="Density in g/cm³ replacing the preset's",
            default=defaults["density"],
            min=0.0,
            soft_max=25.0,
            precision=3,
            update=update,
        ),
    }


class XrayMaterialSettings(bpy.types.PropertyGroup):
    __annotations__ = _material_properties(_MATERIAL_DEFAULTS)


class XrayObjectSettings(bpy.types.PropertyGroup):
    __annotations__ = {
        "include": BoolProperty(
            name="Include",
            description="Project this object (NURBS surfaces, meshes, curves with a bevel or extrusion, "
            "text and metaballs; it must also be visible and renderable)",
            default=_OBJECT_DEFAULTS["include"],
        ),
        "use_object_material": BoolProperty(
            name="Object Material",
            description="Use the material below for the whole object instead of its Blender materials' "
            "X-ray settings (editing the material below switches this on)",
            default=_OBJECT_DEFAULTS["use_object_material"],
        ),
        **_material_properties(_OBJECT_DEFAULTS, update=_switch_object_material_on),
        "priority": IntProperty(
            name="Priority",
            description="Where objects overlap, the one of highest priority owns the segment "
            "(equal priorities: the first listed wins)",
            default=_OBJECT_DEFAULTS["priority"],
        ),
        "volume_file": StringProperty(
            name="Volume File",
            description="A CT volume that this Empty places: a .npy array indexed [i, j, k], a NIfTI file "
            "(.nii, .nii.gz; needs nibabel) or a folder of one DICOM series (needs pydicom); empty: not a volume",
            default=_OBJECT_DEFAULTS["volume_file"], subtype="FILE_PATH", options=_PATH_OPTIONS,
        ),
        "volume_unit": EnumProperty(
            name="Unit",
            items=[("hu", "HU", "Hounsfield units: water at HU 0, air (or vacuum) at HU -1000"),
                   ("mu", "μ (1/mm)", "Linear attenuation at the scene's energy, scaled across energies as the "
                    "X-ray material below")],
            default=_OBJECT_DEFAULTS["volume_unit"],
        ),
        "volume_voxel_size": FloatVectorProperty(
            name="Voxel Size", description="Voxel size along the Empty's local x, y, z, in mm (.npy files only: "
            "NIfTI and DICOM files carry their own affine)",
            size=3, default=_OBJECT_DEFAULTS["volume_voxel_size"], min=1e-9, subtype="NONE", unit="CAMERA", precision=4,
        ),
        "volume_air": BoolProperty(
            name="Air at HU -1000",
            description="HU -1000 is air (ICRU dry air); off: vacuum",
            default=_OBJECT_DEFAULTS["volume_air"],
        ),
    }


class XraySceneSettings(bpy.types.PropertyGroup):
    # -- geometry ---------------------------------------------------------------
    geometry: EnumProperty(
        name="Geometry",
        items=(
            ("CIRCULAR", "Circular", "Source and detector turn about the world z axis (or the isocenter object)"),
            ("CAMERA", "From Camera", "A Blender camera is the source; the detector sits at SDD along its view axis"),
            # new items go last: a saved file stores an enum by its item's number
            ("HELICAL", "Helical", "The circular trajectory with source and detector rising along z (pitch or "
             "table feed per turn)"),
            ("CONE_VEC", "ASTRA Vectors", "Per-view source, detector centre and pixel vectors from an ASTRA "
             "cone_vec file (.npy or text)"),
            ("RTK", "RTK Geometry", "The projections of an RTK ThreeDCircularProjectionGeometry XML file"),
        ),
        default=_SCENE_DEFAULTS["geometry"], update=_mark_geometry_set,
    )
    sid: FloatProperty(
        name="SID", description="Source to isocenter (rotation axis) distance, in mm",
        default=_SCENE_DEFAULTS["sid"], min=1e-6, subtype="DISTANCE_CAMERA", unit="CAMERA", precision=2,
        update=_mark_geometry_set,
    )
    sdd: FloatProperty(
        name="SDD", description="Source to detector distance, in mm",
        default=_SCENE_DEFAULTS["sdd"], min=1e-6, subtype="DISTANCE_CAMERA", unit="CAMERA", precision=2,
        update=_mark_geometry_set,
    )
    detector_width: IntProperty(
        name="Width", description="Detector columns", default=_SCENE_DEFAULTS["detector_width"], min=1, soft_max=8192,
        subtype="PIXEL",
    )
    detector_height: IntProperty(
        name="Height", description="Detector rows", default=_SCENE_DEFAULTS["detector_height"], min=1, soft_max=8192,
        subtype="PIXEL",
    )
    pixel_size: FloatVectorProperty(
        name="Pixel Size", description="Detector pixel width (U) and height (V), in mm",
        size=2, default=_SCENE_DEFAULTS["pixel_size"], min=1e-9, subtype="NONE", unit="CAMERA", precision=4,
        update=_mark_geometry_set,
    )
    principal_point: FloatVectorProperty(
        name="Principal Point Offset", description="Shift of the principal point from the detector centre, in pixels",
        size=2, default=_SCENE_DEFAULTS["principal_point"], subtype="NONE", precision=3,
    )
    views: IntProperty(
        name="Views", description="Number of projections", default=_SCENE_DEFAULTS["views"], min=1, soft_max=3600,
    )
    arc: FloatProperty(
        name="Arc", description="Angle covered by the views (a full circle does not repeat the first view)",
        default=_SCENE_DEFAULTS["arc"], subtype="ANGLE",
    )
    start_angle: FloatProperty(
        name="Start Angle", description="Angle of the first view; 0 puts the source at -y looking along +y",
        default=_SCENE_DEFAULTS["start_angle"], subtype="ANGLE",
    )
    isocenter: PointerProperty(
        name="Isocenter", type=bpy.types.Object,
        description="Optional object whose location is the centre of rotation (default: the world origin)",
        update=_mark_geometry_set,
    )
    detector_shape: EnumProperty(
        name="Detector Shape",
        items=(
            ("flat", "Flat", "A flat panel perpendicular to the central ray"),
            ("cylindrical", "Cylindrical", "Curved as on clinical CT: columns on a cylinder about an axis parallel "
             "to the rotation axis; a pixel's width is its arc length"),
        ),
        default=_SCENE_DEFAULTS["detector_shape"], update=_mark_geometry_set,
    )
    detector_radius: FloatProperty(
        name="Detector Radius",
        description="Radius of the cylindrical detector, in mm (0: the SDD, its axis through the source)",
        default=_SCENE_DEFAULTS["detector_radius"], min=0.0, subtype="DISTANCE_CAMERA", unit="CAMERA", precision=2,
        update=_mark_geometry_set,
    )
    helical_feed: EnumProperty(
        name="Feed",
        items=(
            ("PITCH", "Pitch", "Table feed per turn in detector heights at the isocenter"),
            ("TABLE_FEED", "Table Feed", "Table feed per turn in mm"),
        ),
        default=_SCENE_DEFAULTS["helical_feed"],
    )
    pitch: FloatProperty(
        name="Pitch", description="Rise per turn over the detector's height at the isocenter (either sign)",
        default=_SCENE_DEFAULTS["pitch"], soft_min=-2.0, soft_max=2.0, precision=3,
    )
    table_feed: FloatProperty(
        name="Table Feed", description="Rise of source and detector along +z per turn, in mm (either sign)",
        default=_SCENE_DEFAULTS["table_feed"], subtype="DISTANCE_CAMERA", unit="CAMERA", precision=2,
        update=_length_set,
    )
    start_z: FloatProperty(
        name="Start Z", description="Height of the source and the central ray at the first view, in mm",
        default=_SCENE_DEFAULTS["start_z"], subtype="DISTANCE_CAMERA", unit="CAMERA", precision=2,
        update=_length_set,
    )
    cone_vec_file: StringProperty(
        name="Vectors File",
        description="ASTRA cone_vec rows, one per view: source, detector centre, u and v (a .npy file or text "
        "rows; // is the .blend file's folder)",
        default=_SCENE_DEFAULTS["cone_vec_file"], subtype="FILE_PATH", options=_PATH_OPTIONS,
    )
    cone_vec_unit: FloatProperty(
        name="Unit (mm)", description="Millimetres per unit of the vectors (ASTRA in voxel units: the voxel size)",
        default=_SCENE_DEFAULTS["cone_vec_unit"], min=1e-9, soft_max=10.0, precision=4,
    )
    rtk_file: StringProperty(
        name="RTK File", description="An RTK ThreeDCircularProjectionGeometry XML file (// is the .blend file's folder)",
        default=_SCENE_DEFAULTS["rtk_file"], subtype="FILE_PATH", options=_PATH_OPTIONS,
    )
    geometry_set_by_user: BoolProperty(
        name="Geometry Set",
        description="The geometry was chosen by hand or imported; off, a render first fits it to the objects "
        "(Fit to Objects)",
        default=False, options={"HIDDEN"},
    )
    lengths_version: IntProperty(
        name="Lengths Version",
        description="How the lengths are stored: 0 in Blender units (files before millimetres), 1 in mm",
        default=0, min=0, options={"HIDDEN"},
    )
    camera: PointerProperty(
        name="Camera", type=bpy.types.Object, poll=_camera_poll,
        description="Camera used as the source (default: the scene camera)",
    )

    # -- time -------------------------------------------------------------------
    time_mode: EnumProperty(
        name="Time",
        items=(
            ("CURRENT", "Current Frame", "Every view at the current frame"),
            ("SWEEP", "Sweep", "View k at its own time, spread evenly over the frame range (first and last frame included)"),
            ("EVERY_FRAME", "Every Frame", "A full set of views at every frame of the range"),
        ),
        default=_SCENE_DEFAULTS["time_mode"],
    )
    use_frame_range: BoolProperty(
        name="Custom Range", description="Use the frame range below instead of the scene's",
        default=_SCENE_DEFAULTS["use_frame_range"],
    )
    frame_start: FloatProperty(name="Start", description="First frame (sub-frames allowed)", default=1.0, precision=3)
    frame_end: FloatProperty(name="End", description="Last frame (sub-frames allowed)", default=250.0, precision=3)
    exposure_time: FloatProperty(
        name="Exposure", description="Frames each view integrates over, centred on its time: motion blur of "
        "moving NURBS surfaces (0: none)",
        default=_SCENE_DEFAULTS["exposure_time"], min=0.0, soft_max=10.0, precision=3,
    )
    exposure_auto_samples: BoolProperty(
        name="Auto Exposure Samples",
        description="One sub-frame per pixel the fastest point travels on the detector during the exposure "
        "(the compute engine's default); off: the Exposure Samples count",
        default=_SCENE_DEFAULTS["exposure_auto_samples"],
    )
    exposure_samples: IntProperty(
        name="Exposure Samples", description="Sub-frame times over the exposure, their signals averaged",
        default=_SCENE_DEFAULTS["exposure_samples"], min=1, max=64,
    )

    # -- output -----------------------------------------------------------------
    output_line_integral: BoolProperty(
        name="Line Integral", description="Sum of μ·L per ray", default=_SCENE_DEFAULTS["output_line_integral"],
    )
    output_intensity: BoolProperty(
        name="Intensity", description="I0·exp(−line integral)", default=_SCENE_DEFAULTS["output_intensity"],
    )
    output_path_length: BoolProperty(
        name="Path Lengths", description="Path length through each material, in mm",
        default=_SCENE_DEFAULTS["output_path_length"],
    )
    output_object_path_length: BoolProperty(
        name="Object Path Lengths", description="Label layer: path length inside each object where it wins by "
        "priority, in mm", default=_SCENE_DEFAULTS["output_object_path_length"],
    )
    output_label: BoolProperty(
        name="Label", description="Label layer: the number (1, 2, ... in the objects' order) of the object with "
        "the longest path in the pixel, 0 where none", default=_SCENE_DEFAULTS["output_label"],
    )
    i0: FloatProperty(name="I0", description="Unattenuated intensity", default=_SCENE_DEFAULTS["i0"], min=1e-30)
    output_dir: StringProperty(
        name="Folder", description="Where EXR files go (// is the .blend file's folder)",
        default=_SCENE_DEFAULTS["output_dir"], subtype="DIR_PATH", options=_PATH_OPTIONS,
    )
    file_naming: EnumProperty(
        name="Naming",
        items=(
            ("VIEWS", "Views", "All views in the folder: view_0000.exr, ... (Every Frame numbers views frame by frame)"),
            ("FRAME_FOLDERS", "Folder per Frame",
             "Every Frame only: frame_0001/view_0000.exr, ...; each frame is written as soon as it is done"),
        ),
        default=_SCENE_DEFAULTS["file_naming"],
    )
    overwrite: BoolProperty(
        name="Overwrite", description="Replace existing files", default=_SCENE_DEFAULTS["overwrite"],
    )
    previews: BoolProperty(
        name="PNG Previews", description="Also write 8-bit PNG previews", default=_SCENE_DEFAULTS["previews"],
    )
    write_files: BoolProperty(
        name="Write Files", description="Write EXR files (else only Blender images)",
        default=_SCENE_DEFAULTS["write_files"],
    )
    write_dicom: BoolProperty(
        name="DICOM", description="Also write the views as one multi-frame DICOM XA file, projections.dcm, with "
        "the geometry in its tags", default=_SCENE_DEFAULTS["write_dicom"],
    )
    dicom_channel: EnumProperty(
        name="DICOM Output",
        items=(
            ("line_integral", "Line Integral", "Store the line integrals"),
            ("intensity", "Intensity", "Store the intensities"),
        ),
        default=_SCENE_DEFAULTS["dicom_channel"],
    )
    dicom_frame_time: FloatProperty(
        name="Frame Time (ms)", description="DICOM Frame Time of each view", default=_SCENE_DEFAULTS["dicom_frame_time"],
        min=1e-3, soft_max=1000.0, precision=1,
    )
    export_toolkit_geometry: BoolProperty(
        name="Toolkit Geometry",
        description="Also write the sweep's geometry for ASTRA (astra_cone_vec.txt), LEAP (leap_modular_beam.npz) "
        "and RTK (rtk_geometry.xml, circular and helical sweeps)",
        default=_SCENE_DEFAULTS["export_toolkit_geometry"],
    )
    preview_view: IntProperty(
        name="Shown View", description="View shown in the X-ray images after a render", default=0, min=0,
        update=_preview_view_update,
    )
    display_auto: BoolProperty(
        name="Auto Window",
        description="Show each view's display image from its own minimum (black) to maximum (white); "
        "off: the Window below. The data images keep the true values",
        default=True, update=_display_update,
    )
    display_window: FloatVectorProperty(
        name="Window", description="Values shown as black and white in the display images (low, high)",
        size=2, default=(0.0, 4.0), update=_display_update,
    )
    show_geometry_overlay: BoolProperty(
        name="Show Geometry",
        description="Draw the source, the detector and field of view of the shown view and, for the circular "
        "geometry, the source's path in the 3D viewports",
        default=False, update=_overlay_update,
    )

    # -- sampling ---------------------------------------------------------------
    sampling: EnumProperty(
        name="Sampling",
        items=(
            ("TOLERANCE", "Tolerance", "The engine chooses the tessellation from the tolerance"),
            ("BLENDER", "Blender Resolution", "Tessellate exactly like Blender (points × resolution per direction)"),
        ),
        default=_SCENE_DEFAULTS["sampling"],
    )
    tolerance: FloatProperty(
        name="Tolerance",
        description="Largest distance between the NURBS surface and its tessellation "
        "(0: automatic, a tenth of a detector pixel at the isocenter)",
        default=_SCENE_DEFAULTS["tolerance"], min=0.0, subtype="DISTANCE_CAMERA", unit="CAMERA", precision=5,
        update=_length_set,
    )

    # -- imaging (docs/scene-format.md, "Imaging settings"); the defaults write nothing, so a
    # scene stays monochromatic and noise-free until "Imaging" is set to the detector model.
    imaging: EnumProperty(
        name="Imaging",
        items=(
            ("MONOCHROMATIC", "Monochromatic", "Lambert-Beer with each material's μ, noise-free"),
            ("DETECTOR", "Detector Model",
             "A spectrum, a detector response and optional photon noise turn path lengths into images"),
        ),
        default=_SCENE_DEFAULTS["imaging"],
    )
    spectrum_source: EnumProperty(
        name="Spectrum",
        items=(
            ("MONOCHROMATIC", "Monochromatic", "One energy"),
            ("CSV", "CSV File", "Rows of 'keV, photons' (a tube model or a measurement), rebinned"),
            ("TUBE", "X-ray Tube", "A tungsten tube spectrum from kVp, anode angle and filtration "
             "(needs the Python package spekpy)"),
        ),
        default=_SCENE_DEFAULTS["spectrum_source"],
    )
    energy_kev: FloatProperty(
        name="Energy (keV)", description="Photon energy of the monochromatic beam",
        default=_SCENE_DEFAULTS["energy_kev"], min=0.001, soft_min=10.0, soft_max=200.0, precision=2,
    )
    spectrum_csv: StringProperty(
        name="CSV File", description="Spectrum file of 'keV, photons' rows (// is the .blend file's folder)",
        default=_SCENE_DEFAULTS["spectrum_csv"], subtype="FILE_PATH", options=_PATH_OPTIONS,
    )
    spectrum_lines: BoolProperty(
        name="Rows as Lines",
        description="Each CSV row is a line at its exact energy (a measured line spectrum); off: the rows sample a "
        "continuum, summed into bins of the bin width split at the materials' absorption edges",
        default=_SCENE_DEFAULTS["spectrum_lines"],
    )
    bin_width_kev: FloatProperty(
        name="Bin Width (keV)",
        description="Width of the energy bins the spectrum is summed into (above 2 keV loses accuracy)",
        default=_SCENE_DEFAULTS["bin_width_kev"], min=0.001, soft_min=0.1, soft_max=5.0, precision=2,
    )
    tube_kvp: FloatProperty(
        name="kVp", description="Peak tube voltage in kV",
        default=_SCENE_DEFAULTS["tube_kvp"], min=1.0, soft_min=30.0, soft_max=150.0, precision=1,
    )
    tube_anode_angle: FloatProperty(
        name="Anode Angle", description="Angle of the anode target",
        default=_SCENE_DEFAULTS["tube_anode_angle"], min=math.radians(0.1), max=math.radians(89.9), subtype="ANGLE",
    )
    tube_filter_al: FloatProperty(
        name="Aluminium (mm)", description="Aluminium filtration of the beam, in mm (0: none)",
        default=_SCENE_DEFAULTS["tube_filter_al"], min=0.0, soft_max=10.0, precision=2,
    )
    tube_filter_cu: FloatProperty(
        name="Copper (mm)", description="Copper filtration of the beam, in mm (0: none)",
        default=_SCENE_DEFAULTS["tube_filter_cu"], min=0.0, soft_max=2.0, precision=2,
    )
    tube_cathode_side: EnumProperty(
        name="Cathode Side",
        description="Heel effect: the detector direction from the anode towards the cathode, along which the "
        "spectrum's intensity and hardness change",
        items=(
            ("NONE", "None", "The central ray's spectrum everywhere"),
            ("+U", "+U", "Cathode towards the detector's last column"),
            ("-U", "-U", "Cathode towards the detector's first column"),
            ("+V", "+V", "Cathode towards the detector's last row"),
            ("-V", "-V", "Cathode towards the detector's first row"),
        ),
        default=_SCENE_DEFAULTS["tube_cathode_side"],
    )
    detector_kind: EnumProperty(
        name="Detector",
        items=(
            ("ENERGY_INTEGRATING", "Energy Integrating", "Signal proportional to the deposited energy"),
            ("PHOTON_COUNTING", "Photon Counting", "Counts photons in energy windows between thresholds"),
        ),
        default=_SCENE_DEFAULTS["detector_kind"],
    )
    thresholds_kev: StringProperty(
        name="Thresholds (keV)",
        description="Increasing energy thresholds in keV, separated by commas; window k counts photons from "
        "threshold k up to the next (the last window is open above), one image per window",
        default=_SCENE_DEFAULTS["thresholds_kev"],
    )
    detector_efficiency: FloatProperty(
        name="Efficiency", description="Quantum efficiency: the fraction of photons the detector registers",
        default=_SCENE_DEFAULTS["detector_efficiency"], min=0.001, max=1.0, subtype="FACTOR",
    )
    psf_sigma: FloatProperty(
        name="Blur (px)", description="Standard deviation of the Gaussian detector blur, in pixels (0: none)",
        default=_SCENE_DEFAULTS["psf_sigma"], min=0.0, soft_max=5.0, precision=2,
    )
    use_noise: BoolProperty(
        name="Noise", description="Draw Poisson photon noise (and electronic noise) from a seeded generator",
        default=_SCENE_DEFAULTS["use_noise"],
    )
    n0: FloatProperty(
        name="Photons per Pixel", description="Photons per pixel of the unattenuated beam, before the efficiency",
        default=_SCENE_DEFAULTS["n0"], min=1e-3, soft_min=1.0, soft_max=1e8, precision=0, step=100000,
    )
    seed: IntProperty(
        name="Seed", description="Seed of the noise generator: the same seed gives the same noise",
        default=_SCENE_DEFAULTS["seed"], min=0,
    )
    electronic_noise: FloatProperty(
        name="Electronic Noise",
        description="Standard deviation of additive Gaussian noise, in counts (photon equivalents)",
        default=_SCENE_DEFAULTS["electronic_noise"], min=0.0, soft_max=100.0, precision=2,
    )
    inverse_square: BoolProperty(
        name="Inverse Square",
        description="The unattenuated beam falls off across the detector as cos³ of the ray's angle (inverse "
        "square and obliquity); the photons per pixel are those at the principal point",
        default=_SCENE_DEFAULTS["inverse_square"],
    )
    use_scatter: BoolProperty(
        name="Scatter", description="A scatter estimate (first order and multiple scatter) from the materials' "
        "path lengths, added to the primary before noise, and a Scatter image (every material needs a "
        "composition; energy-integrating detectors only)",
        default=_SCENE_DEFAULTS["use_scatter"],
    )
    scatter_auto_cells: BoolProperty(
        name="Auto Cells", description="The engine's coarse cells: the detector cut into at most 32 along its "
        "longer side; off: the Cell Size", default=_SCENE_DEFAULTS["scatter_auto_cells"],
    )
    scatter_cell_px: IntProperty(
        name="Cell Size (px)", description="Pixels a side of the coarse cells the scatter is computed on",
        default=_SCENE_DEFAULTS["scatter_cell_px"], min=1, soft_max=64,
    )
    scatter_multiple: BoolProperty(
        name="Multiple Scatter", description="Second and higher orders of scatter (water-slab kernels) besides "
        "the first order; off: the first order only", default=_SCENE_DEFAULTS["scatter_multiple"],
    )
    use_scatter_grid: BoolProperty(
        name="Anti-scatter Grid", description="A focused linear grid, its strips along the detector's v axis",
        default=_SCENE_DEFAULTS["use_scatter_grid"],
    )
    grid_ratio: FloatProperty(
        name="Grid Ratio", description="Strip height over interspace width (up to 16 with Multiple Scatter: the "
                                       "range of its kernel tables)",
        default=_SCENE_DEFAULTS["grid_ratio"], min=1e-3, soft_max=16.0, precision=1,
    )
    grid_lines_per_cm: FloatProperty(
        name="Lines per cm", description="Strip density of the grid",
        default=_SCENE_DEFAULTS["grid_lines_per_cm"], min=1e-3, soft_max=100.0, precision=1,
    )
    grid_primary_transmission: FloatProperty(
        name="Primary Transmission", description="Fraction of the primary beam that passes the grid",
        default=_SCENE_DEFAULTS["grid_primary_transmission"], min=1e-3, max=1.0, subtype="FACTOR",
    )
    grid_penetrable: BoolProperty(
        name="Septal Penetration", description="Strips of the Strip Thickness that photons penetrate, each at "
        "its energy; the primary's transmission follows from them. Off: opaque strips and the Primary Transmission",
        default=_SCENE_DEFAULTS["grid_penetrable"],
    )
    grid_strip_um: FloatProperty(
        name="Strip Thickness (µm)", description="Thickness of the grid's strips, below its pitch",
        default=_SCENE_DEFAULTS["grid_strip_um"], min=1e-3, soft_max=100.0, precision=1,
    )
    grid_strip_material: EnumProperty(
        name="Strips",
        items=(
            ("LEAD", "Lead", "Lead strips, 11.35 g/cm³"),
            ("TUNGSTEN", "Tungsten", "Tungsten strips, 19.3 g/cm³"),
        ),
        default=_SCENE_DEFAULTS["grid_strip_material"],
    )
    grid_interspace: EnumProperty(
        name="Interspace",
        items=(
            ("AIR", "Air", "Air between the strips"),
            ("ALUMINIUM", "Aluminium", "Aluminium between the strips, 2.7 g/cm³"),
        ),
        default=_SCENE_DEFAULTS["grid_interspace"],
    )
    rays_per_pixel: IntProperty(
        name="Rays per Pixel",
        description="n: n × n rays per pixel at sub-pixel centres; a pixel averages their signals "
        "(edges are area-integrated instead of point-sampled)",
        default=_SCENE_DEFAULTS["rays_per_pixel"], min=1, max=16,
    )
    use_focal_spot: BoolProperty(
        name="Focal Spot", description="A finite focal spot instead of a point source (blurs edges)",
        default=_SCENE_DEFAULTS["use_focal_spot"],
    )
    focal_spot_size: FloatVectorProperty(
        name="Size",
        description="Focal spot size seen from the detector, along its u and v: full width (uniform) or FWHM "
        "(Gaussian); 0 along one axis: a line",
        size=2, default=_SCENE_DEFAULTS["focal_spot_size"], min=0.0, subtype="NONE", unit="CAMERA", precision=3,
        update=_length_set,
    )
    focal_spot_shape: EnumProperty(
        name="Shape",
        items=(
            ("UNIFORM", "Uniform", "Equal emission over the spot's full width"),
            ("GAUSSIAN", "Gaussian", "Gaussian emission; the size is its full width at half maximum"),
        ),
        default=_SCENE_DEFAULTS["focal_spot_shape"],
    )
    focal_spot_samples: IntProperty(
        name="Samples", description="n: n × n source positions across the spot",
        default=_SCENE_DEFAULTS["focal_spot_samples"], min=1, max=8,
    )
    focal_spot_auto_samples: BoolProperty(
        name="Auto Samples",
        description="As many source positions as keep the edges' penumbra converged (the compute engine's "
        "\"samples\": \"auto\"); off: the Samples count",
        default=_SCENE_DEFAULTS["focal_spot_auto_samples"],
    )


CLASSES = (XrayMaterialSettings, XrayObjectSettings, XraySceneSettings)


_register_classes, _unregister_classes = bpy.utils.register_classes_factory(CLASSES)


def register():
    _register_classes()
    bpy.types.Object.xray = PointerProperty(type=XrayObjectSettings, name="X-ray")
    bpy.types.Material.xray = PointerProperty(type=XrayMaterialSettings, name="X-ray")
    bpy.types.Scene.xray = PointerProperty(type=XraySceneSettings, name="X-ray")


def unregister():
    del bpy.types.Scene.xray
    del bpy.types.Material.xray
    del bpy.types.Object.xray
    _unregister_classes()
