"""The live X-ray preview of the 3D viewport (Rendered shading with the X-ray Projector engine).

The engine (``addon/engine.py``) forwards ``view_update`` and ``view_draw`` here.
What a preview needs is split in two, by what invalidates it:

* the scene: the included objects at the current frame, read by ``addon/extract.py``
  (``build_scene_dict``, the render's own extraction) and loaded by ``compute.load_scene``,
  with the projector's prepared tables (``Projector.prepare``). Object edits, the frame and
  the X-ray settings invalidate it. ``view_update`` only notes that: the extraction changes
  the scene (it sets the frame and links temporary copies of NURBS surfaces), which Blender
  does not allow while it evaluates or draws, so it runs from a one-shot timer;
* the view: every draw projects with the region's own perspective matrix
  (``viewport_matrix``), so orbiting, zooming and looking through the camera only re-render.

The view is rendered by the engine's render path (``rendering.render_on`` with the kept
projector, whose programs ``compute/opencl/cache.py`` keeps per context) at a pixel budget:
``CPU_LONGER_SIDE`` pixels along the longer side on a CPU device, the region's own size on a
GPU (``compute.opencl.device.is_gpu``). It is drawn as the transmission exp(-line integral)
(air white, dense material dark), stretched over the region. A problem (an invalid setting,
an object reaching behind the viewer, no OpenCL) draws nothing and shows its one-line message
in the viewport's render status (``engine.update_stats``); nothing is raised.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from ..compute.errors import XrayError
from .errors import SettingsError

log = logging.getLogger(__name__)

CPU_LONGER_SIDE = 256  # pixels along the longer side of a preview on a CPU device
VIEW_SOURCE = "X-ray preview"  # how messages name the viewport's view


# --------------------------------------------------------------------------- the view's projection


def viewport_matrix(perspective, image_size: tuple, mm_per_unit: float) -> np.ndarray:
    """The engine's 3x4 projection matrix (mm) of an image of ``image_size`` (W, H) pixels covering
    a 3D viewport region whose ``perspective`` matrix (Blender's ``RegionView3D.perspective_matrix``,
    world units to clip space) is given.

    Clip space maps the region to x, y in [-1, 1] (y up) after division by ``w``; the engine's pixel
    ``(i, j)`` is centred at ``u = i, v = j`` with row 0 at the top, so
    ``u = (x + 1) W / 2 - 1/2`` and ``v = (1 - y) H / 2 - 1/2``. World points are scaled from
    Blender units to mm, and the matrix is scaled so that ``w`` is the depth in mm in front of the
    viewer. An orthographic view (no point source) is refused.
    """
    clip = np.asarray(perspective, dtype=np.float64).reshape(4, 4)
    if not np.any(clip[3, :3]):
        raise SettingsError(
            f"{VIEW_SOURCE}: the view is orthographic, but x-rays come from a point source; switch the "
            "view to perspective (View > Perspective/Orthographic, numpad 5)"
        )
    width, height = int(image_size[0]), int(image_size[1])
    to_pixels = np.array([
        [width / 2.0, 0.0, 0.0, (width - 1) / 2.0],
        [0.0, -height / 2.0, 0.0, (height - 1) / 2.0],
        [0.0, 0.0, 0.0, 1.0],
    ])
    matrix = to_pixels @ clip
    matrix[:, :3] /= float(mm_per_unit)
    return matrix / np.linalg.norm(matrix[2, :3])


def preview_size(region_size: tuple, on_gpu: bool) -> tuple:
    """Pixels (W, H) of the preview of a region: the region's own on a GPU, else at most
    ``CPU_LONGER_SIDE`` along the longer side, with the region's aspect."""
    width, height = max(1, int(region_size[0])), max(1, int(region_size[1]))
    if on_gpu or max(width, height) <= CPU_LONGER_SIDE:
        return width, height
    scale = CPU_LONGER_SIDE / max(width, height)
    return max(1, round(width * scale)), max(1, round(height * scale))


def pixel_pitch(matrix: np.ndarray) -> tuple:
    """(du, dv): the size of a pixel 1 mm in front of the source along the principal ray (the
    geometry's pixel size; the matrix alone decides the rays)."""
    rows = np.asarray(matrix, dtype=np.float64)[:, :3]
    axis = rows[2] / np.linalg.norm(rows[2])
    focal = [np.linalg.norm(row - (row @ axis) * axis) for row in rows[:2]]
    return 1.0 / focal[0], 1.0 / focal[1]


