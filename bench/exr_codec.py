"""EXR writing and reading: the built-in codec (inside Blender) against the OpenEXR package.

    python bench/exr_codec.py [--views 8] [--repeats 5] [--compressions RLE]

Renders ``--views`` views of the heart phantom (sample_scenes/heart_phantom.json, 640x480;
line integral, intensity and three path lengths: five float32 channels) once, then times
``compute.io.output.write_exr`` and ``read_exr`` per view with each backend
(``XRAY_PROJECTOR_EXR``): the best of ``--repeats`` runs per view (the host's other work
only slows a run down), the median over the views. A write includes the fsync and the
check of the staged file. ``--compressions`` (comma-separated, of NO, RLE, ZIPS, ZIP) times
each compression in turn (``compute.io.output.EXR_COMPRESSION``, the default ``RLE``): what a
view costs to write against its bytes on disk. Writes bench/results/exr-codec-<host cpu>.json.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine_info, slug, write_result  # noqa: E402

from xray_projector.compute import load_scene, render  # noqa: E402
from xray_projector.compute.io import output  # noqa: E402
from xray_projector.compute.io.exr_codec import COMPRESSIONS  # noqa: E402
from xray_projector.compute.io.output import EXR_BACKEND_VARIABLE, read_exr, write_exr  # noqa: E402

SCENE = Path(__file__).resolve().parent.parent / "sample_scenes" / "heart_phantom.json"
OUTPUTS = ("line_integral", "intensity", "path_length")


def best_ms(run, repeats: int) -> float:
    seconds = []
    for _ in range(repeats):
        started = time.perf_counter()
        run()
        seconds.append(time.perf_counter() - started)
    return 1e3 * min(seconds)


def backend_row(backend: str, compression: str, views: list[dict], folder: Path, repeats: int) -> dict:
    os.environ[EXR_BACKEND_VARIABLE] = backend
    output.EXR_COMPRESSION = compression
    write, read, sizes = [], [], []
    for k, channels in enumerate(views):
        path = folder / f"{backend}_{k}.exr"
        write.append(best_ms(lambda: write_exr(path, channels, {"view": k}, overwrite=True), repeats))
        read.append(best_ms(lambda: read_exr(path), repeats))
        sizes.append(path.stat().st_size)
    return {"backend": backend, "compression": compression, "views": len(views), "channels": len(views[0]),
            "write_ms_per_view": statistics.median(write), "read_ms_per_view": statistics.median(read),
            "bytes_per_view": statistics.median(sizes)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--compressions", default=output.EXR_COMPRESSION,
                        help=f"comma-separated, of {', '.join(COMPRESSIONS)}")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = parser.parse_args(argv)
    compressions = args.compressions.split(",")
    unknown = [c for c in compressions if c not in COMPRESSIONS]
    if unknown:
        parser.error(f"--compressions: {unknown[0]!r} is none of {', '.join(COMPRESSIONS)}")

    scene = load_scene(SCENE)
    step = max(1, scene.geometry.views // args.views)
    arrays = render(scene, outputs=OUTPUTS, views=list(range(0, step * args.views, step)))
    views = [{name: array[k] for name, array in arrays.items()} for k in range(args.views)]
    with tempfile.TemporaryDirectory(prefix="xray-bench-exr-") as folder:
        rows = [backend_row(b, c, views, Path(folder), args.repeats)
                for c in compressions for b in ("openexr", "builtin")]
    for r in rows:
        print(f"{r['backend']} {r['compression']}: write {r['write_ms_per_view']:.1f} ms, read {r['read_ms_per_view']:.1f} ms, "
              f"{r['bytes_per_view'] / 1e6:.2f} MB per view")
    machine = machine_info()
    record = {"benchmark": "exr-codec", "scene": SCENE.name, "machine": machine, "results": rows}
    path = write_result(args.out, f"exr-codec-{slug(machine['host_cpu'])}", record)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
