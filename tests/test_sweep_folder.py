"""An output folder stays consistent across runs (compute/io/folder.py, issue 13 items 6 and 7).

``--overwrite`` removes the previous render before its first file, ``--resume`` completes an
interrupted or shorter sweep of the same scene and refuses another scene's folder, orphaned
temporary files are removed, and SIGTERM stops a sweep as SIGINT does. The command line runs
in-process (``cli.main``) except for the signal test, which needs a process to signal.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from analytic import circular_geometry, cube_scene_dict
from xray_projector.compute import cli, load_scene, render
from xray_projector.compute.errors import SceneError
from xray_projector.compute.io import exr_codec
from xray_projector.compute.io.folder import RECORD_NAME
from xray_projector.compute.io.output import read_exr
from xray_projector.compute.opencl.device import choose_device
from xray_projector.compute.opencl.projector import Projector
from xray_projector.compute.sweeps.local import render_sweep

VIEWS = 6


def scene_file(folder: Path, views=VIEWS, mu=0.01929, name="scene.json") -> Path:
    data = cube_scene_dict(circular_geometry(detector=(32, 24), pixel_size=(4.0, 4.0), views=views))
    data["materials"]["water"]["mu"] = mu
    path = folder / name
    path.write_text(json.dumps(data))
    return path


def run_main(capsys, *args) -> tuple[int, str]:
    code = cli.main([str(a) for a in args])
    return code, capsys.readouterr().err


def render_files(folder: Path) -> list[str]:
    return sorted(name for name in os.listdir(folder) if name != RECORD_NAME)


def sidecar_views(folder: Path) -> list[int]:
    return [entry["index"] for entry in json.loads((folder / "geometry.json").read_text())["views"]]


def expected_names(views) -> list[str]:
    return sorted([f"view_{v:04d}.exr" for v in views] + [f"preview_{v:04d}.png" for v in views] + ["geometry.json"])


class FailsAfter:
    """A projector that renders its first ``chunks`` chunks, then fails: an interrupted sweep."""

    def __init__(self, chunks: int):
        self.inner = Projector(device=choose_device())
        self.device = self.inner.device
        self.left = chunks

    def prepare(self, scene):
        return self.inner.prepare(scene)

    def render(self, scene, views=None, outputs=("line_integral",), progress=None, prepared=None):
        if self.left == 0:
            raise SceneError("stopped on purpose")
        self.left -= 1
        return self.inner.render(scene, views, outputs, progress, prepared)


def interrupted_sweep(scene_path: Path, out: Path, chunks: int, overwrite: bool = False) -> None:
    with pytest.raises(SceneError, match="on purpose"):
        render_sweep(load_scene(scene_path), [FailsAfter(chunks)], out_dir=out, chunk_views=2,
                     overwrite=overwrite, return_arrays=False)


# --------------------------------------------------------------------------- item 6: --overwrite


def test_overwrite_with_fewer_views_removes_the_old_render_and_says_so(tmp_path, capsys):
    scene, out = scene_file(tmp_path), tmp_path / "out"
    assert run_main(capsys, "render", scene, "--out", out)[0] == 0
    code, err = run_main(capsys, "render", scene, "--out", out, "--views", "0:3", "--overwrite")
    assert code == 0, err
    assert render_files(out) == expected_names([0, 1, 2])
    assert sidecar_views(out) == [0, 1, 2]
    removed = [line for line in err.splitlines() if "removed the previous render" in line]
    assert len(removed) == 1 and "geometry.json" in removed[0] and f"{VIEWS} view file(s)" in removed[0], err


def test_a_failed_overwrite_leaves_only_whole_new_views_and_no_sidecar(tmp_path, capsys):
    """The old render (another mu) is gone before the first new file: no old view, preview or
    geometry.json is left beside the new views."""
    out = tmp_path / "out"
    assert run_main(capsys, "render", scene_file(tmp_path, mu=0.05, name="old.json"), "--out", out)[0] == 0
    new_scene = scene_file(tmp_path)
    interrupted_sweep(new_scene, out, chunks=1, overwrite=True)
    assert render_files(out) == ["view_0000.exr", "view_0001.exr"]
    want = render(load_scene(new_scene), views=[0, 1])["line_integral"]
    for k in range(2):
        assert np.array_equal(read_exr(out / f"view_{k:04d}.exr")[0]["line_integral"], want[k])


def test_a_new_render_refuses_a_folder_holding_another(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "view_0009.exr").write_bytes(b"from an interrupted run")
    code, err = run_main(capsys, "render", scene_file(tmp_path), "--out", out, "--views", "0:2")
    assert code == 1 and "view_0009.exr" in err and "--resume" in err and len(err.strip().splitlines()) == 1, err
    assert os.listdir(out) == ["view_0009.exr"]


# --------------------------------------------------------------------------- item 7: --resume


def fresh_render(tmp_path: Path, capsys, scene: Path, *args) -> Path:
    out = tmp_path / "fresh"
    assert run_main(capsys, "render", scene, "--out", out, *args)[0] == 0
    return out


def assert_same_render(got: Path, want: Path) -> None:
    """Byte for byte: views, previews (one window over all views), geometry.json, the record."""
    assert sorted(os.listdir(got)) == sorted(os.listdir(want))
    for name in os.listdir(want):
        assert (got / name).read_bytes() == (want / name).read_bytes(), name


def test_resume_renders_only_the_missing_views_and_writes_the_whole_sweep(tmp_path, capsys):
    scene, out = scene_file(tmp_path), tmp_path / "out"
    interrupted_sweep(scene, out, chunks=2)
    kept = {name: (out / name).stat().st_mtime_ns for name in ("view_0000.exr", "view_0003.exr")}
    code, err = run_main(capsys, "render", scene, "--out", out, "--resume")
    assert code == 0, err
    assert "rendering view 2/2" in err  # views 4 and 5 only
    assert {name: (out / name).stat().st_mtime_ns for name in kept} == kept
    assert_same_render(out, fresh_render(tmp_path, capsys, scene))


def test_resume_with_more_views_extends_a_complete_sweep(tmp_path, capsys):
    scene, out = scene_file(tmp_path), tmp_path / "out"
    assert run_main(capsys, "render", scene, "--out", out, "--views", "0:3")[0] == 0
    code, err = run_main(capsys, "render", scene, "--out", out, "--views", "3:6", "--resume")
    assert code == 0, err
    assert sidecar_views(out) == list(range(VIEWS))
    assert_same_render(out, fresh_render(tmp_path, capsys, scene))


@pytest.mark.parametrize("change", ["mu", "views", "outputs"])
def test_resume_refuses_another_scene_or_outputs_and_touches_nothing(tmp_path, capsys, change):
    out = tmp_path / "out"
    interrupted_sweep(scene_file(tmp_path), out, chunks=1)
    before = {name: (out / name).read_bytes() for name in os.listdir(out)}
    other = scene_file(tmp_path, mu=0.03 if change == "mu" else 0.01929, views=8 if change == "views" else VIEWS,
                       name="other.json")
    extra = ["--outputs", "line_integral,intensity"] if change == "outputs" else []
    code, err = run_main(capsys, "render", other, "--out", out, "--resume", *extra)
    assert code == 1 and "cannot resume" in err and len(err.strip().splitlines()) == 1, err
    assert {name: (out / name).read_bytes() for name in os.listdir(out)} == before


@pytest.mark.parametrize("flags", [[], ["--overwrite"], ["--resume"]])
def test_orphaned_temporary_files_are_removed_by_the_next_run(tmp_path, capsys, flags):
    scene, out = scene_file(tmp_path), tmp_path / "out"
    out.mkdir()
    orphans = [".view_0001.exr.0badcafe.tmp", ".preview_0004.png.12345678.tmp", ".geometry.json.deadbeef.tmp"]
    for name in orphans:
        (out / name).write_bytes(b"half a file")
    (out / "notes.tmp").write_text("not ours: kept")
    code, err = run_main(capsys, "render", scene, "--out", out, *flags)
    assert code == 0, err
    assert sorted(os.listdir(out)) == sorted(expected_names(range(VIEWS)) + [RECORD_NAME, "notes.tmp"])
    assert "removed 3 temporary file(s)" in err


# --------------------------------------------------------------------------- item 7: SIGTERM


def test_sigterm_stops_the_sweep_cleanly_and_resume_completes_it(tmp_path):
    views = 240
    scene, out = scene_file(tmp_path, views=views), tmp_path / "out"
    command = [sys.executable, "-m", "xray_projector", "render", str(scene), "--out", str(out)]
    process = subprocess.Popen(command, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not list(out.glob("view_*.exr")) and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.01)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    assert not (out / "geometry.json").exists(), "the sweep ended before the signal: give it more views"
    assert process.returncode == 143, err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("xray_projector: terminated (SIGTERM)")
    names = os.listdir(out)
    assert not [name for name in names if name.endswith(".tmp")]
    written = sorted(out.glob("view_*.exr"))
    assert 0 < len(written) < views
    for path in written:
        exr_codec.check_chunks(path.read_bytes())  # whole files only
    resumed = subprocess.run(command + ["--resume", "--no-preview"], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 1 and "previews" in resumed.stderr  # the sweep had previews: same options
    resumed = subprocess.run(command + ["--resume"], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert sidecar_views(out) == list(range(views))
    want = render(load_scene(scene))["line_integral"]
    for v in range(views):
        assert np.array_equal(read_exr(out / f"view_{v:04d}.exr")[0]["line_integral"], want[v]), v
