"""compute/io/output.py: EXR files, PNG previews, the geometry sidecar, write_results."""

from __future__ import annotations

import json
import logging
import math
import os
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

import xray_projector
from xray_projector.compute import load_scene
from xray_projector.compute.io import output
from xray_projector.compute.errors import OutputError
from xray_projector.compute.geometry import source_position
from xray_projector.compute.io.output import (
    check_output_targets,
    png_bytes,
    read_exr,
    write_exr,
    write_geometry_sidecar,
    write_png_preview,
    write_results,
)

from analytic import circular_geometry, cube_scene_dict


def cube_scene(views=4, detector=(32, 24)):
    geometry = circular_geometry(detector=detector, pixel_size=(0.75, 0.5), views=views, start_angle=10.0)
    return load_scene(cube_scene_dict(geometry, i0=1000.0))


def fake_results(count, height=24, width=32, seed=0):
    rng = np.random.default_rng(seed)
    line = rng.random((count, height, width), dtype=np.float32) * 3
    return {
        "line_integral": line,
        "intensity": (1000.0 * np.exp(-line)).astype(np.float32),
        "path_length.water": rng.random((count, height, width), dtype=np.float32) * 40,
    }


def listing(folder: Path) -> list[str]:
    return sorted(os.listdir(folder))


# --------------------------------------------------------------------------- EXR


def test_exr_round_trip_of_channels_and_metadata(tmp_path):
    rng = np.random.default_rng(1)
    base = rng.random((24, 32)).astype(np.float32)
    channels = {
        "line_integral": np.flipud(base),  # non-contiguous on purpose: must not crash
        "intensity": np.exp(-base).T.copy().T,  # Fortran order
        "path_length.bone": (base * 7.5)[:, :],
    }
    matrix = np.array([[1234.567890123, -0.1, 3e-9, 12400.000001], [2.0, 1600.25, -7.0, 9200.5], [-1.0, 1e-17, 0.3, 800.0]])
    header = {"projection_matrix": matrix, "view": 3, "angle": 42.5, "time": 0.25, "units": output.UNITS, "software": "x 1"}
    path = write_exr(tmp_path / "v.exr", channels, header)
    assert path == tmp_path / "v.exr"

    read, meta = read_exr(path)
    assert set(read) == set(channels)
    for name, array in channels.items():
        assert read[name].dtype == np.float32
        np.testing.assert_array_equal(read[name], np.ascontiguousarray(array))
    # The matrix survives exactly (float64), which a float32 floatvector would not.
    assert meta["projection_matrix"].shape == (3, 4)
    np.testing.assert_array_equal(meta["projection_matrix"], matrix)
    assert meta["view"] == 3
    assert meta["angle"] == 42.5
    assert meta["time"] == 0.25
    assert meta["units"] == output.UNITS
    assert meta["compression"] == "RLE"  # read_exr's plain form of OpenEXR's own attributes
    import OpenEXR

    assert OpenEXR.File(str(path)).header()["compression"] == OpenEXR.RLE_COMPRESSION


def test_results_exr_header_names_view_angle_time_units_and_software(tmp_path):
    scene = cube_scene(views=4)
    write_results(tmp_path, scene, fake_results(1), views=[2])
    channels, meta = read_exr(tmp_path / "view_0002.exr")
    assert set(channels) == {"line_integral", "intensity", "path_length.water"}
    np.testing.assert_array_equal(meta["projection_matrix"], scene.geometry.matrices[2])
    assert meta["view"] == 2
    assert meta["angle"] == pytest.approx(scene.geometry.angles[2])
    assert meta["time"] == 0.0
    assert "line_integral: dimensionless (sum mu*L)" in meta["units"]
    assert "path_length: mm" in meta["units"]
    assert meta["software"] == f"xray_projector {xray_projector.__version__}"
    np.testing.assert_array_equal(meta["pixel_size"], [0.75, 0.5])
    assert meta["i0"] == 1000.0


def test_atomic_write_leaves_no_temporary_file(tmp_path):
    write_exr(tmp_path / "a.exr", {"line_integral": np.ones((4, 5), np.float32)}, {"view": 0})
    write_png_preview(tmp_path / "a.png", np.ones((4, 5)))
    write_geometry_sidecar(tmp_path / "geometry.json", cube_scene().geometry)
    assert listing(tmp_path) == ["a.exr", "a.png", "geometry.json"]


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    import OpenEXR

    class Broken:
        def __init__(self, header, channels):
            pass

        def write(self, path):
            Path(path).write_bytes(b"half a file")
            raise RuntimeError("disk full")

    monkeypatch.setattr(OpenEXR, "File", Broken)
    with pytest.raises(OutputError, match="b.exr.*disk full"):
        write_exr(tmp_path / "b.exr", {"line_integral": np.ones((4, 5), np.float32)}, {})
    assert listing(tmp_path) == []


