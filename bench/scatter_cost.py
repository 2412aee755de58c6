"""Cost of the scatter estimate (issue 18) per 640 x 480 view against the primary's on one device.

The phantom of tests/test_scatter.py: a 200 mm water cylinder, SID 1000 mm, SDD 1500 mm, here
on a 640 x 480 detector of 0.8 mm pixels and the sample scenes' 120 kVp spectrum (an
energy-integrating detector, noise-free). The primary is a render with the spectrum (projector,
energy loop); the scatter's cost is a render with ``"scatter": {}`` (the default cells, 20 pixels
a side: 32 x 24 of them; first order and the multiple scatter's pair sum on the device) less that,
and ``ScatterEstimate.view`` alone (its tables and cells made once, as a render makes them), with
and without multiple scatter (``"multiple": false``): their difference is the multiple-scatter
sum's cost. Medians of ``--repeats`` after one warm-up, the four taking turns.

The host's share, which is what a GPU host pays besides the device's sums: the main thread's CPU
time (``time.thread_time``) of ``view`` and of its host steps (``cells``: the cells, their emitting
rays and crossings; ``multiple_brackets``; ``upsampled``). On a CPU OpenCL device the sums run on
the runtime's own threads, so the main thread's time is the host's work alone.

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


def alternated_medians_ms(calls: dict, repeats: int, clock=time.perf_counter) -> dict:
    """Median time (ms, of ``clock``) of each call, the calls taking turns so that a shared
    machine's load falls on all alike; one warm-up each (programs built, tables made)."""
    for call in calls.values():
        call()
    times = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            start = clock()
            call()
            times[name].append(clock() - start)
    return {name: 1e3 * statistics.median(values) for name, values in times.items()}


def scatter_estimate(scene, device, multiple: bool):
    """The render's ``ScatterEstimate`` of ``scene`` (made once, as a render makes it), with or
    without multiple scatter, and the arguments of one ``view``: a render's path lengths, the
    view's matrix and the cells' crossings it needs (``reference.ray_crossings``)."""
    from xray_projector.compute.opencl.device import default_queue
    from xray_projector.compute.opencl.scatter import ScatterEstimate
    from xray_projector.compute.physics.scatter import scatter_tables
    from xray_projector.compute.reference import ray_crossings

    paths = render(scene, device=device, outputs=("path_length",))["path_length.water"][0][None].astype(np.float64)
    imaging, geometry = scene.imaging, scene.geometry
    tables = scatter_tables([scene.materials["water"].spec], imaging.spectrum, imaging.detector)
    settings = dataclasses.replace(imaging.scatter, multiple=multiple)
    half = np.array([SETUP.radius, SETUP.radius, SETUP.half_height])
    box = np.stack([-half, half])
    estimate = ScatterEstimate(default_queue(), tables, settings, *geometry.detector, geometry.pixel_size, box)
    return estimate, (paths, geometry.matrices[0], partial(ray_crossings, scene, 0, estimate.grid.cell))


def host_steps(estimate, view) -> dict:
    """``view`` and its host steps alone, as calls to time."""
    cells = estimate.cells(*view)
    estimate.sum_first_order(cells, view[1])
    mean, var = estimate.read()
    return {"view": lambda: estimate.view(*view), "cells": lambda: estimate.cells(*view),
            "multiple_brackets": lambda: estimate.multiple_brackets(cells),
            "upsampled": lambda: estimate.upsampled(mean, var)}


def main(argv=None) -> int:
    args = benchmark_arguments(__doc__, "scatter_cost", argv)
    from xray_projector.compute.opencl.device import choose_device

    device = choose_device(args.device)
    spectrum = {"csv": SPECTRUM}
    primary = load_scene(cylinder_scene(SETUP, spectrum, None), base_dir=ROOT)
    scattered = load_scene(cylinder_scene(SETUP, spectrum, {}), base_dir=ROOT)
    full, view = scatter_estimate(scattered, device, multiple=True)
    first, _ = scatter_estimate(scattered, device, multiple=False)
    medians = alternated_medians_ms({
        "primary_ms": lambda: render(primary, device=device, outputs=("intensity",)),
        "with_scatter_ms": lambda: render(scattered, device=device, outputs=("intensity",)),
        "scatter_sum_ms": lambda: full.view(*view),
        "first_order_sum_ms": lambda: first.view(*view)}, args.repeats)
    host = alternated_medians_ms({f"{name}_host_cpu_ms": call for name, call in host_steps(full, view).items()},
                                 args.repeats, clock=time.thread_time)
    result = {
        "machine": machine_info(device),
        "method": f"medians of {args.repeats} after one warm-up, wall time per view, the four taking turns; "
                  "*_host_cpu_ms: the main thread's CPU time",
        "scene": "200 mm water cylinder, 640x480 pixels of 0.8 mm, 120 kVp (SpekPy, 2.5 mm Al), 32x24 scatter cells",
        "load_average": os.getloadavg()[0],
        **medians,
        "scatter_ms": medians["with_scatter_ms"] - medians["primary_ms"],
        "multiple_sum_ms": medians["scatter_sum_ms"] - medians["first_order_sum_ms"],
        **host,
    }
    print(json.dumps(result, indent=1))
    print(f"wrote {write_result(args.out, f'scatter_cost-{slug(device.name)}', result)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
