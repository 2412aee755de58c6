"""A render of a Blender scene, in steps: prepare, render views, write, finish.

The operator (modal: one view per step), the command line and the Python API
all drive a ``RenderJob``. Views are rendered in chunks of ``CHUNK_VIEWS``;
each view's EXR file is written (atomically) as soon as its chunk is done, as
the compute CLI's sweeps do, so a long render holds at most a chunk of images
beyond what the caller keeps, and cancelling keeps the whole files of the
views already done and no partial file. Previews (one display window for all
views) and geometry.json are written at the end. With "Folder per Frame" each
frame's folder is written when the frame is complete.

Output folders follow the engine's rules (compute/io/folder.py, docs/sweeps.md):
a render refuses a folder holding another one, an overwrite removes the old
render's files before the first new one, and geometry.json comes last.

What is kept in memory: every output of every view when the caller wants the
arrays (the Python API, Blender's images). With files only, no image of a view
whose file is written: the previews' display window is the engine's
``PreviewWindow`` and the previews are read back from the EXR files (as the
engine's sweeps do), so memory does not grow with the views; with "Folder per
Frame" a frame's views wait in memory until its folder is written. Before the
first view is stored the job checks that the kept arrays fit in the memory
available and refuses with advice if they do not.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import re
from pathlib import Path

import numpy as np

from ..compute.errors import XrayError
from . import images
from .errors import SettingsError, for_panel, readable, scene_label
from .extract import blend_path, build_scene_dict
from .placement import check_placement, has_volumes, hulls_of, volume_hulls
from .settings import Settings, scene_settings

log = logging.getLogger(__name__)

CHUNK_VIEWS = 8  # views per engine call: progress, files and transient memory come per chunk
MEMORY_SHARE = 0.8  # of the memory available, what the kept images may take
DICOM_FILE = "projections.dcm"  # in each written folder, with "DICOM" on


def engine():
    """The compute package (imported lazily: it may pull in pyopencl)."""
    from .. import compute

    return compute


def user_errors() -> tuple:
    """Exceptions whose message is meant for the user (scene, settings, device, output)."""
    return (XrayError,)


def user_message(exc: Exception, panel: bool = True) -> str:
    """An engine error as a report: the Blender fix for a missing OpenCL platform, no scene-file locations
    (``errors.readable``); ``panel``: the panel's controls named instead of command-line flags."""
    from .preferences import friendly_device_error

    text = friendly_device_error(str(exc))
    return for_panel(text) if panel else readable(text)


def resolve_output_dir(path: str, frame: int) -> Path:
    """``//`` is the .blend file's folder, or the current folder for an unsaved file; each run of ``#``
    is ``frame`` padded to that many digits, as in Blender's output paths. An empty folder is refused
    rather than read as the current folder."""
    if not path.strip():
        raise SettingsError('the output "Folder" (Output panel) is empty: choose a folder, or turn "Write Files" off')
    return blend_path(re.sub(r"#+", lambda run: f"{frame:0{len(run.group())}d}", path))


class MemoryBudgetError(XrayError):
    """The images a render would keep do not fit in the memory available."""


