"""Runs inside a real Blender: the live X-ray viewport preview, for tests/real_blender/test_viewport_gui.py.

``blender -b --python viewport_gui.py -- make OUT``: saves ``OUT/viewport.blend``, a NURBS
sphere at the origin seen by a camera, the X-ray Projector engine chosen.

``blender OUT/viewport.blend --python viewport_gui.py -- shoot OUT`` (the GUI, under Xvfb):
from a timer, makes the 3D viewport fill the window with every panel, overlay and gizmo
hidden, looks through the camera in Rendered shading, then grabs the X screen with ``xwd``
each second until the region's middle is darker than its corners (the preview arrived):
``OUT/screen.xwd``. It stays idle for 3 s, moves the sphere 0.1 m along +x and grabs again
once the preview followed (``OUT/moved.xwd``), then switches the X-ray geometry overlay on
(every overlay of Blender's own hidden), grabs ``OUT/overlay.xwd`` and quits. ``OUT/view.json``
holds the window region's rectangle (pixels from the bottom left), the screen's height, the
region's perspective matrix (Blender's own, world units to clip space) and how often the
preview had read the scene at each step.
"""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import bpy

SPHERE_RADIUS_M = 0.05
WAIT_S = 40.0


def make():
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    bpy.ops.surface.primitive_nurbs_surface_sphere_add(radius=SPHERE_RADIUS_M, location=(0.0, 0.0, 0.0))
    bpy.context.object.name = "Sphere"
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(camera)
    camera.location = (0.0, -0.6, 0.0)
    camera.rotation_euler = (1.5707963267948966, 0.0, 0.0)  # looking along +y at the sphere
    camera.data.lens = 50.0
    camera.data.show_passepartout = False  # it greys the region outside the camera frame
    scene.camera = camera
    scene.render.resolution_x, scene.render.resolution_y = 1280, 800  # the frame fills the screen's region
    scene.render.engine = "XRAY_PROJECTOR"
    scene.view_settings.view_transform = "Standard"  # the display shows the transmission itself (sRGB)
    xray = scene.xray  # the geometry the overlay draws (lengths in mm)
    xray.sid, xray.sdd = 700.0, 1100.0
    xray.detector_width, xray.detector_height = 400, 300
    xray.pixel_size = (1.0, 1.0)
    xray.views, xray.start_angle, xray.preview_view = 4, 0.0, 0
    bpy.ops.wm.save_as_mainfile(filepath=str(OUT / "viewport.blend"))


def view3d():
    window = bpy.context.window_manager.windows[0]
    area = next(a for a in window.screen.areas if a.type == "VIEW_3D")
    return window, area


def prepare_view():
    window, area = view3d()
    with bpy.context.temp_override(window=window, area=area):
        bpy.ops.screen.screen_full_area(use_hide_panels=True)
    window, area = view3d()
    space = area.spaces.active
    space.overlay.show_overlays = False
    space.show_gizmo = False
    space.show_region_header = space.show_region_tool_header = False  # they overlap the region
    space.region_3d.view_perspective = "CAMERA"
    with bpy.context.temp_override(window=window, area=area, region=_window_region(area)):
        bpy.ops.view3d.view_center_camera()  # the camera frame fills the region
    space.shading.type = "RENDERED"


def _window_region(area):
    return next(r for r in area.regions if r.type == "WINDOW")


def grab(name: str):
    subprocess.run(f"xwd -root -silent -display {os.environ['DISPLAY']} > {OUT / name}", shell=True, check=True)


def show_geometry_overlay():
    """*Show Geometry* on, with Blender's own overlays on (Python draw handlers are among them) but
    each of them hidden, so only the X-ray overlay is drawn over the preview."""
    _, area = view3d()
    overlay = area.spaces.active.overlay
    overlay.show_overlays = True
    for name in ("show_floor", "show_axis_x", "show_axis_y", "show_axis_z", "show_cursor", "show_text",
                 "show_stats", "show_extras", "show_object_origins", "show_outline_selected",
                 "show_relationship_lines", "show_annotation"):
        setattr(overlay, name, False)
    bpy.context.scene.xray.show_geometry_overlay = True


