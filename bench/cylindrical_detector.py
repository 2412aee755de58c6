"""Cylindrical against flat detectors: device ms per view and error against the float64 reference.

    python bench/cylindrical_detector.py [--device SPEC] [--repeats 3] [--out DIR]

A ball of 9,024 triangles (uv_sphere 48 x 96, 60 mm, off the axis) in a circular sweep (sid 500,
sdd 1000 mm), on detectors of 128 x 32 and 256 x 64 pixels (pixel 2 mm, an arc of 2 mm on the
cylinder, radius sdd), 4 views. A cylindrical view is drawn in one launch per view, each triangle
in the planes of the columns it spans (docs/projector.md, "Cylindrical detectors"); the rows
"cylindrical, column views" time the same views drawn as W one-column flat views, the path scenes
with volumes still take (and every cylindrical view took before), under the same load. Per shape
and detector: device ms per view (OpenCL profiling events of the project, rasterize and resolve
stages, median of the repeats after one warm-up), wall ms per view, and the largest and rms
difference of the line integral from ``reference.reference_view`` (float64, exact rays) on every
7th pixel; the load average before and after. Writes
bench/results/cylindrical-detector-<device>.json.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from machine import benchmark_arguments, kernel_ms, machine_info, slug, write_result  # noqa: E402
from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.scene.model import FORMAT_NAME, FORMAT_VERSION  # noqa: E402
from xray_projector.compute.opencl.projector import Projector  # noqa: E402
from xray_projector.compute.reference import reference_view  # noqa: E402
from xray_projector.compute.shapes.primitives import uv_sphere  # noqa: E402

DETECTORS = ((128, 32), (256, 64))
VIEWS = 4
# how each shape's views are drawn: (shape in the scene, render call)
PATHS = {
    "flat": ("flat", lambda projector, scene, prepared: projector.render(scene, prepared=prepared)),
    "cylindrical": ("cylindrical", lambda projector, scene, prepared: projector.render(scene, prepared=prepared)),
    "cylindrical, column views": ("cylindrical", lambda projector, scene, prepared: projector._render_columns(
        scene, list(range(VIEWS)), ("line_integral",), None, prepared, warn_blank=True)),
}


def ball_scene(detector, shape: str):
    vertices, triangles = uv_sphere((40.0, 15.0, -4.0), 60.0, 48, 96)
    return load_scene({
        "format": FORMAT_NAME, "version": FORMAT_VERSION, "materials": {"water": {"mu": 0.02}},
        "objects": [{"name": "ball", "type": "mesh", "material": "water", "vertices": vertices.tolist(),
                     "triangles": triangles.tolist()}],
        "geometry": {"type": "circular", "sid": 500.0, "sdd": 1000.0, "detector": list(detector),
                     "pixel_size": [2.0, 2.0], "views": VIEWS, "detector_shape": shape}})


def device_ms_per_view(projector) -> float:
    per_stage = {stage: sum(values) for stage, values in projector.stats.stage_ms.items()}
    return kernel_ms(per_stage) / VIEWS


def measure(device, detector, path: str, repeats: int) -> dict:
    shape, draw = PATHS[path]
    scene = ball_scene(detector, shape)
    projector = Projector(device=device, profile=True)
    prepared = projector.prepare(scene)
    draw(projector, scene, prepared)  # warm-up: programs built, buffers grown
    device_ms, wall_ms = [], []
    for _ in range(repeats):
        began = time.perf_counter()
        image = draw(projector, scene, prepared)["line_integral"]
        wall_ms.append((time.perf_counter() - began) * 1e3 / VIEWS)
        device_ms.append(device_ms_per_view(projector))
    width, height = detector
    pixels = np.argwhere(np.ones((height, width), bool))[::7][:, ::-1]
    errors = np.concatenate([image[v][pixels[:, 1], pixels[:, 0]] - reference_view(scene, v, pixels)["line_integral"]
                             for v in range(VIEWS)])
    return {"shape": path, "detector": list(detector), "views": VIEWS,
            "device_ms_per_view": statistics.median(device_ms), "wall_ms_per_view": statistics.median(wall_ms),
            "max_abs_error": float(np.abs(errors).max()), "rms_error": float(np.sqrt(np.mean(errors ** 2))),
            "max_line_integral": float(image.max()), "pixels_compared": int(errors.size)}


def main(argv=None) -> int:
    args = benchmark_arguments(__doc__, "cylindrical-detector", argv)
    from xray_projector.compute.opencl.device import choose_device

    device = choose_device(args.device)
    load_before = os.getloadavg()
    rows = [measure(device, detector, path, args.repeats) for detector in DETECTORS for path in PATHS]
    result = {"machine": machine_info(device),
              "method": "medians after one warm-up; device ms from OpenCL profiling events (kernels, no read-back)",
              "load_average_before": list(load_before), "load_average_after": list(os.getloadavg()),
              "rows": rows}
    print(json.dumps(result, indent=1))
    print(f"wrote {write_result(args.out, f'cylindrical-detector-{slug(device.name)}', result)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
