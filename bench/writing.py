"""Writing while rendering: a heart phantom sweep to EXR files, with and without overlap.

    python bench/writing.py [--device SPEC] [--views 360] [--repeats 3]

Three wall-clock times per view, each the median of ``--repeats`` runs after
a warm-up, for the heart phantom (sample_scenes/heart_phantom.json, 640x480):

* ``render``: ``render_sweep`` on one device without files (device work,
  host overhead, read-back);
* ``sequential``: ``render`` of every view, then ``write_results`` (EXR per
  view, PNG previews, geometry.json), one after the other;
* ``overlapped``: ``render_sweep`` with ``out_dir``, the command line's path:
  the device thread renders the next chunk while writer threads write the
  last ones' files (and the previews at the end, also on those threads).

Files go to a temporary folder on the local disk, removed after each run.
Writes bench/results/writing-<device>.json.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine_info, slug, write_result  # noqa: E402

from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.io.output import write_results  # noqa: E402
from xray_projector.compute.opencl.projector import Projector  # noqa: E402
from xray_projector.compute.rendering import render_on  # noqa: E402
from xray_projector.compute.sweeps.local import render_sweep  # noqa: E402

SCENE = Path(__file__).resolve().parent.parent / "sample_scenes" / "heart_phantom.json"


def timed(run, repeats: int) -> float:
    """Median wall seconds of ``run(folder)`` over ``repeats``, each into a fresh folder."""
    seconds = []
    for _ in range(repeats):
        folder = Path(tempfile.mkdtemp(prefix="xray-bench-writing-"))
        try:
            started = time.perf_counter()
            run(folder / "out")
            seconds.append(time.perf_counter() - started)
        finally:
            shutil.rmtree(folder, ignore_errors=True)
    return statistics.median(seconds)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None)
    parser.add_argument("--views", type=int, default=360)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = parser.parse_args(argv)

    scene = load_scene(SCENE)
    views = list(range(args.views))
    projector = Projector(device=args.device, batch_views=8)
    render_on(projector, scene, views[:8])  # warm-up: compile, allocate, tessellate once

    def render_only(_folder):
        render_sweep(scene, [projector], views=views)

    def sequential(folder):
        write_results(folder, scene, render_on(projector, scene, views), views)

    def overlapped(folder):
        render_sweep(scene, [projector], out_dir=folder, views=views)

    per_view = {name: timed(run, args.repeats) * 1e3 / len(views)
                for name, run in (("render", render_only), ("sequential", sequential), ("overlapped", overlapped))}
    row = {"views": len(views), "repeats": args.repeats, **{f"{k}_ms_per_view": v for k, v in per_view.items()}}
    row["write_ms_per_view"] = per_view["sequential"] - per_view["render"]
    row["hidden_share"] = (per_view["sequential"] - per_view["overlapped"]) / max(row["write_ms_per_view"], 1e-9)
    print(f"{projector.device.name.strip()}: render {per_view['render']:.2f}, sequential {per_view['sequential']:.2f}, "
          f"overlapped {per_view['overlapped']:.2f} ms/view; {100 * row['hidden_share']:.0f} % of the writing hidden")
    record = {"benchmark": "writing", "scene": SCENE.name, "machine": machine_info(projector.device), "results": [row]}
    path = write_result(args.out, f"writing-{slug(projector.device.name)}", record)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
