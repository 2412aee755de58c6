"""Writing while rendering: a heart phantom sweep to EXR files, rendering and writing apart and overlapped.

    python bench/writing.py [--device SPEC] [--views 360] [--repeats 5] [--label TEXT]

Three wall-clock times per view, each the median of ``--repeats`` runs after a
warm-up (the three take turns; this process's CPU time is recorded too), for the
heart phantom (sample_scenes/heart_phantom.json, 640x480, the command line's
default outputs: the line integral, PNG previews, geometry.json):

* ``render``: ``render_sweep`` on one device without files (device work,
  host overhead, read-back);
* ``write``: the command line's sweep writer (``render_sweep`` with ``out_dir``
  and ``return_arrays=False``) on views rendered once before, which a stand-in
  device hands over at once: the writing alone;
* ``overlapped``: ``render_sweep`` with ``out_dir``, the command line's path:
  the device thread renders the next chunk while writer threads write the
  last ones' files (the previews, their fsyncs and geometry.json at the end).

Then where the writing's time goes: the ``write`` run once more on one writer
thread (``WRITER_THREADS`` = 1: a stage's time is then its own, not another
writer's hold on the GIL), each thread under its own cProfile, the wall time
spent in each stage's functions (``STAGES``) in ms per view; the profiler slows
every call down a little.

Files go to a temporary folder on the local disk, removed after each run. The
host's load average before and after is recorded (other work on a shared host
slows wall times). Writes bench/results/writing-<device>[-<label>].json.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import load_average, machine_info, slug, write_result  # noqa: E402

from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.io.output import exr_backend  # noqa: E402
from xray_projector.compute.opencl.projector import Projector  # noqa: E402
from xray_projector.compute.rendering import render_on  # noqa: E402
from xray_projector.compute.sweeps import local as sweeps  # noqa: E402
from xray_projector.compute.sweeps.local import render_sweep  # noqa: E402

SCENE = Path(__file__).resolve().parent.parent / "sample_scenes" / "heart_phantom.json"

# Stage -> the functions whose cumulative times it sums, as pstats names them (file name ending,
# function name); a stage none of whose functions ran (the other EXR backend's) is left out.
STAGES = {
    "EXR encode + write (OpenEXR)": [("~", "<built-in method OpenEXR.write>")],
    "EXR encode (built-in codec)": [("exr_codec.py", "encode")],
    "check of the staged EXR": [("output.py", "_verify_exr")],
    "preview window sample": [("output.py", "add")],
    "EXR read back for previews": [("output.py", "read_exr")],
    "previewed images kept": [("local.py", "keep")],
    "PNG encode": [("output.py", "png_bytes")],
    "fsync": [("~", "<built-in method posix.fsync>")],
    "temporary file + rename": [("files.py", "_temp_path"), ("files.py", "commit_file")],
    # A sweep makes geometry.json's bytes on a writer thread while the devices render, outside write_sidecar.
    "geometry.json": [("local.py", "write_sidecar"), ("output.py", "sidecar_bytes")],
}


class StoredViews:
    """A stand-in device that hands over views rendered before: ``render_sweep`` then times
    the writing alone, through the same code as with a device."""

    device = "stored views"

    def __init__(self, arrays: dict):
        self.arrays = arrays

    def prepare(self, scene):
        return None

    def render(self, scene, views=None, outputs=("line_integral",), progress=None, prepared=None, **_):
        return {name: self.arrays[name][list(views)] for name in outputs}


def timed(runs: dict, repeats: int) -> tuple[dict, dict]:
    """Median wall and CPU (this process's) seconds of each ``run(folder)`` over ``repeats``,
    each into a fresh folder; the runs take turns, so that a shared host's drifting load
    slows them alike."""
    wall = {name: [] for name in runs}
    cpu = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            folder = Path(tempfile.mkdtemp(prefix="xray-bench-writing-"))
            try:
                started, cpu_started = time.perf_counter(), time.process_time()
                run(folder / "out")
                wall[name].append(time.perf_counter() - started)
                cpu[name].append(time.process_time() - cpu_started)
            finally:
                shutil.rmtree(folder, ignore_errors=True)
    return ({name: statistics.median(s) for name, s in wall.items()},
            {name: statistics.median(s) for name, s in cpu.items()})


def stage_ms(run, views: int) -> dict[str, float]:
    """ms per view of each of ``STAGES`` in one ``run(folder)`` on one writer thread, every
    thread profiled."""
    profiles = []

    def profile_this_thread(*_):
        profile = cProfile.Profile()
        profiles.append(profile)
        profile.enable()  # replaces this hook in the thread

    main = cProfile.Profile()
    folder = Path(tempfile.mkdtemp(prefix="xray-bench-writing-"))
    # Python 3.12+ profiles through sys.monitoring, one profiler for every thread at once (a
    # second one per thread is refused); older Pythons need one per thread.
    per_thread = sys.version_info < (3, 12)
    if per_thread:
        threading.setprofile(profile_this_thread)
    writer_threads, sweeps.WRITER_THREADS = sweeps.WRITER_THREADS, 1
    try:
        main.enable()
        run(folder / "out")
    finally:
        sweeps.WRITER_THREADS = writer_threads
        main.disable()
        if per_thread:
            threading.setprofile(None)
        for profile in profiles:
            profile.disable()
        shutil.rmtree(folder, ignore_errors=True)
    totals = pstats.Stats(main, *profiles).stats  # (file, line, name) -> (calls, ..., tottime, cumtime, callers)
    result = {}
    for stage, functions in STAGES.items():
        seconds = sum(entry[3] for (file, _, name), entry in totals.items()
                      if any(file.endswith(f) and name == n for f, n in functions))
        if seconds:
            result[stage] = 1e3 * seconds / views
    return result


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None)
    parser.add_argument("--views", type=int, default=360)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--label", default="", help="added to the result's name and rows (e.g. the code measured)")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = parser.parse_args(argv)

    load_before = load_average()
    scene = load_scene(SCENE)
    views = list(range(args.views))
    projector = Projector(device=args.device, batch_views=8)
    render_on(projector, scene, views[:8])  # warm-up: compile, allocate, tessellate once
    stored = StoredViews(render_sweep(scene, [projector], views=views))

    def render_only(_folder):
        render_sweep(scene, [projector], views=views)

    def write_only(folder):
        render_sweep(scene, [stored], out_dir=folder, views=views, return_arrays=False)

    def overlapped(folder):
        render_sweep(scene, [projector], out_dir=folder, views=views, return_arrays=False)

    def overlapped_no_preview(folder):  # the command line's --no-preview
        render_sweep(scene, [projector], out_dir=folder, views=views, return_arrays=False, previews=False)

    wall, cpu = timed({"render": render_only, "write": write_only, "overlapped": overlapped,
                       "overlapped_no_preview": overlapped_no_preview}, args.repeats)
    per_view = {name: seconds * 1e3 / len(views) for name, seconds in wall.items()}
    row = {"views": len(views), "repeats": args.repeats, "label": args.label, "exr_backend": exr_backend(),
           **{f"{k}_ms_per_view": v for k, v in per_view.items()},
           **{f"{k}_cpu_ms_per_view": seconds * 1e3 / len(views) for k, seconds in cpu.items()}}
    hidden = per_view["render"] + per_view["write"] - per_view["overlapped"]
    row["hidden_share"] = hidden / max(per_view["write"], 1e-9)
    row["write_stage_ms_per_view"] = stage_ms(write_only, len(views))
    print(f"{projector.device.name.strip()}: render {per_view['render']:.2f}, write {per_view['write']:.2f}, "
          f"overlapped {per_view['overlapped']:.2f} ms/view ({per_view['overlapped_no_preview']:.2f} without previews); "
          f"{100 * row['hidden_share']:.0f} % of the writing hidden")
    for stage, ms in row["write_stage_ms_per_view"].items():
        print(f"  {stage}: {ms:.2f} ms/view")
    record = {"benchmark": "writing", "scene": SCENE.name, "machine": machine_info(projector.device),
              "load_average_before": load_before, "load_average_after": load_average(), "results": [row]}
    name = f"writing-{slug(projector.device.name)}" + (f"-{slug(args.label)}" if args.label else "")
    print(f"wrote {write_result(args.out, name, record)}")


if __name__ == "__main__":
    main()
