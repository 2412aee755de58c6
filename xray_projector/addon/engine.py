"""The X-ray Projector render engine: F12 and Ctrl+F12 through Blender's own output.

With ``scene.render.engine = "XRAY_PROJECTOR"`` Blender calls ``render`` once
per frame (F12, ``bpy.ops.render.render``, ``blender -b FILE -f N`` / ``-a``)
and writes the files itself from the render result filled here: its output
path with ``#`` placeholders, file format (a multilayer OpenEXR holds every
pass), overwrite and placeholders. The frame is one view from the active
camera (addon/camera.py: lens, sensor fit, shift, resolution and percentage,
pixel aspect) through the same extraction and render job as the sweep
operator (addon/extract.py, addon/job.py).

Passes: Combined shows the transmission exp(-line integral) as grey (air
white, dense material dark; alpha 1); one single-channel pass per output of
the X-ray Output settings (setting_table.OUTPUTS: line integral, intensity,
a path length per material, the label layers: a path length per scene object,
named as the extraction names the object's parts, and the label), plus the
detected counts when the imaging settings use the detector model, each
photon-counting window apart.
"""

from __future__ import annotations

import hashlib
import logging

import bpy
import numpy as np

from .errors import SettingsError
from .job import RenderJob, user_errors, user_message

log = logging.getLogger(__name__)

ENGINE_ID = "XRAY_PROJECTOR"
COMBINED = "Combined"
# panels of Blender's own that hold what this engine reads (output, format, frames, camera, colour)
_BORROWED_PANEL_MODULES = ("bl_ui.properties_output", "bl_ui.properties_data_camera")
_BORROWED_PANEL_PREFIXES = ("RENDER_PT_color_management",)


# Blender keeps a multilayer EXR channel's whole name, "<view layer>.<pass>.X", in 64 bytes (a
# pass's own name in 63, which this always leaves room for)
EXR_CHANNEL_BYTES = 64
PASS_HASH_CHARACTERS = 8  # hex digits of the channel's hash that end a shortened name


def pass_name(channel: str, layer: str) -> str:
    """The render pass of an output channel in view layer ``layer``: ``path_length.bone`` ->
    ``Path Length bone``.

    Blender splits multilayer EXR channel names at dots (layer.pass.channel), so none are kept.
    A name with no room beside the view layer's in Blender's EXR channel names (an object's name
    takes up to 63 bytes after "Object Path Length ") is cut and ends in "~" and a hash of the
    whole channel: Blender would cut it by itself, so the file's channel would lose its name's end
    and two long names with one beginning would write one channel.
    """
    quantity, _, detail = channel.partition(".")
    title = quantity.replace("_", " ").title()
    name = f"{title} {detail.replace('.', '_')}" if detail else title
    room = EXR_CHANNEL_BYTES - len(f"{layer}..X".encode("utf-8"))
    room = max(room, 2 * PASS_HASH_CHARACTERS)  # a view layer's name too long for any pass: Blender cuts them all
    if len(name.encode("utf-8")) <= room:
        return name
    digest = hashlib.sha256(channel.encode("utf-8")).hexdigest()[:PASS_HASH_CHARACTERS]
    kept = name.encode("utf-8")[:room - PASS_HASH_CHARACTERS - 1].decode("utf-8", errors="ignore")
    return f"{kept}~{digest}"


def frame_settings(scene):
    """The settings of one engine frame: the X-ray settings seen from the active camera, at the
    render's size, the current frame only, no files of the add-on's own (Blender writes them)."""
    from .camera import raster_of
    from .settings import scene_settings

    raster = raster_of(scene.render)
    settings = scene_settings(scene)
    return settings.replace(
        geometry="CAMERA", camera=scene.camera, time_mode="CURRENT", views=1,
        detector=(raster.width, raster.height), write_files=False, write_dicom=False, export_toolkit_geometry=False,
        outputs=settings.outputs or ("line_integral",),
    )


