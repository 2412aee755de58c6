"""Results as Blender float images: the data (non-colour, true values) and a windowed display.

Row 0 of the engine's arrays is the top row of the detector image; Blender's
``Image.pixels`` start at the bottom row, so rows are flipped on the way in
and the Image Editor shows the projection right side up. One image per
output quantity, named ``X-ray <quantity>``, shows one view at a time:
``scene.xray.preview_view`` picks it from the last render of that scene.

The data images keep the true values (a line integral of 3.3 is 3.3), which the
Image Editor shows clipped at 1, white. Each has a display twin,
``X-ray <quantity> display``: the same view mapped linearly from the window
(``scene.xray.display_window``, or the view's own range with *Auto Window*) to
black..white, the one an open Image Editor switches to after a render.

Both are kept with the .blend: they have a fake user, and before a save they
are packed into the file as float EXR (packing re-links nothing, so the
results survive moving the .blend or deleting the output folder).

The cache of whole renders (to step through views without reading files) is
keyed by the scene's ``session_uid``, which Blender gives anew to every scene of
a loaded or new file: a new file never sees the previous file's results.
"""

from __future__ import annotations

import bpy
import numpy as np
from bpy.app.handlers import persistent

IMAGE_PREFIX = "X-ray "
DISPLAY_SUFFIX = " display"
KEEP_BYTES = 512 * 2**20  # results larger than this are not kept; other views are read back from the EXR files

# scene session_uid -> (results dict of (views, H, W) arrays or None, per-view metadata list)
_last_results: dict[int, tuple[dict | None, list]] = {}


def image_name(quantity: str) -> str:
    return IMAGE_PREFIX + quantity


def display_name(quantity: str) -> str:
    return IMAGE_PREFIX + quantity + DISPLAY_SUFFIX


def to_image(name: str, array: np.ndarray, metadata: dict | None = None):
    """Write a (H, W) array into the float image ``name`` (created or resized as needed)."""
    array = np.asarray(array, dtype=np.float32)
    height, width = array.shape
    image = bpy.data.images.get(name)
    if image is not None and (tuple(image.size) != (width, height) or not image.is_float):
        bpy.data.images.remove(image)
        image = None
    if image is None:
        image = bpy.data.images.new(name, width, height, alpha=True, float_buffer=True, is_data=True)
        image.use_fake_user = True  # kept with the .blend (packed before saving) though nothing uses it
    image.colorspace_settings.is_data = True
    rgba = np.empty((height, width, 4), dtype=np.float32)
    rgba[..., :3] = array[::-1, :, None]  # our row 0 is the top; Blender's is the bottom
    rgba[..., 3] = 1.0
    image.pixels.foreach_set(np.ascontiguousarray(rgba).ravel())
    image.update()
    for key, value in (metadata or {}).items():
        image[f"xray_{key}"] = value
    return image


def image_array(image) -> np.ndarray:
    """The red channel of ``image`` as (H, W) float32 with row 0 at the top (our convention)."""
    width, height = image.size
    flat = np.empty(width * height * 4, dtype=np.float32)
    image.pixels.foreach_get(flat)
    return flat.reshape(height, width, 4)[::-1, :, 0].copy()


def display_window(scene, array: np.ndarray) -> tuple[float, float]:
    """(low, high) shown as black and white: the settings' window, or the view's range with Auto Window."""
    props = getattr(scene, "xray", None)
    if props is not None and not props.display_auto:
        low, high = (float(x) for x in props.display_window)
    else:
        finite = array[np.isfinite(array)]
        low, high = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    return low, (high if high > low else low + 1.0)  # a flat view shows as black, not as a division by 0


def to_display_image(scene, quantity: str, array: np.ndarray):
    """The display twin of a data image: ``array`` windowed to 0..1 (see ``display_window``)."""
    low, high = display_window(scene, array)
    shown = np.clip((np.asarray(array, dtype=np.float32) - low) / (high - low), 0.0, 1.0)
    return to_image(display_name(quantity), shown, {"window": [low, high]})


def store_results(scene, results: dict, metadata: list, view: int | None = None) -> list:
    """Remember a render's results for ``scene``, show one view and switch open Image Editors to it;
    return the data images.

    ``metadata[k]`` may name the EXR file of view k (``"file"``): when the
    results are too large to keep, other views are read back from there.
    """
    if view is None:
        props = getattr(scene, "xray", None)
        view = int(props.preview_view) if props is not None else 0
    images = _show(scene, results, metadata, view)
    kept = results if sum(a.nbytes for a in results.values()) <= KEEP_BYTES else None
    _last_results[scene.session_uid] = (kept, metadata)
    from ..compute.io.output import preview_channel

    show_in_image_editors(bpy.data.images[display_name(preview_channel(results))])
    return images


def render_metadata(scene) -> list:
    """Per-view metadata (``time``, ``projection_matrix``, ...) of the scene's last render; empty if none."""
    stored = _last_results.get(scene.session_uid)
    return stored[1] if stored else []


def show_view(scene, view: int) -> list:
    """Show view ``view`` (clamped to the last render's views) in the X-ray images."""
    stored = _last_results.get(scene.session_uid)
    if not stored:
        return []
    results, metadata = stored
    if results is None:
        k = min(max(int(view), 0), len(metadata) - 1)
        path = metadata[k].get("file")
        if not path:
            return []
        from ..compute.io.output import read_exr

        channels, _ = read_exr(path)
        results = {name: array[None] for name, array in channels.items()}
        return _show(scene, results, [metadata[k]], 0, k)
    return _show(scene, results, metadata, view)


def _show(scene, results: dict, metadata: list, view: int, label: int | None = None) -> list:
    images = []
    for quantity, array in results.items():
        count = array.shape[0]
        k = min(max(int(view), 0), count - 1)
        meta = {key: value for key, value in (metadata[k] if k < len(metadata) else {}).items() if key != "file"}
        meta["view"] = k if label is None else label
        images.append(to_image(image_name(quantity), array[k], meta))
        to_display_image(scene, quantity, array[k])
    return images


def redisplay(scene) -> None:
    """Window the display images again from their data images (the window settings changed)."""
    for image in list(bpy.data.images):
        quantity = image.name[len(IMAGE_PREFIX):]
        if image.name.startswith(IMAGE_PREFIX) and not image.name.endswith(DISPLAY_SUFFIX):
            if display_name(quantity) in bpy.data.images:
                to_display_image(scene, quantity, image_array(image))


def show_in_image_editors(image) -> None:
    """Every open Image Editor shows ``image`` (none without a window: background Blender)."""
    window_manager = bpy.context.window_manager
    for window in window_manager.windows if window_manager is not None else ():
        for area in window.screen.areas:
            if area.type == "IMAGE_EDITOR":
                area.spaces.active.image = image
                area.tag_redraw()


@persistent
def pack_before_save(*_args) -> None:
    """Pack the X-ray images into the .blend as float EXR, so they survive a save and reopen."""
    for image in bpy.data.images:
        if image.name.startswith(IMAGE_PREFIX) and (image.packed_file is None or image.is_dirty):
            image.file_format = "OPEN_EXR"
            image.pack()


def forget(scene=None):
    """Drop the cached results of ``scene`` (all scenes: None)."""
    if scene is None:
        _last_results.clear()
    else:
        _last_results.pop(scene.session_uid, None)


def register():
    bpy.app.handlers.save_pre.append(pack_before_save)


def unregister():
    if pack_before_save in bpy.app.handlers.save_pre:
        bpy.app.handlers.save_pre.remove(pack_before_save)
    forget()
