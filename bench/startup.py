"""Start-up cost: building the programs, with and without the compiled-program cache.

    python bench/startup.py [--device SPEC] [--repeats 3]

Each measurement is a fresh Python process that creates a ``Projector``
(context, queue, the projector's programs) and renders one view of a small
sphere, timing both. Three cases, median of ``--repeats`` processes:

* ``cold``: empty cache folders, ours (``XRAY_PROJECTOR_CACHE_DIR``) and the
  drivers' own (``POCL_CACHE_DIR``, ``CUDA_CACHE_PATH``): every program is
  compiled from source, and stored;
* ``warm``: the same folders again: our cache loads the programs as binaries;
* ``driver``: our cache off (``XRAY_PROJECTOR_NO_CACHE=1``) with the drivers'
  caches as the cold run left them: what the drivers' caching alone gives.

Writes bench/results/startup-<device>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine_info, slug, write_result  # noqa: E402

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
from xray_projector.compute.opencl.projector import Projector
from xray_projector.compute.loading import load_scene
from xray_projector.compute.shapes.primitives import uv_sphere
from xray_projector.compute.opencl import programs as program_cache
v, t = uv_sphere((0.0, 0.0, 0.0), 30.0, 16, 32)
scene = load_scene({"format": "xray-projector-scene", "version": 1, "materials": {"m": {"mu": 0.02}},
    "objects": [{"name": "ball", "material": "m", "vertices": v.tolist(), "triangles": t.tolist()}],
    "geometry": {"type": "circular", "sid": 800, "sdd": 1200, "detector": [64, 48], "pixel_size": [2, 2]}})
t1 = time.perf_counter()
projector = Projector(device=sys.argv[1] or None)
t2 = time.perf_counter()
projector.render(scene)
t3 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "projector_s": t2 - t1, "first_view_s": t3 - t2,
                  "cache": dict(program_cache.counts)}))
"""


def child(device: str, env: dict) -> dict:
    done = subprocess.run([sys.executable, "-c", CHILD, device], env=env, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = parser.parse_args(argv)

    rows = []
    for case in ("cold", "warm", "driver"):
        runs = []
        for _ in range(args.repeats):
            folder = tempfile.mkdtemp(prefix="xray-bench-cache-") if case == "cold" else rows[0]["folder"]
            env = dict(os.environ, XRAY_PROJECTOR_CACHE_DIR=f"{folder}/ours", POCL_CACHE_DIR=f"{folder}/pocl",
                       CUDA_CACHE_PATH=f"{folder}/cuda")
            env.pop("XRAY_PROJECTOR_NO_CACHE", None)
            if case == "driver":
                env["XRAY_PROJECTOR_NO_CACHE"] = "1"
            runs.append(child(args.device, env))
        row = {"case": case, "folder": folder, "cache": runs[-1]["cache"],
               **{key: statistics.median(r[key] for r in runs) for key in ("import_s", "projector_s", "first_view_s")}}
        rows.append(row)
        print(f"{case:5}: projector {row['projector_s']:.3f} s, first view {row['first_view_s']:.3f} s, cache {row['cache']}")
    import pyopencl as cl

    from xray_projector.compute.opencl.device import choose_device

    device = choose_device(args.device or None)
    for row in rows:
        del row["folder"]
    record = {"benchmark": "startup", "machine": machine_info(device), "repeats": args.repeats, "results": rows,
              "pyopencl": cl.VERSION_TEXT}
    print(f"wrote {write_result(args.out, f'startup-{slug(device.name)}', record)}")


if __name__ == "__main__":
    main()