def extra_outputs(settings) -> tuple:
    """What the engine renders beyond the selected outputs (the line integral comes always, for
    Combined): the detected counts with the detector model."""
    return ("counts",) if settings.imaging == "DETECTOR" else ()


def frame_outputs(settings) -> tuple:
    """Every output of a frame, in pass order."""
    return tuple(dict.fromkeys(("line_integral", *settings.outputs, *extra_outputs(settings))))


def expected_channels(scene) -> list:
    """The channels a frame will have, without rendering: for the passes Blender lists before a render."""
    from ..compute.io.output import window_labels
    from ..compute.rendering import LABEL, OBJECT_PATH_LENGTH
    from .extract import included_objects
    from .imaging import parse_thresholds
    from .settings import scene_settings

    settings = scene_settings(scene)
    windows = []
    if settings.imaging == "DETECTOR" and settings.detector_kind == "PHOTON_COUNTING":
        try:
            thresholds = parse_thresholds(settings.thresholds_kev)
        except SettingsError:
            thresholds = ()
        windows = window_labels(thresholds) if len(thresholds) > 1 else []
    channels = []
    for output in frame_outputs(settings):
        if output == "path_length":
            materials = dict.fromkeys(name for ob in included_objects(scene) for name in _material_names(ob))
            channels += [f"path_length.{name}" for name in materials]
        elif output == OBJECT_PATH_LENGTH:
            channels += [f"{OBJECT_PATH_LENGTH}.{name}" for ob in included_objects(scene) for name in _part_names(ob)]
        elif output == LABEL:
            channels.append(LABEL)  # geometry alone: one layer whatever the energy windows
        else:
            channels += [f"{output}.{window}" for window in windows] or [output]
    if settings.imaging == "DETECTOR" and settings.use_scatter:
        channels.append("scatter")  # the engine returns the estimate with every render that makes it
    return channels


def _part_names(ob) -> list:
    """The scene-file names of ``ob``'s parts (addon.extract.object_part_names)."""
    from .extract import object_part_names

    try:
        return object_part_names(ob)
    except SettingsError:
        return []  # the render itself reports it


def _material_names(ob) -> list:
    """The X-ray materials ``ob``'s faces or splines use (addon.object_materials), or a volume's."""
    from .extract import is_volume, volume_materials
    from .object_materials import used_materials

    try:
        return [name for name, _ in volume_materials(ob)] if is_volume(ob) else used_materials(ob)
    except SettingsError:
        return []  # the render itself reports it


def combined_pixels(channels: dict) -> np.ndarray:
    """(H, W, 4) RGBA of the Combined pass: the transmission exp(-line integral), alpha 1."""
    line_integral = channels.get("line_integral")
    if line_integral is None:  # photon-counting windows: the first window's
        line_integral = next(array for name, array in channels.items() if name.startswith("line_integral."))
    transmission = np.exp(-np.asarray(line_integral, dtype=np.float64)).astype(np.float32)
    rgba = np.empty(transmission.shape + (4,), dtype=np.float32)
    rgba[..., :3] = transmission[..., None]
    rgba[..., 3] = 1.0
    return rgba


def result_rect(image: np.ndarray) -> np.ndarray:
    """An (H, W) or (H, W, C) image, row 0 the top, as a render pass's pixels (bottom row first)."""
    image = np.asarray(image, dtype=np.float32)
    pixels = image[::-1].reshape(image.shape[0] * image.shape[1], -1)
    return np.ascontiguousarray(pixels)


def metadata_fields(job) -> dict:
    """Header fields of the frame (Blender writes them into the file's metadata)."""
    from ..compute.rendering import LABEL, label_legend

    geometry = job.compute_scene.geometry
    matrix = geometry.matrices[0]
    legend = {"X-ray Labels": label_legend(job.compute_scene)} if LABEL in job.results else {}
    return {
        "X-ray Projection Matrix": " ".join(repr(float(x)) for x in matrix.ravel()),
        "X-ray Projection Convention": "P (x, y, z, 1) = (u w, v w, w) in mm; pixel (i, j) centred at u = i, "
                                       "v = j, row 0 the top row",
        "X-ray Pixel Size": f"{geometry.pixel_size[0]!r} {geometry.pixel_size[1]!r}",
        "X-ray Units": "mm; line integral: sum of mu L (no unit); path length: mm",
        "X-ray Time": repr(float(geometry.times[0])),
        **legend,
    }


