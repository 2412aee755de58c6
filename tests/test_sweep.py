"""compute/sweeps/local.py: one sweep split over several devices is exactly one render.

The host has one OpenCL device (PoCL's CPU device in CI); listing it twice
gives two contexts, each in its own thread, which is all the splitting,
gathering and writing logic needs.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import numpy as np
import pytest

from analytic import circular_geometry, scene_dict
from xray_projector.compute import load_scene, render
from xray_projector.compute.opencl.device import choose_device
from xray_projector.compute.errors import OutputError, SceneError
from xray_projector.compute.io.folder import RECORD_NAME
from xray_projector.compute.io.output import read_exr, write_results
from xray_projector.compute.shapes.primitives import box, icosphere
from xray_projector.compute.sweeps.local import (
    CHUNK_BYTES,
    DEFAULT_CHUNK_VIEWS,
    ChunkTiming,
    default_chunk_views,
    exr_name,
    plan_chunks,
    preview_name,
    render_sweep,
    split_views,
)

OUTPUTS = ("line_integral", "intensity", "path_length")
VIEWS = 12


def sweep_scene_dict(views=VIEWS, **extra) -> dict:
    ball = icosphere((6.0, -4.0, 3.0), 28.0, 2)
    block = box((-30.0, -12.0, -20.0), (18.0, 22.0, 26.0))
    data = scene_dict(
        [("ball", "bone", 1, *ball), ("block", "water", 0, *block)],
        {"bone": 0.05, "water": 0.0193},
        circular_geometry(detector=(32, 24), pixel_size=(3.0, 3.0), views=views, start_angle=5.0),
        i0=1000.0,
    )
    data.update(extra)
    return data


@pytest.fixture(scope="module")
def scene():
    return load_scene(sweep_scene_dict())


@pytest.fixture(scope="module")
def device():
    return choose_device()


@pytest.fixture(scope="module")
def reference(scene, tmp_path_factory):
    """The single-device render and its write_results folder."""
    folder = tmp_path_factory.mktemp("single")
    results = render(scene, outputs=OUTPUTS)
    write_results(folder, scene, results)
    return results, folder


def bits(array) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=np.float32).view(np.uint32)


def assert_same_arrays(got: dict, want: dict) -> None:
    assert list(got) == list(want)
    for name in want:
        assert got[name].dtype == np.float32 and got[name].shape == want[name].shape, name
        assert np.array_equal(bits(got[name]), bits(want[name])), name


def assert_same_folder(got: Path, want: Path) -> None:
    # Both hold the record of their sweep (io/folder.py): the same scene and views, but a sweep's
    # lists the outputs asked for, write_results' the arrays it was given.
    got_record, want_record = (json.loads((folder / RECORD_NAME).read_text()) for folder in (got, want))
    for key in ("scene_fingerprint", "views"):
        assert got_record[key] == want_record[key], key
    assert sorted(os.listdir(got)) == sorted(os.listdir(want))
    for name in sorted(set(os.listdir(want)) - {RECORD_NAME}):
        if name.endswith(".exr"):
            got_channels, got_header = read_exr(got / name)
            want_channels, want_header = read_exr(want / name)
            assert sorted(got_channels) == sorted(want_channels)
            for channel in want_channels:
                assert np.array_equal(bits(got_channels[channel]), bits(want_channels[channel])), (name, channel)
            assert got_header.keys() == want_header.keys()
            for key, value in want_header.items():
                if isinstance(value, np.ndarray):
                    assert np.array_equal(got_header[key], value), (name, key)
                else:  # OpenEXR's Channel objects have no __eq__, their repr tells name and sampling
                    assert repr(got_header[key]) == repr(value), (name, key)
        # Same bytes for every file: EXR, PNG previews and geometry.json.
        assert (got / name).read_bytes() == (want / name).read_bytes(), name


# --------------------------------------------------------------------------- planning


@pytest.mark.parametrize("count,parts", [(12, 2), (12, 5), (13, 4), (3, 8), (1, 1), (100, 7)])
def test_split_views_is_balanced_and_contiguous(count, parts):
    views = list(range(10, 10 + count))
    runs = split_views(views, parts)
    assert [v for run in runs for v in run] == views
    assert len(runs) == min(parts, count) and all(runs)
    assert max(map(len, runs)) - min(map(len, runs)) <= 1


def test_plan_chunks_cap_size_and_balance_devices():
    views = list(range(12))
    assert plan_chunks(views, 2, None) == [list(range(6)), list(range(6, 12))]
    chunks = plan_chunks(views, 2, 5)  # ceil(12/5) = 3 chunks, rounded up to 4 for two devices
    assert [len(c) for c in chunks] == [3, 3, 3, 3]
    chunks = plan_chunks(views, 3, 8)
    assert [len(c) for c in chunks] == [4, 4, 4]
    assert plan_chunks([4, 9], 4, 8) == [[4], [9]]
    with pytest.raises(ValueError):
        plan_chunks(views, 2, 0)


def test_automatic_chunks_hold_whole_batches_within_their_byte_bound():
    """Four batches of small views to a chunk, fewer whole batches as the images grow, one batch
    of a large detector (whose chunk alone is over the bound: a batch is the least a chunk holds)."""
    cases = {(64, 48, ("line_integral",)): 32, (640, 480, ("line_integral",)): 32,
             (1024, 1024, ("line_integral",)): 16, (1024, 1024, ("line_integral", "intensity")): 8,
             (4096, 4096, ("line_integral",)): 8}
    for (width, height, outputs), views in cases.items():
        geometry = circular_geometry(views=4, detector=(width, height), pixel_size=(0.5, 0.5))
        scene = load_scene(scene_dict([("ball", "water", 0, *icosphere((0.0, 0.0, 0.0), 20.0, 1))], {"water": 0.02},
                                      geometry))
        chunk = default_chunk_views(scene, outputs)
        assert chunk == views and chunk % DEFAULT_CHUNK_VIEWS == 0, (width, height, outputs, chunk)
        assert chunk == DEFAULT_CHUNK_VIEWS or chunk * width * height * 4 * len(outputs) <= CHUNK_BYTES


# --------------------------------------------------------------------------- sweeps


def test_same_device_twice_equals_one_render(scene, device, reference, tmp_path):
    want, want_dir = reference
    timings: list[ChunkTiming] = []
    calls = []
    got = render_sweep(scene, devices=[device, device], out_dir=tmp_path / "sweep", outputs=OUTPUTS, chunk_views=2,
                       timings=timings, progress=lambda done, total, message: calls.append((done, total)))
    assert_same_arrays(got, want)
    assert_same_folder(tmp_path / "sweep", want_dir)
    # 12 views in 6 chunks of 2, each device rendered some, every view exactly once.
    assert sorted(v for t in timings for v in t.views) == list(range(VIEWS))
    assert {t.device for t in timings} == {0, 1}
    assert all(len(t.views) == 2 for t in timings)
    assert [c[0] for c in calls] == list(range(2, VIEWS + 1, 2)) and {c[1] for c in calls} == {VIEWS}


def test_files_only_sweep_keeps_no_images_and_writes_the_same_files(scene, device, reference, tmp_path):
    """return_arrays=False (the command line's way) writes what write_results writes, previews
    and sidecar included, and returns nothing."""
    _, want_dir = reference
    got = render_sweep(scene, devices=[device], out_dir=tmp_path / "sweep", outputs=OUTPUTS, chunk_views=3,
                       return_arrays=False)
    assert got == {}
    assert_same_folder(tmp_path / "sweep", want_dir)
    with pytest.raises(ValueError, match="out_dir"):
        render_sweep(scene, devices=[device], return_arrays=False)


def test_subset_of_views_in_uneven_chunks_equals_one_render(scene, device, tmp_path):
    views = [1, 2, 3, 5, 8, 9, 10]
    want = render(scene, outputs=("line_integral",), views=views)
    write_results(tmp_path / "single", scene, want, views, previews=False)
    got = render_sweep(scene, devices=[device, device, device], out_dir=tmp_path / "sweep", views=views,
                       chunk_views=None, previews=False)
    assert_same_arrays(got, want)
    assert_same_folder(tmp_path / "sweep", tmp_path / "single")
    assert sorted(os.listdir(tmp_path / "sweep")) == sorted([exr_name(v) for v in views] + ["geometry.json", RECORD_NAME])


def test_imaging_scene_with_noise_equals_one_render(device):
    """Noise is drawn per (seed, view, pixel): chunking cannot change it."""
    scene = load_scene(sweep_scene_dict(views=6, spectrum=70, n0=500.0, seed=7))
    want = render(scene, outputs=("line_integral", "intensity", "counts"))
    got = render_sweep(scene, devices=[device, device], outputs=("line_integral", "intensity", "counts"), chunk_views=2)
    assert sorted(got) == sorted(want)
    for name in want:
        assert np.array_equal(bits(got[name]), bits(want[name])), name


def test_existing_file_stops_the_sweep_before_rendering(scene, tmp_path):
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / preview_name(3)).write_bytes(b"keep")

    class Untouchable:
        device = "none"

        def render(self, *args, **kwargs):  # pragma: no cover - must not be called
            raise AssertionError("rendered although the output folder was not writable")

    with pytest.raises(OutputError, match="already exists"):
        render_sweep(scene, devices=[Untouchable()], out_dir=folder)
    assert os.listdir(folder) == [preview_name(3)]


def test_bad_views_are_refused(scene, device):
    with pytest.raises(SceneError, match="view 12 does not exist"):
        render_sweep(scene, devices=[device], views=[0, 12])
    with pytest.raises(ValueError, match="listed twice"):
        render_sweep(scene, devices=[device], views=[1, 2, 1])
    with pytest.raises(ValueError, match="empty"):
        render_sweep(scene, devices=[])


def test_a_failing_device_stops_the_sweep_and_reports_its_error(scene, device, tmp_path):
    """The error of one device thread reaches the caller; no sidecar claims a finished sweep."""
    from xray_projector.compute.opencl.projector import Projector

    class Failing:
        def __init__(self):
            self.device = "failing"
            self.calls = 0

        def prepare(self, scene):
            return None

        def render(self, scene, views=None, outputs=(), progress=None, prepared=None):
            self.calls += 1
            raise SceneError(f"cannot render views {views}")

    failing = Failing()
    with pytest.raises(SceneError, match="cannot render views"):
        render_sweep(scene, devices=[Projector(device=device), failing], out_dir=tmp_path / "out", chunk_views=2)
    assert failing.calls == 1
    written = os.listdir(tmp_path / "out") if (tmp_path / "out").exists() else []
    assert "geometry.json" not in written and not any(name.endswith(".tmp") for name in written)
    assert not [t for t in threading.enumerate() if t.name.startswith("xray-sweep-device-")]  # joined
