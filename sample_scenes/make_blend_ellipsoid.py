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

from make_blend_common import HERE, make_blend, script_args  # noqa: E402


def main() -> int:
    args = script_args()
    out = Path(args[0]) if args else HERE / "ellipsoid_phantom.blend"
    source = HERE / "ellipsoid_phantom.json"
    if not source.exists():
        import make_ellipsoid_phantom

        make_ellipsoid_phantom.main([str(source)])
    make_blend(source, out, "Ellipsoid Phantom")
    return 0


if __name__ == "__main__":
    sys.exit(main())
