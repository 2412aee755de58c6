"""Pinned staging on and off: a sweep's wall time with host<->device copies through pinned memory or not.

    python bench/pinned_staging.py [--device SPEC] [--repeats 5] [--out FILE]

Renders the same views of two scenes with ``Projector.pinned_staging`` True and False
(compute/opencl/staging.py; the device rule ``device.uses_pinned_staging`` picks one):
``heart`` is sample_scenes/heart_phantom.json (23 time-variant NURBS surfaces, every view
at its own time, 640x480), ``mesh`` bench/scenes.py's static heart of meshes on the same
geometry. Outputs line integral and intensity. The two settings alternate, after one
warm-up each, so a shared machine's load falls on both alike; medians of wall ms per
view, the median of the paired runs' ratios (staged over pageable), and the machine's load
average beside them. Writes
bench/results/pinned-staging-<device>.json.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import benchmark_arguments, machine_info, slug, write_result  # noqa: E402
from scenes import heart_scene_dict  # noqa: E402
from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.opencl.projector import Projector  # noqa: E402

HEART = ROOT / "sample_scenes" / "heart_phantom.json"
VIEWS = 16  # two batches of the projector's default eight
OUTPUTS = ("line_integral", "intensity")


def compare(device, scene, views: int, repeats: int) -> dict:
    """Median wall ms per view with staging on and off (alternating runs)."""
    projectors = {}
    for staged in (True, False):
        projectors[staged] = Projector(device)
        projectors[staged].pinned_staging = staged
        projectors[staged].render(scene, views=range(views), outputs=OUTPUTS)  # warm-up: build, upload
    times = {True: [], False: []}
    for _ in range(repeats):
        for staged, projector in projectors.items():
            start = time.perf_counter()
            projector.render(scene, views=range(views), outputs=OUTPUTS)
            times[staged].append((time.perf_counter() - start) * 1e3 / views)
    on, off = statistics.median(times[True]), statistics.median(times[False])
    paired = statistics.median(a / b for a, b in zip(times[True], times[False]))  # runs side by side share a load
    return {"views": views, "staged_ms_per_view": on, "pageable_ms_per_view": off, "staged_over_pageable": paired,
            "runs_ms_per_view": {"staged": times[True], "pageable": times[False]}}


def main(argv=None) -> int:
    args = benchmark_arguments(__doc__, "pinned-staging", argv)
    from xray_projector.compute.opencl.device import choose_device, uses_pinned_staging

    device = choose_device(args.device)
    views = VIEWS
    result = {
        "machine": machine_info(device),
        "method": "medians of alternating runs after one warm-up each; wall ms per view of Projector.render "
                  f"({', '.join(OUTPUTS)})",
        "rule_uses_pinned_staging": uses_pinned_staging(device),
        "load_average_before": os.getloadavg(),
        "heart": compare(device, load_scene(HEART), views, args.repeats),
        "mesh": compare(device, load_scene(heart_scene_dict(views=views)), views, args.repeats),
        "load_average_after": os.getloadavg(),
    }
    print(json.dumps({k: v for k, v in result.items() if k != "machine"}, indent=1))
    print(f"wrote {write_result(args.out, f'pinned-staging-{slug(device.name)}', result)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