def test_no_overwrite_without_the_flag(tmp_path):
    target = tmp_path / "v.exr"
    write_exr(target, {"line_integral": np.zeros((3, 4), np.float32)}, {})
    with pytest.raises(OutputError, match="v.exr.*already exists"):
        write_exr(target, {"line_integral": np.ones((3, 4), np.float32)}, {})
    assert read_exr(target)[0]["line_integral"].max() == 0.0  # untouched
    write_exr(target, {"line_integral": np.ones((3, 4), np.float32)}, {}, overwrite=True)
    assert read_exr(target)[0]["line_integral"].min() == 1.0
    assert listing(tmp_path) == ["v.exr"]
    with pytest.raises(OutputError, match="already exists"):
        write_png_preview(target, np.ones((2, 2)))


def test_channel_shapes_must_agree(tmp_path):
    with pytest.raises(OutputError, match="'b'"):
        write_exr(tmp_path / "x.exr", {"a": np.zeros((3, 4)), "b": np.zeros((4, 3))}, {})
    with pytest.raises(OutputError, match="2-D"):
        write_exr(tmp_path / "x.exr", {"a": np.zeros((2, 3, 4))}, {})
    assert listing(tmp_path) == []


# --------------------------------------------------------------------------- PNG


def decode_png(data: bytes):
    """A minimal grayscale PNG reader: (width, height, bit depth, pixels as a uint array)."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    position, chunks = 8, []
    while position < len(data):
        (length,) = struct.unpack(">I", data[position : position + 4])
        kind = data[position + 4 : position + 8]
        body = data[position + 8 : position + 8 + length]
        (crc,) = struct.unpack(">I", data[position + 8 + length : position + 12 + length])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF, kind
        chunks.append((kind, body))
        position += 12 + length
    assert chunks[0][0] == b"IHDR" and chunks[-1] == (b"IEND", b"")
    width, height, bits, colour, compression, filtering, interlace = struct.unpack(">IIBBBBB", chunks[0][1])
    assert (colour, compression, filtering, interlace) == (0, 0, 0, 0)
    raw = zlib.decompress(b"".join(body for kind, body in chunks if kind == b"IDAT"))
    stride = width * bits // 8
    assert len(raw) == height * (stride + 1)
    bpp = max(1, bits // 8)
    rows = []
    previous = bytearray(stride)
    for j in range(height):
        kind = raw[j * (stride + 1)]
        line = bytearray(raw[j * (stride + 1) + 1 : (j + 1) * (stride + 1)])
        for i in range(stride):
            left = line[i - bpp] if i >= bpp else 0
            up = previous[i]
            upper_left = previous[i - bpp] if i >= bpp else 0
            if kind == 0:
                predictor = 0
            elif kind == 1:
                predictor = left
            elif kind == 2:
                predictor = up
            elif kind == 3:
                predictor = (left + up) // 2
            elif kind == 4:
                p = left + up - upper_left
                pa, pb, pc = abs(p - left), abs(p - up), abs(p - upper_left)
                predictor = left if pa <= pb and pa <= pc else (up if pb <= pc else upper_left)
            else:
                raise AssertionError(f"bad filter type {kind}")
            line[i] = (line[i] + predictor) & 0xFF
        rows.append(bytes(line))
        previous = line
    pixels = np.frombuffer(b"".join(rows), dtype=">u2" if bits == 16 else np.uint8).reshape(height, width)
    return width, height, bits, pixels


def test_png_is_valid_windowed_and_top_row_first(tmp_path):
    image = np.zeros((6, 10))
    image[0, :] = 2.0  # top row bright
    image[1, 3] = 1.0  # mid grey
    image[2, 4] = -5.0  # below the window: black
    image[3, 5] = 9.0  # above: white
    image[4, 6] = np.nan  # NaN: black
    path = write_png_preview(tmp_path / "p.png", image, lo=0.0, hi=2.0)
    width, height, bits, pixels = decode_png(path.read_bytes())
    assert (width, height, bits) == (10, 6, 8)
    assert np.all(pixels[0] == 255)
    assert pixels[1, 3] == 128
    assert pixels[1, 2] == 0 and pixels[2, 4] == 0 and pixels[4, 6] == 0
    assert pixels[3, 5] == 255
    assert listing(tmp_path) == ["p.png"]


def test_png_sixteen_bit():
    image = np.linspace(0.0, 1.0, 12).reshape(3, 4)
    width, height, bits, pixels = decode_png(png_bytes(image, 0.0, 1.0, bits=16))
    assert (width, height, bits) == (4, 3, 16)
    np.testing.assert_array_equal(pixels, np.rint(image * 65535))


def windowed_level(x: float, lo: float, hi: float, top: int) -> int:
    """A preview pixel's level by its definition, one float64 value at a time."""
    if math.isnan(x):
        return 0
    return round(min(max((x - lo) / (hi - lo), 0.0), 1.0) * top)  # round: half to even, as rint


