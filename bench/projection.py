"""The paper's Table 2 and a run time / error sweep for the beating heart phantom.

    python bench/projection.py [--device SPEC] [--repeats 20] [--sweep-views 360]

The heart phantom (sample_scenes/heart_phantom.json: 23 time-variant NURBS
surfaces, 640x480 pixels of 0.75 mm, SID 800 mm, SDD 1200 mm) with every view
at its own time of the heartbeat, so every view is tessellated anew. For each
sampling (fixed grids 50x50, 70x70, 100x100 as in the paper, and automatic
grids from chord tolerances given as fractions of a pixel at the isocentre):

* device ms per view, tessellation included: the sum of the view's kernel
  durations (tessellate, project, rasterize, resolve) from profiling events,
  median over ``--repeats`` single-view renders after warm-up;
* sweep ms per view: wall clock of a ``--sweep-views`` render through the
  Python API (device work, host overhead and read-back; no disk), per view;
* error against the float64 reference of the same triangles (the projector's
  own error) and against the float64 reference of a much finer tessellation
  (tolerance 0.005 mm, the sampling error included), max and RMS of the line
  integral and max path length, on every pixel of view 0.

Writes bench/results/projection-<device>.json and prints a table.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import kernel_ms, machine_info, slug, write_result  # noqa: E402

from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.shapes.nurbs.grid import isocenter_pixel_mm  # noqa: E402
from xray_projector.compute.opencl.projector import Projector  # noqa: E402
from xray_projector.compute.reference import reference_view  # noqa: E402
from xray_projector.compute.rendering import render_on  # noqa: E402

SCENE = Path(__file__).resolve().parent.parent / "sample_scenes" / "heart_phantom.json"
GRIDS = (50, 70, 100)
FRACTIONS = (0.4, 0.2, 0.1, 0.05)  # chord tolerance in pixels at the isocentre
TRUTH_TOLERANCE_MM = 0.005


def sampled_scene(grid=None, tolerance_mm=None):
    scene = load_scene(SCENE)
    for obj in scene.objects:
        if grid is not None:
            obj.set_grid((grid, grid))
        else:
            obj.set_tolerance(tolerance_mm)
    return scene


def sampling_configs(grids, fractions, pixel_mm):
    """(label, ``sampled_scene`` keywords) for fixed grids and pixel-fraction chord tolerances."""
    configs = [(f"{g}x{g}", dict(grid=g)) for g in grids]
    return configs + [(f"auto {f:g} px ({f * pixel_mm:.3g} mm)", dict(tolerance_mm=f * pixel_mm)) for f in fractions]


def reference_outputs(scene, view=0):
    ref = reference_view(scene, view)
    assert ref["unpaired"] == 0
    return ref


def error_stats(out, ref, scene, prefix):
    line = out["line_integral"][0] - ref["line_integral"]
    stats = {
        f"{prefix}_line_integral_max": float(np.max(np.abs(line))),
        f"{prefix}_line_integral_rms": float(np.sqrt(np.mean(line**2))),
    }
    stats[f"{prefix}_path_length_max_mm"] = max(
        float(np.max(np.abs(out[f"path_length.{n}"][0] - ref[f"path_length.{n}"]))) for n in scene.material_names()
    )
    return stats


def device_ms(projector, scene, repeats):
    """Median kernel ms of single-view renders after two warm-ups, and the median per stage.

    ``render_on``, not ``projector.render``, so that scenes with rays_per_pixel > 1 are
    timed as rendered.
    """
    views = scene.geometry.views
    samples, stages = [], {}
    for r in range(repeats + 2):
        render_on(projector, scene, views=[(r * 37) % views])
        per_stage = {k: sum(v) for k, v in projector.stats.stage_ms.items()}
        if r >= 2:
            samples.append(kernel_ms(per_stage))
            for k, v in per_stage.items():
                stages.setdefault(k, []).append(v)
    return statistics.median(samples), {k: statistics.median(v) for k, v in stages.items()}


def measure(projector, scene, repeats, sweep_views):
    dev_ms, stage_ms = device_ms(projector, scene, repeats)
    projector.profile = False
    render_on(projector, scene, views=range(min(sweep_views, projector.batch_views)))
    t0 = time.perf_counter()
    render_on(projector, scene, views=range(sweep_views))
    sweep_ms = (time.perf_counter() - t0) * 1e3 / sweep_views
    projector.profile = True
    return dev_ms, stage_ms, sweep_ms


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--sweep-views", type=int, default=360)
    parser.add_argument("--batch-views", type=int, default=32)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = parser.parse_args(argv)

    truth_scene = sampled_scene(tolerance_mm=TRUTH_TOLERANCE_MM)
    truth = reference_outputs(truth_scene)
    truth_triangles = sum(o.triangle_count for o in truth_scene.objects)
    pixel_mm = isocenter_pixel_mm(truth_scene.geometry)

    rows, device = [], None
    for label, sampling in sampling_configs(GRIDS, FRACTIONS, pixel_mm):
        scene = sampled_scene(**sampling)
        triangles = sum(o.triangle_count for o in scene.objects)
        for strategy in ("local", "global") if sampling.get("grid") == 100 else ("local",):
            projector = Projector(device=args.device, strategy=strategy, profile=True, batch_views=args.batch_views)
            device = projector.device
            out = projector.render(scene, views=[0], outputs=("line_integral", "path_length"))
            unpaired = projector.stats.unpaired_pixels
            dev_ms, stage_ms, sweep_ms = measure(projector, scene, args.repeats, args.sweep_views)
            row = {
                "sampling": label, "triangles": triangles, "strategy": strategy,
                "device_tessellation": projector.device_tessellation,
                "device_ms_per_view": dev_ms, "stage_ms": stage_ms,
                "sweep_ms_per_view": sweep_ms, "sweep_views": args.sweep_views,
                "unpaired_pixels_view0": unpaired, "peak_device_memory_mb": projector.device_bytes / 2**20,
            }
            row.update(error_stats(out, reference_outputs(scene), scene, "same_triangles"))
            row.update(error_stats(out, truth, scene, "vs_fine"))
            rows.append(row)
            print(f"{label:24} {strategy:6} {triangles:7d} tri  device {dev_ms:8.3f} ms  sweep {sweep_ms:8.2f} ms/view  "
                  f"err(same) {row['same_triangles_path_length_max_mm']:.2e} mm  "
                  f"err(fine) max {row['vs_fine_line_integral_max']:.2e} rms {row['vs_fine_line_integral_rms']:.2e}",
                  flush=True)
    record = {"benchmark": "projection", "scene": str(SCENE.name), "machine": machine_info(device),
              "truth_tolerance_mm": TRUTH_TOLERANCE_MM, "truth_triangles": truth_triangles,
              "pixel_at_isocenter_mm": pixel_mm, "results": rows}
    path = write_result(args.out, f"projection-{slug(device.name)}", record)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
