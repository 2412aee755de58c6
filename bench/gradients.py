"""Gradient benchmark: the VJP of a heart-phantom view against its forward, and a
registration iteration (docs/gradients.md).

    python bench/gradients.py [--device SPEC] [--repeats 5] [--views 1] [--out FILE]

* forward: ``Projector.render`` of one view of sample_scenes/heart_phantom.json (23
  time-variant NURBS surfaces, 640x480), device ms from OpenCL profiling events (the
  project, rasterize, resolve and tessellate stages) and wall ms;
* VJP: ``GradientProjector.backward_view`` of the same view with the line integral's
  sensitivities (a random cotangent times mu), device ms of every stage including the
  backward kernel, and the wall ms of ``gradients.vjp(wrt=("control_points", "pose",
  "mu"))``, which adds the host's per-vertex sums and the chain to control points and
  poses;
* registration iteration: the forward (``render``) and ``vjp(wrt="pose")`` of
  examples/registration_2d3d.py's phantom, 2 views of 64x64, wall ms.

Medians after one warm-up. Writes bench/results/gradients-<device>.json.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "examples"))

from machine import benchmark_arguments, machine_info, slug, write_result  # noqa: E402
from xray_projector.compute import load_scene, render  # noqa: E402
from xray_projector.compute.gradients import vjp  # noqa: E402
from xray_projector.compute.opencl.projector import GradientProjector, Projector  # noqa: E402

HEART = ROOT / "sample_scenes" / "heart_phantom.json"
DEVICE_STAGES = ("tessellate", "project", "rasterize", "resolve", "gradient")


def _device_ms(projector) -> float:
    return sum(sum(values) for stage, values in projector.stats.stage_ms.items() if stage in DEVICE_STAGES)


def _median_ms(run, repeats: int) -> float:
    run()
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        run()
        times.append((time.perf_counter() - began) * 1e3)
    return statistics.median(times)


def heart_view(device, repeats: int, view: int = 0) -> dict:
    scene = load_scene(HEART)
    forward = Projector(device=device, profile=True, batch_views=1)
    backward = GradientProjector(device=device, profile=True, batch_views=1)
    prepared_forward, prepared_backward = forward.prepare(scene), backward.prepare(scene)
    cotangent = np.random.default_rng(0).normal(size=(1, scene.geometry.height, scene.geometry.width))
    names = prepared_backward.materials
    mu = np.array([scene.materials[name].mu for name in names])

    def line_sensitivity(_rendered):
        return mu[:, None, None] * cotangent[0][None]

    forward_device, backward_device = [], []

    def run_forward():
        forward.render(scene, views=[view], prepared=prepared_forward)
        forward_device.append(_device_ms(forward))

    def run_backward():
        backward.backward_view(scene, view, line_sensitivity, prepared_backward)
        backward_device.append(_device_ms(backward))

    forward_wall = _median_ms(run_forward, repeats)
    backward_wall = _median_ms(run_backward, repeats)
    vjp_wall = _median_ms(lambda: vjp(scene, cotangent, wrt=("control_points", "pose", "mu"), views=[view],
                                      device=device), repeats)
    result = {
        "scene": f"{HEART.name}, view {view}, {scene.geometry.width}x{scene.geometry.height}",
        "fragments": backward.stats.views[0].fragments,
        "forward_device_ms": statistics.median(forward_device[1:]),
        "forward_wall_ms": forward_wall,
        "backward_view_device_ms": statistics.median(backward_device[1:]),
        "backward_view_wall_ms": backward_wall,
        "vjp_wall_ms": vjp_wall,
    }
    result["device_ratio"] = result["backward_view_device_ms"] / result["forward_device_ms"]
    result["wall_ratio"] = result["vjp_wall_ms"] / result["forward_wall_ms"]
    return result


def registration_iteration(device, repeats: int) -> dict:
    from registration_2d3d import phantom_scene

    scene = load_scene(phantom_scene())
    measured = render(scene, device=device)["line_integral"]

    def iteration():
        residual = render(scene, device=device)["line_integral"] - measured + 1e-3
        vjp(scene, residual, wrt="pose", device=device)

    return {"scene": "examples/registration_2d3d.py phantom, 2 views of 64x64",
            "forward_plus_vjp_wall_ms": _median_ms(iteration, repeats)}


def main(argv=None) -> int:
    args = benchmark_arguments(__doc__, "gradients", argv)
    from xray_projector.compute.opencl.device import choose_device

    device = choose_device(args.device)
    result = {
        "machine": machine_info(device),
        "method": "medians after one warm-up; device ms from OpenCL profiling events",
        "heart_view": heart_view(device, args.repeats),
        "registration_iteration": registration_iteration(device, args.repeats),
    }
    print(json.dumps(result, indent=1))
    print(f"wrote {write_result(args.out, f'gradients-{slug(device.name)}', result)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
