"""Menu entries: Render > Render X-ray Projections, File > Import / Export > X-ray Projector Scene (.json).

The entries call the operators of ``addon.operators`` (render, export, and import: ``addon.import_scene``
reading a scene file into the current scene); their errors are one-line reports.
"""

from __future__ import annotations

import bpy

SCENE_FILE_LABEL = "X-ray Projector Scene (.json)"


def _render_menu(self, context):
    self.layout.separator()
    self.layout.operator("xray_projector.render", icon="RENDER_STILL")


def _import_menu(self, context):
    self.layout.operator("xray_projector.import_scene", text=SCENE_FILE_LABEL)


def _export_menu(self, context):
    self.layout.operator("xray_projector.export_scene", text=SCENE_FILE_LABEL)


MENUS = (
    ("TOPBAR_MT_render", _render_menu),
    ("TOPBAR_MT_file_import", _import_menu),
    ("TOPBAR_MT_file_export", _export_menu),
)


def register():
    for menu, draw in MENUS:
        getattr(bpy.types, menu).append(draw)


def unregister():
    for menu, draw in MENUS:
        getattr(bpy.types, menu).remove(draw)
