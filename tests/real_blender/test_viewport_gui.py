"""The live X-ray preview in Blender 4.3.2's GUI (Xvfb and mesa's llvmpipe in the chroot).

A NURBS sphere seen through a camera; the 3D viewport switched to Rendered shading with the
X-ray Projector engine from a startup script's timer (tests/real_blender/viewport_gui.py),
the X screen grabbed with xwd. The truth: the chord of the sphere along each screen pixel's
ray, from the region's own perspective matrix as Blender reports it. With the Standard view
transform the grey on the screen is the transmission exp(-mu chord) in sRGB: air white, the
sphere's centre darkest, every pixel within a few levels of 8 bits (the preview has 256
pixels along the longer side on the chroot's CPU device and is stretched over the region).
An idle viewport does not read the scene again; moving the sphere reads it once, and the
preview then shows the sphere where it moved to.
Then the geometry overlay (*Show Geometry*) must draw the detector frame where the circular
geometry puts it (view 0: the detector plane 400 mm beyond the isocenter along +y) and the
source's circle (700 mm about the z axis) where Blender's matrix projects them.
"""

from __future__ import annotations

import json
import shlex

import numpy as np

from real_blender_env import in_root, output  # tests/real_blender, on sys.path by conftest.py
from xwd import crop_region, read_xwd

SCRIPT = "/repo/tests/real_blender/viewport_gui.py"
RADIUS_MM = 50.0
MU = 0.01916  # 1/mm, the default soft tissue


def screen_rays(matrix: np.ndarray, width: int, height: int):
    """Origins and unit directions (H, W, 3), Blender units, of the rays through every screen
    pixel centre of a region with this perspective matrix (row 0 the top)."""
    x = (np.arange(width) + 0.5) / width * 2.0 - 1.0
    y = 1.0 - (np.arange(height) + 0.5) / height * 2.0
    ndc_x, ndc_y = np.meshgrid(x, y)
    inverse = np.linalg.inv(matrix)

    def unproject(depth):
        clip = np.stack([ndc_x, ndc_y, np.full_like(ndc_x, depth), np.ones_like(ndc_x)], axis=-1)
        world = clip @ inverse.T
        return world[..., :3] / world[..., 3:]

    near, far = unproject(-1.0), unproject(1.0)
    directions = far - near
    return near, directions / np.linalg.norm(directions, axis=-1, keepdims=True)


def sphere_chord_mm(origins, directions, radius_mm, center_m=(0.0, 0.0, 0.0)):
    """Chords of the sphere about ``center_m`` (origins in metres)."""
    origins_mm = (origins - np.asarray(center_m)) * 1000.0
    along = -np.einsum("...i,...i->...", origins_mm, directions)
    miss2 = np.einsum("...i,...i->...", origins_mm, origins_mm) - along ** 2
    return 2.0 * np.sqrt(np.clip(radius_mm ** 2 - miss2, 0.0, None))


def project(matrix: np.ndarray, points_mm: np.ndarray, width: int, height: int) -> np.ndarray:
    """Screen pixels (x right, y down from the region's top) of world points in mm."""
    homogeneous = np.column_stack([np.asarray(points_mm) / 1000.0, np.ones(len(points_mm))]) @ matrix.T
    ndc = homogeneous[:, :2] / homogeneous[:, 3:]
    return np.column_stack([(ndc[:, 0] + 1.0) / 2.0 * width, (1.0 - ndc[:, 1]) / 2.0 * height])


def coloured_near(rgb: np.ndarray, pixels: np.ndarray, channel_excess, reach: int = 3) -> np.ndarray:
    """Per pixel position: whether a pixel within ``reach`` has ``channel_excess(rgb) > 60`` (a colour
    the grey preview never has)."""
    found = []
    for x, y in np.round(pixels).astype(int):
        patch = rgb[max(y - reach, 0):y + reach + 1, max(x - reach, 0):x + reach + 1].astype(np.float64)
        found.append(bool((channel_excess(patch) > 60.0).any()))
    return np.array(found)


def srgb_levels(linear: np.ndarray) -> np.ndarray:
    """8-bit sRGB levels of linear values in [0, 1] (the display's encoding of the Standard view)."""
    encoded = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)
    return 255.0 * encoded


