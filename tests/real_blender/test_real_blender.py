"""The extension in a real Blender binary, as a user runs it.

Blender 4.3.2 from Debian 13 (Python 3.13, numpy 2, PoCL 6.0, its own OpenEXR 3.1
library loaded into the process), the zip built and installed from the command
line. The truths: analytic chords of a sphere and a box for the operator's files;
the compute-only render (this machine's Python, the OpenEXR package) of the scene
the same Blender exports, for the command line on the sample files.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from xray_projector.compute.io.output import read_exr

from real_blender_env import IN_BLENDER, ROOT, output  # tests/real_blender, on sys.path by conftest.py


def test_devices_lists_debians_pocl(blender):
    result = blender.run(["-b", "-c", "xray_projector", "devices"], timeout=120)
    assert result.returncode == 0, output(result)
    assert "Portable Computing Language" in result.stdout and "CPU" in result.stdout


# --------------------------------------------------------------------------- analytic chords


def pixel_rays(matrix: np.ndarray, source: np.ndarray, width: int, height: int, offset=(0.0, 0.0)):
    """Unit directions (H, W, 3) of the rays from ``source`` through every pixel centre."""
    u, v = np.meshgrid(np.arange(width) + offset[0], np.arange(height) + offset[1])
    homogeneous = np.stack([u, v, np.ones_like(u)], axis=-1)
    directions = homogeneous @ np.linalg.inv(matrix[:, :3]).T
    return directions / np.linalg.norm(directions, axis=-1, keepdims=True)


def sphere_chord(source, directions, center, radius):
    along = (np.asarray(center) - source) @ directions.reshape(-1, 3).T
    miss2 = np.sum((np.asarray(center) - source) ** 2) - along ** 2
    return (2.0 * np.sqrt(np.clip(radius ** 2 - miss2, 0.0, None))).reshape(directions.shape[:2])


def box_chord(source, directions, center, size):
    low, high = np.asarray(center) - size / 2, np.asarray(center) + size / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (low - source) / directions
        t2 = (high - source) / directions
    near = np.nanmax(np.minimum(t1, t2), axis=-1)
    far = np.nanmin(np.maximum(t1, t2), axis=-1)
    return np.clip(far - near, 0.0, None)


def edge_free(chord, matrix, source, width, height, tolerance=0.01):
    """Pixels whose chord moves by less than ``tolerance`` mm for rays 1e-4 pixel away: a box's
    edges and a sphere's silhouette, where the chord is not smooth, are left out."""
    center = chord(pixel_rays(matrix, source, width, height))
    spread = np.zeros_like(center)
    for offset in ((1e-4, 0), (-1e-4, 0), (0, 1e-4), (0, -1e-4)):
        spread = np.maximum(spread, np.abs(chord(pixel_rays(matrix, source, width, height, offset)) - center))
    return spread < tolerance


def check_view(lengths: dict, objects: dict, view: dict, width: int, height: int) -> int:
    """Per-material path lengths of one view against the chords; returns the pixels checked."""
    matrix, source = np.asarray(view["matrix"]), np.asarray(view["source_position"])
    rays = pixel_rays(matrix, source, width, height)
    sphere = objects["Sphere"]
    center = sphere["center_mm"][int(round(view["time"])) - 1]  # every frame is keyed
    radius, tolerance = sphere["radius_mm"], sphere["tolerance_mm"]
    want = sphere_chord(source, rays, center, radius)
    got = lengths["path_length.water"]
    assert want.max() > 50.0  # the sphere is really in view
    # The tessellation lies within the tolerance of the sphere: between the chords of the
    # spheres that much smaller and larger (float32 rounding aside), silhouettes included.
    inner = sphere_chord(source, rays, center, radius - tolerance)
    outer = sphere_chord(source, rays, center, radius + tolerance)
    assert np.all(got >= inner - 1e-3) and np.all(got <= outer + 1e-3), np.abs(got - want).max()
    assert np.abs(got - want)[want > 10.0].max() < 0.01
    checked = int((want > 10.0).sum())
    if "Cube" in objects:
        cube = objects["Cube"]
        chord = lambda d: box_chord(source, d, cube["center_mm"], cube["size_mm"])  # noqa: E731
        want, got = chord(rays), lengths["path_length.bone"]
        inside = edge_free(chord, matrix, source, width, height)
        assert want.max() > 15.0 and inside[want > 0].mean() > 0.7  # the cube is in view
        assert np.abs(got - want)[inside].max() < 1e-3, np.abs(got - want)[inside].max()
        checked += int((inside & (want > 0)).sum())
    return checked


