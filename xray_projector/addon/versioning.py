"""Files saved before the lengths were millimetres keep their geometry.

Up to ``lengths_version`` 0 the length settings (SID, SDD, pixel size, tolerance, focal
spot size) were stored in Blender units, so their physical size changed with the scene's
unit scale. Since version 1 they are millimetres (``addon.setting_table``, kind
``length``). After a file is loaded (``load_post``, and for the open file when the add-on
is enabled) each scene of version 0 has every stored length, and its keyframes, multiplied
by the scene's millimetres per Blender unit; a value never set is the default, in mm now. A
scene that stored any geometry setting counts as set by the user (no automatic Fit to Objects).
Before saving (``save_pre``) every scene is stamped with the current version, so a file
saved by this code is never converted twice.

A file that stored a focal spot's *Samples* but no *Auto Samples* (saved before the switch
existed; the panel shows *Samples* only with the switch off, which stores it) keeps its count:
*Auto Samples* is switched off after loading.
"""

from __future__ import annotations

import logging

import bpy

from . import setting_table
from .import_scene import action_fcurves
from .settings import mm_per_unit

log = logging.getLogger(__name__)

LENGTHS_VERSION = setting_table.LENGTHS_VERSION
LENGTH_PROPERTIES = tuple(row.prop for row in setting_table.SCENE if row.kind in ("length", "length_pair"))


def migrate_scene(scene) -> bool:
    """Convert the lengths of a version-0 scene to mm; True if anything was converted."""
    props = getattr(scene, "xray", None)
    if props is None or props.lengths_version >= LENGTHS_VERSION:
        return False
    factor = mm_per_unit(scene)
    converted = [name for name in LENGTH_PROPERTIES if props.is_property_set(name)]
    for name in converted:
        value = getattr(props, name)
        setattr(props, name, tuple(v * factor for v in value) if hasattr(value, "__len__") else value * factor)
    animated = _scale_keyframes(scene, factor)
    props.lengths_version = LENGTHS_VERSION
    if any(props.is_property_set(name) for name in setting_table.FITTED_PROPERTIES) or animated:
        props.geometry_set_by_user = True  # a saved geometry is kept, not fitted before each render
    if converted or animated:
        log.info("scene %r: lengths %s converted from Blender units to mm (x %g)", scene.name,
                 ", ".join(sorted(set(converted) | animated)), factor)
    return bool(converted or animated)


def _scale_keyframes(scene, factor: float) -> set:
    """Multiply the keyframes of the length properties by ``factor``; the names of those animated."""
    action = getattr(scene.animation_data, "action", None) if scene.animation_data else None
    if action is None:
        return set()
    paths = {f"xray.{name}": name for name in LENGTH_PROPERTIES}
    animated = set()
    for fc in action_fcurves(action, scene):
        if fc.data_path not in paths:
            continue
        animated.add(paths[fc.data_path])
        for key in fc.keyframe_points:
            key.co[1] *= factor
            key.handle_left[1] *= factor
            key.handle_right[1] *= factor
        fc.update()
    return animated


def keep_focal_spot_count(scene) -> bool:
    """A file saved before *Auto Samples* existed keeps the focal spot's sample count it stored (the
    switch, new and on by default, would replace it by the engine's automatic count); True if kept."""
    props = getattr(scene, "xray", None)
    if props is None or not props.is_property_set("focal_spot_samples"):
        return False
    if props.is_property_set("focal_spot_auto_samples"):
        return False
    props.focal_spot_auto_samples = False
    return True


def migrate_all() -> None:
    for scene in bpy.data.scenes:
        migrate_scene(scene)
        keep_focal_spot_count(scene)


@bpy.app.handlers.persistent
def _after_load(_dummy=None):
    migrate_all()


@bpy.app.handlers.persistent
def _before_save(_dummy=None):
    for scene in bpy.data.scenes:
        props = getattr(scene, "xray", None)
        if props is not None and props.lengths_version < LENGTHS_VERSION:
            # a scene made in this session (or already converted): its lengths are mm
            props.lengths_version = LENGTHS_VERSION


def register():
    bpy.app.handlers.load_post.append(_after_load)
    bpy.app.handlers.save_pre.append(_before_save)
    try:
        migrate_all()  # the file already open when the add-on is enabled
    except AttributeError:  # Blender's start-up: bpy.data is not readable yet; load_post follows
        pass


def unregister():
    for handlers, handler in ((bpy.app.handlers.load_post, _after_load), (bpy.app.handlers.save_pre, _before_save)):
        if handler in handlers:
            handlers.remove(handler)
