"""Results as Blender float images (non-colour data).

Row 0 of the engine's arrays is the top row of the detector image; Blender's
``Image.pixels`` start at the bottom row, so rows are flipped on the way in
and the Image Editor shows the projection right side up. One image per
output quantity, named ``X-ray <quantity>``, shows one view at a time:
``scene.xray.preview_view`` picks it from the last render of that scene.
"""

from __future__ import annotations

import bpy
import numpy as np

IMAGE_PREFIX = "X-ray "
KEEP_BYTES = 512 * 2**20  # results larger than this are not kept; other views are read back from the EXR files

# scene name -> (results dict of (views, H, W) arrays or None, per-view metadata list)
_last_results: dict[str, tuple[dict | None, list]] = {}


def image_name(quantity: str) -> str:
    return IMAGE_PREFIX + quantity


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


def store_results(scene, results: dict, metadata: list, view: int | None = None) -> list:
    """Remember a render's results for ``scene`` and show one view; return the images.

    ``metadata[k]`` may name the EXR file of view k (``"file"``): when the
    results are too large to keep, other views are read back from there.
    """
    if view is None:
        props = getattr(scene, "xray", None)
        view = int(props.preview_view) if props is not None else 0
    images = _show(results, metadata, view)
    kept = results if sum(a.nbytes for a in results.values()) <= KEEP_BYTES else None
    _last_results[scene.name] = (kept, metadata)
    return images


def show_view(scene, view: int) -> list:
    """Show view ``view`` (clamped to the last render's views) in the X-ray images."""
    stored = _last_results.get(scene.name)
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
        return _show(results, [metadata[k]], 0, k)
    return _show(results, metadata, view)


def _show(results: dict, metadata: list, view: int, label: int | None = None) -> list:
    images = []
    for quantity, array in results.items():
        count = array.shape[0]
        k = min(max(int(view), 0), count - 1)
        meta = {key: value for key, value in (metadata[k] if k < len(metadata) else {}).items() if key != "file"}
        meta["view"] = k if label is None else label
        images.append(to_image(image_name(quantity), array[k], meta))
    return images


def forget(scene_name: str | None = None):
    if scene_name is None:
        _last_results.clear()
    else:
        _last_results.pop(scene_name, None)
