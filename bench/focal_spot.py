"""Focal spot cost: one view rendered with a point source and with uniform and Gaussian spots at
their "auto" sample counts, against the former Gaussian default of 3x3 (docs/physics.md).

    python bench/focal_spot.py [--device SPEC] [--repeats 3] [--out FOLDER]

The scene: a ball of water (radius 40 mm, 48x96 UV sphere) 600 mm from the source, sdd 1000 mm,
256x192 pixels of 0.5 mm, a 1 mm spot (penumbra 1.4 pixels at the ball's near side), noise-free
line integrals. Every spot sample is one projection of the view, so the time grows as the sample
count. Medians of wall ms after one warm-up. Writes bench/results/focal-spot-<device>.json.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from machine import benchmark_arguments, machine_info, slug, write_result  # noqa: E402
from xray_projector.compute import load_scene, render  # noqa: E402
from xray_projector.compute.scene.model import FORMAT_NAME, FORMAT_VERSION  # noqa: E402
from xray_projector.compute.shapes.primitives import uv_sphere  # noqa: E402

SPOTS = {
    "point source": None,
    "uniform, auto": {"size_mm": 1.0},
    "gaussian 3x3 (the former default)": {"size_mm": 1.0, "shape": "gaussian", "samples": 3},
    "gaussian, auto": {"size_mm": 1.0, "shape": "gaussian"},
}


def ball_scene(spot) -> dict:
    vertices, triangles = uv_sphere((0.0, 0.0, 0.0), 40.0, 48, 96)
    geometry = {"type": "circular", "detector": [256, 192], "pixel_size": [0.5, 0.5], "sid": 640.0, "sdd": 1000.0,
                "views": 1}
    ball = {"name": "ball", "type": "mesh", "material": "water", "vertices": vertices.tolist(),
            "triangles": triangles.tolist()}
    data = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "materials": {"water": {"mu": 0.01929}},
            "objects": [ball], "geometry": geometry}
    if spot is not None:
        data["focal_spot"] = spot
    return data


def time_spot(spot, device, repeats: int) -> dict:
    scene = load_scene(ball_scene(spot))
    samples = scene.focal_spot.samples if scene.focal_spot is not None else (1, 1)
    render(scene, device=device)
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        render(scene, device=device)
        times.append((time.perf_counter() - began) * 1e3)
    return {"samples": list(samples), "wall_ms": statistics.median(times)}


def main(argv=None) -> int:
    args = benchmark_arguments(__doc__, "focal-spot", argv)
    from xray_projector.compute.opencl.device import choose_device

    device = choose_device(args.device)
    result = {
        "machine": machine_info(device),
        "method": "medians of wall ms after one warm-up, one view of 256x192",
        "spots": {name: time_spot(spot, device, args.repeats) for name, spot in SPOTS.items()},
    }
    print(json.dumps(result, indent=1))
    print(f"wrote {write_result(args.out, f'focal-spot-{slug(device.name)}', result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
