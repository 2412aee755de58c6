"""Stepping a render's results with the timeline: the current frame picks the view shown.

After a render of the *Render X-ray Projections* button (``bpy.ops.xray_projector.render``,
``api.render_scene``), a change of the current frame (``frame_change_post``: the timeline, the
arrow keys, playback, ``scene.frame_set``) shows the view rendered at that frame in the X-ray
images: the view whose time is nearest the frame (sub-frames included), and where several views
share that time (*Every Frame*: a full set per frame; *Current Frame*: every view at one frame)
the one at the same place among them as the view shown, so stepping frames keeps the angle and
*Shown View* steps the angles. It sets *Shown View*, whose update shows the view. A keyframed
*Shown View* wins: its animated value is shown instead (a frame -> view mapping of the user's own).

The handler leaves alone every frame change that is not the user's: the add-on's own, which
sample the scene at the views' times (``set_frame``, the one way the add-on changes the frame),
and those while Blender renders (``render_init`` until ``render_complete`` or ``render_cancel``:
the render engine's animation steps the frames of the scene it renders).
"""

from __future__ import annotations

import math

import bpy
import numpy as np
from bpy.app.handlers import persistent

from . import images
from .import_scene import action_fcurves

SHOWN_VIEW_PATH = "xray.preview_view"

_own_frame_changes = 0  # nesting depth of set_frame
_blender_rendering = False


def set_frame(scene, time: float) -> None:
    """Go to frame ``time`` (its fraction as the sub-frame) without the handler swapping images."""
    global _own_frame_changes
    frame = math.floor(time)
    _own_frame_changes += 1
    try:
        scene.frame_set(int(frame), subframe=float(time - frame))
    finally:
        _own_frame_changes -= 1


def view_for_frame(times, shown: int, frame: float) -> int:
    """The view of a render with view ``times`` (frames) to show at ``frame`` while view ``shown`` is shown."""
    times = np.asarray(times, dtype=np.float64)
    shown = min(max(int(shown), 0), len(times) - 1)
    nearest = times[np.argmin(np.abs(times - frame))]
    group = np.flatnonzero(times == nearest)
    place = int(np.searchsorted(np.flatnonzero(times == times[shown]), shown))
    return int(group[min(place, len(group) - 1)])


def _shown_view_is_animated(scene) -> bool:
    animation = scene.animation_data
    action = animation.action if animation is not None else None
    return action is not None and any(fc.data_path == SHOWN_VIEW_PATH for fc in action_fcurves(action, scene))


def show_frame(scene) -> None:
    """Show the last render's view at the current frame (see the module docstring)."""
    metadata = images.render_metadata(scene)
    props = getattr(scene, "xray", None)
    if not metadata or props is None:
        return
    if _shown_view_is_animated(scene):
        images.show_view(scene, props.preview_view)  # an animated value reaches no update callback
        return
    frame = scene.frame_current + scene.frame_subframe
    view = view_for_frame([entry["time"] for entry in metadata], props.preview_view, frame)
    if view != props.preview_view:
        props.preview_view = view  # its update shows the view


@persistent
def _frame_changed(scene, _depsgraph=None) -> None:
    if _own_frame_changes or _blender_rendering:
        return
    show_frame(scene)


@persistent
def _render_started(*_args) -> None:
    global _blender_rendering
    _blender_rendering = True


@persistent
def _render_ended(*_args) -> None:
    global _blender_rendering
    _blender_rendering = False


_HANDLERS = (
    (bpy.app.handlers.frame_change_post, _frame_changed),
    (bpy.app.handlers.render_init, _render_started),
    (bpy.app.handlers.render_complete, _render_ended),
    (bpy.app.handlers.render_cancel, _render_ended),
)


def register():
    for handlers, handler in _HANDLERS:
        handlers.append(handler)


def unregister():
    global _blender_rendering
    for handlers, handler in _HANDLERS:
        if handler in handlers:
            handlers.remove(handler)
    _blender_rendering = False
