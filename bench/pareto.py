"""Run time against error for the beating heart sweep (issue 6), with its Pareto front.

    python bench/pareto.py [--device SPEC] [--views N] [--repeats N] [--error-views N]
                           [--workers N] [--quick] [--replot RESULT.json]

The heart phantom of bench/projection.py (sample_scenes/heart_phantom.json,
360 views of 640x480, every view at its own time of the heartbeat) over every
combination of

* sampling: fixed grids 20x20 .. 100x100 and automatic grids from chord
  tolerances of 0.5 / 0.2 / 0.1 / 0.05 pixel at the isocentre;
* buffering strategy: "global" and "local";
* tessellation: "host" (float64 on the host, uploaded) and "device" (the
  float32 batch tessellation kernels, variant (a)), where the device runs them;
* rays per pixel: 1 and 2 (2x2 rays per pixel, intensities averaged).

Time per view, both by ``bench/projection.py``'s ``measure``: device ms is the
sum of the view's kernel events, median of ``--repeats`` single-view renders
after warm-up (host tessellation and the host's 2x2 averaging are not in it);
wall ms is a ``--views``-view sweep through the Python API divided by its views.
The front is taken on wall ms, the only one of the two that counts everything.

Error: the line integral of ``--error-views`` evenly spaced views of the
sweep against the float64 reference ray caster (compute/reference.py) on the
tessellation bench/projection.py uses as truth (chord tolerance 0.005 mm),
cast with the same rays per pixel and averaged the same way; max and RMS over
every pixel of those views. Reference views are cached in bench/results/.cache/.

Writes bench/results/pareto-<device>.json and docs/figures/pareto-<device>.png.
Defaults: a CPU device gets a short sweep (4 views, 3 repeats, 4 error views);
a GPU the full 360 views, 20 repeats and 8 error views. On 2 CPU cores the
default run takes about 6 minutes (40 s of it the reference, cached for the next
run); ``--quick`` (3 samplings, fewer views) about one. ``--replot`` takes the
fronts anew and draws the figure from a result file, measuring nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine_info, slug, write_result  # noqa: E402
from projection import SCENE, TRUTH_TOLERANCE_MM, measure, sampled_scene, sampling_configs  # noqa: E402
from reconstruction import CACHE_DIR, reference_projections  # noqa: E402

from xray_projector.compute.opencl.device import choose_device  # noqa: E402
from xray_projector.compute.shapes.nurbs.grid import isocenter_pixel_mm  # noqa: E402
from xray_projector.compute.opencl.projector import STRATEGIES, Projector  # noqa: E402
from xray_projector.compute.rendering import render_on  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
FIGURES = ROOT / "docs" / "figures"
GRIDS = (20, 35, 50, 70, 100)
FRACTIONS = (0.5, 0.2, 0.1, 0.05)  # chord tolerance in pixels at the isocentre
QUICK_GRIDS, QUICK_FRACTIONS = (20, 100), (0.1,)
TESSELLATIONS = ("device", "host")  # device first: what a GPU run keeps when its time runs out
RAYS_PER_PIXEL = (1, 2)
# Errors this close count as equal on the front: host float64 and device float32
# vertices of one grid differ in the third digit, which says nothing about the sampling.
ERROR_RTOL = 0.01
# (views, repeats, error views) when not given: a 2-core CPU must finish in minutes
CPU_DEFAULTS, GPU_DEFAULTS, QUICK_DEFAULTS = (4, 3, 4), (360, 20, 8), (2, 1, 1)


class ReferenceStandIn:
    """Takes a Projector's place in ``render_on`` so that the float64 reference
    goes through exactly the projector's n x n ray averaging."""

    def __init__(self, workers: int):
        self.workers = workers

    def prepare(self, scene):
        return None  # nothing is shared between the reference's calls

    def render(self, scene, views=None, outputs=("line_integral",), progress=None, prepared=None):
        size = f"{scene.geometry.width}x{scene.geometry.height}"
        ref = reference_projections(scene, views, self.workers, CACHE_DIR, label=f"reference {size}")
        if ref["unpaired"].any():
            raise RuntimeError(f"reference: unpaired rays in views {np.flatnonzero(ref['unpaired'])}; truth unusable")
        line = ref["line_integral"]
        return {"line_integral": line, "intensity": scene.i0 * np.exp(-np.asarray(line, dtype=np.float64))}


