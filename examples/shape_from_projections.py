"""Example 2 of docs/gradients.md: NURBS control points from 8 projections.

    .venv/bin/python examples/shape_from_projections.py [--iterations 200] [--json OUT.json]

The truth is an exact (rational) NURBS ellipsoid with a few control points pushed
outwards or inwards (a bump, a dent, a bulge), projected from 8 views over 180 degrees.
Starting from the undeformed ellipsoid, the positions of every control point off the two
poles (the pole rows stay where they are: each pole is one point shared by its row) are
fitted by L-BFGS to the squared difference of the line integrals, with the gradient from
``gradients.vjp(..., wrt="control_points")``. Forward and gradient both come from the
float64 reference (one model); the tessellation keeps the starting surface's grid and
triangles (``NurbsObject.with_control_points``). Prints the control-point errors
against the truth before and after.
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
from xray_projector.compute.gradients import vjp  # noqa: E402
from xray_projector.compute.reference import reference_render  # noqa: E402
from xray_projector.compute.scene.model import FORMAT_NAME, FORMAT_VERSION  # noqa: E402
from xray_projector.compute.shapes.nurbs.library import ellipsoid_net  # noqa: E402

# (u index, v index, outward push in mm): a bump, a dent and a bulge, all off the poles
DEFORMATION = ((1, 1, 4.0), (4, 2, -3.0), (6, 3, 2.5))


def ellipsoid_scene(net, detector=(64, 64), pixel_mm=1.0) -> dict:
    return {
        "format": FORMAT_NAME, "version": FORMAT_VERSION,
        "materials": {"tissue": {"mu": 0.02}},
        "objects": [{"name": "organ", "type": "nurbs_surface", "material": "tissue",
                     "control_points": np.asarray(net).tolist(), "order": [3, 3],
                     "knot_mode": ["bezier", "endpoint+bezier"], "cyclic": [True, False], "grid": [32, 17]}],
        "geometry": {"type": "circular", "detector": list(detector), "pixel_size": [pixel_mm, pixel_mm],
                     "sid": 600.0, "sdd": 900.0, "views": 8, "arc": 180.0},
    }


def deformed(net: np.ndarray) -> np.ndarray:
    out = net.copy()
    center = net[..., :3].reshape(-1, 3).mean(axis=0)
    for i, j, push in DEFORMATION:
        outward = net[i, j, :3] - center
        out[i, j, :3] += push * outward / np.linalg.norm(outward)
    return out


class ShapeFit:
    """The free control points (all but the pole rows) as one parameter vector."""

    def __init__(self, scene, measured):
        self.scene = scene
        self.progress = None  # called with (evaluation, loss, x) after each evaluation
        self.measured = measured
        self.start = scene.objects[0]
        self.keyed = self.start.surface.keyed.copy()
        self.free = np.zeros(self.keyed.shape[:3], dtype=bool)
        self.free[:, :, 1:-1] = True  # v rows 0 and 4 are the poles
        self.evaluations = 0

    def keyed_from(self, x) -> np.ndarray:
        keyed = self.keyed.copy()
        keyed[..., :3][self.free] = x.reshape(-1, 3)
        return keyed

    def loss_and_gradient(self, x):
        scene = dataclasses.replace(self.scene, objects=[self.start.with_control_points(self.keyed_from(x))])
        residual = reference_render(scene)["line_integral"] - self.measured
        grad = vjp(scene, residual, wrt="control_points", device="reference")["control_points.organ"]
        self.evaluations += 1
        loss = 0.5 * float(np.sum(residual**2))
        if self.progress is not None:
            self.progress(self.evaluations, loss, x)
        return loss, grad[..., :3][self.free].ravel()


def run(iterations=200) -> dict:
    base = ellipsoid_net((0.0, 0.0, 0.0), (18.0, 13.0, 10.0))
    truth_net = deformed(base)
    measured = reference_render(load_scene(ellipsoid_scene(truth_net)))["line_integral"]
    fit = ShapeFit(load_scene(ellipsoid_scene(base)), measured)
    truth = truth_net[None][..., :3][fit.free]
    error = lambda x: np.linalg.norm(x.reshape(-1, 3) - truth, axis=1)

    def progress(evaluation, loss, x):
        if evaluation % 10 == 0:
            print(f"evaluation {evaluation}: loss {loss:.3e}, control-point rms error {np.sqrt(np.mean(error(x)**2)):.4f} mm",
                  file=sys.stderr, flush=True)

    fit.progress = progress
    x0 = fit.keyed[..., :3][fit.free].ravel()
    began = time.perf_counter()
    found = minimize(fit.loss_and_gradient, x0, jac=True, method="L-BFGS-B",
                     options={"maxiter": iterations, "gtol": 1e-12, "ftol": 1e-15})
    seconds = time.perf_counter() - began
    before, after = error(x0), error(found.x)
    return {
        "control_points_fitted": int(fit.free.sum()), "views": 8, "detector": [64, 64],
        "start_rms_error_mm": float(np.sqrt(np.mean(before**2))), "start_max_error_mm": float(before.max()),
        "final_rms_error_mm": float(np.sqrt(np.mean(after**2))), "final_max_error_mm": float(after.max()),
        "final_loss": float(found.fun), "iterations": int(found.nit), "evaluations": fit.evaluations,
        "seconds": seconds, "message": str(found.message),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=200, help="L-BFGS iterations at most")
    parser.add_argument("--json", type=Path, help="also write the result here")
    args = parser.parse_args(argv)
    result = run(args.iterations)
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
