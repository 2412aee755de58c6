"""Issue 16's geometries and outputs: device ms per view and error against the float64 reference.

    python bench/trajectories.py [--device SPEC] [--repeats 5] [--out DIR]

* geometries: one static mesh phantom (three overlapping UV spheres of two materials, 27 072
  triangles, 256x192 pixels of 1 mm, SID 800 mm, SDD 1200 mm), 24 views each, on a circular sweep,
  a helix (pitch 0.5, two turns from z = -64 mm: every view sees the phantom) and ASTRA ``cone_vec`` views (the circular ones with each detector tilted 10 degrees
  out of plane and turned in it, and the source moved off the circle). Device ms per view: the
  kernels' durations from profiling events (``machine.kernel_ms``), median of single-view renders
  after a warm-up; error: max and RMS of the line integral against
  ``compute.reference.reference_view`` (float64, the same triangles) on two views.
* label layers: the circular sweep with ``outputs`` ``line_integral`` alone and with
  ``object_path_length`` and ``label`` (a second render of the scene with one material per object).
* motion blur: a NURBS ball (tolerance 0.05 mm) moving 20 mm across the field during each view's
  exposure, rendered with 1, 2, 4, 8 and 16 exposure samples: device ms per view and its growth
  per sample.

Every device ms sums all renders a view takes (label layers, sub-frames). Writes
bench/results/trajectories-<device>.json.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from machine import benchmark_arguments, kernel_ms, machine_info, slug, write_result  # noqa: E402
from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.geometry import circular_angles, circular_matrices  # noqa: E402
from xray_projector.compute.opencl.projector import Projector  # noqa: E402
from xray_projector.compute.reference import reference_view  # noqa: E402
from xray_projector.compute.rendering import render_on  # noqa: E402
from xray_projector.compute.scene.model import FORMAT_NAME, FORMAT_VERSION  # noqa: E402
from xray_projector.compute.shapes.nurbs.library import ELLIPSOID_SPEC, ellipsoid_net  # noqa: E402
from xray_projector.compute.shapes.primitives import uv_sphere  # noqa: E402
from xray_projector.compute.toolkit_geometry import cone_vec_rows  # noqa: E402

SID, SDD = 800.0, 1200.0
DETECTOR, PIXEL = (256, 192), (1.0, 1.0)
VIEWS = 24
BALLS = (("water", 0, (0.0, 0.0, 0.0), 60.0), ("bone", 1, (20.0, -10.0, 15.0), 25.0),
         ("bone", 1, (-30.0, 15.0, -20.0), 20.0))
MU = {"water": 0.02, "bone": 0.05}
SEGMENTS = (48, 96)
ERROR_VIEWS = (0, VIEWS // 2)
EXPOSURE_SAMPLES = (1, 2, 4, 8, 16)


class SummingProjector(Projector):
    """A projector that adds up the kernel ms of every render since ``reset``: label layers and
    the sub-frames of an exposure render the scene more than once per view."""

    def reset(self):
        self.total_ms = 0.0

    def render(self, *args, **kwargs):
        out = super().render(*args, **kwargs)
        self.total_ms += kernel_ms({stage: sum(ms) for stage, ms in self.stats.stage_ms.items()})
        return out


def scene_file(objects, geometry: dict) -> dict:
    return {"format": FORMAT_NAME, "version": FORMAT_VERSION,
            "materials": {name: {"mu": mu} for name, mu in MU.items()}, "objects": objects, "geometry": geometry}


def phantom_objects() -> list[dict]:
    objects = []
    for k, (material, priority, centre, radius) in enumerate(BALLS):
        vertices, triangles = uv_sphere(centre, radius, *SEGMENTS)
        objects.append({"name": f"ball{k}", "material": material, "priority": priority,
                        "vertices": vertices.tolist(), "triangles": triangles.tolist()})
    return objects


def base_geometry(kind: str, **fields) -> dict:
    return {"type": kind, "detector": list(DETECTOR), "pixel_size": list(PIXEL), **fields}


def tilted_cone_vec_rows() -> np.ndarray:
    """The circular sweep's ``cone_vec`` rows with each detector tilted 10 degrees about its u
    axis, turned by up to 5 degrees about its normal, and the source moved off the circle."""
    angles = circular_angles(VIEWS)
    rows = cone_vec_rows(circular_matrices(SID, SDD, DETECTOR, PIXEL, angles), DETECTOR, PIXEL)
    tilted = []
    for k, row in enumerate(rows):
        source, centre, u, v = row.reshape(4, 3)
        normal = np.cross(u, v) / np.linalg.norm(np.cross(u, v))
        u, v = rotate(u, normal, np.radians(5.0 * np.sin(k))), rotate(v, normal, np.radians(5.0 * np.sin(k)))
        v = rotate(v, u / np.linalg.norm(u), np.radians(10.0))
        source = source + np.array([0.0, 0.0, 30.0 * np.cos(k)])
        tilted.append(np.concatenate([source, centre, u, v]))
    return np.array(tilted)


def rotate(vector, axis, angle) -> np.ndarray:
    """Rodrigues' rotation of ``vector`` about the unit ``axis``."""
    return (vector * np.cos(angle) + np.cross(axis, vector) * np.sin(angle)
            + axis * (axis @ vector) * (1.0 - np.cos(angle)))


