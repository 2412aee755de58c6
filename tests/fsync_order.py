"""Which files a sweep fsyncs, and whether its folder was complete then (geometry.json there):
the recorder tests/test_sweep_writing.py and tests/test_addon_folders.py share."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


def record_fsyncs(monkeypatch, out: Path) -> list[tuple[Path, bool]]:
    """Patch ``os.fsync`` to note, in order, each path fsynced and whether ``out`` held
    geometry.json at that moment (the list fills as the sweep runs). Skips where a descriptor
    cannot be named (no /proc/self/fd: not Linux)."""
    if not Path("/proc/self/fd").is_dir():
        pytest.skip("naming an fsynced descriptor needs /proc/self/fd (Linux)")
    synced: list[tuple[Path, bool]] = []
    real_fsync = os.fsync

    def recording_fsync(fd):
        synced.append((Path(os.readlink(f"/proc/self/fd/{fd}")), (out / "geometry.json").exists()))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", recording_fsync)
    return synced


def files_in(synced: list[tuple[Path, bool]], out: Path) -> dict[Path, bool]:
    """The files of ``out`` among ``record_fsyncs``' entries: whether geometry.json was there."""
    return {path: complete for path, complete in synced if path.parent == out}
