"""The sweep's geometry drawn in every 3D viewport: source, detector, field of view, trajectory.

With *Show Geometry* on (``scene.xray.show_geometry_overlay``, a display-only property) a
``POST_VIEW`` draw handler draws, for the circular geometry of the X-ray settings, the source
point and the detector frame of the shown view (``scene.xray.preview_view``), the field of view
(lines from the source to the detector's corners) and the circular paths of the source and of
the detector's middle over the sweep's arc, around the isocenter at the current frame.

``sweep_overlay`` is a pure function of the settings (mm, no ``bpy``) built from the very
matrices renders use (``extract.circular_view_matrices``): the source is a matrix's null vector
and the detector corners are the outer corners of its first and last pixels, (-1/2, -1/2) and
(W - 1/2, H - 1/2) in the engine's pixel convention, at the SDD from the source. The handler
only converts to Blender units and draws with the ``gpu`` module's builtin shaders; invalid
settings draw nothing. With the *From Camera* geometry it draws the camera's source and the
detector at the SDD (``camera_overlay``, from ``extract.camera_views``), without a path. A helix
or a file's views (*ASTRA Vectors*, *RTK Geometry*) are drawn from the engine's matrices of the
views (``extract.set_geometry``), the paths through every view's source and detector middle; a
file's detector, whose distance its matrices do not fix, at 1.5 times the world origin's depth.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ..compute.errors import XrayError
from ..compute.geometry import principal_axis, source_position
from .extract import about_centers, circular_view_matrices, set_geometry, view_angles
from .settings import TRAJECTORIES, Settings

log = logging.getLogger(__name__)

TRAJECTORY_STEP_DEG = 2.0  # the drawn paths' step along the arc
SOURCE_MARK = 0.03  # the source's cross: arms of this fraction of the source's distance to the detector
COLORS = {
    "source": (1.0, 0.85, 0.2, 1.0),
    "detector": (0.3, 0.85, 1.0, 1.0),
    "field": (0.3, 0.85, 1.0, 0.35),
    "trajectory": (1.0, 0.55, 0.2, 0.8),
}

_handle = None
_reported: set = set()  # messages of unexpected drawing errors, logged once each


@dataclass(frozen=True)
class SweepOverlay:
    """What the overlay draws, in mm."""

    source: np.ndarray  # (3,) the shown view's source
    # (4, 3) its detector's corners, those of the pixels: (-1/2, -1/2), (W-1/2, -1/2), (W-1/2, H-1/2), (-1/2, H-1/2)
    detector: np.ndarray
    source_path: np.ndarray  # (n, 3) the source over the arc
    detector_path: np.ndarray  # (n, 3) the detector's middle over the arc


def detector_points(matrix: np.ndarray, pixels: np.ndarray, sdd: float) -> np.ndarray:
    """Points (n, 3) mm of the detector at ``pixels`` (n, 2) (u, v): along each pixel's ray, at
    the distance ``sdd`` from the source along the principal ray."""
    matrix = np.asarray(matrix, dtype=np.float64)
    source = source_position(matrix)
    homogeneous = np.column_stack([np.asarray(pixels, dtype=np.float64), np.ones(len(pixels))])
    directions = homogeneous @ np.linalg.inv(matrix[:, :3]).T
    depth = directions @ principal_axis(matrix)
    return source + directions * (sdd / depth)[:, None]


def detector_corners(matrix: np.ndarray, detector: tuple, sdd: float) -> np.ndarray:
    width, height = detector
    corners = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]])
    return detector_points(matrix, corners, sdd)


def trajectory_angles(settings) -> np.ndarray:
    """Angles (degrees) from the start over the whole arc, both ends included (a full circle closes)."""
    steps = max(1, math.ceil(abs(settings.arc) / TRAJECTORY_STEP_DEG))
    return settings.start_angle + settings.arc * np.arange(steps + 1) / steps


def sweep_overlay(settings, center_mm, view: int) -> SweepOverlay:
    """The overlay of a circular, helical or file geometry (the first two about ``center_mm``, the
    isocenter), ``view`` shown (taken modulo the views of a set)."""
    if settings.geometry != "CIRCULAR":
        return _views_overlay(settings, center_mm, view)
    center = np.asarray(center_mm, dtype=np.float64)
    angles = view_angles(settings, int(settings.views))
    shown = circular_view_matrices(settings, angles[[int(view) % len(angles)]], center[None])[0]
    path_angles = trajectory_angles(settings)
    path = circular_view_matrices(settings, path_angles, np.repeat(center[None], len(path_angles), axis=0))
    return _overlay_of(settings, shown, path, settings.sdd)


def _views_overlay(settings, center_mm, view: int) -> SweepOverlay:
    """A helix or a file's views from the engine's matrices (``extract.set_geometry``), the paths
    through every view's source and detector middle."""
    center = np.asarray(center_mm, dtype=np.float64) if settings.geometry in TRAJECTORIES else np.zeros(3)
    views = set_geometry(settings).matrices
    views = about_centers(views, np.repeat(center[None], len(views), axis=0))
    shown = views[int(view) % len(views)]
    if settings.geometry in TRAJECTORIES:
        return _overlay_of(settings, shown, views, settings.sdd)
    # a file's matrices fix the rays, not where the detector lies: drawn as far beyond the world origin
    # as the default SDD lies beyond the default SID
    origin_depth = float(-source_position(shown) @ principal_axis(shown))
    return _overlay_of(settings, shown, views, origin_depth * Settings.sdd / Settings.sid)


