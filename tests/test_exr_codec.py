"""The built-in EXR codec against the OpenEXR package, and the library clash it avoids.

OpenEXR (the package, a C++ library) is the independent truth: files written by the
codec must read back bit for bit through it, with the header attributes it reads from
its own files, and the codec must read what the package writes.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from xray_projector.compute.io import exr_codec

from xray_projector.compute.io import output
from xray_projector.compute.errors import OutputError

OpenEXR = pytest.importorskip("OpenEXR", reason="the OpenEXR package is the reference (pip install OpenEXR)")

COMPRESSIONS = list(exr_codec.COMPRESSIONS)


def sample_channels(height: int, width: int, seed: int = 0) -> dict:
    """Channels that exercise every RLE path: noise, long zero runs, runs around 128, NaN."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width]
    r2 = ((x - width / 2) ** 2 + (y - height / 2) ** 2) / (0.4 * max(width, height)) ** 2
    chord = np.where(r2 < 1, 2 * np.sqrt(np.clip(1 - r2, 0, 1)), 0).astype(np.float32)
    steps = np.repeat(rng.integers(0, 3, size=width // 7 + 1).astype(np.float32), 7)[:width]
    special = np.zeros((height, width), dtype=np.float32)
    special.flat[:: max(1, special.size // 5)] = [np.nan, np.inf, -np.inf, -0.0, 3e38][: len(special.flat[:: max(1, special.size // 5)])]
    return {
        "line_integral": chord,
        "intensity": np.exp(-chord).astype(np.float32),
        "noise": rng.standard_normal((height, width)).astype(np.float32),
        "path_length.a_material_name_longer_than_31_bytes": np.broadcast_to(steps, (height, width)).copy(),
        "special": special,
    }


HEADER = {
    "view": 7,
    "angle": 12.5,
    "time": 0.25,
    "projection_matrix": np.arange(12.0).reshape(3, 4) * 1e6 + 0.1,
    "pixel_size": np.array([0.75, 0.5]),
    "detector": np.array([64, 48]),
    "world": np.diag([1.0, 2.0, 3.0, 1.0]),
    "software": "xray_projector test",
    "levels": [1.5, 2.5, 3.5, 4.5],
    "names": ["a", "bc", ""],
}


def openexr_read(path) -> tuple[dict, dict]:
    exr = OpenEXR.File(str(path), separate_channels=True)
    return {name: np.array(c.pixels) for name, c in exr.channels().items()}, dict(exr.header())


def assert_same_pixels(got: dict, want: dict) -> None:
    assert sorted(got) == sorted(want)
    for name in want:
        assert got[name].dtype == np.float32 and got[name].shape == want[name].shape, name
        # bit for bit, NaN included
        assert np.array_equal(got[name].view(np.uint32), np.asarray(want[name], np.float32).view(np.uint32)), name


@pytest.mark.parametrize("compression", COMPRESSIONS)
@pytest.mark.parametrize("shape", [(48, 64), (17, 5), (1, 1), (33, 1), (1, 300)])
def test_openexr_reads_the_codecs_files_bit_for_bit(tmp_path, compression, shape):
    channels = sample_channels(*shape)
    path = tmp_path / "codec.exr"
    path.write_bytes(exr_codec.encode(channels, {"view": 3, "note": "x"}, compression))
    pixels, header = openexr_read(path)
    assert_same_pixels(pixels, channels)
    assert header["compression"] == getattr(OpenEXR, f"{compression}_COMPRESSION")
    assert header["view"] == 3 and header["note"] == "x"
    assert tuple(header["dataWindow"][1]) == (shape[1] - 1, shape[0] - 1)


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_codec_reads_files_of_the_openexr_package(tmp_path, compression):
    channels = sample_channels(40, 70, seed=3)
    path = tmp_path / "openexr.exr"
    header = {"compression": getattr(OpenEXR, f"{compression}_COMPRESSION"), "type": OpenEXR.scanlineimage, "view": 1}
    OpenEXR.File(header, dict(channels)).write(str(path))  # the binding turns the dict's arrays into Channels
    pixels, attributes = exr_codec.decode(path.read_bytes())
    assert_same_pixels(pixels, channels)
    assert attributes["view"] == 1 and attributes["compression"] == exr_codec.COMPRESSIONS[compression]


def test_codec_reads_half_and_uint_channels_of_the_openexr_package(tmp_path):
    rng = np.random.default_rng(5)
    half = rng.standard_normal((9, 13)).astype(np.float16)
    count = rng.integers(0, 2**32, size=(9, 13), dtype=np.uint32)
    path = tmp_path / "mixed.exr"
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"h": half.copy(), "n": count.copy()}).write(str(path))
    pixels, _ = exr_codec.decode(path.read_bytes())
    assert pixels["h"].dtype == np.float16 and np.array_equal(pixels["h"], half)
    assert pixels["n"].dtype == np.uint32 and np.array_equal(pixels["n"], count)


@pytest.mark.parametrize("run", [1, 2, 3, 4, 127, 128, 129, 255, 256, 257, 1000])
def test_rle_round_trip_and_openexr_agree_on_runs_of_every_length(tmp_path, run):
    # A row of `run` equal floats, then noise, then `run` more: byte runs straddle 127/128.
    rng = np.random.default_rng(run)
    row = np.concatenate([np.full(run, 1.5), rng.random(run), np.zeros(run)]).astype(np.float32)[None, :]
    predicted = exr_codec.predict(row.view(np.uint8))
    (packed,) = exr_codec.rle_encode(predicted)
    decoded = exr_codec.rle_decode([packed], predicted.size)
    assert np.array_equal(decoded, predicted)
    assert np.array_equal(exr_codec.unpredict(decoded), row.view(np.uint8))
    path = tmp_path / "runs.exr"
    path.write_bytes(exr_codec.encode({"r": row}, {}, "RLE"))
    assert_same_pixels(openexr_read(path)[0], {"r": row})


def test_rle_packs_constant_rows_to_a_few_bytes():
    rows = np.zeros((3, 4096), dtype=np.uint8)
    packed = exr_codec.rle_encode(rows)
    assert [len(p) for p in packed] == [2 * 32] * 3  # 4096 / 128 runs of two bytes each


@pytest.mark.parametrize("backend", ["openexr", "builtin"])
def test_write_exr_backends_give_the_openexr_header_and_pixels(tmp_path, monkeypatch, backend):
    """The files of both backends, read by the OpenEXR package: same header, same pixels."""
    channels = sample_channels(24, 32, seed=9)
    monkeypatch.setenv(output.EXR_BACKEND_VARIABLE, "openexr")
    output.write_exr(tmp_path / "reference.exr", channels, HEADER)
    monkeypatch.setenv(output.EXR_BACKEND_VARIABLE, backend)
    output.write_exr(tmp_path / "file.exr", channels, HEADER)
    got_pixels, got = openexr_read(tmp_path / "file.exr")
    want_pixels, want = openexr_read(tmp_path / "reference.exr")
    assert_same_pixels(got_pixels, want_pixels)
    assert sorted(got) == sorted(want)
    for key in want:
        assert repr(got[key]) == repr(want[key]), key
    assert got["compression"] == OpenEXR.RLE_COMPRESSION


@pytest.mark.parametrize("compression", COMPRESSIONS)
@pytest.mark.parametrize("backend", ["openexr", "builtin"])
def test_write_exr_files_of_every_compression_decode_through_openexr_to_the_arrays(tmp_path, monkeypatch,
                                                                                   backend, compression):
    """``write_exr``'s whole path (staging, the check, the rename) with each compression: the
    OpenEXR package decodes the arrays bit for bit."""
    monkeypatch.setenv(output.EXR_BACKEND_VARIABLE, backend)
    monkeypatch.setattr(output, "EXR_COMPRESSION", compression)
    channels = sample_channels(37, 45, seed=4)
    pixels, header = openexr_read(output.write_exr(tmp_path / "f.exr", channels, HEADER))
    assert_same_pixels(pixels, channels)
    assert header["compression"] == getattr(OpenEXR, f"{compression}_COMPRESSION")


@pytest.mark.parametrize("writer", ["openexr", "builtin"])
@pytest.mark.parametrize("reader", ["openexr", "builtin"])
def test_read_exr_gives_one_form_whichever_backend(tmp_path, monkeypatch, writer, reader):
    channels = sample_channels(12, 20, seed=2)
    monkeypatch.setenv(output.EXR_BACKEND_VARIABLE, writer)
    output.write_exr(tmp_path / "f.exr", channels, HEADER)
    monkeypatch.setenv(output.EXR_BACKEND_VARIABLE, reader)
    pixels, header = output.read_exr(tmp_path / "f.exr")
    assert_same_pixels(pixels, channels)
    assert header["compression"] == "RLE" and header["lineOrder"] == "INCREASING_Y"
    assert header["type"] == "scanlineimage" and "channels" not in header
    assert np.array_equal(header["projection_matrix"], HEADER["projection_matrix"])  # exact float64
    assert header["view"] == 7 and header["angle"] == 12.5 and header["software"] == HEADER["software"]
    assert header["pixel_size"].dtype == np.float64 and list(header["pixel_size"]) == [0.75, 0.5]
    assert np.array_equal(header["world"], HEADER["world"])
    assert header["names"] == HEADER["names"]


@pytest.mark.parametrize("backend", ["openexr", "builtin"])
def test_read_exr_names_a_cut_short_file(tmp_path, monkeypatch, backend):
    monkeypatch.setenv(output.EXR_BACKEND_VARIABLE, "builtin")
    path = output.write_exr(tmp_path / "whole.exr", sample_channels(30, 40), HEADER)
    data = path.read_bytes()
    cut = tmp_path / "cut.exr"
    cut.write_bytes(data[: len(data) - 100])
    monkeypatch.setenv(output.EXR_BACKEND_VARIABLE, backend)
    with pytest.raises(OutputError, match="cut.exr"):
        output.read_exr(cut)


def test_check_chunks_finds_every_truncation():
    data = exr_codec.encode(sample_channels(20, 16), {"view": 1}, "RLE")
    exr_codec.check_chunks(data)
    for length in range(0, len(data), 37):
        with pytest.raises(exr_codec.ExrFormatError):
            exr_codec.check_chunks(data[:length])


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_check_chunks_finds_a_chunk_leader_that_names_the_wrong_scanline(compression):
    data = bytearray(exr_codec.encode(sample_channels(40, 16), {"view": 1}, compression))
    header, at = exr_codec.read_header(bytes(data))
    offsets = exr_codec.chunk_offsets(bytes(data), header, at)
    exr_codec.check_chunks(bytes(data))
    last = int(offsets[-1])
    data[last:last + 4] = (0).to_bytes(4, "little")  # the last chunk claims scanline 0
    with pytest.raises(exr_codec.ExrFormatError, match=f"chunk {len(offsets) - 1} "):
        exr_codec.check_chunks(bytes(data))


# --------------------------------------------------------------------------- the clash

CLASH = r"""
import ctypes, glob, os, sys
ctypes.CDLL(sys.argv[1], mode=ctypes.RTLD_GLOBAL)  # what a Blender executable has loaded
import numpy as np
from xray_projector.compute.io import output
channels = {"line_integral": np.linspace(0, 3, 20 * 30, dtype=np.float32).reshape(20, 30)}
path = output.write_exr(sys.argv[2], channels, {"view": 4, "angle": 1.5})
pixels, header = output.read_exr(path)
assert np.array_equal(pixels["line_integral"], channels["line_integral"])
assert header["view"] == 4 and header["angle"] == 1.5
print(output.exr_backend())
"""


def _bpy_openexr_core() -> str:
    spec = importlib.util.find_spec("bpy")
    found = sorted(Path(spec.submodule_search_locations[0]).glob("lib/libOpenEXRCore.so*")) if spec else []
    if not found:
        pytest.skip("no bpy module with lib/libOpenEXRCore.so* (pip install bpy) to preload")
    return str(found[0])


def _run_clash(tmp_path, backend: str | None) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.pop(output.EXR_BACKEND_VARIABLE, None)
    if backend:
        env[output.EXR_BACKEND_VARIABLE] = backend
    return subprocess.run([sys.executable, "-c", CLASH, _bpy_openexr_core(), str(tmp_path / "v.exr")],
                          capture_output=True, text=True, env=env, timeout=120)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the symbol clash is a Linux (ELF) one")
def test_writes_and_reads_survive_a_preloaded_openexr_library(tmp_path):
    """bpy's libOpenEXRCore loaded RTLD_GLOBAL, as in a Blender executable: the default path
    notices it, uses the built-in codec and round-trips the file."""
    result = _run_clash(tmp_path, None)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split()[-1] == "builtin"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the symbol clash is a Linux (ELF) one")
def test_the_openexr_package_crashes_beside_a_preloaded_openexr_library(tmp_path):
    """The control: forcing the OpenEXR package there fails (the clash the codec avoids)."""
    result = _run_clash(tmp_path, "openexr")
    assert result.returncode != 0
