"""An output folder across runs: which sweep it holds, and how a new run keeps it consistent.

A folder holds one render at a time: ``view_NNNN.exr``, ``preview_NNNN.png``,
``geometry.json`` and the sweep's record, ``.xray_projector_sweep.json``
(the scene's fingerprint, the outputs, whether there are previews, every view
of the sweep), written before the first view file. ``geometry.json`` comes
last, so a folder that has it is complete; one without it is a sweep in
progress or interrupted, and holds only whole files of that sweep.

A run chooses how to treat what the folder holds (``plan_folder``):

* ``"new"``: the folder holds no render (an error names the first file found);
* ``"overwrite"``: the previous render's files are removed, ``geometry.json``
  first, before the first file of the new one is written;
* ``"resume"``: the record must be of the same scene and outputs; the sweep
  becomes the recorded views plus the asked ones, and only views without a
  whole file are rendered (``geometry.json`` is removed until the end).

In every mode the temporary files a killed writer left are removed first.
Each removal is reported as one log line.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path

import numpy as np

from . import exr_codec
from ..errors import OutputError
from .files import atomic_write, bytes_writer, check_output_targets, exr_name, json_bytes, output_names

log = logging.getLogger(__name__)

RECORD_NAME = ".xray_projector_sweep.json"
RECORD_FORMAT = "xray-projector-sweep"
MODES = ("new", "overwrite", "resume")
_RENDER_NAME = r"(?:view_\d{4,}\.exr|preview_\d{4,}\.png|geometry\.json|\.xray_projector_sweep\.json)"
RENDER_FILE = re.compile(_RENDER_NAME + r"\Z")
# What files._temp_path names a staged file: "." + final name + 8 hex digits + ".tmp".
TEMPORARY_FILE = re.compile(r"\." + _RENDER_NAME + r"\.[0-9a-f]{8}\.tmp\Z")


# --------------------------------------------------------------------------- the scene's fingerprint


def _feed(digest, value, depth: int = 0) -> None:
    """Hash ``value`` by content: dataclasses by fields, arrays by dtype, shape and bytes."""
    if depth > 40:
        raise ValueError("the scene nests too deep to fingerprint")
    if isinstance(value, np.ndarray):
        digest.update(f"array{value.dtype.str}{value.shape}".encode())
        digest.update(np.ascontiguousarray(value).tobytes())
    elif is_dataclass(value) and not isinstance(value, type):
        digest.update(type(value).__name__.encode())
        for item in fields(value):
            if item.name != "source":  # where the scene file lies is not what it holds
                digest.update(item.name.encode())
                _feed(digest, getattr(value, item.name), depth + 1)
    elif isinstance(value, dict):
        digest.update(b"dict")
        for key in sorted(value, key=str):
            digest.update(str(key).encode())
            _feed(digest, value[key], depth + 1)
    elif isinstance(value, (list, tuple)):
        digest.update(f"seq{len(value)}".encode())
        for item in value:
            _feed(digest, item, depth + 1)
    elif value is None or isinstance(value, (bool, int, float, str, np.generic)):
        digest.update(repr(value).encode())
    else:
        # Objects of the shape readers (NURBS surfaces, spectra): their public state; private
        # attributes are caches filled while rendering.
        digest.update(type(value).__name__.encode())
        _feed(digest, {k: v for k, v in vars(value).items() if not k.startswith("_")}, depth + 1)


def scene_fingerprint(scene) -> str:
    """A SHA-256 of what a scene renders (materials, objects, geometry, imaging), not of its path."""
    digest = hashlib.sha256()
    _feed(digest, scene)
    return digest.hexdigest()


# --------------------------------------------------------------------------- files of a render


def render_files(folder) -> list[str]:
    """The names of a render's files in ``folder`` (views, previews, geometry.json, record), sorted."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(entry.name for entry in os.scandir(folder) if RENDER_FILE.match(entry.name))


def _remove(folder: Path, names) -> list[str]:
    removed = []
    for name in names:
        try:
            os.unlink(folder / name)
        except FileNotFoundError:
            continue
        except OSError as exc:
            raise OutputError(f"cannot remove {folder / name}: {exc.strerror or exc}") from None
        removed.append(name)
    return removed


def remove_orphaned_temporaries(folder) -> list[str]:
    """Remove the temporary files that killed writers left in ``folder``; their names."""
    folder = Path(folder)
    orphans = sorted(entry.name for entry in os.scandir(folder) if TEMPORARY_FILE.match(entry.name))
    removed = _remove(folder, orphans)
    if removed:
        log.warning("removed %d temporary file(s) an interrupted run left in %s", len(removed), folder)
    return removed


def describe(names) -> str:
    """``"geometry.json, 10 view files, 10 previews"``: what a list of render files holds."""
    names = list(names)
    views = sum(name.startswith("view_") for name in names)
    previews = sum(name.startswith("preview_") for name in names)
    parts = [name for name in ("geometry.json", RECORD_NAME) if name in names]
    parts += [f"{views} view file(s)"] if views else []
    parts += [f"{previews} preview(s)"] if previews else []
    return ", ".join(parts) or "nothing"


def remove_render(folder) -> list[str]:
    """Remove every file of the render in ``folder``, ``geometry.json`` first (so that the folder
    never looks complete meanwhile), then the record; the names removed."""
    folder = Path(folder)
    names = render_files(folder)
    first = [name for name in ("geometry.json", RECORD_NAME) if name in names]
    return _remove(folder, first + [name for name in names if name not in first])


# --------------------------------------------------------------------------- the record


