"""Render the heart phantom at several heart rates: one projection sweep per rate.

The heart phantom's animation is one heartbeat of 24 frames (60 bpm at 24
fps), repeated by Cycles modifiers. A gantry rotation of ``--rotation``
seconds at ``H`` bpm sees ``rotation * H / 60`` beats, so the sweep's views
are spread over that many beats of animation: view k of N sits at frame
``1 + 24 * beats * k / N``. Each rate gets its own folder of EXR files.

    blender -b sample_scenes/heart_phantom.blend -P sample_scenes/sweep_heart_rates.py -- --out /tmp/hr
    python sample_scenes/sweep_heart_rates.py --out /tmp/hr --views 36 --size 160x120   # bpy from PyPI

Options: --rates 60,75,90,120  --rotation 1.0 (s)  --views N  --size WxH
(pixels; the pixel size grows so the detector keeps its width in mm)
--blend FILE (default: heart_phantom.blend beside this script, when not already open)
--export (also write each sweep's scene file, for rendering without Blender).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bpy  # noqa: E402

from make_blend_common import HERE, load_addon, script_args  # noqa: E402

FRAMES_PER_BEAT = 24  # the phantom's heartbeat at 60 bpm
FIRST_FRAME = 1.0


def sweep_frames(rate_bpm: float, rotation_s: float, views: int) -> tuple[float, float]:
    """First and last frame of a sweep of ``views`` views at ``rate_bpm``."""
    beats = rotation_s * rate_bpm / 60.0
    span = FRAMES_PER_BEAT * beats
    last = FIRST_FRAME + span * (views - 1) / views if views > 1 else FIRST_FRAME
    return FIRST_FRAME, last


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="output folder (one subfolder per heart rate)")
    parser.add_argument("--rates", default="60,75,90,120", help="heart rates in bpm, comma-separated")
    parser.add_argument("--rotation", type=float, default=1.0, help="gantry rotation time in seconds")
    parser.add_argument("--views", type=int, help="views per sweep (default: the .blend's)")
    parser.add_argument("--size", help="detector WxH in pixels (default: the .blend's)")
    parser.add_argument("--blend", help="the .blend to open (default: the open file, else heart_phantom.blend)")
    parser.add_argument("--device", help="OpenCL device spec")
    parser.add_argument("--export", action="store_true", help="also write each sweep's scene file")
    args = parser.parse_args(script_args() if argv is None else argv)

    blend = args.blend or (None if bpy.data.filepath else str(HERE / "heart_phantom.blend"))
    if blend:
        bpy.ops.wm.open_mainfile(filepath=blend)
    package = load_addon()
    from importlib import import_module

    api = import_module(f"{package.__name__}.addon.api")
    scene = bpy.context.scene
    base = api.settings_for(scene)
    overrides = {}
    views = args.views or base.views
    if args.size:
        width, height = (int(x) for x in args.size.lower().split("x"))
        factor = base.detector[0] / width
        overrides["detector"] = (width, height)
        overrides["pixel_size"] = (base.pixel_size[0] * factor, base.pixel_size[1] * factor)
    if args.device:
        overrides["device"] = args.device
    out = Path(args.out)
    for rate in (float(r) for r in args.rates.split(",") if r.strip()):
        frames = sweep_frames(rate, args.rotation, views)
        folder = out / f"hr_{rate:g}bpm"
        result = api.render_scene(
            scene, time_mode="SWEEP", frames=frames, views=views, out_dir=str(folder), overwrite=True,
            update_images=False, progress=None, **overrides,
        )
        if args.export:
            api.export_scene(scene, folder / "scene.json", time_mode="SWEEP", frames=frames, views=views, **overrides)
        print(f"{rate:g} bpm: frames {frames[0]:g}-{frames[1]:.3f}, {views} views, {len(result.files)} files in {folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
