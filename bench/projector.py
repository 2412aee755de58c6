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
* peak device memory: bytes of buffers the projector holds;
* fragments per second (view 0's fragments over its device time) and the
  bytes a view moves at least (``bytes_moved``: a model from the buffer
  sizes and counts, not a counter reading) against the device's copy
  bandwidth measured with a 256 MiB buffer copy.

A second table measures object culling: the same scene magnified 3x
(pixels of 0.25 mm) and looking at one corner of the heart, so that most
objects lie outside the view, with culling on and off.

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
from projection import device_ms  # noqa: E402
from scenes import heart_scene_dict  # noqa: E402

from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.opencl.projector import FRAGMENT_BYTES, Projector  # noqa: E402
from xray_projector.compute.reference import reference_view  # noqa: E402


def wall_ms_per_view(projector, scene, views):
    projector.render(scene, views=range(views))  # warm-up at this batch size
    samples = []
    for _ in range(3):
        t0 = time.perf_counter()
        projector.render(scene, views=range(views))
        samples.append((time.perf_counter() - t0) * 1e3 / views)
    return statistics.median(samples)


def bytes_moved(vertices: int, triangles: int, fragments: int, pixels: int, materials: int) -> int:
    """Least bytes a view reads and writes (kernels/*.cl): vertices in (32 B) and screen
    positions out (16 B); triangles (16 B) and their three screen corners; per fragment
    its node (12 B) and the head exchange (4 B read, 4 B written) when drawn, the node
    again when resolved; heads filled and read, and the line integral and per-material
    path lengths written (4 B per pixel each)."""
    project = vertices * (32 + 16)
    rasterize = triangles * (16 + 3 * 16) + fragments * (FRAGMENT_BYTES + 8)
    resolve = pixels * 4 * 2 + fragments * FRAGMENT_BYTES + pixels * 4 * (1 + materials)
    return project + rasterize + resolve


def copy_bandwidth_gbs(projector, megabytes: int = 256, repeats: int = 10) -> float:
    """Device-to-device copy bandwidth (read + write bytes per second), median of event times."""
    import pyopencl as cl

    nbytes = megabytes * 2**20
    src = cl.Buffer(projector.context, cl.mem_flags.READ_WRITE, nbytes)
    dst = cl.Buffer(projector.context, cl.mem_flags.READ_WRITE, nbytes)
    queue = cl.CommandQueue(projector.context, properties=cl.command_queue_properties.PROFILING_ENABLE)
    cl.enqueue_fill_buffer(queue, src, np.uint32(1), 0, nbytes).wait()
    seconds = []
    for _ in range(repeats + 1):
        event = cl.enqueue_copy(queue, dst, src)
        event.wait()
        seconds.append((event.profile.end - event.profile.start) * 1e-9)
    return 2 * nbytes / statistics.median(seconds[1:]) / 1e9


def culling_rows(args, resolution: int) -> list[dict]:
    """Device ms per view with object culling on and off, most objects out of view."""
    zoomed = heart_scene_dict(resolution, views=1)
    zoomed["geometry"]["pixel_size"] = [0.25, 0.25]
    zoomed["geometry"]["principal_point_offset"] = [480.0, 360.0]  # the detector centre looks at a corner
    scene = load_scene(zoomed)
    rows = []
    for cull in (True, False):
        projector = Projector(device=args.device, profile=True, cull_objects=cull)
        projector.render(scene, views=[0])
        drawn = projector.stats.views[0].drawn_triangles
        dev_ms, stage_ms = device_ms(projector, scene, args.repeats)
        rows.append({"cull_objects": cull, "drawn_triangles": int(drawn),
                     "triangles": int(sum(len(o.triangles) for o in scene.objects)),
                     "device_ms_per_view": dev_ms, "stage_ms": stage_ms})
    return rows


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
    vertices = sum(len(o.vertices) for o in scene.objects)
    pixels = scene.geometry.width * scene.geometry.height
    configs = [(s, d) for d in args.depths.split(",") for s in args.strategies.split(",")]
    for strategy, depth in configs:
        projector = Projector(device=args.device, strategy=strategy, profile=True, depth_precision=depth)
        device = projector.device
        out = projector.render(scene, views=[0], outputs=("line_integral", "path_length"))
        fragments = projector.stats.views[0].fragments
        unpaired = projector.stats.unpaired_pixels
        dev_ms, stage_ms = device_ms(projector, scene, args.repeats)
        projector.profile = False
        wall_ms = wall_ms_per_view(projector, scene, args.views)
        moved = int(bytes_moved(vertices, triangles, fragments, pixels, len(scene.material_names())))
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
                "fragments_per_second": fragments / (dev_ms * 1e-3),
                "bytes_moved_view0": moved,
                "bandwidth_used_gbs": moved / (dev_ms * 1e-3) / 1e9,
                **errors(out, ref, scene),
            }
        )
    bandwidth = copy_bandwidth_gbs(projector)
    culling = culling_rows(args, args.resolution)
    record = {"benchmark": "projector", "machine": machine_info(device), "reference_seconds_view0": ref_seconds,
              "copy_bandwidth_gbs": bandwidth, "results": rows, "culling": culling}
    path = write_result(args.out, f"projector-{slug(device.name)}-r{args.resolution}", record)

    print(f"device: {device.name.strip()} ({device.platform.name.strip()}); {triangles} triangles; reference {ref_seconds:.1f} s")
    print(f"{'strategy':8} {'depth':6} {'device ms':>10} {'wall ms':>9} {'max err mm':>11} {'mean err mm':>12} {'memory MB':>10}")
    for r in rows:
        print(f"{r['strategy']:8} {r['depth_precision']:6} {r['device_ms_per_view']:10.3f} {r['wall_ms_per_view']:9.2f} "
              f"{r['path_length_max_mm']:11.2e} {r['path_length_mean_mm']:12.2e} {r['peak_device_memory_mb']:10.1f}  "
              f"{r['fragments_per_second'] / 1e9:.2f} G fragments/s, {r['bandwidth_used_gbs']:.1f} GB/s "
              f"of {bandwidth:.1f} GB/s copy bandwidth")
    for r in culling:
        print(f"culling {'on ' if r['cull_objects'] else 'off'}: {r['drawn_triangles']} of {r['triangles']} triangles "
              f"drawn, device {r['device_ms_per_view']:.3f} ms")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
