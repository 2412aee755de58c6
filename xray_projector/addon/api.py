"""Python API for scripts: render sweeps and export scene files.

Usable inside Blender (``blender -b file.blend -P script.py``) and with the
``bpy`` module from PyPI. Lengths given here are in millimetres, angles in
degrees; anything not given comes from the scene's X-ray settings (or the
defaults when the add-on is not enabled)::

    from xray_projector.addon import api        # or the enabled extension's module
    result = api.render_scene(bpy.context.scene, out_dir="/tmp/xray", views=90,
                              time_mode="SWEEP", frames=(1, 48))
    result.arrays["line_integral"].shape        # (90, 480, 640)

Every failure raises ``compute.errors.XrayError`` (a subclass) with a
message naming the object or setting at fault.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["RenderResult", "render_scene", "scene_dict", "export_scene", "settings_for"]


@dataclass
class RenderResult:
    arrays: dict  # output name -> float32 (views, H, W), row 0 the top of the image
    files: list  # written paths
    scene: object  # the compute.Scene that was rendered
    scene_dict: dict  # its scene-file form (arrays inline as numpy arrays)
    warnings: list = field(default_factory=list)
    images: list = field(default_factory=list)  # Blender images that show the result


def _context_scene(scene):
    if scene is not None:
        return scene
    import bpy

    return bpy.context.scene


def settings_for(scene=None, *, views=None, frames=None, time_mode=None, outputs=None, out_dir=None,
                 device=None, overwrite=None, **settings):
    """The scene's settings with these overrides (see ``addon.settings.Settings`` for all names)."""
    from .settings import scene_settings

    scene = _context_scene(scene)
    overrides = dict(settings)
    if views is not None:
        overrides["views"] = int(views)
    if frames is not None:
        if isinstance(frames, str):
            frames = parse_frames(frames)
        elif isinstance(frames, (int, float)):
            frames = (frames, frames)
        overrides["frame_range"] = (float(frames[0]), float(frames[1]))
    if time_mode is not None:
        overrides["time_mode"] = str(time_mode).upper().replace("-", "_")
    if outputs is not None:
        overrides["outputs"] = tuple([outputs] if isinstance(outputs, str) else outputs)
    if out_dir is not None:
        overrides["output_dir"] = str(out_dir)
        overrides.setdefault("write_files", True)
    if device is not None:
        overrides["device"] = device
    if overwrite is not None:
        overrides["overwrite"] = bool(overwrite)
    return scene_settings(scene, **overrides)


def parse_frames(text: str) -> tuple[float, float]:
    """``"A:B"`` or ``"A"`` -> (A, B)."""
    from .settings import SettingsError

    number = r"-?\d+(?:\.\d*)?"
    match = re.fullmatch(rf"\s*({number})\s*(?::\s*({number})\s*)?", text)
    if not match:
        raise SettingsError(f"frames must be A:B or A (frame numbers), found {text!r}")
    a = float(match.group(1))
    b = float(match.group(2)) if match.group(2) is not None else a
    return a, b


def render_scene(scene=None, *, progress=None, update_images: bool = True, write_files: bool | None = None,
                 return_arrays: bool = True, reading_progress=None, **overrides) -> RenderResult:
    """Render ``scene`` (default: the context scene) synchronously.

    Keyword arguments: ``views``, ``frames`` ((A, B) or "A:B"), ``time_mode``
    ("CURRENT", "SWEEP", "EVERY_FRAME"), ``outputs`` (names from
    line_integral, intensity, path_length, object_path_length, label), ``out_dir`` (files are written
    when it is given, or with ``write_files=True`` into the scene's output
    folder), ``device``, ``overwrite``, and any field
    of ``addon.settings.Settings`` (mm and degrees). ``progress(done, total)``
    is called as views finish, ``reading_progress(done, total)`` as the scene is
    read at each view time. ``return_arrays=False`` (files written into one
    folder) keeps no image in memory, whatever the number of views, and
    ``arrays`` is empty: the views are in the files.
    """
    from .job import RenderJob
    from .settings import SettingsError

    scene = _context_scene(scene)
    writes = write_files if write_files is not None else overrides.get("out_dir") is not None
    if not return_arrays and not writes:
        raise SettingsError("return_arrays=False needs files written (out_dir or write_files=True)")
    settings = settings_for(scene, **overrides).replace(write_files=bool(writes))
    job = RenderJob(scene, settings, update_images=update_images, keep_arrays=return_arrays).prepare(reading_progress)
    files = job.run(progress=progress)
    from . import images as _images

    shown = []
    if update_images:
        import bpy

        shown = [bpy.data.images[_images.image_name(name)] for name in job.results if _images.image_name(name) in bpy.data.images]
    return RenderResult(job.results, files, job.compute_scene, job.extraction.scene, job.warnings, shown)


def scene_dict(scene=None, **overrides) -> dict:
    """The scene-file dict of ``scene`` (numpy arrays inline); ``load_scene`` accepts it."""
    from .extract import build_scene_dict

    scene = _context_scene(scene)
    return build_scene_dict(scene, settings_for(scene, **overrides)).scene


def _copy_spectrum_csv(spectrum: dict, source: Path, data_dir: Path) -> dict:
    """Copy the spectrum's CSV file into ``data_dir``; the spectrum with the path relative to the scene file.

    Like the arrays, the spectrum then travels with the scene file to a machine without the .blend.
    """
    import shutil

    target = data_dir / source.name
    if target.resolve() != source:
        shutil.copyfile(source, target)
    return {**spectrum, "csv": f"{data_dir.name}/{source.name}"}


def export_scene(scene=None, path="scene.json", **overrides) -> Path:
    """Write ``scene`` as a scene file: ``path`` (JSON) plus ``<stem>_data/*.npy`` for the arrays
    (and the spectrum's CSV file, when the imaging settings use one).

    The file renders without Blender: ``python -m xray_projector render path --out DIR``.
    Returns the JSON path. Existing files are replaced.
    """
    from ..compute.errors import OutputError
    from ..compute.scene.files import write_scene_file

    data = scene_dict(scene, **overrides)
    path = Path(path)
    if path.suffix.lower() != ".json":
        path = path.with_suffix(".json")
    data_dir_name = f"{path.stem}_data"
    data_dir = path.parent / data_dir_name
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
        spectrum = data.get("spectrum")
        csv = Path(spectrum["csv"]).resolve() if isinstance(spectrum, dict) and "csv" in spectrum else None
        for pattern in ("*.npy", "*.csv"):
            for stale in data_dir.glob(pattern):
                if stale.resolve() != csv:  # the spectrum may already live there
                    stale.unlink()
        document = dict(data)
        if csv is not None:
            document["spectrum"] = _copy_spectrum_csv(spectrum, csv, data_dir)
        objects = []
        arrays = {}
        for index, obj in enumerate(data["objects"]):
            entry = {}
            for key, value in obj.items():
                if isinstance(value, np.ndarray):
                    stem = re.sub(r"[^A-Za-z0-9_-]+", "_", str(obj.get("name", index))).strip("_") or "object"
                    name = f"{index:03d}_{stem}_{key}.npy"
                    entry[key] = f"{data_dir_name}/{name}"
                    arrays[entry[key]] = value
                else:
                    entry[key] = value
            objects.append(entry)
        document["objects"] = objects
        write_scene_file(path, document, arrays)
    except OSError as exc:
        raise OutputError(f"cannot write scene file {path}: {exc.strerror or exc}") from None
    return path
