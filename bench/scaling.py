"""How the projector's cost grows with triangles, pixels and views (issue 17), with fitted exponents.

    python bench/scaling.py [--device SPEC] [--preset cpu|gpu]
        [--triangles 10000,...] [--pixels 256,...] [--views 10,...] [--sweeps triangles,pixels,views] [--batch 8]
        [--out DIR]

Three sweeps over bench/scenes.py's 23-ellipsoid heart of meshes (static meshes, so no
tessellation), each varying one size with the others held:

* triangles: the ellipsoids' UV grid chosen for about N triangles, 640x480 pixels, a few views;
* pixels: a square detector of N x N pixels over the same field of view (the pixel size scaled
  from 640 pixels of 0.75 mm), so fragments grow with the pixels, not with what is seen;
* views: N views of one orbit at 640x480, rendered in one call.

Per point: the summed device time (profiling events), the wall time of the whole
``render_on`` (after a warm-up at that size) and the fragments drawn. The exponent ``b`` of
``time ~ size^b`` is the least-squares slope in log-log; "ns per fragment" tells whether cost
follows the fragments. Writes bench/results/scaling-<device>.json.

Presets: ``cpu`` (the default where the device is no GPU) keeps to sizes a 2-core PoCL
device renders in minutes; ``gpu`` runs the issue's ranges: triangles 10k to 5M, pixels
256 to 4096 squared, views 10 to 3600.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import benchmark_arguments, machine_info, slug, write_result  # noqa: E402
from scenes import HEART_PARTS, MATERIALS  # noqa: E402

from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.opencl.device import is_gpu  # noqa: E402
from xray_projector.compute.opencl.projector import Projector  # noqa: E402
from xray_projector.compute.rendering import render_on  # noqa: E402
from xray_projector.compute.scene.files import paper_geometry  # noqa: E402
from xray_projector.compute.shapes.primitives import ellipsoid, rotation_about  # noqa: E402

PRESETS = {
    "cpu": {"triangles": (10_000, 40_000, 160_000), "pixels": (128, 256, 512), "views": (4, 16, 64),
            "fixed_views": 4},
    "gpu": {"triangles": (10_000, 100_000, 455_000, 1_000_000, 5_000_000), "pixels": (256, 512, 1024, 2048, 4096),
            "views": (10, 100, 360, 1000, 3600), "fixed_views": 32},
}
TRIANGLES_PER_GRID = 2 * len(HEART_PARTS)  # a UV ellipsoid of n x n has about 2 n^2 triangles
BASE_PIXEL_MM, BASE_WIDTH = 0.75, 640  # the paper's detector: what the pixels sweep keeps in view


def heart_scene(triangles: int, views: int, detector: tuple[int, int]):
    """The heart of meshes with about ``triangles`` triangles; pixels sized to keep the
    640-pixel field of view."""
    grid = max(4, round(math.sqrt(triangles / TRIANGLES_PER_GRID)))
    objects = []
    for name, material, priority, center, radii, axis, angle in HEART_PARTS:
        vertices, faces = ellipsoid(center, radii, rotation_about(axis, angle), grid, grid)
        objects.append({"name": name, "type": "mesh", "material": material, "priority": priority,
                        "vertices": vertices, "triangles": faces})
    pixel = BASE_PIXEL_MM * BASE_WIDTH / detector[0]
    geometry = paper_geometry(views, detector)
    geometry["pixel_size"] = [pixel, pixel]
    return load_scene({"format": "xray-projector-scene", "version": 1, "materials": MATERIALS,
                       "objects": objects, "geometry": geometry})


def measure(projector: Projector, scene) -> dict:
    """Device and wall time of rendering every view of ``scene`` once (after a warm-up)."""
    views = list(range(scene.geometry.views))
    prepared = projector.prepare(scene)
    render_on(projector, scene, views=views[: projector.batch_views], prepared=prepared)
    start = time.perf_counter()
    render_on(projector, scene, views=views, prepared=prepared)
    wall = time.perf_counter() - start
    device_ms = float(sum(sum(ms) for ms in projector.stats.stage_ms.values()))
    fragments = int(sum(v.fragments for v in projector.stats.views))
    triangles = int(len(prepared.packed.triangles))
    return {"triangles": triangles, "pixels": scene.geometry.width * scene.geometry.height,
            "views": len(views), "fragments": fragments, "wall_ms": wall * 1e3, "device_ms": device_ms,
            "stage_ms": {k: float(sum(v)) for k, v in projector.stats.stage_ms.items()},
            "ns_per_fragment_device": device_ms * 1e6 / max(fragments, 1),
            "ns_per_fragment_wall": wall * 1e9 / max(fragments, 1)}


def exponent(sizes, times) -> float | None:
    """The slope b of log(time) = a + b log(size); None with fewer than two points."""
    if len(sizes) < 2:
        return None
    return float(np.polyfit(np.log(sizes), np.log(times), 1)[0])


def fitted(rows: list[dict], size_key: str) -> dict:
    sizes = [r[size_key] for r in rows]
    return {name: exponent(sizes, [r[name] for r in rows]) for name in ("device_ms", "wall_ms", "fragments")}


def run_sweep(projector: Projector, name: str, values, fixed_views: int) -> dict:
    rows = []
    for value in values:
        if name == "triangles":
            scene = heart_scene(value, fixed_views, (640, 480))
        elif name == "pixels":
            scene = heart_scene(455_000, fixed_views, (value, value))
        else:
            scene = heart_scene(455_000, value, (640, 480))
        row = measure(projector, scene)
        print(f"  {name} {value}: {row['triangles']} triangles, {row['pixels']} pixels, {row['views']} views, "
              f"{row['fragments']} fragments: device {row['device_ms']:.1f} ms, wall {row['wall_ms']:.1f} ms",
              flush=True)
        rows.append(row)
    return {"rows": rows, "exponents": fitted(rows, name)}


def sizes(text: str | None, default) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(",")) if text else tuple(default)


def arguments(argv=None):
    """The command line (the device scripts' ``--preset gpu --out DIR``)."""
    return benchmark_arguments(__doc__, "scaling", argv, repeats=None, options=(
        ("--preset", {"choices": tuple(PRESETS), "default": None,
                      "help": "size ranges (default: gpu on a GPU, cpu otherwise)"}),
        ("--triangles", {"default": None, "help": "comma-separated triangle counts"}),
        ("--pixels", {"default": None, "help": "comma-separated detector widths (square detectors)"}),
        ("--views", {"default": None, "help": "comma-separated view counts"}),
        ("--sweeps", {"default": "triangles,pixels,views"}),
        ("--batch", {"type": int, "default": 8, "help": "views per batch (the projector's batch_views)"})))


def main(argv=None):
    args = arguments(argv)

    projector = Projector(args.device, batch_views=args.batch, profile=True)
    preset = PRESETS[args.preset or ("gpu" if is_gpu(projector.device) else "cpu")]
    chosen = {"triangles": sizes(args.triangles, preset["triangles"]), "pixels": sizes(args.pixels, preset["pixels"]),
              "views": sizes(args.views, preset["views"])}
    record = {"machine": machine_info(projector.device), "batch_views": args.batch,
              "strategy": projector.strategy, "fixed_views": preset["fixed_views"], "sweeps": {}}
    for name in args.sweeps.split(","):
        print(f"{name}:", flush=True)
        record["sweeps"][name] = run_sweep(projector, name, chosen[name], preset["fixed_views"])
        print(f"  exponents: {record['sweeps'][name]['exponents']}", flush=True)
    print(f"wrote {write_result(args.out, f'scaling-{slug(projector.device.name)}', record)}")


if __name__ == "__main__":
    main()