def _overlay_of(settings, shown: np.ndarray, path: np.ndarray, sdd: float) -> SweepOverlay:
    width, height = settings.detector
    middle = np.array([[(width - 1) / 2.0, (height - 1) / 2.0]])
    return SweepOverlay(
        source=source_position(shown),
        detector=detector_corners(shown, settings.detector, sdd),
        source_path=np.array([source_position(m) for m in path]),
        detector_path=np.array([detector_points(m, middle, sdd)[0] for m in path]),
    )


def overlay_segments(overlay: SweepOverlay) -> dict:
    """Line segments (pairs of points, mm) by colour key: a cross on the source, the detector
    frame, the field of view and both paths."""
    corners = overlay.detector
    arm = SOURCE_MARK * np.linalg.norm(corners.mean(axis=0) - overlay.source)
    cross = [overlay.source + sign * arm * axis for axis in np.eye(3) for sign in (-1.0, 1.0)]
    frame = [p for k in range(4) for p in (corners[k], corners[(k + 1) % 4])]
    field = [p for corner in corners for p in (overlay.source, corner)]
    paths = [p for path in (overlay.source_path, overlay.detector_path)
             for a, b in zip(path[:-1], path[1:]) for p in (a, b)]
    return {"source": np.array(cross), "detector": np.array(frame), "field": np.array(field),
            "trajectory": np.array(paths)}


# --------------------------------------------------------------------------- drawing


def camera_overlay(matrix: np.ndarray, detector: tuple, sdd: float) -> SweepOverlay:
    """The overlay of one view from a camera: its source and detector; it has no path."""
    no_path = np.zeros((0, 3))
    return SweepOverlay(source_position(matrix), detector_corners(matrix, detector, sdd), no_path, no_path)


def scene_overlay(scene) -> SweepOverlay | None:
    """The overlay of ``scene``'s X-ray settings; None for the camera geometry without a camera."""
    from .settings import scene_settings

    settings = scene_settings(scene).check()
    if settings.geometry == "CAMERA":
        return _scene_camera_overlay(scene, settings)
    center = np.zeros(3)
    if settings.isocenter is not None:
        center = np.array(settings.isocenter.matrix_world.translation, dtype=np.float64) * settings.mm_per_unit
    return sweep_overlay(settings, center, scene.xray.preview_view)


def _scene_camera_overlay(scene, settings) -> SweepOverlay | None:
    from .camera import lens_of
    from .extract import camera_views

    camera = settings.camera or scene.camera
    if camera is None or camera.type != "CAMERA":
        return None  # the panel says what is missing
    matrices, _ = camera_views(scene, settings, [(np.array(camera.matrix_world, dtype=np.float64), lens_of(camera))])
    return camera_overlay(matrices[0], settings.detector, settings.sdd)


def draw_overlay() -> None:
    """The draw handler: the overlay of the context's scene when its *Show Geometry* is on."""
    import bpy

    scene = getattr(bpy.context, "scene", None)
    props = getattr(scene, "xray", None)
    if props is None or not props.show_geometry_overlay:
        return
    try:
        overlay = scene_overlay(scene)
        if overlay is not None:
            from .settings import mm_per_unit

            _draw(overlay, mm_per_unit(scene))
    except XrayError:
        return  # an invalid setting: the panel and the render report it
    except Exception as exc:  # a bug: logged once, never raised into Blender's drawing
        if str(exc) not in _reported:
            _reported.add(str(exc))
            log.exception("X-ray geometry overlay failed")


def _draw(overlay: SweepOverlay, mm_per_unit: float) -> None:
    import gpu
    from gpu_extras.batch import batch_for_shader

    gpu.state.blend_set("ALPHA")
    lines = gpu.shader.from_builtin("POLYLINE_UNIFORM_COLOR")
    lines.uniform_float("viewportSize", gpu.state.viewport_get()[2:])
    lines.uniform_float("lineWidth", 1.5)
    for key, segments in overlay_segments(overlay).items():
        if len(segments):
            lines.uniform_float("color", COLORS[key])
            batch_for_shader(lines, "LINES", {"pos": (segments / mm_per_unit).tolist()}).draw(lines)
    gpu.state.blend_set("NONE")


def redraw_viewports() -> None:
    """Redraw every 3D viewport (the overlay's switch and settings changed)."""
    import bpy

    for window in getattr(bpy.context.window_manager, "windows", ()):
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


def register():
    import bpy

    global _handle
    if _handle is None:
        _handle = bpy.types.SpaceView3D.draw_handler_add(draw_overlay, (), "WINDOW", "POST_VIEW")


def unregister():
    import bpy

    global _handle
    if _handle is not None:
        bpy.types.SpaceView3D.draw_handler_remove(_handle, "WINDOW")
        _handle = None