@dataclass
class SweepRecord:
    """What ``.xray_projector_sweep.json`` says of the sweep a folder holds."""

    scene: str  # scene_fingerprint
    outputs: list[str]
    previews: bool
    views: list[int]

    def document(self) -> dict:
        return {"format": RECORD_FORMAT, "version": 1, "scene_fingerprint": self.scene,
                "outputs": list(self.outputs), "previews": bool(self.previews), "views": list(self.views)}


def read_record(folder) -> SweepRecord | None:
    """The record of the sweep in ``folder``; None if there is none. A damaged one is an error."""
    path = Path(folder) / RECORD_NAME
    if not path.is_file():
        return None
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
        if document.get("format") != RECORD_FORMAT:
            raise ValueError("not a sweep record")
        return SweepRecord(str(document["scene_fingerprint"]), [str(o) for o in document["outputs"]],
                           bool(document["previews"]), [int(v) for v in document["views"]])
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise OutputError(f"{path} is damaged ({exc}); use --overwrite to start the sweep again") from None


def write_record(folder, record: SweepRecord) -> Path:
    return atomic_write(Path(folder) / RECORD_NAME, bytes_writer(json_bytes(record.document())), overwrite=True)


def _whole_exr(path: Path) -> bool:
    """Whether ``path`` is a complete EXR file (header, offsets, every chunk)."""
    try:
        exr_codec.check_chunks(path.read_bytes())
    except (OSError, exr_codec.ExrFormatError):
        return False
    return True


# --------------------------------------------------------------------------- planning a run


@dataclass
class FolderPlan:
    """How a sweep uses its output folder: every view of the sweep (for the previews and
    geometry.json), those to render, and what ``open`` does before the first file."""

    folder: Path
    mode: str
    record: SweepRecord
    views: list[int]  # the whole sweep, in geometry.json's order
    todo: list[int]  # the views to render
    channels: list[str] = field(default_factory=list)  # a resumed sweep's, from its geometry.json
    opened: bool = field(default=False, init=False)

    @property
    def kept(self) -> list[int]:
        """Views whose files a resumed sweep keeps (rendered by an earlier run)."""
        todo = set(self.todo)
        return [v for v in self.views if v not in todo]

    def open(self) -> Path:
        """Before the first file: make the folder, remove orphaned temporaries and what the mode
        replaces, write the record. Once."""
        if self.opened:
            return self.folder
        check_output_targets(self.folder, [], overwrite=True, create=True)
        remove_orphaned_temporaries(self.folder)
        if self.mode == "overwrite":
            removed = remove_render(self.folder)
            if removed:
                log.warning("--overwrite: removed the previous render in %s (%s)", self.folder, describe(removed))
        elif self.mode == "resume":
            if _remove(self.folder, ["geometry.json"]):
                log.warning("resuming %s: geometry.json removed until all %d views are there", self.folder,
                            len(self.views))
        write_record(self.folder, self.record)
        self.opened = True
        return self.folder


def plan_folder(out_dir, scene, views, outputs, previews: bool, mode: str = "new") -> FolderPlan:
    """Check ``out_dir`` for a sweep of ``views`` of ``scene`` (nothing is written) and plan it.

    ``mode`` (see the module): ``"new"``, ``"overwrite"`` or ``"resume"``.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, not {mode!r}")
    folder = Path(out_dir)
    views = [int(v) for v in views]
    record = SweepRecord(scene_fingerprint(scene), list(outputs), bool(previews), views)
    check_output_targets(folder, output_names(views, previews), overwrite=mode != "new")
    present = render_files(folder)
    if mode == "new" and present:
        more = f" and {len(present) - 1} more" if len(present) > 1 else ""
        raise OutputError(f"{folder / present[0]}{more}: {folder} holds another render; nothing was written "
                          "(use --overwrite to replace it, or --resume to complete it)")
    if mode == "resume" and present:
        return _resume_plan(folder, record, present)
    return FolderPlan(folder, mode, record, views, list(views))


def _resume_plan(folder: Path, asked: SweepRecord, present: list[str]) -> FolderPlan:
    """The plan of a resumed sweep: the recorded views plus the asked ones, rendering those
    without a whole file."""
    recorded = read_record(folder)
    if recorded is None:
        raise OutputError(f"cannot resume in {folder}: it holds {describe(present)} but no sweep record "
                          f"({RECORD_NAME}); use --overwrite to replace that render")
    if recorded.scene != asked.scene:
        raise OutputError(f"cannot resume in {folder}: it holds a render of another scene or geometry "
                          "(the scene fingerprints differ); use --overwrite to replace it")
    for what in ("outputs", "previews"):
        if getattr(recorded, what) != getattr(asked, what):
            raise OutputError(f"cannot resume in {folder}: its sweep has {what} {getattr(recorded, what)}, "
                              f"this run {getattr(asked, what)}; use the same options or --overwrite")
    views = sorted(set(recorded.views) | set(asked.views))
    todo = [v for v in views if not _whole_exr(folder / exr_name(v))]
    record = SweepRecord(asked.scene, asked.outputs, asked.previews, views)
    return FolderPlan(folder, "resume", record, views, todo, _sidecar_channels(folder))


def _sidecar_channels(folder: Path) -> list[str]:
    """The channels a complete folder's geometry.json lists, in render order; [] without one."""
    try:
        return [str(c) for c in json.loads((folder / "geometry.json").read_text(encoding="utf-8"))["channels"]]
    except (OSError, ValueError, KeyError, TypeError):
        return []
