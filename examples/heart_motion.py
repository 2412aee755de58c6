"""Example 3 of docs/gradients.md: the heart phantom's beat amplitude and phase from a sweep.

    .venv/bin/python examples/heart_motion.py [--device SPEC] [--json OUT.json]

The beat of sample_scenes/heart_phantom.json (23 NURBS surfaces, keyed over a cyclic
period of 1 s) is scaled and shifted: every surface's keyed nets become
``M + a (K_k - M)`` (M the mean of its keys, ``a`` the amplitude) and every view is seen
at its time plus ``phase``. A sweep of 24 views over 360 degrees, one every 1/24 of the
period (160x120 pixels of 3 mm), rendered with ``a = 1, phase = 0`` is the measurement.
From ``a = 0.7, phase = 0.08 s``, L-BFGS fits both to the squared difference of the line
integrals (the phase bounded to half a period either way): ``d/da`` is the control-point
gradient of ``gradients.vjp`` against ``K_k - M``, ``d/dphase`` the sum of its per-view
time gradients. Forward (``render``) and gradient run on the OpenCL device.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from xray_projector.compute import load_scene, render  # noqa: E402
from xray_projector.compute.gradients import vjp  # noqa: E402
from xray_projector.compute.shapes.nurbs.surface import NurbsObject  # noqa: E402

HEART = ROOT / "sample_scenes" / "heart_phantom.json"
VIEWS = 24


def sweep_scene():
    data = json.loads(HEART.read_text(encoding="utf-8"))
    data["geometry"].update(detector=[160, 120], pixel_size=[3.0, 3.0], views=VIEWS,
                            times=[k / VIEWS for k in range(VIEWS)])
    return load_scene(data, base_dir=HEART.parent)


class BeatFit:
    """The scene as a function of (amplitude, phase)."""

    def __init__(self, scene, measured, device):
        self.scene = scene
        self.measured = measured
        self.device = device
        self.beats = {obj.name: obj.surface.keyed - obj.surface.keyed.mean(axis=0)
                      for obj in scene.objects if isinstance(obj, NurbsObject) and not obj.is_static}
        self.evaluations = 0

    def scene_at(self, amplitude: float, phase: float):
        objects = [obj.with_control_points(obj.surface.keyed + (amplitude - 1.0) * self.beats[obj.name])
                   if obj.name in self.beats else obj for obj in self.scene.objects]
        geometry = dataclasses.replace(self.scene.geometry, times=np.asarray(self.scene.geometry.times) + phase)
        return dataclasses.replace(self.scene, objects=objects, geometry=geometry)

    def loss_and_gradient(self, x):
        scene = self.scene_at(*x)
        residual = render(scene, device=self.device)["line_integral"].astype(np.float64) - self.measured
        grads = vjp(scene, residual, wrt=("control_points", "time"), device=self.device)
        by_amplitude = sum(float(np.sum(grads[f"control_points.{name}"] * beat)) for name, beat in self.beats.items())
        self.evaluations += 1
        return 0.5 * float(np.sum(residual**2)), np.array([by_amplitude, float(np.sum(grads["time"]))])


def run(device=None) -> dict:
    scene = sweep_scene()
    measured = render(scene, device=device)["line_integral"].astype(np.float64)
    fit = BeatFit(scene, measured, device)
    start = np.array([0.7, 0.08])
    began = time.perf_counter()
    # the phase within half a period either way: the beat is periodic, so phase and phase - 1 s look alike
    found = minimize(fit.loss_and_gradient, start, jac=True, method="L-BFGS-B", bounds=[(0.3, 2.0), (-0.5, 0.5)],
                     options={"maxiter": 100, "gtol": 1e-10, "ftol": 1e-14})
    seconds = time.perf_counter() - began
    return {
        "views": VIEWS, "detector": [160, 120], "moving_surfaces": len(fit.beats),
        "start_amplitude": float(start[0]), "start_phase_s": float(start[1]),
        "final_amplitude": float(found.x[0]), "final_phase_s": float(found.x[1]),
        "amplitude_error": float(abs(found.x[0] - 1.0)), "phase_error_s": float(abs(found.x[1])),
        "iterations": int(found.nit), "evaluations": fit.evaluations, "seconds": seconds,
        "message": str(found.message),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", help="an OpenCL device spec (as for render's device=)")
    parser.add_argument("--json", type=Path, help="also write the result here")
    args = parser.parse_args(argv)
    result = run(args.device)
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
