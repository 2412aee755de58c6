"""The host's OpenBLAS threads during a CPU-device sweep (issue 17): with and without the limit.

    python bench/blas_threads.py [--device SPEC] [--views 36] [--rounds 4] [--out DIR]

``Projector.render`` runs numpy's OpenBLAS on one thread when the device is a CPU
(compute/opencl/blas_threads.py). This measures what that saves on the heart phantom,
alternating the two within one process so both see the same load of a shared machine:

* the host's part of every batch alone (``Projector._host_batch``: NURBS evaluation,
  culling, view parameters; the device idle), its CPU time on the calling thread and in
  the whole process (OpenBLAS's own threads included);
* whole sweeps through ``render_on`` (``Projector.render.__wrapped__`` is the render without
  the limit): wall time and the process's CPU time (PoCL's threads included) per view.

CPU time is the figure a shared machine's load disturbs least: it is what the sweep takes
from the cores, whoever else runs. Writes bench/results/blas_threads-<device>.json.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import benchmark_arguments, machine_info, slug, write_result  # noqa: E402

from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.opencl.blas_threads import one_blas_thread  # noqa: E402
from xray_projector.compute.opencl.projector import Projector  # noqa: E402
from xray_projector.compute.rendering import render_on  # noqa: E402

HEART = Path(__file__).resolve().parent.parent / "sample_scenes" / "heart_phantom.json"


def host_batches(projector: Projector, scene, prepared, views: list[int], limited: bool) -> dict:
    """CPU ms per view of every batch's host part, on this thread and in the process."""
    with one_blas_thread(limited):
        thread, process = time.thread_time(), time.process_time()
        for start in range(0, len(views), projector.batch_views):
            projector._host_batch(scene, prepared, views, start)
        return {"thread_ms": (time.thread_time() - thread) * 1e3 / len(views),
                "process_ms": (time.process_time() - process) * 1e3 / len(views)}


def sweep(projector: Projector, scene, views: list[int], limited: bool) -> dict:
    """Wall and process CPU ms per view of a whole sweep, with the limit or without it."""
    render = Projector.render if limited else Projector.render.__wrapped__
    original = type(projector).render
    type(projector).render = render
    try:
        wall, process = time.perf_counter(), time.process_time()
        render_on(projector, scene, views=views)
        return {"wall_ms": (time.perf_counter() - wall) * 1e3 / len(views),
                "process_ms": (time.process_time() - process) * 1e3 / len(views)}
    finally:
        type(projector).render = original


def summary(rows: list[dict]) -> dict:
    return {key: {"min": min(r[key] for r in rows), "median": float(np.median([r[key] for r in rows]))}
            for key in rows[0]}


def arguments(argv=None):
    """The command line: the sweep length and the rounds alternating the two modes."""
    return benchmark_arguments(__doc__, "blas_threads", argv, repeats=None, options=(
        ("--views", {"type": int, "default": 36, "help": "views of the heart phantom per sweep"}),
        ("--rounds", {"type": int, "default": 4, "help": "rounds, each running both modes in turn"})))


def main(argv=None):
    args = arguments(argv)

    scene = load_scene(HEART)
    views = list(range(args.views))
    projector = Projector(args.device, batch_views=8)
    prepared = projector.prepare(scene)
    render_on(projector, scene, views=views[:8])  # warm-up: programs, buffers
    load_before = list(os.getloadavg())
    runs = {mode: {"host": [], "sweep": []} for mode in ("threaded", "one thread")}
    for _ in range(args.rounds):
        for mode, limited in (("threaded", False), ("one thread", True)):
            runs[mode]["host"].append(host_batches(projector, scene, prepared, views, limited))
            runs[mode]["sweep"].append(sweep(projector, scene, views, limited))
    record = {
        "machine": machine_info(projector.device), "scene": "heart", "views": args.views, "rounds": args.rounds,
        "load_average_before": load_before, "load_average_after": list(os.getloadavg()),
        "runs": runs, "summary": {mode: {part: summary(rows) for part, rows in parts.items()}
                                  for mode, parts in runs.items()},
    }
    print(f"wrote {write_result(args.out, f'blas_threads-{slug(projector.device.name)}', record)}")
    for mode, parts in record["summary"].items():
        cells = "; ".join(f"{part} {key} median {value['median']:.2f} (min {value['min']:.2f})"
                          for part, keys in parts.items() for key, value in keys.items())
        print(f"{mode:>10}: {cells}")
    print(f"load average {load_before[0]:.2f} -> {record['load_average_after'][0]:.2f}")


if __name__ == "__main__":
    main()
