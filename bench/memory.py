"""Bounded memory: a 4096x4096 view of the heart phantom within 2 GiB of device memory.

    python bench/memory.py [--device SPEC] [--size 4096] [--budget-mib 2048]

The heart phantom (sample_scenes/heart_phantom.json) on a square detector
of ``--size`` pixels covering the same field as the paper's 640 pixels
(0.75 mm x 640 / size), tessellated at the 640x480 scene's default chord
tolerance (a tenth of a 0.75 mm pixel at the isocentre), so only the
detector grows. One view (time 0, angle 0), line integrals only:

* ``budgeted``: a projector whose append buffer is capped so that all its
  device buffers fit ``--budget-mib``; views needing more are drawn in row
  tiles (compute/opencl/projector.py). Records the buffers' peak bytes, the
  tiles, the fragments and the wall time;
* ``unbounded`` (when the device has room): the same view in one piece,
  and the largest difference between the two images (tiling changes no
  list, so it should be 0).

Also the host's peak resident memory (``ru_maxrss``) after rendering, and
with ``--cli-sweeps`` the peak resident memory of the command line rendering
every view of each sample scene to EXR files (a process of its own each), and
with ``--views-growth 10,90,360`` that of the heart phantom's first 10, 90 and
360 views (``--views 0:N``), with and without previews: it must not grow with N.
Writes bench/results/memory-<device>-<size>-b<budget>.json.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine_info, slug, write_result  # noqa: E402

from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.shapes.nurbs.grid import tolerance_for_geometry  # noqa: E402
from xray_projector.compute.shapes.nurbs.surface import NurbsObject  # noqa: E402
from xray_projector.compute.opencl.projector import FRAGMENT_BYTES, Projector  # noqa: E402

SCENE = Path(__file__).resolve().parent.parent / "sample_scenes" / "heart_phantom.json"
# scene files only (ellipsoid_phantom_analytic.json describes that phantom's exact shapes)
SAMPLES = sorted(p for p in SCENE.parent.glob("*.json") if json.loads(p.read_text()).get("format") == "xray-projector-scene")
CHILD_RSS = (
    "import resource, subprocess, sys\n"
    "subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)\n"
    "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
)


def cli_sweep_rss(scene_path: Path, device, previews: bool, views: int | None = None) -> dict:
    """Peak RSS (MiB) of ``python -m xray_projector render`` over all views of a scene (the first
    ``views`` of them if given)."""
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory(prefix="xray-bench-rss-") as folder:
        command = [sys.executable, "-m", "xray_projector", "render", str(scene_path), "--out", folder, "--overwrite"]
        if device:
            command += ["--device", device]
        if not previews:
            command.append("--no-preview")
        if views is not None:
            command += ["--views", f"0:{views}"]
        started = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", CHILD_RSS, *command], check=True, capture_output=True, text=True)
        seconds = time.perf_counter() - started
    scene = load_scene(scene_path)
    return {"scene": scene_path.name, "views": views or scene.geometry.views, "previews": previews,
            "detector": [scene.geometry.width, scene.geometry.height],
            "peak_rss_mib": int(done.stdout.split()[-1]) / 1024, "seconds": seconds}


def large_detector_scene(size: int):
    data = json.loads(SCENE.read_text())
    tolerance = tolerance_for_geometry(load_scene(data, base_dir=SCENE.parent).geometry, 0.1)
    pixel = 0.75 * 640 / size
    data["geometry"].update(detector=[size, size], pixel_size=[pixel, pixel], views=1)
    data["geometry"].pop("times", None)
    scene = load_scene(data, base_dir=SCENE.parent)
    for obj in scene.objects:
        if isinstance(obj, NurbsObject):
            obj.set_tolerance(tolerance)
    return scene, tolerance


def fixed_bytes(scene) -> int:
    """Device bytes besides the append buffer and sort scratch for one view: heads,
    line integral, vertices (double4), screen positions, triangles, the large list."""
    pixels = scene.geometry.width * scene.geometry.height
    vertices = sum(len(o.mesh_at(0.0)[0]) for o in scene.objects)
    triangles = sum(o.triangle_count for o in scene.objects)
    return pixels * 4 * 2 + vertices * (32 + 16) + triangles * (16 + 4)


def render_once(projector, scene):
    started = time.perf_counter()
    image = projector.render(scene, views=[0])["line_integral"][0]
    seconds = time.perf_counter() - started
    stat = projector.stats.views[0]
    return image, {"seconds": seconds, "peak_device_mib": projector.device_bytes / 2**20,
                   "pinned_host_mib": projector.pinned_bytes / 2**20, "tiles": stat.tiles,
                   "fragments": stat.fragments, "reruns": stat.reruns}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None)
    parser.add_argument("--size", type=int, default=4096)
    parser.add_argument("--budget-mib", type=int, default=2048)
    parser.add_argument("--cli-sweeps", action="store_true", help="also the command line's peak RSS per sample scene")
    parser.add_argument("--views-growth", default=None, metavar="N,N,...",
                        help="also the command line's peak RSS over the heart phantom's first N views, for each N")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = parser.parse_args(argv)

    scene, tolerance = large_detector_scene(args.size)
    budget = args.budget_mib * 2**20
    # The append buffer and the sort scratch (capped at the same bytes) share what the rest leaves.
    nodes = (budget - fixed_bytes(scene)) // (2 * FRAGMENT_BYTES)
    budgeted = Projector(device=args.device, batch_views=1, max_fragments=int(nodes))
    image, row = render_once(budgeted, scene)
    row.update(size=args.size, budget_mib=args.budget_mib, tolerance_mm=tolerance,
               triangles=int(sum(o.triangle_count for o in scene.objects)), within_budget=row["peak_device_mib"] <= args.budget_mib)
    device = budgeted.device
    needed = row["fragments"] * FRAGMENT_BYTES * 2 + fixed_bytes(scene)
    if needed < 0.5 * device.global_mem_size:
        unbounded = Projector(device=args.device, batch_views=1)
        whole, info = render_once(unbounded, scene)
        row["unbounded"] = info
        row["max_difference_tiled_vs_whole"] = float(np.max(np.abs(whole - image)))
    row["host_peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{device.name.strip()}: {args.size}^2 heart, {row['triangles']} triangles, {row['fragments']} fragments: "
          f"{row['peak_device_mib']:.0f} MiB device memory in {row['tiles']} tile(s), {row['seconds']:.2f} s; "
          f"host peak RSS {row['host_peak_rss_mib']:.0f} MiB" +
          (f"; unbounded {row['unbounded']['peak_device_mib']:.0f} MiB, max |difference| "
           f"{row['max_difference_tiled_vs_whole']:.1e}" if "unbounded" in row else ""))
    record = {"benchmark": "memory", "scene": SCENE.name, "machine": machine_info(device), "results": [row]}
    if args.cli_sweeps:
        record["cli_sweeps"] = [cli_sweep_rss(path, args.device, previews) for path in SAMPLES for previews in (True, False)]
        for r in record["cli_sweeps"]:
            print(f"command line, {r['scene']}{'' if r['previews'] else ' --no-preview'}: {r['views']} views of "
                  f"{r['detector'][0]}x{r['detector'][1]}, "
                  f"peak RSS {r['peak_rss_mib']:.0f} MiB, {r['seconds']:.1f} s")
    if args.views_growth:
        counts = [int(n) for n in args.views_growth.split(",")]
        record["views_growth"] = [cli_sweep_rss(SCENE, args.device, previews, n) for previews in (True, False)
                                  for n in counts]
        for r in record["views_growth"]:
            print(f"command line, heart phantom views 0:{r['views']}{'' if r['previews'] else ' --no-preview'}: "
                  f"peak RSS {r['peak_rss_mib']:.0f} MiB, {r['seconds']:.1f} s")
    print(f"wrote {write_result(args.out, f'memory-{slug(device.name)}-{args.size}-b{args.budget_mib}', record)}")


if __name__ == "__main__":
    main()
