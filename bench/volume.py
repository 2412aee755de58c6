"""Volume benchmark (issue 16): a 256^3 CT volume at 640x480, alone and with a mesh implant.

    python bench/volume.py [--device SPEC] [--repeats 5] [--out DIR]

* volume: two smooth Gaussian blobs in a 256^3 volume of 1 mm voxels (mu), SID 800, SDD 1200 mm,
  640x480 pixels of 0.8 mm; device ms per view (profiling events of every kernel) and wall ms
  per view; error against RTK's Joseph forward projector (itk-rtk, when installed) on the same
  voxels and views, rms and max relative to the peak line integral, and RTK's wall ms per view;
* volume + implant: the same with an icosphere (1280 triangles) of priority 1 inside, whose
  material replaces the volume's where it lies.

Medians over the repeats after one warm-up. Writes bench/results/volume-<device>.json.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from machine import benchmark_arguments, kernel_ms, machine_info, slug, write_result  # noqa: E402
from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.opencl.projector import Projector  # noqa: E402
from xray_projector.compute.scene.model import FORMAT_NAME, FORMAT_VERSION  # noqa: E402
from xray_projector.compute.shapes.primitives import icosphere  # noqa: E402

N, VOXEL = 256, 1.0
DETECTOR, PIXEL = (640, 480), (0.8, 0.8)
BLOBS = [((20.0, -15.0, 10.0), 40.0, 0.02), ((-40.0, 30.0, -15.0), 20.0, 0.04)]  # centre, sigma (mm), peak mu
IMPLANT = ((5.0, 0.0, 0.0), 15.0)
VIEWS = 4


def blob_volume() -> tuple[np.ndarray, np.ndarray]:
    """(N, N, N) float32 mu and voxel (0, 0, 0)'s centre (mm), the volume centred on the origin."""
    origin = np.full(3, -(N - 1) / 2 * VOXEL)
    axis = origin[0] + np.arange(N) * VOXEL
    values = np.zeros((N, N, N), dtype=np.float32)
    for centre, sigma, peak in BLOBS:
        g = [np.exp(-((axis - c) ** 2) / (2 * sigma**2)).astype(np.float32) for c in centre]
        values += peak * g[0][:, None, None] * g[1][None, :, None] * g[2][None, None, :]
    return values, origin


def scene_data(origin, views: int, implant: bool) -> dict:
    objects = [{"name": "ct", "type": "volume", "material": "tissue", "values": "ct.npy", "unit": "mu",
                "origin": origin.tolist(), "spacing": [VOXEL] * 3}]
    if implant:
        vertices, triangles = icosphere(*IMPLANT, subdivisions=3)
        objects.append({"name": "implant", "material": "titanium", "priority": 1, "vertices": vertices.tolist(),
                        "triangles": triangles.tolist()})
    return {"format": FORMAT_NAME, "version": FORMAT_VERSION,
            "materials": {"tissue": {"mu": 0.02}, "titanium": {"mu": 0.25}}, "objects": objects,
            "geometry": {"type": "circular", "detector": list(DETECTOR), "pixel_size": list(PIXEL), "sid": 800.0,
                         "sdd": 1200.0, "views": views, "start_angle": 10.0}}


def timed_renders(scene, device, repeats: int) -> tuple[dict, float, float]:
    """The line integrals, and the medians of device ms per view and wall ms per view."""
    projector = Projector(device=device, profile=True)
    prepared = projector.prepare(scene)
    views = scene.geometry.views
    projector.render(scene, prepared=prepared)  # warm-up: compiles, uploads the voxels
    device_ms, wall_ms = [], []
    for _ in range(repeats):
        began = time.perf_counter()
        out = projector.render(scene, prepared=prepared)
        wall_ms.append((time.perf_counter() - began) * 1e3 / views)
        per_stage = {stage: sum(values) for stage, values in projector.stats.stage_ms.items()}
        device_ms.append(kernel_ms(per_stage) / views)
    return out, statistics.median(device_ms), statistics.median(wall_ms)


def rtk_comparison(values, origin, scene, ours) -> dict:
    """Error against RTK's Joseph projector on the same voxels and views (tests/test_rtk_volume.py's)."""
    try:
        import test_rtk_volume as rtk_side
    except BaseException as exc:  # pytest's module-level skip when itk-rtk is missing is a BaseException
        return {"rtk": f"not measured: {exc}"}
    began = time.perf_counter()
    theirs = rtk_side.rtk_joseph(values, origin, (VOXEL,) * 3, scene.geometry)
    wall = (time.perf_counter() - began) * 1e3 / scene.geometry.views
    peak = float(theirs.max())
    difference = ours - theirs
    return {"rtk_wall_ms_per_view": wall, "peak_line_integral": peak,
            "rms_error_vs_rtk": float(np.sqrt(np.mean(difference**2)) / peak),
            "max_error_vs_rtk": float(np.abs(difference).max() / peak)}


def main(argv=None) -> int:
    args = benchmark_arguments(__doc__, "volume", argv)
    from xray_projector.compute.opencl.device import choose_device

    device = choose_device(args.device)
    values, origin = blob_volume()
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        np.save(Path(folder) / "ct.npy", values)
        for implant in (False, True):
            scene = load_scene(scene_data(origin, VIEWS, implant), base_dir=folder)
            out, device_ms, wall_ms = timed_renders(scene, device, args.repeats)
            row = {"scene": "256^3 volume + implant" if implant else "256^3 volume", "views": VIEWS,
                   "device_ms_per_view": device_ms, "wall_ms_per_view": wall_ms}
            if not implant:
                row.update(rtk_comparison(values, origin, scene, out["line_integral"]))
            rows.append(row)
            print(json.dumps(row))
    result = {"machine": machine_info(device), "load_average": os.getloadavg()[0], "method": "medians after one warm-up; device ms from OpenCL "
              "profiling events of every kernel, read-back excluded", "detector": list(DETECTOR),
              "voxels": [N] * 3, "rows": rows}
    print(f"wrote {write_result(args.out, f'volume-{slug(device.name)}', result)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