def sphere_shown(name: str, rect: dict, screen_height: int, shift_px: int = 0) -> bool:
    """Whether the region's middle, moved ``shift_px`` to the right (where the sphere is), is
    clearly darker than the region's corners."""
    sys.path.insert(0, str(Path(__file__).parent))
    from xwd import read_xwd, crop_region

    grey = crop_region(read_xwd(OUT / name), rect, screen_height).mean(axis=-1)
    height, width = grey.shape
    y, x = height // 2, width // 2 + shift_px
    middle = grey[y - 2:y + 3, x - 2:x + 3].mean()
    corners = [grey[:5, :5].mean(), grey[:5, -5:].mean(), grey[-5:, :5].mean(), grey[-5:, -5:].mean()]
    return bool(middle < min(corners) - 20.0)


def record(**extra) -> tuple[dict, int]:
    """view.json: the region, the screen's height, the region's perspective matrix, how often the
    preview read the scene, and ``extra``."""
    window, area = view3d()
    region = _window_region(area)
    rect = {"x": region.x, "y": region.y, "width": region.width, "height": region.height}
    matrix = [list(row) for row in area.spaces.active.region_3d.perspective_matrix]
    path = OUT / "view.json"
    view = json.loads(path.read_text()) if path.exists() else {}
    view.update(region=rect, screen_height=window.height, perspective_matrix=matrix,
                blender=bpy.app.version_string, reads=READS[0], **extra)
    path.write_text(json.dumps(view))
    return rect, window.height


def count_reads():
    """Count the preview's readings of the scene (Preview.refresh), to see that an idle viewport
    does not read it again and again."""
    viewport = importlib.import_module("bl_ext.user_default.xray_projector.addon.viewport")
    original = viewport.Preview.refresh

    def counted(self, scene):
        READS[0] += 1
        return original(self, scene)

    viewport.Preview.refresh = counted


MOVE_M = 0.1  # the sphere's step along +x after the first grab


def shoot():
    """Phases, one timer tick (a second) apart at least: wait for the preview, grab it; stay
    idle; move the sphere and wait for the preview to follow, grab it; the overlay, grab it."""
    state = {"phase": "start", "since": time.monotonic()}

    def waited() -> float:
        return time.monotonic() - state["since"]

    def next_phase(name):
        state["phase"], state["since"] = name, time.monotonic()
        return 1.0

    def step():
        for area in bpy.context.window_manager.windows[0].screen.areas:
            area.tag_redraw()
        phase = state["phase"]
        if phase == "start":
            count_reads()
            prepare_view()
            return next_phase("preview")
        rect, screen_height = record()
        if phase == "preview":
            grab("screen.xwd")
            if not sphere_shown("screen.xwd", rect, screen_height) and waited() < WAIT_S:
                return 1.0
            print("viewport_gui: preview after", round(waited(), 1), "s", flush=True)
            record(reads_at_preview=READS[0])
            return next_phase("idle")
        if phase == "idle":
            if waited() < 3.0:
                return 1.0
            record(reads_when_idle=READS[0])
            bpy.data.objects["Sphere"].location.x += MOVE_M
            return next_phase("moved")
        if phase == "moved":
            grab("moved.xwd")
            if not sphere_shown("moved.xwd", rect, screen_height, shift_px=MOVED_SHIFT_PX) and waited() < WAIT_S:
                return 1.0
            print("viewport_gui: moved after", round(waited(), 1), "s", flush=True)
            record(reads_after_move=READS[0])
            show_geometry_overlay()
            return next_phase("overlay")
        grab("overlay.xwd")
        record(reads_at_end=READS[0])
        bpy.ops.wm.quit_blender()
        return None

    bpy.app.timers.register(step, first_interval=1.0)


ARGS = sys.argv[sys.argv.index("--") + 1:]
OUT = Path(ARGS[1])
READS = [0]
# the moved sphere's centre on the screen: 0.1 m at 0.6 m with a 50 mm lens on a 36 mm sensor fit to 1280 px
MOVED_SHIFT_PX = round(MOVE_M / 0.6 * 50.0 / 36.0 * 1280)
OUT.mkdir(parents=True, exist_ok=True)
{"make": make, "shoot": shoot}[ARGS[0]]()
