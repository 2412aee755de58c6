"""Runs inside a real Blender's GUI (under Xvfb): F12 as a user presses it, for test_real_engine.py.

``blender FILE --python engine_gui.py -- OUT``: from a timer, first turns an area into an Image
Editor and runs the sweep button's operator (one view of a small detector, no files), noting
which image that editor shows then; then runs ``render.render`` with
``INVOKE_DEFAULT`` and ``write_still`` (Blender's render job: the engine's ``render`` runs in
a thread of its own while the interface stays live), waits until the job has ended and a
file is in ``OUT/frames``, writes ``OUT/gui.json`` (the operator's result, the files, the
seconds, the Image Editor's image) and quits. After 300 s it quits with what it has.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import bpy

OUT = Path(sys.argv[sys.argv.index("--") + 1])
TIMEOUT_S = 300.0
state: dict = {}


def finish(**report) -> None:
    (OUT / "gui.json").write_text(json.dumps(dict(state, **report)))
    bpy.ops.wm.quit_blender()


def sweep_into_an_image_editor(window) -> str:
    """The sweep operator with an Image Editor open: the name of the image it shows afterwards."""
    area = window.screen.areas[0]
    area.type = "IMAGE_EDITOR"
    xray = bpy.context.scene.xray
    xray.views, xray.detector_width, xray.detector_height, xray.write_files = 1, 32, 24, False
    with bpy.context.temp_override(window=window, area=area):
        state["sweep"] = sorted(bpy.ops.xray_projector.render("EXEC_DEFAULT"))
    image = area.spaces.active.image
    return image.name if image is not None else ""


def step():
    if "started" not in state:
        window = bpy.context.window_manager.windows[0]
        state["image_editor"] = sweep_into_an_image_editor(window)
        state["started"] = time.time()
        with bpy.context.temp_override(window=window):
            state["operator"] = sorted(bpy.ops.render.render("INVOKE_DEFAULT", write_still=True))
        return 0.5
    files = sorted(p.name for p in (OUT / "frames").glob("*.exr"))
    if files and not bpy.app.is_job_running("RENDER"):
        finish(files=files, seconds=time.time() - state["started"])
        return None
    if time.time() - state["started"] > TIMEOUT_S:
        finish(files=files, timed_out=True)
        return None
    return 0.5


bpy.app.timers.register(step, first_interval=2.0)