def geometries() -> dict:
    circular = dict(sid=SID, sdd=SDD, views=VIEWS)
    return {"circular": base_geometry("circular", **circular),
            "helical": base_geometry("helical", **circular, arc=720.0, pitch=0.5, start_z=-64.0),
            "cone_vec": base_geometry("cone_vec", vectors=tilted_cone_vec_rows().tolist())}


def per_view_ms(projector: SummingProjector, scene, outputs, repeats: int) -> tuple[float, float]:
    """Median device ms and wall ms of single-view renders (one warm-up)."""
    device, wall = [], []
    for r in range(repeats + 1):
        projector.reset()
        began = time.perf_counter()
        render_on(projector, scene, views=[(r * 7) % scene.geometry.views], outputs=outputs)
        if r:
            wall.append((time.perf_counter() - began) * 1e3)
            device.append(projector.total_ms)
    return statistics.median(device), statistics.median(wall)


def reference_error(projector, scene) -> dict:
    differences = []
    for view in ERROR_VIEWS:
        ours = render_on(projector, scene, views=[view])["line_integral"][0]
        truth = reference_view(scene, view)
        assert truth["unpaired"] == 0
        differences.append(ours - truth["line_integral"])
    differences = np.stack(differences)
    return {"line_integral_max_error": float(np.abs(differences).max()),
            "line_integral_rms_error": float(np.sqrt(np.mean(differences**2)))}


def geometry_rows(projector, repeats: int) -> list[dict]:
    rows, objects = [], phantom_objects()
    for name, geometry in geometries().items():
        scene = load_scene(scene_file(objects, geometry))
        device_ms, wall_ms = per_view_ms(projector, scene, ("line_integral",), repeats)
        rows.append({"geometry": name, "device_ms_per_view": device_ms, "wall_ms_per_view": wall_ms,
                     **reference_error(projector, scene)})
        print(f"{name:10} device {device_ms:8.2f} ms/view  wall {wall_ms:8.1f} ms  "
              f"max error {rows[-1]['line_integral_max_error']:.2e}", flush=True)
    return rows


def label_rows(projector, repeats: int) -> list[dict]:
    scene = load_scene(scene_file(phantom_objects(), geometries()["circular"]))
    rows = []
    for outputs in (("line_integral",), ("line_integral", "object_path_length", "label")):
        device_ms, wall_ms = per_view_ms(projector, scene, outputs, repeats)
        rows.append({"outputs": list(outputs), "device_ms_per_view": device_ms, "wall_ms_per_view": wall_ms})
        print(f"{'+'.join(outputs):40} device {device_ms:8.2f} ms/view  wall {wall_ms:8.1f} ms", flush=True)
    return rows


def moving_ball(samples: int) -> dict:
    """A NURBS ball crossing the field at 40 mm per unit of scene time, exposed for 0.5 units."""
    key_times = list(np.linspace(-1.0, 1.0, 9))
    nets = [ellipsoid_net((40.0 * t, 0.0, 5.0), (30.0,) * 3) for t in key_times]
    ball = {"name": "ball", "type": "nurbs_surface", "material": "water", "control_points": [n.tolist() for n in nets],
            "times": key_times, "tolerance_mm": 0.05, **ELLIPSOID_SPEC}
    geometry = base_geometry("circular", sid=SID, sdd=SDD, views=VIEWS, times=[0.1] * VIEWS, exposure_time=0.5,
                             exposure_samples=samples)
    return scene_file([ball], geometry)


def motion_blur_rows(projector, repeats: int) -> list[dict]:
    rows = []
    for samples in EXPOSURE_SAMPLES:
        device_ms, wall_ms = per_view_ms(projector, load_scene(moving_ball(samples)), ("line_integral",), repeats)
        rows.append({"exposure_samples": samples, "device_ms_per_view": device_ms, "wall_ms_per_view": wall_ms})
        print(f"{samples:3d} exposure samples  device {device_ms:8.2f} ms/view  wall {wall_ms:8.1f} ms", flush=True)
    slope = np.polyfit([r["exposure_samples"] for r in rows], [r["device_ms_per_view"] for r in rows], 1)[0]
    for row in rows:
        row["device_ms_per_sample_fit"] = float(slope)
    return rows


def main(argv=None) -> int:
    args = benchmark_arguments(__doc__, "trajectories", argv)
    projector = SummingProjector(device=args.device, profile=True, batch_views=1)
    projector.reset()
    record = {"benchmark": "trajectories", "machine": machine_info(projector.device),
              "phantom": f"{len(BALLS)} UV spheres {SEGMENTS}, {DETECTOR[0]}x{DETECTOR[1]} px of {PIXEL[0]} mm",
              "geometries": geometry_rows(projector, args.repeats),
              "label_layers": label_rows(projector, args.repeats),
              "motion_blur": motion_blur_rows(projector, args.repeats)}
    path = write_result(args.out, f"trajectories-{slug(projector.device.name)}", record)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
