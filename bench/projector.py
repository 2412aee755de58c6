"""Projector benchmark: ms per view against error, per buffering strategy.

    python bench/projector.py [--resolution 100] [--device SPEC] [--repeats 20]

The scene is the size of the paper's heart setup (bench/scenes.py): 23
closed meshes within 15 cm, about 460,000 triangles at resolution 100, on a
640x480 detector of 0.75 mm, SID 800 mm, SDD 1200 mm. Tessellation is
excluded (meshes are static and uploaded once).

* device ms per view: the sum of the view's kernel durations from OpenCL
  profiling events (project, rasterize, resolve), median over ``--repeats``
  renders of single views after two warm-up renders;
* wall ms per view: a batched render of ``--views`` views through the
  Python API, host overhead and read-back included, median of 3;
* error: path length per material and line integral against the float64
  reference (compute/reference.py) on every pixel of view 0;
* peak device memory: bytes of buffers the projector holds.

Writes bench/results/projector-<device>.json and prints a table.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine_info, slug, write_result  # noqa: E402
from scenes import heart_scene_dict  # noqa: E402

from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.projector import Projector  # noqa: E402
from xray_projector.compute.reference import reference_view  # noqa: E402


def device_ms_per_view(projector, scene, repeats):
    samples, stages = [], {}
    for r in range(repeats + 2):
        projector.render(scene, views=[r % scene.geometry.views])
        per_stage = {k: sum(v) for k, v in projector.stats.stage_ms.items()}
        if r >= 2:
            samples.append(sum(per_stage.values()))
            for k, v in per_stage.items():
                stages.setdefault(k, []).append(v)
    return statistics.median(samples), {k: statistics.median(v) for k, v in stages.items()}


def wall_ms_per_view(projector, scene, views):
    projector.render(scene, views=range(views))  # warm-up at this batch size
    samples = []
    for _ in range(3):
        t0 = time.perf_counter()
        projector.render(scene, views=range(views))
        samples.append((time.perf_counter() - t0) * 1e3 / views)
    return statistics.median(samples)


def errors(out, ref, scene):
    result = {"line_integral_max": float(np.max(np.abs(out["line_integral"][0] - ref["line_integral"])))}
    worst = 0.0
    means = []
    for name in scene.material_names():
        e = np.abs(out[f"path_length.{name}"][0] - ref[f"path_length.{name}"])
        worst = max(worst, float(e.max()))
        means.append(float(e.mean()))
    result.update(path_length_max_mm=worst, path_length_mean_mm=float(np.mean(means)))
    return result


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--resolution", type=int, default=100, help="UV grid of every ellipsoid")
    parser.add_argument("--views", type=int, default=16, help="views in the batched wall-clock run")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--device", default=None)
    parser.add_argument("--strategies", default="local,global")
    parser.add_argument("--depths", default="double,float", help="depth precisions to run")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = parser.parse_args(argv)

    scene = load_scene(heart_scene_dict(args.resolution, views=max(args.views, 1)))
    triangles = sum(len(o.triangles) for o in scene.objects)
    t0 = time.perf_counter()
    ref = reference_view(scene, 0)
    ref_seconds = time.perf_counter() - t0
    assert ref["unpaired"] == 0

    rows = []
    device = None
    configs = [(s, d) for d in args.depths.split(",") for s in args.strategies.split(",")]
    for strategy, depth in configs:
        projector = Projector(device=args.device, strategy=strategy, profile=True, depth_precision=depth)
        device = projector.device
        out = projector.render(scene, views=[0], outputs=("line_integral", "path_length"))
        fragments = projector.stats.views[0].fragments
        unpaired = projector.stats.unpaired_pixels
        dev_ms, stage_ms = device_ms_per_view(projector, scene, args.repeats)
        projector.profile = False
        wall_ms = wall_ms_per_view(projector, scene, args.views)
        rows.append(
            {
                "scene": f"heart meshes {args.resolution}x{args.resolution}",
                "objects": len(scene.objects),
                "triangles": triangles,
                "detector": [scene.geometry.width, scene.geometry.height],
                "strategy": strategy,
                "depth_precision": depth,
                "device_ms_per_view": dev_ms,
                "stage_ms": stage_ms,
                "wall_ms_per_view": wall_ms,
                "batched_views": args.views,
                "fragments_view0": fragments,
                "unpaired_pixels_view0": unpaired,
                "peak_device_memory_mb": projector.device_bytes / 2**20,
                **errors(out, ref, scene),
            }
        )
    record = {"benchmark": "projector", "machine": machine_info(device), "reference_seconds_view0": ref_seconds,
              "results": rows}
    path = write_result(args.out, f"projector-{slug(device.name)}-r{args.resolution}", record)

    print(f"device: {device.name.strip()} ({device.platform.name.strip()}); {triangles} triangles; reference {ref_seconds:.1f} s")
    print(f"{'strategy':8} {'depth':6} {'device ms':>10} {'wall ms':>9} {'max err mm':>11} {'mean err mm':>12} {'memory MB':>10}")
    for r in rows:
        print(f"{r['strategy']:8} {r['depth_precision']:6} {r['device_ms_per_view']:10.3f} {r['wall_ms_per_view']:9.2f} "
              f"{r['path_length_max_mm']:11.2e} {r['path_length_mean_mm']:12.2e} {r['peak_device_memory_mb']:10.1f}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
