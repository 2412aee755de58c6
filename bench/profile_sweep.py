"""Where a sweep's wall time goes: host profile and device timeline side by side (issue 17).

    python bench/profile_sweep.py [--device SPEC] [--scene heart|mesh] [--views 360] [--batch 8] [--tag TEXT]
                                  [--staging auto|on|off] [--repeats 3] [--out DIR]

Renders a whole sweep through ``rendering.render_on`` twice after a warm-up render:

* once with ``cProfile`` (the host's view): the sweep's wall time split into the
  functions that spent it (own time), summed per group: OpenCL enqueue and wait calls
  (pyopencl), numpy, the projector's Python bookkeeping, host tessellation and the rest;
* once with profiling events (the device's view): every kernel's and read-back's start
  and end on the device clock (``RenderStats.spans``; the small fills and uploads are
  not profiled), their summed durations per stage and the union of the busy
  intervals, so ``wall - busy`` is about the time the device sat idle waiting for the host.
  With pinned staging (``--staging``, by default the device rule ``uses_pinned_staging``:
  GPUs) "read back" is the device -> pinned copies (opencl/staging.py); the host's copies
  from pinned memory into the render's arrays are host time.

The profiled run is slower than a plain one (cProfile's overhead), so the plain
wall time is measured too (the best of ``--repeats`` sweeps), and the groups are reported as
shares of the profiled run.

Scenes: ``heart`` is sample_scenes/heart_phantom.json (23 time-variant NURBS surfaces,
every view at its own time); ``mesh`` is bench/scenes.py's 455,400-triangle static
heart of meshes on the same geometry.

Writes bench/results/profile-<scene>-<device>[-<tag>].json and prints the breakdown; ``--tag``
names the code measured (e.g. ``before`` for an older checkout on PYTHONPATH) and the machine's
load average is recorded beside the times (a shared CPU's figures depend on it).
"""

from __future__ import annotations

import cProfile
import os
import pstats
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import benchmark_arguments, machine_info, slug, write_result  # noqa: E402
from scenes import heart_scene_dict  # noqa: E402

from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.opencl.projector import Projector  # noqa: E402
from xray_projector.compute.rendering import render_on  # noqa: E402

HEART = Path(__file__).resolve().parent.parent / "sample_scenes" / "heart_phantom.json"

# Host groups, matched on the profiled function's file (first match wins).
GROUPS = (
    ("pyopencl calls (enqueue, copy, wait)", ("pyopencl",)),
    ("numpy", ("numpy",)),
    ("projector bookkeeping", ("compute/opencl/projector.py",)),
    ("device tessellation host side", ("compute/opencl/tessellation.py",)),
    ("host NURBS / mesh evaluation", ("compute/shapes",)),
    ("rendering layer", ("compute/rendering.py",)),
)


def sweep_scene(name: str, views: int):
    if name == "heart":
        scene = load_scene(HEART)
    else:
        scene = load_scene(heart_scene_dict(resolution=100, views=views))
    if scene.geometry.views < views:
        raise SystemExit(f"profile_sweep: the {name} scene has {scene.geometry.views} views, fewer than {views}")
    return scene


def group_of(filename: str, function: str) -> str:
    if filename == "~":  # built-ins: pyopencl's C extension calls show as methods of its objects
        return GROUPS[0][0] if ("pyopencl" in function or "_cl" in function) else "other built-ins"
    for name, needles in GROUPS:
        if any(needle in filename for needle in needles):
            return name
    return "other Python"


def host_breakdown(profile: cProfile.Profile) -> tuple[dict, list]:
    """Own time per group and the 15 functions with the most own time."""
    stats = pstats.Stats(profile)
    groups: dict[str, float] = {}
    rows = []
    for (filename, line, function), (_, calls, own, _cumulative, _) in stats.stats.items():
        group = group_of(filename, function)
        groups[group] = groups.get(group, 0.0) + own
        rows.append((own, calls, f"{Path(filename).name}:{line}:{function}" if filename != "~" else function))
    rows.sort(reverse=True)
    top = [{"function": name, "calls": calls, "own_s": own} for own, calls, name in rows[:15]]
    return groups, top


def busy_union(intervals: list[tuple[int, int]]) -> int:
    """Length of the union of [start, end) intervals (nanoseconds)."""
    total, reach = 0, None
    for start, end in sorted(intervals):
        if reach is None or start > reach:
            total += end - start
            reach = end
        elif end > reach:
            total += end - reach
            reach = end
    return total


