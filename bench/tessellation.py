"""Reproduce the paper's Table 1: spline evaluation speed and accuracy, plus tessellation.

One million evaluations each of
  1-D: a 3-D curve with 12 control points,
  2-D: a curved surface with 12 x 8 control points,
  3-D: a time-variant surface with 31 x 12 x 35 control points (u, v, time),
all uniform cubic B-splines (the paper's Eq. 1-3, approximating in time) so
every variant applies:
  float64   compute.shapes.nurbs.basis (numpy) - the truth, wall-clock time
  direct    variant (a): Cox-de Boor basis + tensor sum in float32 (OpenCL)
            (the variants: bench/tessellation_variants.py)
  lerp8     variant (b): 2 / 4 / 8 linear interpolations in plain arithmetic
  image     variant (b) through the texture unit (CLK_FILTER_LINEAR)
OpenCL times are kernel times from event profiling: median of >= 10 runs
after warm-up (``--repeats``). Accuracy is the max distance (mm) from the
float64 result. Coordinates are in mm, placed away from the world origin
(the kernels work relative to a local origin).

Then the tessellation of the heart phantom (23 surfaces, grids chosen for
0.05 mm chord error): device time per frame and float64 numpy time per
frame; and the grid sizes against the paper's rule of thumb at equal error.

Writes bench/results/tessellation-<device>.json.

Usage: python bench/tessellation.py [--device SUBSTRING] [--points N] [--repeats N] [--quick]
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import re
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

PAPER_TABLE1 = {  # Quadro FX 5800, single precision; CPU = Java double precision
    "1-D": {"cpu_java_ms": 278, "opencl_ms": 13, "opencl_error_mm": 4.24e-7, "texture_ms": 7, "texture_error_mm": 0.0018},
    "2-D": {"cpu_java_ms": 1097, "opencl_ms": 27, "opencl_error_mm": 9.63e-7, "texture_ms": 1, "texture_error_mm": 0.0031},
    "3-D": {"cpu_java_ms": 4146, "opencl_ms": 81, "opencl_error_mm": 4.35e-5, "texture_ms": 10, "texture_error_mm": 0.028},
}


def _imports():
    sys.path.insert(0, str(ROOT))
    import xray_projector  # noqa: F401


def pick_device(substring: str | None):
    import pyopencl as cl

    devices = [d for p in cl.get_platforms() for d in p.get_devices()]
    if not devices:
        raise SystemExit("no OpenCL device")
    if substring:
        chosen = [d for d in devices if substring.lower() in (d.name + " " + d.platform.name).lower()]
        if not chosen:
            raise SystemExit(f"no OpenCL device matches {substring!r}: {[d.name for d in devices]}")
        return chosen[0]
    gpus = [d for d in devices if d.type & cl.device_type.GPU]
    return (gpus or devices)[0]


def slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:60]


def float64_points(case, spec, u, v, s, chunk=50_000):
    from xray_projector.compute.shapes.nurbs.basis import NurbsPatch

    out = np.empty((len(u), 3))
    for a in range(0, len(u), chunk):
        b = min(a + chunk, len(u))
        if case == "1-D":
            pts, du = spec
            m = du.basis_matrix(u[a:b])
            h = m @ (pts[:, :3] * pts[:, 3:])
            out[a:b] = h / (m @ pts[:, 3:])
        elif case == "2-D":
            net, du, dv = spec
            out[a:b] = NurbsPatch(net, du, dv).evaluate(u[a:b], v[a:b])
        else:
            out[a:b] = spec.evaluate(u[a:b], v[a:b], s[a:b])  # times are 0..34: t == key coordinate
    return out


def profile(run, repeats):
    run().wait()  # warm-up (compilation, first touch)
    run().wait()
    times = []
    for _ in range(repeats):
        ev = run()
        ev.wait()
        times.append((ev.profile.end - ev.profile.start) * 1e-6)
    return times


def table1(queue, points, repeats, rng):
    import pyopencl.array as cl_array

    import tessellation_variants as variants

    from xray_projector.compute.opencl.tessellation import upload_surface

    results = {}
    for case, spec in variants.table1_splines().items():
        if case == "1-D":
            data = variants.upload_curve(queue, spec[0], spec[1])
            du, dv = spec[1], None
        elif case == "2-D":
            data = variants.upload_patch(queue, spec[0], spec[1], spec[2])
            du, dv = spec[1], spec[2]
        else:
            data = upload_surface(queue, spec)
            du, dv = spec.u, spec.v
        u = rng.uniform(*du.domain, points)
        v = rng.uniform(*dv.domain, points) if dv is not None else np.zeros(points)
        s = rng.uniform(0.0, 35.0, points) if case == "3-D" else np.zeros(points)
        t0 = time.perf_counter()
        truth = float64_points(case, spec, u, v, s)
        cpu_ms = (time.perf_counter() - t0) * 1e3
        pu = cl_array.to_device(queue, u.astype(np.float32))
        pv = cl_array.to_device(queue, v.astype(np.float32))
        ps = cl_array.to_device(queue, s.astype(np.float32))
        out = cl_array.empty(queue, 3 * points, np.float32)
        entry = {
            "control_points": list(spec[0].shape[:-1]) if case != "3-D" else [31, 12, 35],
            "evaluations": points,
            "float64_numpy_ms": round(cpu_ms, 1),
        }
        for method in variants.METHODS:
            try:
                launch = variants.points_kernel(data, method)
            except Exception as exc:  # e.g. no image support
                entry[method] = {"error": str(exc)}
                continue
            times = profile(lambda: launch(pu, pv, ps, out, points), repeats)
            got = out.get().reshape(-1, 3).astype(np.float64) + data.origin
            err = np.linalg.norm(got - truth, axis=1)
            entry[method] = {
                "ms_median": round(statistics.median(times), 4),
                "ms_min": round(min(times), 4),
                "runs": len(times),
                "max_error_mm": float(f"{err.max():.3e}"),
                "rms_error_mm": float(f"{np.sqrt((err**2).mean()):.3e}"),
            }
        results[case] = entry
        print(f"{case}: " + ", ".join(
            f"{m} {entry[m].get('ms_median', '-')} ms / {entry[m].get('max_error_mm', entry[m].get('error'))} mm" for m in variants.METHODS
        ) + f"; float64 numpy {cpu_ms:.0f} ms", flush=True)
    return results


def heart(queue, repeats, quick):
    from xray_projector.compute import load_scene
    from xray_projector.compute.opencl import tessellation as tcl
    from xray_projector.compute.shapes.nurbs.grid import chord_error, choose_grid, paper_rule_grid

    scene = load_scene(ROOT / "sample_scenes" / "heart_phantom.json")
    t0 = time.perf_counter()
    for o in scene.objects:
        o.set_tolerance(0.05)
        o.grid  # noqa: B018 - choose the grid now
    choose_s = time.perf_counter() - t0
    devs = [tcl.DeviceTessellation(queue, o) for o in scene.objects]
    times = np.linspace(0.0, 1.0, repeats, endpoint=False)
    frame_ms = []
    worst = 0.0
    for k, t in enumerate(np.concatenate([[0.0], times])):
        total = 0.0
        outs = []
        for d in devs:
            outs.append(d.vertices_at(t))
        queue.finish()
        for d in devs:
            total += sum((e.profile.end - e.profile.start) * 1e-6 for e in d.data.last_events)
        if k:
            frame_ms.append(total)
        if k in (0, 3):
            for d, o, arr in zip(devs, scene.objects, outs):
                ref = o.mesh_at(t)[0]
                worst = max(worst, float(np.abs(arr.get().astype(np.float64) + d.origin - ref).max()))
    t0 = time.perf_counter()
    for o in scene.objects:
        o.mesh_at(0.123)
    numpy_ms = (time.perf_counter() - t0) * 1e3
    tri = sum(d.triangle_count for d in devs)
    verts = sum(d.vertex_count for d in devs)
    result = {
        "surfaces": len(devs),
        "tolerance_mm": 0.05,
        "triangles": tri,
        "vertices": verts,
        "choose_grid_s": round(choose_s, 2),
        "device_ms_per_frame_median": round(statistics.median(frame_ms), 4),
        "float64_numpy_ms_per_frame": round(numpy_ms, 1),
        "max_error_vs_float64_mm": float(f"{worst:.3e}"),
    }
    print(f"heart: {tri} triangles, device {result['device_ms_per_frame_median']} ms/frame, numpy {numpy_ms:.0f} ms/frame, "
          f"error {worst:.2e} mm", flush=True)
    if not quick:
        rows = []
        for o in scene.objects:
            rule = paper_rule_grid(o.surface, 1.0)
            err = chord_error(o.surface, rule)
            ours = choose_grid(o.surface, err)
            rows.append({"name": o.name, "paper_rule": list(rule.shape), "paper_triangles": rule.triangles,
                         "error_mm": round(err, 5), "ours": list(ours.shape), "our_triangles": ours.triangles})
        result["grid_vs_paper_rule_voxel_1mm"] = {
            "paper_triangles": sum(r["paper_triangles"] for r in rows),
            "our_triangles": sum(r["our_triangles"] for r in rows),
            "per_surface": rows,
        }
        print(f"grid vs paper rule at equal error: {result['grid_vs_paper_rule_voxel_1mm']['our_triangles']} vs "
              f"{result['grid_vs_paper_rule_voxel_1mm']['paper_triangles']} triangles", flush=True)
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", help="substring of the OpenCL device or platform name")
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--quick", action="store_true", help="skip the grid comparison")
    parser.add_argument("--out", help="output JSON (default bench/results/tessellation-<device>.json)")
    args = parser.parse_args(argv)
    _imports()
    import pyopencl as cl

    device = pick_device(args.device)
    ctx = cl.Context([device])
    queue = cl.CommandQueue(ctx, properties=cl.command_queue_properties.PROFILING_ENABLE)
    print(f"device: {device.name} ({device.platform.name}, {device.version})", flush=True)
    rng = np.random.default_rng(2013)
    result = {
        "device": device.name.strip(),
        "platform": device.platform.name,
        "device_version": device.version,
        "driver": device.driver_version,
        "host": platform.node(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "method": "kernel time from OpenCL event profiling, median after 2 warm-up runs; float64 = numpy wall clock",
        "table1": table1(queue, args.points, max(args.repeats, 10), rng),
        "paper_table1": PAPER_TABLE1,
        "heart_tessellation": heart(queue, max(args.repeats, 10), args.quick),
    }
    out = Path(args.out) if args.out else ROOT / "bench" / "results" / f"tessellation-{slug(device.name)}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
