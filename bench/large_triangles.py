"""The rasterizer's large-triangle threshold (issue 17, device time): which triangles are drawn a
work-group each rather than a work-item each.

    python bench/large_triangles.py [--device SPEC] [--views 32] [--thresholds 256,128,64,32,16]

kernels/rasterize.cl defers a triangle whose bounding box holds more than
``LARGE_TRIANGLE_PIXELS`` pixels (default 256) to ``rasterize_large``. On the heart phantom
(60k NURBS triangles, about 5 fragments each, some of them long and thin) rasterizing costs
several times more per fragment than on the 455k-triangle mesh scene, which points at work-items
of one wave looping over bounding boxes of very different sizes. This benchmark builds the
projector with each threshold (the device rule ``large_triangle_pixels`` replaced while it is made;
the package keeps its default) and reports the device ms per view of each stage, median of ``--repeats`` profiled renders
after a warm-up, and whether the images equal those of the default threshold bit for bit.

Writes bench/results/large_triangles-<device>.json.
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import benchmark_arguments, machine_info, slug, write_result  # noqa: E402
from scenes import heart_scene_dict  # noqa: E402

from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.opencl import projector as projector_module  # noqa: E402
from xray_projector.compute.opencl.device import choose_device, large_triangle_pixels  # noqa: E402

HEART = Path(__file__).resolve().parent.parent / "sample_scenes" / "heart_phantom.json"


def projector_with_threshold(device, threshold: int):
    """A profiling Projector built with LARGE_TRIANGLE_PIXELS = ``threshold`` (the device rule
    ``large_triangle_pixels`` replaced while it is made)."""
    rule = projector_module.large_triangle_pixels
    projector_module.large_triangle_pixels = lambda _device: threshold
    try:
        return projector_module.Projector(device, profile=True)
    finally:
        projector_module.large_triangle_pixels = rule


def stage_ms_per_view(projector, scene, views, repeats: int) -> tuple[dict, np.ndarray]:
    projector.render(scene, views=views)  # warm-up
    runs = []
    for _ in range(repeats):
        image = projector.render(scene, views=views)["line_integral"]
        runs.append({stage: sum(ms) / len(views) for stage, ms in projector.stats.stage_ms.items()})
    stages = {stage: statistics.median(run.get(stage, 0.0) for run in runs) for stage in runs[0]}
    return stages, image


def main(argv=None):
    args = benchmark_arguments(__doc__, "large_triangles", argv, repeats=3, options=(
        ("--views", {"type": int, "default": 32, "help": "views of each scene"}),
        ("--thresholds", {"default": "256,128,64,32,16", "help": "LARGE_TRIANGLE_PIXELS values"}),
    ))
    thresholds = [int(t) for t in args.thresholds.split(",")]
    scenes = {"heart": load_scene(HEART), "mesh": load_scene(heart_scene_dict(resolution=100, views=args.views))}
    rows, truth = [], {}
    device = choose_device(args.device)
    default = large_triangle_pixels(device)
    for threshold in [default] + [t for t in thresholds if t != default]:
        projector = projector_with_threshold(device, threshold)
        for name, scene in scenes.items():
            views = list(range(min(args.views, scene.geometry.views)))
            stages, image = stage_ms_per_view(projector, scene, views, args.repeats)
            truth.setdefault(name, image)
            rows.append({"threshold": threshold, "scene": name, "views": len(views), "stage_ms_per_view": stages,
                         "device_ms_per_view": sum(stages.values()),
                         "identical_to_default": bool(np.array_equal(image, truth[name]))})
            print(f"threshold {threshold:4d} {name:5s}: device {rows[-1]['device_ms_per_view']:.3f} ms/view "
                  f"(rasterize {stages.get('rasterize', 0.0):.3f}), identical {rows[-1]['identical_to_default']}")
    info = machine_info(device)
    path = write_result(args.out, f"large_triangles-{slug(info['device'])}",
                        {"benchmark": "large_triangles", "machine": info, "repeats": args.repeats, "results": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