def display_pixels(line_integral: np.ndarray) -> np.ndarray:
    """(H, W, 4) float32 RGBA, bottom row first (as textures are): the transmission exp(-line
    integral) as grey, alpha 1."""
    transmission = np.exp(-np.asarray(line_integral, dtype=np.float64))[::-1]
    rgba = np.empty(transmission.shape + (4,), dtype=np.float32)
    rgba[..., :3] = transmission[..., None]
    rgba[..., 3] = 1.0
    return rgba


# --------------------------------------------------------------------------- the scene of a preview


def preview_settings(scene):
    """The scene's X-ray settings as a preview reads its objects: the current frame, one view, no
    files. The preview's own view replaces the geometry, so only a circular geometry's SID and SDD
    (for the automatic tolerance) are read; a camera geometry's SID is put between source and detector."""
    from .settings import Settings, scene_settings

    settings = scene_settings(scene)
    # the viewport's own pinhole view: no curved detector, no files
    overrides = dict(geometry="CIRCULAR", detector_shape="flat", time_mode="CURRENT", views=1, write_files=False,
                     write_dicom=False, export_toolkit_geometry=False, outputs=("line_integral",))
    if not settings.sid < settings.sdd:
        overrides["sid"] = settings.sdd * Settings.sid / Settings.sdd
    return settings.replace(**overrides)


@dataclasses.dataclass
class PreviewScene:
    """A preview's scene: the compute scene at one time, its device, projector and prepared tables."""

    scene: object  # compute.scene.model.Scene
    time: float
    settings: object  # the Settings it was read with
    projector: object
    prepared: object


def read_scene(scene) -> PreviewScene:
    """Read ``scene`` at its current frame as a preview renders it (``XrayError`` naming the fault)."""
    from .. import compute
    from ..compute.opencl.device import choose_device
    from ..compute.rendering import get_projector
    from .extract import build_scene_dict

    settings = preview_settings(scene)
    extraction = build_scene_dict(scene, settings)
    loaded = compute.load_scene(extraction.scene, allow_outside_paths=True)
    loaded.source = VIEW_SOURCE
    projector = get_projector(choose_device(settings.device), settings.strategy)
    return PreviewScene(loaded, float(loaded.geometry.times[0]), settings, projector, projector.prepare(loaded))


def render_view(preview: PreviewScene, matrix: np.ndarray, image_size: tuple) -> np.ndarray:
    """The line integral (H, W) float32 of ``preview`` through ``matrix`` (mm, engine conventions)."""
    from ..compute.geometry import Geometry, check_in_front_of_the_source
    from ..compute.rendering import render_on

    geometry = Geometry(np.asarray(matrix, dtype=np.float64)[None], tuple(image_size), pixel_pitch(matrix),
                        times=np.array([preview.time]))
    check_in_front_of_the_source(preview.scene.objects, geometry, VIEW_SOURCE)
    scene = dataclasses.replace(preview.scene, geometry=geometry)
    # looking away from every object shows air, no fault: no warning at each redraw
    return render_on(preview.projector, scene, [0], ("line_integral",), prepared=preview.prepared,
                     warn_blank=False)["line_integral"][0]


# --------------------------------------------------------------------------- the engine's callbacks


class Preview:
    """What one viewport engine keeps between draws: its scene (or why there is none), the last
    image and the view it was rendered for."""

    def __init__(self):
        self.scene: PreviewScene | None = None
        self.error: str | None = None
        self.stale = True  # the scene must be read again
        self.reading = False  # updates while the scene is read are the reading's own (frame_set, copies)
        self.timer = None
        self.image_key = None
        self.image: np.ndarray | None = None
        self.texture = None

    def note_updates(self, scene, depsgraph) -> None:
        """Mark the scene stale when an object, the frame or the X-ray settings changed; after a
        failed reading, at any change (it may be the fix)."""
        from .extract import TMP_PREFIX

        if self.reading:
            return
        if (self.scene is None or _scene_time(scene) != self.scene.time
                or _settings_changed(scene, self.scene.settings)
                or any(_touches_objects(update, TMP_PREFIX) for update in depsgraph.updates)):
            self.stale = True

    def refresh(self, scene) -> None:
        """Read the scene again (from a timer, or directly in background mode)."""
        self.image_key = None
        self.reading = True
        try:
            self.scene, self.error = read_scene(scene), None
        except XrayError as exc:
            self.scene, self.error = None, _message(exc)
        except Exception as exc:  # a bug or a broken install: one line in the viewport, the traceback in the log
            log.exception("X-ray preview: reading the scene failed")
            self.scene, self.error = None, f"X-ray preview failed: {type(exc).__name__}: {exc}"
        finally:
            self.reading, self.stale = False, False

    def view_image(self, perspective, region_size: tuple, mm_per_unit: float) -> np.ndarray:
        """The line integral of the region's view (cached while view and scene stay); ``XrayError``
        when it cannot be rendered."""
        if self.scene is None:
            raise SettingsError(self.error or f"{VIEW_SOURCE}: reading the scene")
        from ..compute.opencl.device import is_gpu

        size = preview_size(region_size, is_gpu(self.scene.projector.device))
        matrix = viewport_matrix(perspective, size, mm_per_unit)
        key = (size, matrix.tobytes(), id(self.scene))
        if key != self.image_key:
            self.image, self.image_key, self.texture = render_view(self.scene, matrix, size), key, None
        return self.image


