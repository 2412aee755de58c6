"""The X-ray render engine in a real Blender binary: ``blender -b FILE -E XRAY_PROJECTOR -f 1``
and ``-a`` write Blender's own files (multilayer EXR named by the ``#`` placeholders) whose
path-length pass equals the chords of the sphere along the rays of Blender's camera frame."""

from __future__ import annotations

import json
import shlex

import numpy as np

from xray_projector.compute.io import exr_codec

from real_blender_env import in_root, output  # tests/real_blender, on sys.path by conftest.py

SCENE_SCRIPT = "/repo/tests/real_blender/engine_scene.py"
GUI_SCRIPT = "/repo/tests/real_blender/engine_gui.py"


def frame_rays(frame: dict, width: int, height: int):
    """Unit directions (H, W, 3) through every pixel centre of Blender's camera frame (row 0 the top)."""
    top_right, bottom_right, bottom_left, top_left = (np.array(c) for c in frame["frame_mm"])
    fx = (np.arange(width) + 0.5) / width
    fy = (np.arange(height) + 0.5) / height
    left = top_left + fy[:, None] * (bottom_left - top_left)
    right = top_right + fy[:, None] * (bottom_right - top_right)
    points = left[:, None, :] + fx[None, :, None] * (right - left)[:, None, :]
    directions = points - np.array(frame["source_mm"])
    return directions / np.linalg.norm(directions, axis=-1, keepdims=True)


def sphere_chord(source, directions, center, radius):
    offset = np.asarray(center) - np.asarray(source)
    along = directions @ offset
    miss2 = offset @ offset - along ** 2
    return 2.0 * np.sqrt(np.clip(radius ** 2 - miss2, 0.0, None))


def path_length(path) -> tuple[np.ndarray, dict]:
    channels, header = exr_codec.decode(path.read_bytes())
    return channels["ViewLayer.Path Length water.X"], header


def check_frame(path, truth: dict, frame: int) -> None:
    width, height = truth["size"]
    got, header = path_length(path)
    assert got.shape == (height, width)
    view = truth["frames"][str(frame)]
    rays = frame_rays(view, width, height)
    radius, tolerance = truth["radius_mm"], truth["tolerance_mm"]
    inner = sphere_chord(view["source_mm"], rays, view["center_mm"], radius - tolerance)
    outer = sphere_chord(view["source_mm"], rays, view["center_mm"], radius + tolerance)
    assert (inner > 20.0).sum() > 30, frame  # the sphere is really in view
    assert np.all(got >= inner - 2e-3) and np.all(got <= outer + 2e-3), (frame, np.abs(got - inner).max())
    assert float(header["X-ray Time"]) == frame and "X-ray Projection Matrix" in header


def test_engine_renders_a_frame_and_an_animation_into_blenders_files(blender, work):
    out = work / "engine"
    result = blender.python(SCENE_SCRIPT, [out.inside], timeout=300)
    assert result.returncode == 0, output(result)
    truth = json.loads((out.host / "engine.json").read_text())
    assert truth["blender"].startswith("4.3")
    blend = f"{out.inside}/engine.blend"
    result = blender.run(["-b", blend, "-E", "XRAY_PROJECTOR", "-f", "3"], timeout=600)
    assert result.returncode == 0, output(result)
    assert sorted(p.name for p in (out.host / "frames").iterdir()) == ["xray_003.exr"], output(result)
    check_frame(out.host / "frames" / "xray_003.exr", truth, 3)
    result = blender.run(["-b", blend, "-E", "XRAY_PROJECTOR", "-s", "1", "-e", "5", "-j", "2", "-a"], timeout=900)
    assert result.returncode == 0, output(result)
    names = sorted(p.name for p in (out.host / "frames").iterdir())
    assert names == ["xray_001.exr", "xray_003.exr", "xray_005.exr"], output(result)
    for frame in (1, 3, 5):
        check_frame(out.host / "frames" / f"xray_{frame:03d}.exr", truth, frame)


def test_f12_in_the_interface_renders_in_blenders_render_thread(blender, work):
    """F12 with a window (Xvfb): Blender runs the engine in its render job's thread, while the
    interface stays live; the file written is the same as in background. Before it, the sweep
    button switches an open Image Editor to its result."""
    out = work / "engine_gui"
    result = blender.python(SCENE_SCRIPT, [out.inside], timeout=300)
    assert result.returncode == 0, output(result)
    truth = json.loads((out.host / "engine.json").read_text())
    gui = shlex.join(["blender", f"{out.inside}/engine.blend", "--python-exit-code", "1", "--python", GUI_SCRIPT,
                      "--", out.inside])
    result = in_root(f"xvfb-run -a -s '-screen 0 1280x800x24' {gui}", timeout=400, env={"HOME": blender.home.inside})
    assert result.returncode == 0, output(result)
    report = json.loads((out.host / "gui.json").read_text())
    # the sweep button switched the open Image Editor to its windowed line-integral image
    assert report["sweep"] == ["FINISHED"] and report["image_editor"] == "X-ray line_integral display", report
    assert report["operator"] == ["RUNNING_MODAL"] and not report.get("timed_out"), report
    assert report["files"] == ["xray_###.exr"], report  # write_still keeps the # (Blender's rule for stills)
    check_frame(out.host / "frames" / "xray_###.exr", truth, 1)
