"""Blender properties: per object (``ob.xray``) and per scene (``scene.xray``).

Lengths are stored in Blender units (subtype DISTANCE, unit LENGTH) so they
display and edit in the scene's unit system; ``addon.settings`` converts them
to millimetres with the scene's unit scale. Angles are stored in radians
(subtype ANGLE). Every property is animatable (Blender's default).
"""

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

from . import materials

# Keep the enum item list alive: Blender keeps pointers into these strings.
_MATERIAL_ITEMS = materials.enum_items()


def _camera_poll(self, obj):
    return obj.type == "CAMERA"


def _preview_view_update(self, context):
    from . import images

    images.show_view(context.scene, self.preview_view)


class XrayObjectSettings(bpy.types.PropertyGroup):
    include: BoolProperty(
        name="Include",
        description="Project this object (NURBS surfaces and meshes; it must also be visible and renderable)",
        default=True,
    )
    material: EnumProperty(
        name="Material",
        description="X-ray material of the object's interior",
        items=_MATERIAL_ITEMS,
        default=materials.DEFAULT,
    )
    custom_mu: FloatProperty(
        name="μ",
        description="Linear attenuation coefficient of a custom material, in 1/mm",
        default=0.01916,
        min=0.0,
        soft_max=1.0,
        precision=5,
        step=0.1,
    )
    custom_name: StringProperty(
        name="Name",
        description="Material name of a custom material (objects with the same name share it); "
        "empty: custom_<object name>",
        default="",
    )
    use_density_override: BoolProperty(
        name="Density Override",
        description="Replace the preset's density; μ scales with it",
        default=False,
    )
    density: FloatProperty(
        name="Density",
        description="Density in g/cm³ replacing the preset's",
        default=1.0,
        min=0.0,
        soft_max=25.0,
        precision=3,
    )
    priority: IntProperty(
        name="Priority",
        description="Where objects overlap, the one of highest priority owns the segment "
        "(equal priorities: the first listed wins)",
        default=0,
    )


class XraySceneSettings(bpy.types.PropertyGroup):
    # -- geometry ---------------------------------------------------------------
    geometry: EnumProperty(
        name="Geometry",
        items=(
            ("CIRCULAR", "Circular", "Source and detector turn about the world z axis (or the isocenter object)"),
            ("CAMERA", "From Camera", "A Blender camera is the source; the detector sits at SDD along its view axis"),
        ),
        default="CIRCULAR",
    )
    sid: FloatProperty(
        name="SID", description="Source to isocenter (rotation axis) distance",
        default=0.8, min=1e-6, subtype="DISTANCE", unit="LENGTH", precision=4,
    )
    sdd: FloatProperty(
        name="SDD", description="Source to detector distance",
        default=1.2, min=1e-6, subtype="DISTANCE", unit="LENGTH", precision=4,
    )
    detector_width: IntProperty(name="Width", description="Detector columns", default=640, min=1, soft_max=8192)
    detector_height: IntProperty(name="Height", description="Detector rows", default=480, min=1, soft_max=8192)
    pixel_size: FloatVectorProperty(
        name="Pixel Size", description="Detector pixel width and height",
        size=2, default=(0.00075, 0.00075), min=1e-9, subtype="NONE", unit="LENGTH", precision=5,
    )
    principal_point: FloatVectorProperty(
        name="Principal Point Offset", description="Shift of the principal point from the detector centre, in pixels",
        size=2, default=(0.0, 0.0), subtype="NONE", precision=3,
    )
    views: IntProperty(name="Views", description="Number of projections", default=360, min=1, soft_max=3600)
    arc: FloatProperty(
        name="Arc", description="Angle covered by the views (a full circle does not repeat the first view)",
        default=6.283185307179586, subtype="ANGLE",
    )
    start_angle: FloatProperty(
        name="Start Angle", description="Angle of the first view; 0 puts the source at -y looking along +y",
        default=0.0, subtype="ANGLE",
    )
    isocenter: PointerProperty(
        name="Isocenter", type=bpy.types.Object,
        description="Optional object whose location is the centre of rotation (default: the world origin)",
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
        default="CURRENT",
    )
    use_frame_range: BoolProperty(
        name="Custom Range", description="Use the frame range below instead of the scene's", default=False,
    )
    frame_start: FloatProperty(name="Start", description="First frame (sub-frames allowed)", default=1.0, precision=3)
    frame_end: FloatProperty(name="End", description="Last frame (sub-frames allowed)", default=250.0, precision=3)

    # -- output -----------------------------------------------------------------
    output_line_integral: BoolProperty(name="Line Integral", description="Sum of μ·L per ray", default=True)
    output_intensity: BoolProperty(name="Intensity", description="I0·exp(−line integral)", default=False)
    output_path_length: BoolProperty(
        name="Path Lengths", description="Path length through each material, in mm", default=False,
    )
    i0: FloatProperty(name="I0", description="Unattenuated intensity", default=1.0, min=1e-30)
    output_dir: StringProperty(
        name="Folder", description="Where EXR files go (// is the .blend file's folder)",
        default="//xray/", subtype="DIR_PATH",
    )
    file_naming: EnumProperty(
        name="Naming",
        items=(
            ("VIEWS", "Views", "All views in the folder: view_0000.exr, ... (Every Frame numbers views frame by frame)"),
            ("FRAME_FOLDERS", "Folder per Frame",
             "Every Frame only: frame_0001/view_0000.exr, ...; each frame is written as soon as it is done"),
        ),
        default="VIEWS",
    )
    overwrite: BoolProperty(name="Overwrite", description="Replace existing files", default=False)
    previews: BoolProperty(name="PNG Previews", description="Also write 8-bit PNG previews", default=True)
    write_files: BoolProperty(name="Write Files", description="Write EXR files (else only Blender images)", default=True)
    preview_view: IntProperty(
        name="Shown View", description="View shown in the X-ray images after a render", default=0, min=0,
        update=_preview_view_update,
    )

    # -- sampling ---------------------------------------------------------------
    sampling: EnumProperty(
        name="Sampling",
        items=(
            ("TOLERANCE", "Tolerance", "The engine chooses the tessellation from the tolerance"),
            ("BLENDER", "Blender Resolution", "Tessellate exactly like Blender (points × resolution per direction)"),
        ),
        default="TOLERANCE",
    )
    tolerance: FloatProperty(
        name="Tolerance",
        description="Largest distance between the NURBS surface and its tessellation "
        "(0: automatic, a tenth of a detector pixel at the isocenter)",
        default=0.0, min=0.0, subtype="DISTANCE", unit="LENGTH", precision=6,
    )


CLASSES = (XrayObjectSettings, XraySceneSettings)


_register_classes, _unregister_classes = bpy.utils.register_classes_factory(CLASSES)


def register():
    _register_classes()
    bpy.types.Object.xray = PointerProperty(type=XrayObjectSettings, name="X-ray")
    bpy.types.Scene.xray = PointerProperty(type=XraySceneSettings, name="X-ray")


def unregister():
    del bpy.types.Scene.xray
    del bpy.types.Object.xray
    _unregister_classes()