def error_views(total: int, count: int) -> list[int]:
    return [int(v) for v in np.linspace(0, total, count, endpoint=False)]


def truth_line_integrals(views, workers) -> dict[int, np.ndarray]:
    """Reference line integrals of ``views`` per rays-per-pixel setting."""
    scene = sampled_scene(tolerance_mm=TRUTH_TOLERANCE_MM)
    stand_in = ReferenceStandIn(workers)
    return {n: render_on(stand_in, replace(scene, rays_per_pixel=n), views)["line_integral"] for n in RAYS_PER_PIXEL}


def error_stats(line, truth) -> dict:
    diff = line.astype(np.float64) - truth
    return {"line_integral_max_error": float(np.max(np.abs(diff))),
            "line_integral_rms_error": float(np.sqrt(np.mean(diff**2)))}


def make_projectors(device, batch_views, probe) -> tuple[dict, dict]:
    """Projectors by (strategy, tessellation), each tried on ``probe``, and why a variant was left out."""
    projectors, skipped = {}, {}
    for tessellation in TESSELLATIONS:
        for strategy in STRATEGIES:
            try:
                p = Projector(device=device, strategy=strategy, profile=True, batch_views=batch_views,
                              device_tessellation=tessellation == "device")
                p.render(probe, views=[0])
                projectors[strategy, tessellation] = p
            except Exception as exc:  # a device without what a variant needs (e.g. doubles) skips it
                skipped[f"{strategy}/{tessellation}"] = f"{type(exc).__name__}: {exc}"
    return projectors, skipped


def config_label(sampling: str, strategy: str, tessellation: str, rays: int) -> str:
    return f"{sampling}, {strategy}, {tessellation} tess., {rays} ray{'s' if rays > 1 else ''}/px"


def measure_config(projector, scene, settings, views, truth) -> dict:
    line = render_on(projector, scene, views)["line_integral"]
    unpaired = projector.stats.unpaired_pixels
    device_ms, stage_ms, wall_ms = measure(projector, scene, settings["repeats"], settings["views"])
    return {"device_ms_per_view": device_ms, "stage_ms": stage_ms, "wall_ms_per_view": wall_ms,
            "unpaired_pixels": unpaired, **error_stats(line, truth)}


def measure_configs(samplings, projectors, settings, views, truth, save, seconds=None) -> list[dict]:
    """Every configuration, ``save(rows, left)`` after each one (a run cut short keeps what it
    measured); with ``seconds``, no configuration starts after that many seconds."""
    rows, left = [], []
    started = time.monotonic()
    for sampling_label, sampling in samplings:
        base = sampled_scene(**sampling)
        triangles = sum(o.triangle_count for o in base.objects)
        for rays in RAYS_PER_PIXEL:
            scene = replace(base, rays_per_pixel=rays)
            for (strategy, tessellation), projector in projectors.items():
                if seconds is not None and time.monotonic() - started > seconds:
                    left.append(config_label(sampling_label, strategy, tessellation, rays))
                    continue
                row = {"id": len(rows) + 1, "label": config_label(sampling_label, strategy, tessellation, rays),
                       "sampling": sampling_label, **sampling, "triangles": triangles, "strategy": strategy,
                       "tessellation": tessellation, "rays_per_pixel": rays}
                row.update(measure_config(projector, scene, settings, views, truth[rays]))
                rows.append(row)
                print(f"{row['id']:3d} {row['label']:55} device {row['device_ms_per_view']:8.2f} ms  "
                      f"wall {row['wall_ms_per_view']:8.2f} ms/view  max {row['line_integral_max_error']:.2e}  "
                      f"rms {row['line_integral_rms_error']:.2e}", flush=True)
                save(rows, left)
    save(rows, left)
    return rows


