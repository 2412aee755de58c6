"""Example 1 of docs/gradients.md: rigid 2D/3D registration from two projections.

    .venv/bin/python examples/registration_2d3d.py [--json OUT.json]

A mesh phantom (a soft-tissue box, a bone sphere of higher priority partly inside it and a
bone ellipsoid, rotated) is projected from two views 90 degrees apart; these are the
measured images. The same phantom, moved 10 mm and turned 10 degrees, is registered back
by minimising the squared difference of the line integrals over its pose (translation and
rotation vector about the phantom's centre) with L-BFGS, the gradient from
``gradients.vjp(..., wrt="pose")``. Forward and gradient both come from the float64
reference, so the loss and its gradient are one model. Prints the pose error before and
after, the iterations and the seconds per iteration.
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

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.gradients import move_rigidly, pose_center, pose_vjp, vjp  # noqa: E402
from xray_projector.compute.reference import reference_render  # noqa: E402
from xray_projector.compute.scene.model import FORMAT_NAME, FORMAT_VERSION  # noqa: E402
from xray_projector.compute.shapes import primitives  # noqa: E402

ROTATION_SCALE_MM = 50.0  # optimiser units: 1 unit of rotation = the arc of 1 mm at 50 mm


def phantom_scene(detector=(64, 64), pixel_mm=1.0) -> dict:
    box = primitives.box((-22.0, -15.0, -12.0), (18.0, 16.0, 14.0))
    ball = primitives.icosphere((10.0, 5.0, 4.0), 9.0, subdivisions=2)
    egg = primitives.ellipsoid((-9.0, -5.0, -3.0), (11.0, 6.0, 5.0), primitives.rotation_about((1, 1, 0), 35.0))
    objects = [("box", "soft", 0, box), ("ball", "bone", 2, ball), ("egg", "bone", 1, egg)]
    return {
        "format": FORMAT_NAME, "version": FORMAT_VERSION,
        "materials": {"soft": {"mu": 0.02}, "bone": {"mu": 0.05}},
        "objects": [{"name": name, "type": "mesh", "material": material, "priority": priority,
                     "vertices": np.asarray(mesh[0]).tolist(), "triangles": np.asarray(mesh[1]).tolist()}
                    for name, material, priority, mesh in objects],
        "geometry": {"type": "circular", "detector": list(detector), "pixel_size": [pixel_mm, pixel_mm],
                     "sid": 600.0, "sdd": 900.0, "views": 2, "arc": 90.0, "start_angle": 15.0},
    }


class Registration:
    """The phantom's objects moved together by one pose about the phantom's box centre c0."""

    def __init__(self, scene, measured):
        self.scene = scene
        self.measured = measured
        boxes = np.stack([obj.bounds() for obj in scene.objects])
        self.center = 0.5 * (boxes[:, 0].min(axis=0) + boxes[:, 1].max(axis=0))
        self.evaluations = 0

    def posed(self, pose) -> object:
        objects = [dataclasses.replace(obj, vertices=move_rigidly(obj.vertices, pose, self.center))
                   for obj in self.scene.objects]
        return dataclasses.replace(self.scene, objects=objects)

    def loss_and_gradient(self, x):
        pose = np.concatenate([x[:3], x[3:] / ROTATION_SCALE_MM])
        scene = self.posed(pose)
        residual = reference_render(scene)["line_integral"] - self.measured
        grads = vjp(scene, residual, wrt="pose", device="reference")
        grad = sum(pose_vjp(pose, grads[f"pose.{obj.name}"], self.center, pose_center(obj)) for obj in scene.objects)
        self.evaluations += 1
        return 0.5 * float(np.sum(residual**2)), np.concatenate([grad[:3], grad[3:] / ROTATION_SCALE_MM])


def pose_error(pose) -> tuple[float, float]:
    """(translation error mm, rotation error degrees) of a pose against the identity."""
    return float(np.linalg.norm(pose[:3])), float(np.degrees(np.linalg.norm(pose[3:])))


def run(start_mm=10.0, start_deg=10.0, seed=0) -> dict:
    scene = load_scene(phantom_scene())
    measured = reference_render(scene)["line_integral"]
    rng = np.random.default_rng(seed)
    shift = rng.normal(size=3)
    axis = rng.normal(size=3)
    start = np.concatenate([start_mm * shift / np.linalg.norm(shift),
                            np.radians(start_deg) * axis / np.linalg.norm(axis)])
    problem = Registration(scene, measured)
    began = time.perf_counter()
    found = minimize(problem.loss_and_gradient, np.concatenate([start[:3], start[3:] * ROTATION_SCALE_MM]),
                     jac=True, method="L-BFGS-B", options={"maxiter": 200, "gtol": 1e-12, "ftol": 1e-15})
    seconds = time.perf_counter() - began
    final = np.concatenate([found.x[:3], found.x[3:] / ROTATION_SCALE_MM])
    before, after = pose_error(start), pose_error(final)
    return {
        "start_error_mm": before[0], "start_error_deg": before[1],
        "final_error_mm": after[0], "final_error_deg": after[1],
        "iterations": int(found.nit), "evaluations": problem.evaluations,
        "seconds": seconds, "seconds_per_evaluation": seconds / problem.evaluations,
        "detector": [scene.geometry.width, scene.geometry.height],
        "triangles": int(sum(len(obj.triangles) for obj in scene.objects)),
        "message": str(found.message),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="also write the result here")
    args = parser.parse_args(argv)
    result = run()
    print(json.dumps(result, indent=2, default=str))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, default=str) + "\n", encoding="utf-8")
    return 0 if result["final_error_mm"] <= 0.05 and result["final_error_deg"] <= 0.05 else 1


if __name__ == "__main__":
    sys.exit(main())