@pytest.mark.parametrize("scenario", ["sphere", "sphere_cube"])
def test_operator_renders_a_moving_sphere_into_files_equal_to_its_images_and_the_chords(blender, work, scenario):
    """The operator, files on (the default), on a NURBS sphere keyframed over frames 1-5,
    alone and beside a static cube: every view's per-material path length equals the analytic
    chord, the EXR files are whole, and Blender's images hold the same numbers."""
    out = work / scenario
    result = blender.python(IN_BLENDER, [scenario, out.inside], timeout=600)
    assert result.returncode == 0, output(result)
    report = json.loads((out.host / "scenario.json").read_text())
    assert report["operator"] == ["FINISHED"] and report["blender"].startswith("4.3"), report
    geometry = json.loads((out.host / "files" / "geometry.json").read_text())
    width, height = geometry["detector"]
    images = np.load(out.host / "images.npz")
    assert len(geometry["views"]) == 10  # 2 views at each of frames 1..5
    checked = 0
    for k, view in enumerate(geometry["views"]):
        channels, header = read_exr(out.host / "files" / view["file"])  # the OpenEXR package reads them
        assert header["compression"] == "RLE" and header["view"] == k and header["time"] == view["time"]
        lengths = {name: array for name, array in channels.items() if name.startswith("path_length.")}
        assert sorted(lengths) == sorted({"Sphere": "path_length.water", "Cube": "path_length.bone"}[o]
                                         for o in report["objects"])
        checked += check_view(lengths, report["objects"], view, width, height)
        for name, array in channels.items():
            # Blender's image of view k is the file's channel, number for number
            np.testing.assert_array_equal(images[name][k], array, err_msg=f"{name} view {k}")
    assert checked > 10 * 100


# --------------------------------------------------------------------------- the command line


SAMPLES = [("ellipsoid_phantom", 6), ("heart_phantom", 4)]


@pytest.mark.parametrize("sample, views", SAMPLES)
def test_command_line_render_of_a_sample_file_equals_the_compute_render_of_its_export(blender, work, sample, views):
    """``blender -b FILE -c xray_projector render`` writes whole EXR files, and they equal what
    the compute package (outside Blender) renders from the scene file the same Blender exports."""
    blend = f"/repo/sample_scenes/{sample}.blend"
    rendered, exported = work / f"{sample}_render", work / f"{sample}_export"
    result = blender.run(["-b", blend, "-c", "xray_projector", "render", "--out", rendered.inside,
                          "--views", str(views)], timeout=900)
    assert result.returncode == 0, output(result)
    assert f"rendered {views} views" in result.stdout, output(result)
    result = blender.run(["-b", blend, "-c", "xray_projector", "export", "--out", f"{exported.inside}/scene.json",
                          "--views", str(views)], timeout=300)
    assert result.returncode == 0, output(result)
    compute = subprocess.run(
        [sys.executable, "-m", "xray_projector", "render", str(exported.host / "scene.json"),
         "--out", str(exported.host / "out"), "--outputs", "line_integral"],
        capture_output=True, text=True, timeout=900, cwd=ROOT,
    )
    assert compute.returncode == 0, output(compute)
    for k in range(views):
        got, header = read_exr(rendered.host / f"view_{k:04d}.exr")
        want, want_header = read_exr(exported.host / "out" / f"view_{k:04d}.exr")
        assert want["line_integral"].max() > 0.5  # the phantom is in view
        np.testing.assert_allclose(got["line_integral"], want["line_integral"], rtol=0, atol=1e-5)
        np.testing.assert_allclose(header["projection_matrix"], want_header["projection_matrix"], rtol=1e-12)
        assert (rendered.host / f"preview_{k:04d}.png").stat().st_size > 100
    sidecar = json.loads((rendered.host / "geometry.json").read_text())
    assert len(sidecar["views"]) == views