class XrayProjectorRenderEngine(bpy.types.RenderEngine):
    bl_idname = ENGINE_ID
    bl_label = "X-ray Projector"
    bl_use_preview = False
    bl_use_postprocess = True  # the compositor runs on the passes

    def render(self, depsgraph):
        scene = depsgraph.scene
        try:
            self._render_frame(scene, depsgraph.view_layer.name)
        except user_errors() as exc:
            self.report({"ERROR"}, user_message(exc))
        except Exception as exc:  # a bug: the log keeps the traceback, the report one line
            log.exception("X-ray render of frame %d failed", scene.frame_current)
            self.report({"ERROR"}, f"X-ray render failed: {type(exc).__name__}: {exc}")

    def _render_frame(self, scene, layer: str):
        settings = frame_settings(scene)
        # an animation's frame whose objects have left the view renders air, with a warning
        job = RenderJob(scene, settings, update_images=False, extra_outputs=extra_outputs(settings),
                        blank_allowed=True)
        self.update_stats("X-ray Projector", "reading the scene")
        job.prepare()
        if self.test_break():
            return
        for warning in job.warnings:
            self.report({"WARNING"}, warning)
        self.update_stats("X-ray Projector", "projecting")
        job.run(progress=lambda done, total: self.update_progress(done / max(total, 1)))
        if self.test_break():
            return
        self._fill_result(job, layer)

    def _fill_result(self, job, layer: str):
        channels = {name: array[0] for name, array in job.results.items()}
        for name in channels:
            self.add_pass(pass_name(name, layer), 1, "X", layer=layer)
        width, height = job.compute_scene.geometry.detector
        result = self.begin_result(0, 0, width, height, layer=layer)  # Blender renders each view layer apart
        try:
            passes = result.layers[0].passes
            passes[COMBINED].rect = result_rect(combined_pixels(channels))
            for name, array in channels.items():
                passes[pass_name(name, layer)].rect = result_rect(array)
        finally:
            self.end_result(result)
        # the frame's result, not the partial one end_result merged: its stamp data reaches the files
        final = self.get_result()
        for key, value in metadata_fields(job).items():
            final.stamp_data_add_field(key, value)

    def update_render_passes(self, scene=None, renderlayer=None):
        self.register_pass(scene, renderlayer, COMBINED, 4, "RGBA", "COLOR")
        try:
            channels = expected_channels(scene)
        except user_errors():
            return  # an invalid setting: the render reports it
        for name in channels:
            self.register_pass(scene, renderlayer, pass_name(name, renderlayer.name), 1, "X", "VALUE")

    def view_update(self, context, depsgraph):
        from . import viewport

        viewport.view_update(self, context, depsgraph)

    def view_draw(self, context, depsgraph):
        from . import viewport

        viewport.view_draw(self, context, depsgraph)


def _borrowed_panels():
    for name in dir(bpy.types):
        panel = getattr(bpy.types, name, None)
        engines = getattr(panel, "COMPAT_ENGINES", None)
        if not isinstance(engines, set):
            continue
        module = getattr(panel, "__module__", "")
        if module in _BORROWED_PANEL_MODULES or name.startswith(_BORROWED_PANEL_PREFIXES):
            yield engines


def register():
    bpy.utils.register_class(XrayProjectorRenderEngine)
    for engines in _borrowed_panels():
        engines.add(ENGINE_ID)


def unregister():
    for engines in _borrowed_panels():
        engines.discard(ENGINE_ID)
    bpy.utils.unregister_class(XrayProjectorRenderEngine)