@pytest.mark.parametrize("bits", [8, 16])
def test_png_levels_are_the_windowed_values_rounded_half_to_even(bits):
    """float32 values around every level's rounding edge, NaN and infinities, in a window with
    inexact edges: each decoded pixel is its value's level by the definition."""
    rng = np.random.default_rng(8)
    lo, hi, top = -0.3, 1.7, (1 << bits) - 1
    edges = lo + (hi - lo) * (rng.integers(0, top, 600) + 0.5) / top  # halfway between two levels
    sides = np.where(rng.random(600) < 0.5, -np.inf, np.inf).astype(np.float32)  # just below or above
    near = edges.astype(np.float32)
    image = np.concatenate([np.nextafter(near, sides), near, rng.uniform(-1, 3, 600).astype(np.float32)])
    image = image.reshape(30, 60)
    image.flat[[5, 70, 900]] = np.nan, np.inf, -np.inf
    width, height, depth, pixels = decode_png(png_bytes(image, lo, hi, bits=bits))
    assert (width, height, depth) == (60, 30, bits)
    expected = [windowed_level(float(x), lo, hi, top) for x in image.flat]
    np.testing.assert_array_equal(pixels.reshape(-1), expected)


@pytest.mark.parametrize("lo,hi", [(0.0, 2.2), (-0.3, 1.7), (70.0, 71.0), (-1000.0, -999.0), (3e-6, 4e-6)])
def test_eight_bit_png_of_float32_images_is_the_float64_definition(lo, hi):
    """The 8-bit levels of float32 images (mostly worked in float32) against numpy's float64
    clip-and-round, for windows near 0, far from it for their width (the float32 bound's
    tightest use, and past it) and tiny: values around every level's rounding edge and at
    random, across the window and beyond it, NaN and infinities."""
    rng = np.random.default_rng(21)
    edges = lo + (hi - lo) * (np.arange(256) + 0.5) / 255
    near = np.concatenate([np.nextafter(edges.astype(np.float32), np.float32(side)) for side in (-np.inf, np.inf)])
    spread = rng.uniform(lo - (hi - lo), hi + (hi - lo), 200_000)
    image = np.concatenate([near, edges.astype(np.float32), spread.astype(np.float32),
                            np.float32([np.nan, np.inf, -np.inf, 3e38, -3e38])])
    image = np.resize(image, (400, 504)).astype(np.float32)
    scaled = np.clip((image.astype(np.float64) - lo) / (hi - lo), 0.0, 1.0)
    expected = np.rint(np.nan_to_num(scaled, nan=0.0) * 255)
    pixels = decode_png_levels(png_bytes(image, lo, hi))
    np.testing.assert_array_equal(pixels, expected)


def decode_png_levels(data: bytes) -> np.ndarray:
    """The levels of a filter-2 ("Up") 8-bit PNG as png_bytes writes it, undone with numpy (a
    faster reader than decode_png for large images; test_png_is_valid... checks the format)."""
    width, height = struct.unpack(">II", data[16:24])
    body = data[33 + 8:-12]  # IHDR (8 + 13 + 4 bytes after the signature), IDAT's length and kind
    raw = np.frombuffer(zlib.decompress(body), dtype=np.uint8).reshape(height, width + 1)
    assert (raw[:, 0] == 2).all()
    return np.cumsum(raw[:, 1:], axis=0, dtype=np.uint8)  # each row the sum of the differences above it