def _scene_time(scene) -> float:
    return float(scene.frame_current + scene.frame_subframe)


def _settings_changed(scene, settings) -> bool:
    try:
        return preview_settings(scene) != settings
    except XrayError:
        return True  # a setting just became invalid: reading the scene reports it


# data blocks whose edits can change the projected objects (materials: their X-ray settings), and
# object types that never do (the view comes from the region, not from a camera)
_PROJECTED_KINDS = {"Object", "Mesh", "Curve", "SurfaceCurve", "TextCurve", "MetaBall", "Collection", "Key", "Material"}
_UNPROJECTED_OBJECT_TYPES = {"CAMERA", "LIGHT", "LIGHT_PROBE", "SPEAKER"}


def _touches_objects(update, tmp_prefix: str) -> bool:
    """Whether a depsgraph update may change what the preview projects: an object (not one of the
    extraction's temporary copies), its mesh or curve data, or a collection."""
    try:
        block = update.id.original
        kind = type(block).__name__
        name = block.name
    except (AttributeError, ReferenceError):
        return True
    if name.startswith(tmp_prefix):
        return False
    return kind in _PROJECTED_KINDS and getattr(block, "type", "") not in _UNPROJECTED_OBJECT_TYPES


def _message(exc: Exception) -> str:
    from .job import user_message

    return user_message(exc)


def preview_of(engine) -> Preview:
    preview = getattr(engine, "xray_preview", None)
    if preview is None:
        preview = Preview()
        engine.xray_preview = preview
    return preview


def view_update(engine, context, depsgraph) -> None:
    """Note what changed; the scene is read again from a timer (never while Blender evaluates)."""
    try:
        preview = preview_of(engine)
        preview.note_updates(depsgraph.scene, depsgraph)
        if preview.stale:
            _schedule_refresh(preview, depsgraph.scene)
    except Exception:  # a bug must not break the viewport: the log keeps it
        log.exception("X-ray preview: view_update failed")


def _schedule_refresh(preview: Preview, scene) -> None:
    import bpy

    name = scene.name

    def refresh():
        target = bpy.data.scenes.get(name)
        if target is not None and preview.stale:
            preview.refresh(target)
            _redraw_rendered_viewports()
        return None  # once

    if preview.timer is None or not bpy.app.timers.is_registered(preview.timer):
        preview.timer = refresh
        bpy.app.timers.register(refresh, first_interval=0.0)


def _redraw_rendered_viewports() -> None:
    import bpy

    for window in bpy.context.window_manager.windows:
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


def view_draw(engine, context, depsgraph) -> None:
    """Render the region's view (or reuse the last image) and draw it over the region."""
    from .settings import mm_per_unit

    scene = depsgraph.scene
    region = context.region
    try:
        preview = preview_of(engine)
        image = preview.view_image(context.region_data.perspective_matrix, (region.width, region.height),
                                   mm_per_unit(scene))
    except XrayError as exc:
        engine.update_stats("", _message(exc))
        return
    except Exception as exc:  # a bug: one line in the viewport, the traceback in the log
        log.exception("X-ray preview failed")
        engine.update_stats("", f"X-ray preview failed: {type(exc).__name__}: {exc}")
        return
    try:
        _draw(engine, scene, preview, image, region)
        engine.update_stats("", "")
    except Exception as exc:
        log.exception("X-ray preview: drawing failed")
        engine.update_stats("", f"X-ray preview: drawing failed: {exc}")


def _draw(engine, scene, preview: Preview, image: np.ndarray, region) -> None:
    """The image as a texture (made once per image) stretched over the region."""
    import gpu
    from gpu_extras.presets import draw_texture_2d

    if preview.texture is None:
        rgba = display_pixels(image)
        height, width = image.shape
        buffer = gpu.types.Buffer("FLOAT", rgba.size, rgba.ravel())  # copied through the buffer protocol
        preview.texture = gpu.types.GPUTexture((width, height), format="RGBA16F", data=buffer)
    gpu.state.blend_set("ALPHA_PREMULT")
    engine.bind_display_space_shader(scene)
    draw_texture_2d(preview.texture, (0, 0), region.width, region.height)
    engine.unbind_display_space_shader()
    gpu.state.blend_set("NONE")