def device_timeline(projector: Projector, scene, views) -> dict:
    """Per-stage summed durations and the busy union of one profiled sweep."""
    start = time.perf_counter()
    render_on(projector, scene, views=views)
    wall = time.perf_counter() - start
    per_stage = {stage: float(np.sum(ms)) for stage, ms in projector.stats.stage_ms.items()}
    spans = projector.stats.spans
    first, last = min(s for s, _ in spans), max(e for _, e in spans)
    return {"wall_s": wall, "stage_ms": per_stage, "summed_ms": float(sum(per_stage.values())),
            "busy_ms": busy_union(spans) * 1e-6, "device_span_ms": (last - first) * 1e-6}


def with_staging(projector: Projector, staging: str) -> Projector:
    """The projector with pinned staging as ``--staging`` asks (auto: as the device rule set it)."""
    if staging != "auto":
        projector.pinned_staging = staging == "on"
    return projector


def arguments(argv=None):
    """The command line (the device scripts' ``--scene heart --views 360 --tag X --out DIR --staging off``)."""
    return benchmark_arguments(__doc__, "profile-<scene>", argv, repeats=3, options=(
        ("--scene", {"choices": ("heart", "mesh"), "default": "heart"}),
        ("--views", {"type": int, "default": 360}),
        ("--batch", {"type": int, "default": 8, "help": "views per batch (the projector's batch_views)"}),
        ("--tag", {"default": "", "help": "a label of the code measured, kept in the record and file name"}),
        ("--staging", {"choices": ("auto", "on", "off"), "default": "auto",
                       "help": "pinned staging of copies (auto: the device rule, uses_pinned_staging)"})))


def main(argv=None):
    args = arguments(argv)

    scene = sweep_scene(args.scene, args.views)
    views = list(range(args.views))
    plain = with_staging(Projector(args.device, batch_views=args.batch), args.staging)
    render_on(plain, scene, views=views[: args.batch])  # warm-up: programs, buffers
    walls = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        render_on(plain, scene, views=views)
        walls.append(time.perf_counter() - start)

    profile = cProfile.Profile()
    start = time.perf_counter()
    profile.enable()
    render_on(plain, scene, views=views)
    profile.disable()
    profiled_wall = time.perf_counter() - start
    groups, top = host_breakdown(profile)

    timed = with_staging(Projector(plain.device, batch_views=args.batch, profile=True), args.staging)
    render_on(timed, scene, views=views[: args.batch])
    device = device_timeline(timed, scene, views)

    record = {
        "machine": machine_info(plain.device),
        "scene": args.scene, "views": args.views, "batch_views": args.batch, "tag": args.tag,
        "strategy": plain.strategy, "pinned_staging": plain.pinned_staging, "load_average": list(os.getloadavg()),
        "wall_s": min(walls), "wall_s_all": walls,
        "profiled_wall_s": profiled_wall, "host_groups_s": groups, "host_top": top,
        "device": device,
    }
    name = f"profile-{args.scene}-{slug(plain.device.name)}" + (f"-{slug(args.tag)}" if args.tag else "")
    print(f"wrote {write_result(args.out, name, record)}")
    print_breakdown(record)


def print_breakdown(record: dict) -> None:
    views = record["views"]
    device = record["device"]
    print(f"{record['scene']} {record['tag']}: {views} views on {record['machine']['device']}, "
          f"pinned staging {'on' if record.get('pinned_staging') else 'off'}, load average {record['load_average'][0]:.2f}")
    print(f"  wall {record['wall_s'] * 1e3:.1f} ms ({record['wall_s'] * 1e3 / views:.3f} ms/view); "
          f"device summed {device['summed_ms']:.1f} ms ({device['summed_ms'] / views:.3f} ms/view)"
          f", busy {device['busy_ms']:.1f} ms of a {device['device_span_ms']:.1f} ms device span")
    for stage, ms in sorted(device["stage_ms"].items(), key=lambda kv: -kv[1]):
        print(f"    device {stage:<12} {ms:9.2f} ms")
    total = record["profiled_wall_s"]
    print(f"  host (cProfile, {total * 1e3:.0f} ms profiled):")
    for group, own in sorted(record["host_groups_s"].items(), key=lambda kv: -kv[1]):
        print(f"    {group:<38} {own * 1e3:9.1f} ms  {100 * own / total:5.1f} %")
    for row in record["host_top"][:10]:
        print(f"      {row['own_s'] * 1e3:8.1f} ms {row['calls']:7d}x {row['function']}")


if __name__ == "__main__":
    main()
