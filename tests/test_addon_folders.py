"""The add-on's renders follow the engine's output-folder rules and, writing files only, hold
memory bounded by the detector, not by the views (docs/sweeps.md, "Output folders", "Memory").

bpy from PyPI, as in tests/test_addon.py (tests/blender_env.py).
"""

from __future__ import annotations

import json
import logging
import os
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import blender_env  # noqa: E402  (sets BLENDER_USER_* before bpy)
from fsync_order import files_in, record_fsyncs  # noqa: E402
from test_addon import every_frame_into_folders  # noqa: E402

bpy = blender_env.bpy

RECORD = ".xray_projector_sweep.json"


def mod(name):
    return blender_env.addon_module(name)


def listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def render_files_only(scene, folder: Path, **overrides):
    """What the add-on's command line does: files written, no arrays kept, no Blender image."""
    return mod("addon.api").render_scene(scene, out_dir=folder, return_arrays=False, update_images=False, **overrides)


# --------------------------------------------------------------------------- memory


def peak_files_only_bytes(scene, views: int, folder: Path) -> int:
    blender_env.small_geometry(scene, width=128, height=96, pixel_mm=1.5, views=views)
    tracemalloc.start()
    try:
        render_files_only(scene, folder)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_a_files_only_render_does_not_grow_with_the_views(scene, tmp_path, monkeypatch):
    """8 and 48 views of 128x96 pixels with a 16384-value preview sample (full at 8 views):
    before, the job kept the previewed output of every view (49 kB a view, 2 MB more at 48)."""
    monkeypatch.setattr(mod("compute.io.output"), "WINDOW_SAMPLES", 1 << 14)
    blender_env.nurbs_sphere()
    peak_files_only_bytes(scene, 4, tmp_path / "warm")  # compile and cache outside the measurement
    few = peak_files_only_bytes(scene, 8, tmp_path / "few")
    many = peak_files_only_bytes(scene, 48, tmp_path / "many")
    assert len(list((tmp_path / "many").glob("view_*.exr"))) == 48
    assert len(list((tmp_path / "many").glob("preview_*.png"))) == 48
    # Matrices, file lists and the garbage collector's timing move the peak by a few views' worth:
    # ten views' worth is a quarter of the old growth.
    assert many - few < 128 * 96 * 4 * 10, (few, many)


def test_every_file_is_fsynced_under_its_name_before_geometry_json(scene, tmp_path, monkeypatch):
    """The add-on's sweep makes its files durable together, as the command line's does: each view
    file and preview is fsynced under its final name, all before geometry.json is written."""
    blender_env.small_geometry(scene, width=32, height=24, pixel_mm=4.0, views=3)
    blender_env.nurbs_sphere()
    out = tmp_path / "out"
    synced = record_fsyncs(monkeypatch, out)  # (path, whether geometry.json was there) per fsync
    render_files_only(scene, out)
    files = files_in(synced, out)
    for v in range(3):
        for name in (f"view_{v:04d}.exr", f"preview_{v:04d}.png"):
            assert files.get(out / name) is False, (name, sorted(files))
    assert (out / "geometry.json").is_file()


def test_files_only_previews_are_those_of_the_kept_arrays(scene, tmp_path):
    """Read back from the EXR files, the previews are byte for byte those the kept arrays give."""
    blender_env.nurbs_sphere()
    blender_env.small_geometry(scene, views=5)
    render_files_only(scene, tmp_path / "files")
    kept = mod("addon.api").render_scene(scene, out_dir=tmp_path / "kept", update_images=False)
    assert kept.arrays["line_integral"].shape == (5, 40, 48)
    for k in range(5):
        name = f"preview_{k:04d}.png"
        assert (tmp_path / "files" / name).read_bytes() == (tmp_path / "kept" / name).read_bytes()


# --------------------------------------------------------------------------- folder rules


def test_an_overwrite_with_fewer_views_leaves_no_stale_file_and_says_what_it_removed(scene, tmp_path, caplog):
    blender_env.nurbs_sphere()
    blender_env.small_geometry(scene, views=4)
    render_files_only(scene, tmp_path)
    (tmp_path / ".view_0009.exr.0123abcd.tmp").write_bytes(b"a killed writer's file")
    (tmp_path / "notes.txt").write_text("not a render file")
    scene.xray.views = 2
    with caplog.at_level(logging.WARNING):
        result = render_files_only(scene, tmp_path, overwrite=True)
    assert listing(tmp_path) == [RECORD, "geometry.json", "notes.txt", "preview_0000.png", "preview_0001.png",
                                 "view_0000.exr", "view_0001.exr"]
    assert "removed the previous render in" in caplog.text and "4 view file(s), 4 preview(s)" in caplog.text
    assert "removed 1 temporary file(s)" in caplog.text
    assert [p.name for p in result.files][-1] == "geometry.json"  # last: the folder is complete once it is there
    assert [v["file"] for v in json.loads((tmp_path / "geometry.json").read_text())["views"]] == [
        "view_0000.exr", "view_0001.exr"]
    assert json.loads((tmp_path / RECORD).read_text())["views"] == [0, 1]


def test_a_new_render_refuses_a_folder_holding_another_and_writes_nothing(scene, tmp_path):
    blender_env.nurbs_sphere()
    blender_env.small_geometry(scene, views=2)
    (tmp_path / "view_0007.exr").write_bytes(b"another render's view")
    with pytest.raises(mod("compute.errors").OutputError,
                       match="view_0007.exr: .* holds another render; nothing was written"):
        render_files_only(scene, tmp_path)
    assert listing(tmp_path) == ["view_0007.exr"]


def test_frame_folders_overwritten_with_fewer_views_keep_no_stale_view(scene, tmp_path):
    """Folder per Frame: the operator's render (2 views a frame), then the command line's
    overwrite with 1 view a frame: each frame's folder holds the new render only."""
    props = every_frame_into_folders(scene, tmp_path)
    assert bpy.ops.xray_projector.render() == {"FINISHED"}
    assert len(list((tmp_path / "frame_0003").glob("view_*.exr"))) == 2
    props.views = 1
    assert mod("addon.cli").main(["render", "--out", str(tmp_path), "--overwrite"]) == 0
    for frame in (1, 2, 3):
        folder = tmp_path / f"frame_{frame:04d}"
        assert listing(folder) == [RECORD, "geometry.json", "preview_0000.png", "view_0000.exr"]
        channels, header = mod("compute.io.output").read_exr(folder / "view_0000.exr")
        assert header["time"] == frame and np.isfinite(channels["line_integral"]).all()
