"""A render of a Blender scene, in steps: prepare, render views, write, finish.

The operator (modal: one view per step), the command line and the Python API
all drive a ``RenderJob``. Nothing is written before every view of a file set
is rendered, so cancelling leaves no partial file: with "Folder per Frame"
each completed frame is written at once and is kept; otherwise nothing is
written until the end.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import bpy
import numpy as np

from . import images
from .extract import blend_path, build_scene_dict
from .settings import Settings, scene_settings

log = logging.getLogger(__name__)


def engine():
    """The compute package (imported lazily: it may pull in pyopencl)."""
    from .. import compute

    return compute


def user_errors() -> tuple:
    """Exceptions whose message is meant for the user (scene, settings, device, output)."""
    from ..compute.errors import XrayError

    return (XrayError,)


def user_message(exc: Exception) -> str:
    """An engine error as a report: the Blender fix for a missing OpenCL platform, no ``<dict>:`` prefix."""
    from .preferences import friendly_device_error

    text = str(exc)
    if text.startswith("<dict>: "):
        text = text[len("<dict>: "):]
    return friendly_device_error(text)


def resolve_output_dir(path: str) -> Path:
    """``//`` is the .blend file's folder, or the current folder for an unsaved file."""
    return blend_path(path)


class RenderJob:
    """One render of ``scene`` with ``settings`` (see ``settings.scene_settings``)."""

    def __init__(self, scene, settings: Settings | None = None, update_images: bool = True, **overrides):
        self.scene = scene
        base = settings if settings is not None else scene_settings(scene)
        self.settings = base.replace(**overrides) if overrides else base
        self.update_images = update_images
        self.written: list[Path] = []
        self.done = 0
        self.cancelled = False
        self.finished = False
        self.warnings: list[str] = []

    # -- preparing ----------------------------------------------------------

    def prepare(self) -> "RenderJob":
        """Read the scene, check every setting, the output folder and the device."""
        compute = engine()
        s = self.settings.check()
        self.extraction = build_scene_dict(self.scene, s)
        self.warnings += self.extraction.warnings
        for message in self.extraction.warnings:
            log.warning("%s", message)
        self.compute_scene = compute.load_scene(self.extraction.scene)
        self.compute_scene.source = f"blender:{bpy.data.filepath or '<unsaved>'}:{self.scene.name}"
        self._variants = self._mesh_variants()
        from ..compute.output import scene_windows

        self._windows = scene_windows(self.compute_scene)
        geometry = self.compute_scene.geometry
        self.total = geometry.views
        self.outputs = tuple(s.outputs)
        self.out_dir = resolve_output_dir(s.output_dir) if s.write_files else None
        self.frame_sets = self._frame_sets()
        if self.out_dir is not None:
            from ..compute.output import check_output_targets, output_names

            for folder, views in self.frame_sets:
                local = range(len(views)) if folder is not None else views
                check_output_targets(self._folder(folder), output_names(local, s.previews), s.overwrite)
        from ..compute.device import choose_device

        self.device = choose_device(s.device)
        self.results: dict[str, np.ndarray] = {}
        self._written_sets: set = set()
        return self

    def _mesh_variants(self) -> dict:
        """Time -> scene whose meshes are posed at that time (only when some mesh moves)."""
        poses = self.extraction.mesh_poses
        if not poses:
            return {}
        variants = {}
        for time, vertices_by_name in poses.items():
            objects = []
            for obj in self.compute_scene.objects:
                vertices = vertices_by_name.get(obj.name)
                objects.append(dataclasses.replace(obj, vertices=vertices) if vertices is not None else obj)
            variants[time] = dataclasses.replace(self.compute_scene, objects=objects)
        return variants

    def _frame_sets(self) -> list:
        """(folder name or None, view indices) for each group of views written together."""
        s = self.settings
        if s.time_mode == "EVERY_FRAME" and s.file_naming == "FRAME_FOLDERS":
            groups: dict = {}
            for k, frame in enumerate(self.extraction.view_frames):
                groups.setdefault(frame, []).append(k)
            return [(f"frame_{frame:04d}", views) for frame, views in groups.items()]
        return [(None, list(range(self.total)))]

    def _folder(self, name: str | None) -> Path:
        return self.out_dir if name is None else self.out_dir / name

    # -- rendering ----------------------------------------------------------

    def _scene_for(self, view: int):
        if not self._variants:
            return self.compute_scene
        return self._variants[float(self.compute_scene.geometry.times[view])]

    def _render(self, views: list, progress=None):
        compute = engine()
        groups: dict = {}
        from ..compute.output import split_windows

        for v in views:
            groups.setdefault(id(self._scene_for(v)), (self._scene_for(v), []))[1].append(v)
        for scene, group in groups.values():
            out = compute.render(
                scene, device=self.device, outputs=self.outputs, views=group,
                strategy=self.settings.strategy, progress=progress,
            )
            out = split_windows(out, self._windows)
            for name, array in out.items():
                if name not in self.results:
                    self.results[name] = np.zeros((self.total,) + array.shape[1:], dtype=np.float32)
                self.results[name][group] = array
        self.done += len(views)
        self._write_completed()

    def step(self, count: int = 1) -> bool:
        """Render the next ``count`` views; True while views remain."""
        if self.done < self.total:
            self._render(list(range(self.done, min(self.done + count, self.total))))
        return self.done < self.total

    def run(self, progress=None) -> list[Path]:
        """Render every remaining view, then finish.

        One engine call per frame set ("Folder per Frame": per frame, so each
        frame is written when done), else one for all. ``progress(done, total)``
        counts views of the current call.
        """
        for _, views in self.frame_sets:
            todo = [v for v in views if v >= self.done]
            if todo:
                self._render(todo, progress)
        return self.finish()

    # -- writing ------------------------------------------------------------

    def _subscene(self, views: list):
        """The compute scene restricted to ``views`` (renumbered from 0)."""
        from ..compute.geometry import Geometry

        g = self.compute_scene.geometry
        angles = None if g.angles is None else np.asarray(g.angles)[views]
        geometry = Geometry(g.matrices[views], g.detector, g.pixel_size, g.times[views], angles, dict(g.description))
        return dataclasses.replace(self.compute_scene, geometry=geometry)

    def _write_set(self, folder: str | None, views: list):
        from ..compute.output import write_results

        s = self.settings
        arrays = {name: array[views] for name, array in self.results.items()}
        if folder is None:
            paths = write_results(self._folder(None), self.compute_scene, arrays, views, s.overwrite, s.previews)
        else:
            paths = write_results(self._folder(folder), self._subscene(views), arrays, None, s.overwrite, s.previews)
        self.written += paths
        self._written_sets.add(folder)

    def _write_completed(self):
        """Write every frame folder whose views are all rendered (Folder per Frame only)."""
        if self.out_dir is None or len(self.frame_sets) == 1 and self.frame_sets[0][0] is None:
            return
        for folder, views in self.frame_sets:
            if folder not in self._written_sets and max(views) < self.done:
                self._write_set(folder, views)

    def finish(self) -> list[Path]:
        """Write what is left and fill the Blender images; returns the written paths."""
        if self.done < self.total:
            raise RuntimeError("finish() before every view is rendered")
        if self.out_dir is not None:
            for folder, views in self.frame_sets:
                if folder not in self._written_sets:
                    self._write_set(folder, views)
        if self.update_images and self.results:
            images.store_results(self.scene, self.results, self.view_metadata())
        self.finished = True
        return self.written

    def view_metadata(self) -> list:
        g = self.compute_scene.geometry
        exr = [p for p in self.written if p.suffix == ".exr"]
        meta = []
        for k in range(g.views):
            entry = {"time": float(g.times[k]), "projection_matrix": [float(x) for x in g.matrices[k].ravel()]}
            if g.angles is not None:
                entry["angle"] = float(g.angles[k])
            if len(exr) == g.views:
                entry["file"] = str(exr[k])
            meta.append(entry)
        return meta

    def cancel(self) -> str:
        """Stop; nothing more is written. Returns a report of what was written."""
        self.cancelled = True
        return self.cancel_message()

    def cancel_message(self) -> str:
        head = f"X-ray render cancelled after {self.done} of {getattr(self, 'total', 0)} views"
        if not self.written:
            return f"{head}; nothing was written"
        folders = sorted({str(p.parent) for p in self.written})
        return f"{head}; kept {len(self.written)} files of completed frames in {', '.join(folders)}"

    def summary(self) -> str:
        s = self.settings
        what = ", ".join(self.results) if self.results else ", ".join(s.outputs)
        where = f" into {self.out_dir}" if self.out_dir is not None and self.written else ""
        return f"X-ray: rendered {self.total} views ({what}); wrote {len(self.written)} files{where}"
