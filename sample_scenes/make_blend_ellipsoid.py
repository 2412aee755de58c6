"""Write ellipsoid_phantom.blend: the static ellipsoid phantom as Blender NURBS surfaces.

Exact rational quadrics from ellipsoid_phantom.json (written by
make_ellipsoid_phantom.py, run first if the file is missing), with their
materials and priorities as custom X-ray materials and the file's circular
geometry (360 views, 640 x 480 pixels of 0.75 mm, SID 800 mm, SDD 1200 mm).

    python sample_scenes/make_blend_ellipsoid.py [out.blend]        # bpy from PyPI
    blender -b -P sample_scenes/make_blend_ellipsoid.py -- [out.blend]
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from make_blend_common import blend_script_main  # noqa: E402


def main() -> int:
    return blend_script_main("ellipsoid_phantom", "Ellipsoid Phantom")


if __name__ == "__main__":
    sys.exit(main())
