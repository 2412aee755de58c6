"""Presets, as Blender's camera sensor and Cycles' render presets: the geometry, and the X-ray materials
of the file's Blender materials (a material set).

The presets shipped with the add-on lie in ``xray_projector/presets/<subdir>/`` (registered with
``bpy.utils.register_preset_path``: read-only, as extension files are); *Add Preset* (the +
of the preset menu, ``bl_operators.presets.AddPresetBase``) writes user presets where Blender keeps
them, ``<user scripts>/presets/<subdir>/``. A geometry preset holds the geometry's properties
(lengths in mm, angles in radians); a material-set preset holds the X-ray settings of every Blender
material by name, and applying it leaves the materials the file lacks alone.
"""

from __future__ import annotations

from pathlib import Path

import bpy
from bl_operators.presets import AddPresetBase
from bl_ui.utils import PresetPanel

from .setting_table import GEOMETRY_TYPE_ROWS, MATERIAL, SCENE_ROWS

# not resolved: inside the extension repository, so Blender treats the shipped presets as read-only
PACKAGE = Path(__file__).parent.parent
GEOMETRY_SUBDIR = "xray_projector/geometry"
MATERIALS_SUBDIR = "xray_projector/materials"
# with every geometry type's own fields, so a helical or file geometry's preset keeps them
GEOMETRY_SETTINGS = ("geometry", "sid", "sdd", "detector", "pixel_size", "principal_point", "views", "arc",
                     "start_angle", *(row.name for row in GEOMETRY_TYPE_ROWS))


def _properties(names) -> list:
    """The properties of the settings ``names`` (a pair of ints is two properties)."""
    found = []
    for name in names:
        prop = SCENE_ROWS[name].prop
        found += list(prop) if isinstance(prop, tuple) else [prop]
    return found


class XRAY_PROJECTOR_PT_geometry_presets(PresetPanel, bpy.types.Panel):
    bl_label = "Geometry Presets"
    preset_subdir = GEOMETRY_SUBDIR
    preset_operator = "script.execute_preset"
    preset_add_operator = "xray_projector.geometry_preset_add"


class XRAY_PROJECTOR_OT_geometry_preset_add(AddPresetBase, bpy.types.Operator):
    """Add or remove an X-ray geometry preset"""

    bl_idname = "xray_projector.geometry_preset_add"
    bl_label = "Add X-ray Geometry Preset"
    preset_menu = "XRAY_PROJECTOR_PT_geometry_presets"
    preset_subdir = GEOMETRY_SUBDIR
    preset_defines = ["xray = bpy.context.scene.xray"]
    preset_values = [f"xray.{prop}" for prop in _properties(GEOMETRY_SETTINGS)]


class XRAY_PROJECTOR_PT_material_presets(PresetPanel, bpy.types.Panel):
    bl_label = "Material Set Presets"
    preset_subdir = MATERIALS_SUBDIR
    preset_operator = "script.execute_preset"
    preset_add_operator = "xray_projector.material_preset_add"


class XRAY_PROJECTOR_OT_material_preset_add(AddPresetBase, bpy.types.Operator):
    """Add or remove a preset of the X-ray materials of the file's Blender materials (by name)"""

    bl_idname = "xray_projector.material_preset_add"
    bl_label = "Add X-ray Material Set Preset"
    preset_menu = "XRAY_PROJECTOR_PT_material_presets"
    preset_subdir = MATERIALS_SUBDIR
    # a material the file applying the preset lacks gets a throw-away stand-in instead of a KeyError
    preset_defines = [
        "import collections, types",
        "materials = collections.defaultdict(types.SimpleNamespace, {m.name: m.xray for m in bpy.data.materials})",
    ]

    @property
    def preset_values(self) -> list:
        return [f"materials[{material.name!r}].{row.prop}" for material in bpy.data.materials for row in MATERIAL]


CLASSES = (
    XRAY_PROJECTOR_PT_geometry_presets,
    XRAY_PROJECTOR_OT_geometry_preset_add,
    XRAY_PROJECTOR_PT_material_presets,
    XRAY_PROJECTOR_OT_material_preset_add,
)

_register_classes, _unregister_classes = bpy.utils.register_classes_factory(CLASSES)


def register():
    bpy.utils.register_preset_path(str(PACKAGE))
    _register_classes()


def unregister():
    _unregister_classes()
    bpy.utils.unregister_preset_path(str(PACKAGE))
