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

from make_blend_common import HERE, make_blend, script_args  # noqa: E402


def main() -> int:
    args = script_args()
    out = Path(args[0]) if args else HERE / "heart_phantom.blend"
    source = HERE / "heart_phantom.json"
    if not source.exists():
        import make_heart_phantom

        make_heart_phantom.main([str(source)])
    make_blend(source, out, "Heart Phantom")
    return 0


if __name__ == "__main__":
    sys.exit(main())
