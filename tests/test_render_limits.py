"""Render-time limits (issue 13): a render whose arrays cannot fit fails before anything is
rendered or written, with one line naming the field and the bytes, exit 2; so does a
malformed ``--device``."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from analytic import circular_geometry, cube_scene_dict
from xray_projector.compute import cli, load_scene, render, rendering
from xray_projector.compute.errors import SceneError
from xray_projector.compute.rendering import check_render_memory
from xray_projector.compute.sweeps.local import WRITER_THREADS

MEMORY = 4 * 10**9  # this machine's memory, as the tests make the checks see it: one 32768^2 view does not fit


def scene_file(folder, detector=(32, 24), views=2):
    path = folder / "scene.json"
    path.write_text(json.dumps(cube_scene_dict(circular_geometry(detector=detector, pixel_size=(0.01, 0.01),
                                                                 views=views))))
    return path


def one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.startswith("xray_projector: error: ")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def memory(monkeypatch):
    monkeypatch.setattr(rendering, "_physical_memory", lambda: MEMORY)


def test_a_detector_too_large_for_this_machine_fails_at_once_naming_field_and_bytes(tmp_path, capsys, memory):
    out = tmp_path / "out"
    code = cli.main(["render", str(scene_file(tmp_path, detector=(32768, 32768))), "--out", str(out)])
    line = one_error_line(capsys.readouterr().err)
    assert code == 2
    # The command line holds three chunks of the one device (rendering, queued, being written),
    # of 2 views (the whole sweep) each, and two views per writer thread, of 2^30 float32 pixels.
    held = 3 * 2 + 2 * WRITER_THREADS
    assert "field 'detector'" in line and f"{held * 4 * 2 ** 30 / 1e9:.3g} GB" in line, line
    assert not out.exists()


def test_too_many_views_of_returned_arrays_name_the_views(memory):
    views = 1 + MEMORY // (4 * 2048 * 2048)  # one view of 2048^2 fits, all of them do not
    scene = load_scene(cube_scene_dict(circular_geometry(detector=(2048, 2048), views=views)))
    with pytest.raises(SceneError, match=r"field 'views' .*need ([0-9.]+) GB") as caught:
        render(scene)
    assert f"{views * 4 * 2048 * 2048 / 1e9:.3g} GB" in str(caught.value)


def test_device_buffers_of_a_batch_are_checked_against_the_device():
    scene = load_scene(cube_scene_dict(circular_geometry(detector=(4096, 4096), views=8)))
    small = SimpleNamespace(name="small device", global_mem_size=2 ** 30, max_mem_alloc_size=2 ** 28)
    # line integral, intensity and one material's path lengths per view, plus the list heads
    needed = 4 * 4096 * 4096 * (8 * 3 + 1)
    with pytest.raises(SceneError, match="field 'detector'") as caught:
        check_render_memory(scene, ("line_integral",), 8, 8, small)
    assert f"{needed / 1e9:.3g} GB" in str(caught.value) and "small device" in str(caught.value)
    roomy = SimpleNamespace(name="roomy", global_mem_size=needed, max_mem_alloc_size=needed)
    check_render_memory(scene, ("line_integral",), 8, 8, roomy)  # exactly enough: no error


@pytest.mark.parametrize("spec", [",", "", " ", "0:0,", ",0:0", "0:0,,0:0"])
def test_malformed_device_lists_are_one_line_errors(tmp_path, capsys, spec):
    out = tmp_path / "out"
    code = cli.main(["render", str(scene_file(tmp_path)), "--out", str(out), "--device", spec])
    line = one_error_line(capsys.readouterr().err)
    assert code == 2 and "--device" in line and "empty device spec" in line, line
    assert not out.exists()
