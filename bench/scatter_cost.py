"""Cost of the scatter estimate (issue 18) per 640 x 480 view against the primary's on one device.

The phantom of tests/test_scatter.py: a 200 mm water cylinder, SID 1000 mm, SDD 1500 mm, here
on a 640 x 480 detector of 0.8 mm pixels and the sample scenes' 120 kVp spectrum (an
energy-integrating detector, noise-free). The primary is a render with the spectrum (projector,
energy loop); the scatter's cost is a render with ``"scatter": {}`` (the default cells, 20 pixels
a side: 32 x 24 of them; first order on the device and multiple scatter on the host) less that,
and ``scatter_view`` alone, with and without multiple scatter (``"multiple": false``): their
difference is the multiple-scatter sum's cost. Medians of ``--repeats`` after one warm-up, the
four taking turns.

    python bench/scatter_cost.py [--device SPEC] [--repeats 5] [--out bench/results]

Writes bench/results/scatter_cost-<device>.json.
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT / "tests"))

from machine import benchmark_arguments, machine_info, slug, write_result  # noqa: E402
from scatter_reference import Setup  # noqa: E402
from test_scatter import SPECTRUM, cylinder_scene  # noqa: E402
from xray_projector.compute import load_scene, render  # noqa: E402

SETUP = Setup(detector=(640, 480), pixel_mm=0.8)


def alternated_medians_ms(calls: dict, repeats: int) -> dict:
    """Median wall time (ms) of each call, the calls taking turns so that a shared machine's load
    falls on all alike; one warm-up each (programs built, tables made)."""
    for call in calls.values():
        call()
    times = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            start = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - start)
    return {name: 1e3 * statistics.median(values) for name, values in times.items()}


def scatter_sum(scene, device, multiple: bool):
    """``scatter_view`` of one view alone, from a render's path lengths, with or without multiple
    scatter, and the cells' crossings it needs (``reference.ray_crossings``): a call to time."""
    from xray_projector.compute.opencl.device import default_queue
    from xray_projector.compute.opencl.scatter import scatter_view
    from xray_projector.compute.physics.scatter import scatter_tables
    from xray_projector.compute.reference import ray_crossings

    paths = render(scene, device=device, outputs=("path_length",))["path_length.water"][0][None].astype(np.float64)
    imaging = scene.imaging
    tables = scatter_tables([scene.materials["water"].spec], imaging.spectrum, imaging.detector)
    matrix = scene.geometry.matrices[0]
    settings = dataclasses.replace(imaging.scatter, multiple=multiple)
    cell = settings.cell_for(*scene.geometry.detector)
    box = np.array([[-SETUP.radius, -SETUP.radius, -SETUP.half_height], [SETUP.radius, SETUP.radius, SETUP.half_height]])
    return lambda: scatter_view(default_queue(), paths, tables, settings, matrix, scene.geometry.pixel_size, box,
                                partial(ray_crossings, scene, 0, cell))


def main(argv=None) -> int:
    args = benchmark_arguments(__doc__, "scatter_cost", argv)
    from xray_projector.compute.opencl.device import choose_device

    device = choose_device(args.device)
    spectrum = {"csv": SPECTRUM}
    primary = load_scene(cylinder_scene(SETUP, spectrum, None), base_dir=ROOT)
    scattered = load_scene(cylinder_scene(SETUP, spectrum, {}), base_dir=ROOT)
    medians = alternated_medians_ms({
        "primary_ms": lambda: render(primary, device=device, outputs=("intensity",)),
        "with_scatter_ms": lambda: render(scattered, device=device, outputs=("intensity",)),
        "scatter_sum_ms": scatter_sum(scattered, device, multiple=True),
        "first_order_sum_ms": scatter_sum(scattered, device, multiple=False)}, args.repeats)
    result = {
        "machine": machine_info(device),
        "method": f"medians of {args.repeats} after one warm-up, wall time per view, the four taking turns",
        "scene": "200 mm water cylinder, 640x480 pixels of 0.8 mm, 120 kVp (SpekPy, 2.5 mm Al), 32x24 scatter cells",
        "load_average": os.getloadavg()[0],
        **medians,
        "scatter_ms": medians["with_scatter_ms"] - medians["primary_ms"],
        "multiple_sum_ms": medians["scatter_sum_ms"] - medians["first_order_sum_ms"],
    }
    print(json.dumps(result, indent=1))
    print(f"wrote {write_result(args.out, f'scatter_cost-{slug(device.name)}', result)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