def pareto_front(points) -> list[bool]:
    """Per (time, error) point: True unless another is no worse in both and better in one
    (errors within ERROR_RTOL of each other being equal)."""
    def dominates(a, b):
        no_worse = a[0] <= b[0] and a[1] <= b[1] * (1 + ERROR_RTOL)
        return no_worse and (a[0] < b[0] or a[1] < b[1] * (1 - ERROR_RTOL))

    return [not any(dominates(q, p) for q in points) for p in points]


def mark_fronts(record) -> None:
    rows = record["results"]
    record["front_error_rtol"] = ERROR_RTOL
    for metric in ("max", "rms"):
        points = [(r["wall_ms_per_view"], r[f"line_integral_{metric}_error"]) for r in rows]
        for row, on in zip(rows, pareto_front(points)):
            row[f"front_{metric}"] = on


def is_gpu(device) -> bool:
    import pyopencl as cl

    return bool(device.type & cl.device_type.GPU)


def run_settings(args, device) -> dict:
    defaults = QUICK_DEFAULTS if args.quick else GPU_DEFAULTS if is_gpu(device) else CPU_DEFAULTS
    given = (args.views, args.repeats, args.error_views)
    views, repeats, errors = (d if g is None else g for g, d in zip(given, defaults))
    return {"views": views, "repeats": repeats, "error_views": errors, "quick": args.quick,
            "workers": args.workers or os.cpu_count() or 1, "batch_views": args.batch_views}


def measure_all(args) -> dict:
    device = choose_device(args.device)
    settings = run_settings(args, device)
    load_before = os.getloadavg()
    probe = sampled_scene(grid=20)
    views = error_views(probe.geometry.views, settings["error_views"])
    truth = truth_line_integrals(views, settings["workers"])
    pixel_mm = isocenter_pixel_mm(probe.geometry)
    samplings = sampling_configs(*((QUICK_GRIDS, QUICK_FRACTIONS) if args.quick else (GRIDS, FRACTIONS)), pixel_mm)
    projectors, skipped = make_projectors(device, settings["batch_views"], probe)
    record = {
        "benchmark": "pareto", "scene": SCENE.name, "machine": machine_info(device), "device_is_gpu": is_gpu(device),
        "settings": settings, "error_views": views, "truth_tolerance_mm": TRUTH_TOLERANCE_MM,
        "pixel_at_isocenter_mm": pixel_mm,
        # how far apart the two detector models are, against the errors within each
        "rays_per_pixel_model_difference": error_stats(truth[2], truth[1]), "skipped_variants": skipped,
        "figure": f"pareto-{slug(device.name)}.png", "note": args.note,
    }

    def save(rows, left):
        record.update(results=rows, not_measured=left, load_average_before_after=[list(load_before),
                                                                                  list(os.getloadavg())])
        mark_fronts(record)
        write_result(args.out, Path(record["figure"]).stem, record)

    measure_configs(samplings, projectors, settings, views, truth, save, args.seconds)
    return record


# --------------------------------------------------------------------------- figure

MARKERS = {("global", "host"): "o", ("local", "host"): "s", ("global", "device"): "^", ("local", "device"): "D"}