def assert_transmission(grey: np.ndarray, origins, directions, center_m):
    """The screen's grey is 8-bit sRGB of exp(-mu chord) of the sphere about ``center_m``, air white."""
    chord = sphere_chord_mm(origins, directions, RADIUS_MM, center_m)
    # the preview has fewer pixels than the screen: leave out a band around the silhouette
    air = sphere_chord_mm(origins, directions, RADIUS_MM * 1.08, center_m) == 0
    inside = sphere_chord_mm(origins, directions, RADIUS_MM * 0.92, center_m) > 0
    assert air.sum() > 10000 and inside.sum() > 2000, (air.sum(), inside.sum())
    assert grey[air].min() >= 253.0, grey[air].min()  # air is white
    error = np.abs(grey - srgb_levels(np.exp(-MU * chord)))[inside]
    assert error.max() <= 3.0, error.max()  # the grey follows the transmission across the sphere
    center = chord > 0.97 * chord.max()
    rim = inside & (chord < 0.45 * chord.max())
    assert grey[center].mean() < grey[rim].mean() - 40.0, (grey[center].mean(), grey[rim].mean())


def test_rendered_viewport_shows_the_xray_preview_of_a_sphere(blender, work):
    out = work / "viewport"
    made = blender.python(SCRIPT, ["make", out.inside], timeout=300)
    assert made.returncode == 0, output(made)
    gui = shlex.join(["blender", f"{out.inside}/viewport.blend", "--python-exit-code", "1",
                      "--python", SCRIPT, "--", "shoot", out.inside])
    result = in_root(f"xvfb-run -a -s '-screen 0 1280x800x24' {gui}", timeout=400, env={"HOME": blender.home.inside})
    assert result.returncode == 0 and "viewport_gui: moved" in result.stdout, output(result)
    view = json.loads((out.host / "view.json").read_text())
    assert view["blender"].startswith("4.3"), view
    rect = view["region"]
    grey = crop_region(read_xwd(out.host / "screen.xwd"), rect, view["screen_height"]).astype(np.float64).mean(axis=-1)
    origins, directions = screen_rays(np.array(view["perspective_matrix"]), rect["width"], rect["height"])
    assert_transmission(grey, origins, directions, (0.0, 0.0, 0.0))
    # idle: no second reading of the scene; the move: one, and the preview follows it
    assert view["reads_at_preview"] == view["reads_when_idle"] == 1, view
    assert view["reads_after_move"] == view["reads_at_end"] == 2, view
    moved = crop_region(read_xwd(out.host / "moved.xwd"), rect, view["screen_height"]).astype(np.float64).mean(axis=-1)
    assert_transmission(moved, origins, directions, (0.1, 0.0, 0.0))

    rgb = crop_region(read_xwd(out.host / "overlay.xwd"), rect, view["screen_height"])
    matrix, size = np.array(view["perspective_matrix"]), (rect["width"], rect["height"])
    corners = np.array([[-200.0, 400.0, 150.0], [200.0, 400.0, 150.0], [200.0, 400.0, -150.0], [-200.0, 400.0, -150.0]])
    edges = np.concatenate([corners[k] + np.linspace(0.1, 0.9, 9)[:, None] * (corners[(k + 1) % 4] - corners[k])
                            for k in range(4)])
    cyan = coloured_near(rgb, project(matrix, edges, *size), lambda p: p[..., 2] - p[..., 0])
    assert cyan.all(), cyan.reshape(4, -1)  # the detector frame
    angles = np.radians(np.linspace(150.0, 210.0, 7))  # the circle's part the camera sees
    circle = 700.0 * np.column_stack([np.sin(angles), -np.cos(angles), np.zeros_like(angles)])
    orange = coloured_near(rgb, project(matrix, circle, *size), lambda p: p[..., 0] - p[..., 2])
    assert orange.all(), orange  # the source's path
    interior = rgb[200:380, 300:480].astype(np.float64)  # inside the frame, beside the sphere, above the circle
    assert np.abs(interior[..., 2] - interior[..., 0]).max() < 3
