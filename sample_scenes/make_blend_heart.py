"""Write heart_phantom.blend: the beating heart phantom as Blender NURBS surfaces.

The surfaces, materials and geometry come from heart_phantom.json (written
by make_heart_phantom.py, run first if the file is missing). One heartbeat
(1 s) is 24 frames: keyframes on the control points at the scene file's key
times, repeated by Cycles modifiers. The X-ray settings sweep 360 views over
frames 1 to 24.93 (the file's view times).

    python sample_scenes/make_blend_heart.py [out.blend]            # bpy from PyPI
    blender -b -P sample_scenes/make_blend_heart.py -- [out.blend]
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from make_blend_common import blend_script_main  # noqa: E402


def main() -> int:
    return blend_script_main("heart_phantom", "Heart Phantom")


if __name__ == "__main__":
    sys.exit(main())