def plot(record: dict, folder: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    rows = record["results"]
    samplings = list(dict.fromkeys(r["sampling"] for r in rows))
    # tab10 without its grey, which the legend uses for marker shapes
    colours = dict(zip(samplings, [c for k, c in enumerate(plt.get_cmap("tab10").colors) if k != 7]))
    fig, axes = plt.subplots(1, 2, figsize=(15, 7), sharex=True, constrained_layout=True)
    for ax, metric, name in zip(axes, ("max", "rms"), ("max", "RMS")):
        plot_panel(ax, rows, metric, colours)
        ax.set_title(f"{name} line-integral error vs float64 reference")
        ax.set_ylabel(f"{name} |error| of the line integral")
    handles = [Line2D([], [], ls="", marker="o", color=c, label=s) for s, c in colours.items()]
    handles += [Line2D([], [], ls="", marker=m, color="grey", label=f"{s}, {t} tess.") for (s, t), m in MARKERS.items()]
    handles += [Line2D([], [], ls="", marker="o", color="grey", label="1 ray/px (filled)"),
                Line2D([], [], ls="", marker="o", mfc="none", color="grey", label="2x2 rays/px (hollow)"),
                Line2D([], [], color="black", lw=1.2, drawstyle="steps-post", label="Pareto front (ringed)")]
    fig.legend(handles=handles, loc="outside right center", fontsize=8)
    settings = record["settings"]
    fig.suptitle(f"Heart phantom sweep on {record['machine'].get('device', '?')}: wall ms/view over a "
                 f"{settings['views']}-view sweep; errors on views {record['error_views']}; numbers are the "
                 f"table's ids" + ("" if record["device_is_gpu"] else "\nCPU device shared with other jobs: timings are noisy"),
                 fontsize=10)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / record["figure"]
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_panel(ax, rows, metric, colours) -> None:
    from matplotlib.ticker import FuncFormatter, LogLocator

    key = f"line_integral_{metric}_error"
    points = [(r["wall_ms_per_view"], r[key]) for r in rows]
    for r, (x, y) in zip(rows, points):
        colour = colours[r["sampling"]]
        ax.plot(x, y, ls="", marker=MARKERS[r["strategy"], r["tessellation"]], ms=7,
                color=colour, mfc=colour if r["rays_per_pixel"] == 1 else "none")
    for (x, y), ids in label_groups(points, [r["id"] for r in rows]):
        ax.annotate(",".join(map(str, ids)), (x, y), xytext=(4, 4), textcoords="offset points", fontsize=7)
    front = sorted(p for r, p in zip(rows, points) if r[f"front_{metric}"])
    ax.plot(*zip(*front), color="black", lw=1.2, drawstyle="steps-post")
    ax.plot(*zip(*front), ls="", marker="o", ms=13, mfc="none", mec="black")
    ax.set_xscale("log")
    ax.set_yscale("log")
    # plain numbers at 1, 2, 3, 5: the axes span a decade or two, where 4x10^1 reads badly
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_minor_locator(LogLocator(subs=(2, 3, 5)))
        axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        axis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.set_xlabel("wall ms per view (sweep, log)")
    ax.grid(True, which="both", alpha=0.3)


def label_groups(points, ids, radius=(0.06, 0.015)):
    """Points closer than ``radius`` decades (x, y) share one label, so ids do not overprint."""
    groups = []
    for (x, y), i in sorted(zip(points, ids)):
        near = next((g for g in groups if abs(np.log10(x / g[0][0])) < radius[0]
                     and abs(np.log10(y / g[0][1])) < radius[1]), None)
        if near is None:
            groups.append(((x, y), [i]))
        else:
            near[1].append(i)
    return [(xy, sorted(members)) for xy, members in groups]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None)
    parser.add_argument("--views", type=int, default=None, help="sweep length for wall ms/view")
    parser.add_argument("--repeats", type=int, default=None, help="single-view renders for device ms (median)")
    parser.add_argument("--error-views", type=int, default=None, help="evenly spaced views the errors are taken on")
    parser.add_argument("--workers", type=int, default=None, help="processes for the reference (default: all cores)")
    parser.add_argument("--batch-views", type=int, default=32)
    parser.add_argument("--quick", action="store_true", help="fewer configurations and views")
    parser.add_argument("--seconds", type=float, default=None,
                        help="start no configuration after this many seconds (the rest are listed as not measured)")
    parser.add_argument("--note", default="", help="recorded with the result and printed under its table")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    parser.add_argument("--figure-dir", default=str(FIGURES))
    parser.add_argument("--replot", default=None, help="measure nothing: take the fronts anew and draw the figure "
                        "of this result file (rewritten with the fronts)")
    args = parser.parse_args(argv)

    if args.replot:
        result = Path(args.replot)
        record, out = json.loads(result.read_text()), result.parent
    else:
        record, out = measure_all(args), args.out
    mark_fronts(record)
    print(f"wrote {write_result(out, Path(record['figure']).stem, record)}")
    try:
        print(f"wrote {plot(record, Path(args.figure_dir))}")
    except ImportError:  # a bare GPU machine: draw it later where matplotlib is installed
        print("matplotlib is not installed here: no figure; draw it with bench/pareto.py --replot on the result file")


if __name__ == "__main__":
    main()
