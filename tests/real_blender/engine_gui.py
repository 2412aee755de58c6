"""Runs inside a real Blender's GUI (under Xvfb): F12 as a user presses it, for test_real_engine.py.

``blender FILE --python engine_gui.py -- OUT``: from a timer, runs ``render.render`` with
``INVOKE_DEFAULT`` and ``write_still`` (Blender's render job: the engine's ``render`` runs in
a thread of its own while the interface stays live), waits until the job has ended and a
file is in ``OUT/frames``, writes ``OUT/gui.json`` (the operator's result, the files, the
seconds) and quits. After 300 s it quits with what it has.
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


def step():
    if "started" not in state:
        state["started"] = time.time()
        window = bpy.context.window_manager.windows[0]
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