def available_memory() -> int | None:
    """Bytes of memory available to this process now (Linux: MemAvailable), None if unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, AttributeError):
        return None


class RenderJob:
    """One render of ``scene`` with ``settings`` (see ``settings.scene_settings``)."""

    def __init__(self, scene, settings: Settings | None = None, update_images: bool = True,
                 keep_arrays: bool = True, extra_outputs: tuple = (), blank_allowed: bool = False, **overrides):
        """``keep_arrays=False`` (files written) keeps no image of a view once its files are written;
        ``extra_outputs``: engine outputs beyond the settings' (the render engine's ``counts``);
        ``blank_allowed``: nothing in view is a warning, not an error (``placement.check_placement``)."""
        self.scene = scene
        self.extra_outputs = tuple(extra_outputs)
        self.blank_allowed = blank_allowed
        base = settings if settings is not None else scene_settings(scene)
        self.settings = base.replace(**overrides) if overrides else base
        self.update_images = update_images
        self.keep_arrays = keep_arrays
        self.written: list[Path] = []
        self.done = 0
        self.cancelled = False
        self.finished = False
        self.warnings: list[str] = []

    # -- preparing ----------------------------------------------------------

    def prepare(self, progress=None) -> "RenderJob":
        """Read the scene, check every setting, the output folder and the device;
        ``progress(done, total)`` counts the view times read from the scene."""
        compute = engine()
        s = self.settings.check()
        self.extraction = build_scene_dict(self.scene, s, progress=progress)
        # cheap checks on the points before tessellation, which a misplaced object makes slow to no end
        from ..compute.loading import read_geometry

        geometry = read_geometry(self.extraction.scene["geometry"], f"{scene_label(self.scene)}: geometry")
        self.warnings += self.extraction.warnings
        # a volume's box is known once its file is read: then every object is checked after loading
        volumes = has_volumes(self.extraction)
        if not volumes:
            self._check_placement(hulls_of(self.extraction), geometry, s)
        # the panel's CSV spectrum is any file the user picked, not one beside a scene file
        self.compute_scene = compute.load_scene(self.extraction.scene, allow_outside_paths=True,
                                                name=scene_label(self.scene))
        if volumes:
            self._check_placement(hulls_of(self.extraction) + volume_hulls(self.compute_scene, self.extraction),
                                  geometry, s)
        for message in self.warnings:
            log.warning("%s", message)
        if s.geometry == "CAMERA":
            # a camera's matrices are oriented (w is the depth along its view axis): the engine's sign guess
            # for matrices (loading.orient_views) would image objects wholly behind the camera as if in front
            self.compute_scene.geometry.matrices[:] = geometry.matrices
        self._variants = self._mesh_variants()
        from ..compute.io.output import scene_windows

        self._windows = scene_windows(self.compute_scene)
        geometry = self.compute_scene.geometry
        self.total = geometry.views
        self.outputs = tuple(dict.fromkeys((*s.outputs, *self.extra_outputs)))
        self.out_dir = resolve_output_dir(s.output_dir, self.scene.frame_current) if s.write_files else None
        self.frame_sets = self._frame_sets()
        self._plans = self._plan_folders() if self.out_dir is not None else {}
        if self.out_dir is not None:
            self._check_files_of_folders()
        from ..compute.io.files import PendingSync
        from ..compute.io.output import PreviewWindow
        from ..compute.opencl.device import choose_device

        # One file set's view files are fsynced together before geometry.json, as the command
        # line's sweep does (io/files.py, "Durability"), not one at a time.
        self._pending = PendingSync()

        self.device = choose_device(s.device)
        self.results: dict[str, np.ndarray] = {}
        self._channels: list[str] = []
        self._waiting: dict[int, dict] = {}  # files only, Folder per Frame: views until their frame's folder
        # Files written view by view: the previews' window is sampled as the views come.
        self._window = PreviewWindow() if s.previews and self._writes_per_view() else None
        self._written_sets: set = set()
        return self

    def _plan_folders(self) -> dict:
        """Each folder of the job checked by the engine's folder rules (compute/io/folder.py)
        before anything is rendered: folder name (None: the output folder itself) -> plan."""
        from ..compute.io.folder import plan_folder

        s = self.settings
        mode = "overwrite" if s.overwrite else "new"
        plans = {}
        for folder, views in self.frame_sets:
            scene, local = (self.compute_scene, views) if folder is None else (self._subscene(views), range(len(views)))
            plans[folder] = plan_folder(self._folder(folder), scene, local, self.outputs, s.previews, mode)
        return plans

    def _check_placement(self, hulls: list, geometry, settings) -> None:
        """``placement.check_placement``: raise for an object behind the source, keep its warnings."""
        self.warnings += check_placement(hulls, geometry, settings, self.blank_allowed)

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
        """Render ``views`` (in order, from ``self.done``) chunk by chunk; ``progress(done, total)``
        after each chunk, counting every view of the job."""
        for start in range(0, len(views), CHUNK_VIEWS):
            chunk = views[start:start + CHUNK_VIEWS]
            for view, channels in self._render_chunk(chunk):
                self._keep(view, channels)
                if self._writes_per_view():
                    self._write_view(view, channels)
            self.done += len(chunk)
            self._write_completed()
            if progress is not None:
                progress(self.done, self.total)

    def _render_chunk(self, views: list):
        """(view, {output: (H, W) array}) of every view in ``views``, in view order."""
        compute = engine()
        from ..compute.io.output import split_windows

        groups: dict = {}
        for v in views:
            groups.setdefault(id(self._scene_for(v)), (self._scene_for(v), []))[1].append(v)
        per_view = {}
        for scene, group in groups.values():
            out = compute.render(scene, device=self.device, outputs=self.outputs, views=group,
                                 strategy=self.settings.strategy)
            out = split_windows(out, self._windows)
            for k, v in enumerate(group):
                per_view[v] = {name: array[k] for name, array in out.items()}
        return [(v, per_view[v]) for v in views]

    def _keep(self, view: int, channels: dict) -> None:
        if not self._channels:
            self._channels = list(channels)
            if self.keep_arrays or self.out_dir is None:
                self._allocate(channels)
        if self.results:
            for name, array in self.results.items():
                array[view] = channels[name]
        elif not self._writes_per_view():
            self._waiting[view] = channels  # a frame's folder is written at once, when the frame is done

    def _allocate(self, channels: dict) -> None:
        """The kept arrays, once the first view shows the channels; refuses what cannot fit."""
        shape = next(iter(channels.values())).shape
        need = self.total * len(channels) * shape[0] * shape[1] * 4
        available = available_memory()
        if available is not None and need > MEMORY_SHARE * available:
            raise MemoryBudgetError(
                f"{self.total} views of {shape[1]}x{shape[0]} pixels with {len(channels)} output(s) need "
                f"{need / 2**30:.1f} GiB in memory, more than the {available / 2**30:.1f} GiB available: "
                + ("render fewer views or a smaller detector" if self.out_dir is None
                   else "render from the command line (blender -b FILE -c xray_projector render), which keeps "
                        "no image of the views it has written, or render fewer views")
            )
        self.results = {name: np.zeros((self.total,) + shape, dtype=np.float32) for name in channels}

    def step(self, count: int = 1) -> bool:
        """Render the next ``count`` views; True while views remain."""
        if self.done < self.total:
            self._render(list(range(self.done, min(self.done + count, self.total))))
        return self.done < self.total

    def run(self, progress=None) -> list[Path]:
        """Render every remaining view, then finish; ``progress(done, total)`` counts the
        job's views (one engine call per chunk, frame sets in order)."""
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

    def _writes_per_view(self) -> bool:
        """One file set in one folder: each view's file is written as its chunk is done."""
        return self.out_dir is not None and self.frame_sets[0][0] is None

    def _write_view(self, view: int, channels: dict) -> None:
        from ..compute.io.output import preview_channel
        from ..compute.sweeps.local import write_view

        plan = self._plans[None]
        folder = plan.open()  # the first time: orphans and an overwritten render removed, the record written
        self.written.append(write_view(folder, self.compute_scene, view, channels, overwrite=plan.mode != "new",
                                       pending=self._pending))
        if self._window is not None:
            self._window.add(view, channels[preview_channel(channels)])

    def _write_set(self, folder: str, views: list):
        """A frame's folder (Folder per Frame): its views' files, previews and geometry.json."""
        from ..compute.io.output import write_results

        arrays = self._frame_arrays(views)
        self.written += write_results(self._plans[folder], self._subscene(views), arrays, previews=self.settings.previews)
        self._written_sets.add(folder)

    def _frame_arrays(self, views: list) -> dict:
        """A frame's views stacked: from the kept arrays, or the views waiting for it (let go)."""
        if self.results:
            return {name: array[views] for name, array in self.results.items()}
        waiting = [self._waiting.pop(v) for v in views]
        return {name: np.stack([channels[name] for channels in waiting]) for name in self._channels}

    def _write_completed(self):
        """Write every frame folder whose views are all rendered (Folder per Frame only)."""
        if self.out_dir is None or self._writes_per_view():
            return
        for folder, views in self.frame_sets:
            if folder not in self._written_sets and max(views) < self.done:
                self._write_set(folder, views)

    def _write_previews_and_sidecar(self):
        """As the engine's sweep ends: previews from the kept arrays or read back from the files."""
        from ..compute.sweeps.local import finish_folder

        self.written += finish_folder(self._plans[None], self.compute_scene, self._channels, self._window, self.results,
                                      pending=self._pending)

    def finish(self) -> list[Path]:
        """Write what is left and fill the Blender images; returns the written paths."""
        if self.done < self.total:
            raise RuntimeError("finish() before every view is rendered")
        if self._writes_per_view():
            self._write_previews_and_sidecar()
        elif self.out_dir is not None:
            for folder, views in self.frame_sets:
                if folder not in self._written_sets:
                    self._write_set(folder, views)
        if self.out_dir is not None:
            for folder, views in self.frame_sets:
                self.written += self._files_of_folder(self._folder(folder), views)
        if self.update_images and self.results:
            images.store_results(self.scene, self.results, self.view_metadata())
        self.finished = True
        return self.written

    def _check_files_of_folders(self) -> None:
        """Before anything is rendered: the DICOM and toolkit files can be written (none is there
        unless Overwrite), so a long render does not end in a refusal."""
        from ..compute.io.files import check_output_targets
        from ..compute.reconstruction.toolkits import toolkit_files

        s = self.settings
        for folder, views in self.frame_sets:
            names = [DICOM_FILE] if s.write_dicom else []
            if s.export_toolkit_geometry:
                names += list(toolkit_files(self._geometry_of(views))[0])
            check_output_targets(self._folder(folder), names, overwrite=s.overwrite)

    def _geometry_of(self, views: list):
        """The geometry of a folder's views (all of them: the scene's own)."""
        return (self.compute_scene if len(views) == self.total else self._subscene(views)).geometry

    def _files_of_folder(self, folder: Path, views: list) -> list[Path]:
        """What the engine's CLI makes from a finished render folder (``export-geometry``, ``dicom``),
        as the Output panel asks."""
        s = self.settings
        written = []
        if s.export_toolkit_geometry:
            from ..compute.cli import write_toolkit_files

            written += write_toolkit_files(self._geometry_of(views), folder, overwrite=s.overwrite)
        if s.write_dicom:
            from ..compute.io.dicom import render_folder_frames, write_dicom

            geometry, frames, scene_views = render_folder_frames(folder, s.dicom_channel)
            written.append(write_dicom(folder / DICOM_FILE, geometry, frames, output=s.dicom_channel,
                                       frame_time_ms=s.dicom_frame_time, overwrite=s.overwrite,
                                       scene_views=scene_views))
        return written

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
        return f"{head}; kept {len(self.written)} files of finished views in {', '.join(folders)}"

    def summary(self) -> str:
        s = self.settings
        what = ", ".join(self.results) if self.results else ", ".join(s.outputs)
        where = f" into {self.out_dir}" if self.out_dir is not None and self.written else ""
        return f"X-ray: rendered {self.total} views ({what}); wrote {len(self.written)} files{where}"
