"""compute/sweeps/cluster.py: a sweep on a Dask LocalCluster is exactly one render.

Two worker processes on the CPU OpenCL device write the files; they must be
those of ``render`` + ``write_results`` in one process, byte for byte, also
when a worker is killed in the middle of a chunk and its task is retried.
Every wait has a timeout and the cluster is always closed.
"""

from __future__ import annotations

import functools
import logging
import os
import signal
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")

from test_sweep import OUTPUTS, VIEWS, assert_same_folder, sweep_scene_dict  # noqa: E402
from xray_projector.compute import load_scene, render  # noqa: E402
from xray_projector.compute.io import output  # noqa: E402
from xray_projector.compute.io.folder import RECORD_NAME, TEMPORARY_FILE  # noqa: E402
from xray_projector.compute.sweeps.cluster import device_for_worker, render_sweep_dask  # noqa: E402
from xray_projector.compute.errors import OutputError  # noqa: E402
from xray_projector.compute.io.output import write_results  # noqa: E402
from xray_projector.compute.sweeps.local import exr_name  # noqa: E402

WAIT_S = 120  # bound on every sweep here; a healthy one takes a few seconds


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    cluster = LocalCluster(
        n_workers=2,
        processes=True,
        threads_per_worker=1,
        memory_limit="1.5GiB",
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=logging.CRITICAL,
    )
    client = None
    try:
        client = Client(cluster, timeout=60)
        client.wait_for_workers(2, timeout=60)
        yield client
    finally:
        if client is not None:
            client.close(timeout=30)
        cluster.close(timeout=30)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The single-process render and its write_results folder."""
    scene = load_scene(sweep_scene_dict())
    folder = tmp_path_factory.mktemp("single")
    write_results(folder, scene, render(scene, outputs=OUTPUTS))
    return folder


def test_device_for_worker():
    assert device_for_worker(None, "a", "tcp://h:1") is None
    assert device_for_worker("0:1", "a", "tcp://h:1") == "0:1"
    table = {"gpu0": "0:0", "tcp://h:2": "0:1", "*": "cpu"}
    assert device_for_worker(table, "gpu0", "tcp://h:1") == "0:0"
    assert device_for_worker(table, "other", "tcp://h:2") == "0:1"
    assert device_for_worker(table, "other", "tcp://h:3") == "cpu"
    assert device_for_worker({"gpu0": "0:0"}, "other", "tcp://h:3") is None


def test_dask_sweep_writes_the_single_process_files(client, reference, tmp_path):
    calls = []
    summary = render_sweep_dask(sweep_scene_dict(), client, tmp_path / "dask", chunk_views=3, outputs=OUTPUTS,
                                timeout=WAIT_S, progress=lambda done, total, message: calls.append(done))
    assert_same_folder(tmp_path / "dask", reference)
    assert summary.views == list(range(VIEWS)) and summary.views_written == VIEWS
    assert summary.files == sorted(set(os.listdir(reference)) - {RECORD_NAME})  # the files, not the record
    assert summary.channels == list(render(load_scene(sweep_scene_dict(views=1)), outputs=OUTPUTS))
    assert [r.views for r in summary.chunks] == [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9, 10, 11]]
    assert all(min(r.setup_s, r.render_s, r.write_s) >= 0 and r.device for r in summary.chunks)
    assert sorted(calls) == [3, 6, 9, 12]
    # Existing files are refused before anything is rendered, and left alone.
    before = {name: (tmp_path / "dask" / name).read_bytes() for name in os.listdir(tmp_path / "dask")}
    with pytest.raises(OutputError, match="already exists"):
        render_sweep_dask(sweep_scene_dict(), client, tmp_path / "dask", chunk_views=3, timeout=WAIT_S)
    assert {name: (tmp_path / "dask" / name).read_bytes() for name in os.listdir(tmp_path / "dask")} == before


def kill_once(stage, view, marker: str, target_dir: str, at_view: int):
    """In a chunk task: after ``at_view``'s file is written, the first time only, leave a
    half-written temporary of the next view behind and kill this worker process."""
    if stage != "written" or view != at_view:
        return
    try:
        fd = os.open(marker, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return  # the retry: carry on
    os.write(fd, str(os.getpid()).encode())
    os.close(fd)
    # a temporary named as the writers stage their files (folder.TEMPORARY_FILE), half written
    staged = Path(target_dir) / f".{exr_name(at_view + 1)}.0badf11e.tmp"
    assert TEMPORARY_FILE.match(staged.name)
    staged.write_bytes(b"half an EXR file")
    os.kill(os.getpid(), signal.SIGKILL)


def test_a_killed_worker_is_retried_without_missing_or_extra_files(client, reference, tmp_path):
    out = tmp_path / "dask"
    marker = tmp_path / "killed"
    hook = functools.partial(kill_once, marker=str(marker), target_dir=str(out), at_view=4)
    summary = render_sweep_dask(sweep_scene_dict(), client, out, chunk_views=3, outputs=OUTPUTS, retries=2,
                                timeout=WAIT_S, hook=hook)
    assert marker.exists(), "the hook never killed a worker"
    killed_pid = int(marker.read_text())
    retried = next(r for r in summary.chunks if 4 in r.views)
    assert retried.views == [3, 4, 5] and retried.pid != killed_pid
    # Every view once, no temporary left, the same bytes as one process.
    assert_same_folder(out, reference)
    assert summary.views == list(range(VIEWS))
    client.wait_for_workers(2, timeout=60)  # the nanny has restarted the killed worker


def test_scene_file_path_and_view_subset(client, tmp_path):
    import json

    path = tmp_path / "scene.json"
    path.write_text(json.dumps(sweep_scene_dict(views=8)))
    scene = load_scene(path)
    views = [2, 3, 4, 7]
    write_results(tmp_path / "single", scene, render(scene, views=views), views)
    summary = render_sweep_dask(str(path), client, tmp_path / "dask", views=views, chunk_views=8, timeout=WAIT_S)
    assert_same_folder(tmp_path / "dask", tmp_path / "single")
    assert [r.views for r in summary.chunks] == [[2, 3], [4, 7]]  # 8-view chunks, balanced over 2 workers
    assert np.array_equal(
        output.read_exr(tmp_path / "dask" / "view_0007.exr")[0]["line_integral"],
        output.read_exr(tmp_path / "single" / "view_0007.exr")[0]["line_integral"],
    )


def test_resume_renders_only_the_missing_views_of_an_interrupted_dask_sweep(client, reference, tmp_path):
    """Views 0-5 written by an earlier run; resume renders 6-11 only and the folder is the
    single process's, previews and geometry.json over all twelve views (io/folder.py)."""
    out = tmp_path / "dask"
    render_sweep_dask(sweep_scene_dict(), client, out, views=list(range(6)), chunk_views=3, outputs=OUTPUTS,
                      timeout=WAIT_S)
    kept = {name: (out / name).stat().st_mtime_ns for name in ("view_0000.exr", "view_0005.exr")}
    with pytest.raises(OutputError, match="already exists"):  # without resume, the earlier views are refused
        render_sweep_dask(sweep_scene_dict(), client, out, chunk_views=3, outputs=OUTPUTS, timeout=WAIT_S)
    summary = render_sweep_dask(sweep_scene_dict(), client, out, chunk_views=3, outputs=OUTPUTS, timeout=WAIT_S,
                                resume=True)
    assert sorted(v for r in summary.chunks for v in r.views) == list(range(6, VIEWS))
    assert summary.views == list(range(VIEWS))
    assert {name: (out / name).stat().st_mtime_ns for name in kept} == kept
    assert_same_folder(out, reference)