def test_png_default_window_ignores_outliers():
    image = np.tile(np.linspace(0.0, 1.0, 200), (50, 1))
    image[10, 10] = 1e6
    _, _, _, pixels = decode_png(png_bytes(image))
    assert pixels[:, 100].mean() == pytest.approx(128, abs=3)  # the outlier did not squash the ramp
    assert pixels[10, 10] == 255
    flat = decode_png(png_bytes(np.full((3, 3), 7.0)))[3]
    assert flat.shape == (3, 3)


# --------------------------------------------------------------------------- geometry sidecar and write_results


def test_write_results_layout_and_geometry_sidecar(tmp_path):
    scene = cube_scene(views=4)
    out = tmp_path / "new" / "folder"
    calls = []
    paths = write_results(out, scene, fake_results(2), views=[1, 3], progress=lambda *a: calls.append(a))
    names = ["view_0001.exr", "view_0003.exr", "preview_0001.png", "preview_0003.png", "geometry.json"]
    assert [p.name for p in paths] == names
    assert listing(out) == sorted(names + [".xray_projector_sweep.json"])  # the folder's sweep record
    assert calls[-1][:2] == (5, 5)

    document = json.loads((out / "geometry.json").read_text())
    assert document["format"] == "xray-projector-geometry"
    assert document["detector"] == [32, 24] and document["pixel_size"] == [0.75, 0.5]
    assert "matrix" in document["conventions"] and "pixels" in document["conventions"]
    assert document["trajectory"]["sid"] == 800.0 and document["trajectory"]["sdd"] == 1200.0
    assert document["channels"] == ["line_integral", "intensity", "path_length.water"]
    assert [v["index"] for v in document["views"]] == [1, 3]
    for view in document["views"]:
        k = view["index"]
        np.testing.assert_array_equal(view["matrix"], scene.geometry.matrices[k])  # exact through JSON
        assert view["angle"] == pytest.approx(scene.geometry.angles[k])
        assert view["time"] == 0.0
        assert view["file"] == f"view_{k:04d}.exr"
        source = np.array(view["source_position"])
        np.testing.assert_allclose(source, source_position(scene.geometry.matrices[k]))
        assert np.linalg.norm(source) == pytest.approx(800.0)
        # Detector vectors: the detector lies at sdd, its pixels have the given size.
        assert view["source_detector_distance"] == pytest.approx(1200.0)
        np.testing.assert_allclose(np.linalg.norm(view["u_step"]), 0.75)
        np.testing.assert_allclose(np.linalg.norm(view["v_step"]), 0.5)
        np.testing.assert_allclose(view["v_step"], [0.0, 0.0, -0.5], atol=1e-12)  # rows run down (-z)
        np.testing.assert_allclose(np.linalg.norm(np.array(view["detector_center"]) - source), 1200.0)
        # The centre pixel projects back onto the detector centre.
        center = np.append(view["detector_center"], 1.0) @ np.array(view["matrix"]).T
        np.testing.assert_allclose(center[:2] / center[2], [15.5, 11.5], atol=1e-9)

    channels, _ = read_exr(out / "view_0003.exr")
    np.testing.assert_array_equal(channels["path_length.water"], fake_results(2)["path_length.water"][1])
    assert decode_png((out / "preview_0001.png").read_bytes())[:3] == (32, 24, 8)


def test_write_results_without_previews(tmp_path):
    paths = write_results(tmp_path, cube_scene(views=2), {"line_integral": np.zeros((2, 24, 32), np.float32)}, previews=False)
    assert [p.name for p in paths] == ["view_0000.exr", "view_0001.exr", "geometry.json"]


def test_write_results_checks_every_target_before_writing(tmp_path):
    scene = cube_scene(views=2)
    (tmp_path / "geometry.json").write_text("keep me")
    with pytest.raises(OutputError, match="geometry.json already exists.*nothing was written"):
        write_results(tmp_path, scene, fake_results(2))
    assert listing(tmp_path) == ["geometry.json"]
    assert (tmp_path / "geometry.json").read_text() == "keep me"
    write_results(tmp_path, scene, fake_results(2), overwrite=True)
    assert len(listing(tmp_path)) == 6  # 2 views, 2 previews, geometry.json, the sweep record
    assert json.loads((tmp_path / "geometry.json").read_text())["format"] == "xray-projector-geometry"


