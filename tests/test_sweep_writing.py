"""compute/sweeps/local.py's writer: files on several threads, their fsyncs together at the end.

A stand-in device (bench/writing.py's ``StoredViews``) hands over arrays made here, so these
tests need no OpenCL: what they check is what the writer does with the arrays (files, their
order on the disk, errors).
"""

from __future__ import annotations

import random
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from analytic import circular_geometry, cube_scene_dict
from fsync_order import files_in, record_fsyncs
from xray_projector.compute import load_scene
from xray_projector.compute.errors import OutputError
from xray_projector.compute.io.output import PreviewWindow, png_bytes, read_exr
from xray_projector.compute.sweeps import local
from xray_projector.compute.sweeps.local import render_sweep
from writing import StoredViews  # bench/writing.py's stand-in device, which hands over arrays made here

VIEWS = 10


@pytest.fixture(scope="module")
def scene():
    return load_scene(cube_scene_dict(circular_geometry(detector=(32, 24), pixel_size=(0.75, 0.5), views=VIEWS)))


@pytest.fixture(scope="module")
def arrays():
    rng = np.random.default_rng(3)
    line = rng.random((VIEWS, 24, 32), dtype=np.float32) * 3
    line[2, 5, 7] = np.nan  # a NaN must come back as the same NaN
    return {"line_integral": line}


def test_every_file_reaches_the_disk_before_geometry_json_marks_the_folder_complete(scene, arrays, tmp_path,
                                                                                     monkeypatch):
    out = tmp_path / "out"
    synced = record_fsyncs(monkeypatch, out)  # (path, whether geometry.json was there) per fsync
    render_sweep(scene, [StoredViews(arrays)], out_dir=out, return_arrays=False, chunk_views=3)
    files = files_in(synced, out)
    for v in range(VIEWS):
        for name in (f"view_{v:04d}.exr", f"preview_{v:04d}.png"):
            assert files.get(out / name) is False, name  # fsynced under its final name, before geometry.json
        pixels = read_exr(out / f"view_{v:04d}.exr")[0]["line_integral"]
        assert np.array_equal(pixels.view(np.uint32), arrays["line_integral"][v].view(np.uint32))
    staged_sidecar = [path for path in files if path.name.startswith(".geometry.json.")]
    assert staged_sidecar and not files[staged_sidecar[0]]  # geometry.json's data before its name
    assert synced[-1] == (out, True)  # and, last, the folder holding that name


def test_a_failed_write_stops_the_sweep_naming_the_file_and_leaves_only_whole_files(scene, arrays, tmp_path,
                                                                                    monkeypatch):
    OpenEXR = pytest.importorskip("OpenEXR", reason="the failure is injected into the OpenEXR package's writer")
    monkeypatch.setenv("XRAY_PROJECTOR_EXR", "openexr")
    real_file = OpenEXR.File

    class FullDiskAtView5:
        def __init__(self, header, channels):
            self.view = header.get("view")
            self.file = real_file(header, channels)

        def write(self, path):
            if self.view == 5:
                Path(path).write_bytes(b"half a file")
                raise RuntimeError("No space left on device")
            self.file.write(path)

    monkeypatch.setattr(OpenEXR, "File", FullDiskAtView5)
    out = tmp_path / "out"
    with pytest.raises(OutputError) as failure:
        render_sweep(scene, [StoredViews(arrays)], out_dir=out, return_arrays=False, chunk_views=2)
    monkeypatch.setattr(OpenEXR, "File", real_file)  # to read back what was written
    message = str(failure.value)
    assert "\n" not in message and str(out / "view_0005.exr") in message and "No space left" in message
    left = sorted(p.name for p in out.iterdir())
    assert "view_0005.exr" not in left and "geometry.json" not in left
    assert not [name for name in left if name.endswith(".tmp") or name.startswith("preview_")]
    for name in (name for name in left if name.startswith("view_")):
        view = int(name[5:9])
        assert np.array_equal(read_exr(out / name)[0]["line_integral"], arrays["line_integral"][view],
                              equal_nan=True)


def test_the_preview_window_is_the_same_from_several_threads_in_any_order():
    rng = np.random.default_rng(11)
    images = rng.standard_normal((24, 40, 50)).astype(np.float32)
    images[3, :10] = np.nan
    images[7, 5, 5] = np.inf
    alone = PreviewWindow(capacity=700)  # small: the threads' candidates merge into a full sample
    for view, image in enumerate(images):
        alone.add(view, image)
    order = list(range(len(images)))
    random.Random(5).shuffle(order)
    threaded = PreviewWindow(capacity=700)
    with ThreadPoolExecutor(max_workers=4) as pool:
        list(pool.map(lambda view: threaded.add(view, images[view]), order))
    assert threaded.window() == alone.window()
    assert (threaded.lowest, threaded.highest) == (alone.lowest, alone.highest)
    assert np.array_equal(np.sort(threaded.keys), np.sort(alone.keys))


@pytest.mark.parametrize("held_views", [0, VIEWS // 2, VIEWS])
def test_previews_from_the_images_kept_in_memory_are_those_of_the_files_read_back(scene, arrays, tmp_path,
                                                                                 monkeypatch, held_views):
    """The writer keeps the previewed images up to PREVIEW_MEMORY_BYTES (here none, one chunk's
    or every view's worth) and reads the others back from their EXR files: either way each
    preview is the PNG of the view's EXR channel in the window of the whole sweep."""
    monkeypatch.setattr(local, "PREVIEW_MEMORY_BYTES", held_views * 32 * 24 * 4)
    read_back = []
    monkeypatch.setattr(local, "read_exr", lambda path: read_back.append(path) or read_exr(path))
    out = tmp_path / "out"
    render_sweep(scene, [StoredViews(arrays)], out_dir=out, return_arrays=False, chunk_views=VIEWS // 2)
    assert len(read_back) == VIEWS - held_views
    window = PreviewWindow()
    for view in range(VIEWS):
        window.add(view, arrays["line_integral"][view])
    lo, hi = window.window()
    for view in range(VIEWS):
        from_file = read_exr(out / f"view_{view:04d}.exr")[0]["line_integral"]
        assert (out / f"preview_{view:04d}.png").read_bytes() == png_bytes(from_file, lo, hi), view