def test_write_results_follows_the_folder_rules(tmp_path, caplog):
    """An overwrite with fewer views leaves no stale file of the previous render and says what it
    removed; a plain write refuses a folder holding another render, even with other file names."""
    scene = cube_scene(views=4)
    write_results(tmp_path, scene, fake_results(4))
    (tmp_path / "notes.txt").write_text("not a render file")
    with caplog.at_level(logging.WARNING):
        write_results(tmp_path, scene, fake_results(2), views=[0, 1], overwrite=True)
    assert listing(tmp_path) == [".xray_projector_sweep.json", "geometry.json", "notes.txt", "preview_0000.png",
                                 "preview_0001.png", "view_0000.exr", "view_0001.exr"]
    assert "removed the previous render in" in caplog.text and "4 view file(s), 4 preview(s)" in caplog.text
    assert [v["file"] for v in json.loads((tmp_path / "geometry.json").read_text())["views"]] == [
        "view_0000.exr", "view_0001.exr"]
    (tmp_path / "geometry.json").unlink()  # as an interrupted render leaves it: other names than the new ones
    with pytest.raises(OutputError, match=r"and 4 more: .* holds another render; nothing was written"):
        write_results(tmp_path, scene, fake_results(2), views=[2, 3])
    assert not (tmp_path / "view_0002.exr").exists()


def test_write_results_rejects_mismatched_results(tmp_path):
    with pytest.raises(OutputError, match="line_integral.*expected \\(2, H, W\\)"):
        write_results(tmp_path / "o", cube_scene(views=2), {"line_integral": np.zeros((3, 24, 32))})
    assert not (tmp_path / "o").exists()


def test_unwritable_output_folder_is_a_clear_error_and_nothing_is_written(tmp_path, monkeypatch):
    folder = tmp_path / "locked"
    folder.mkdir()
    folder.chmod(0o555)
    if os.geteuid() == 0:
        # root writes through permission bits: make the folder refuse new files the way the OS would.
        real_open = os.open

        def refusing_open(path, flags, *args, **kwargs):
            if Path(path).parent == folder and flags & os.O_CREAT:
                raise PermissionError(13, "Permission denied", str(path))
            return real_open(path, flags, *args, **kwargs)

        monkeypatch.setattr(output.os, "open", refusing_open)
    try:
        with pytest.raises(OutputError, match="cannot write in output folder .*locked.*Permission denied"):
            write_results(folder, cube_scene(views=2), fake_results(2))
        with pytest.raises(OutputError, match="cannot create output folder|cannot write in folder"):
            write_results(folder / "sub", cube_scene(views=2), fake_results(2))
        assert listing(folder) == []
    finally:
        folder.chmod(0o755)


def test_output_folder_below_a_file_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    with pytest.raises(OutputError, match="cannot create output folder .*file.txt is not a folder"):
        write_results(blocker / "out", cube_scene(views=2), fake_results(2))
    with pytest.raises(OutputError, match="exists and is not a folder"):
        check_output_targets(blocker, ["geometry.json"])
    assert listing(tmp_path) == ["file.txt"]


def test_check_output_targets_does_not_create_the_folder(tmp_path):
    out = tmp_path / "a" / "b"
    assert check_output_targets(out, ["geometry.json"]) == out
    assert not (tmp_path / "a").exists()
    check_output_targets(out, ["geometry.json"], create=True)
    assert out.is_dir() and listing(out) == []


@pytest.fixture
def small_disk(tmp_path):
    """A 96 KiB tmpfs: writes run out of space part way through a file (needs root)."""
    import subprocess

    folder = tmp_path / "disk"
    folder.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", str(folder)], capture_output=True, text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {result.stderr.strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=True)


@pytest.mark.parametrize("backend", ["openexr", "builtin"])
def test_a_full_disk_commits_no_truncated_exr_and_names_the_file(small_disk, monkeypatch, backend):
    """Issue 13: EXR files are written until the disk is full; every file that took its final
    name reads back whole, the one that did not fit is named in the error and left nowhere."""
    monkeypatch.setenv(output.EXR_BACKEND_VARIABLE, backend)
    rng = np.random.default_rng(7)
    channels = {"line_integral": rng.random((64, 64), dtype=np.float32)}  # noise: about 16 kB per file
    written = []
    with pytest.raises(OutputError) as failure:
        for k in range(100):
            written.append(write_exr(small_disk / f"view_{k:04d}.exr", channels, {"view": k}))
    failed = small_disk / f"view_{len(written):04d}.exr"
    assert str(failed) in str(failure.value) and len(written) >= 2
    assert not failed.exists() and not list(small_disk.glob(".*.tmp"))
    for path in written:
        pixels, header = read_exr(path)
        np.testing.assert_array_equal(pixels["line_integral"], channels["line_integral"])
