"""The absorption stage: path lengths to noisy detector images, beside the projection.

    python bench/absorption.py [--device SPEC] [--views 16]

The heart phantom (sample_scenes/heart_phantom.json, 640x480) with its three
materials given by ICRU-44 composition (blood, heart muscle as soft tissue,
iodinated blood as contrast), a 120 kVp tube spectrum (SpekPy, 2.5 mm Al,
from sample_scenes/tube_120kvp_2.5mmAl.csv) in 1 keV bins, an
energy-integrating detector and Poisson noise at 1e5 photons per pixel. Per view, wall ms, median over ``--views`` views:

* ``project``: the projector's per-material path lengths (``Projector.render``);
* ``absorb (numpy)``: Lambert-Beer per energy bin, the detector response,
  Poisson noise and the log (``compute.physics.absorption.absorb``) on the host;
* ``absorb (device)``: the same with the energy loop and the noise on the
  projector's OpenCL queue (``kernels=DetectorKernels(queue)``, kernels/absorption.cl; what ``render``
  does); blur and the log stay in numpy. Includes uploading the path lengths
  and reading the signal back.

Writes bench/results/absorption-<device>.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine_info, slug, write_result  # noqa: E402

from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.physics.absorption import Readout, absorb  # noqa: E402
from xray_projector.compute.opencl.detector import DetectorKernels  # noqa: E402
from xray_projector.compute.physics.materials import attenuation_table  # noqa: E402
from xray_projector.compute.opencl.projector import Projector  # noqa: E402

SCENE = Path(__file__).resolve().parent.parent / "sample_scenes" / "heart_phantom.json"
MATERIALS = {
    "blood": {"database": "blood"},
    "heart": {"database": "soft_tissue"},
    "contrast": {"iodine_mg_per_ml": 10.0, "base": "blood"},
}
# the 120 kVp tube model (SpekPy) as a CSV file, so machines without SpekPy run it too
SPECTRUM = {"csv": "tube_120kvp_2.5mmAl.csv", "bin_width_keV": 1.0}
N0 = 1e5


def polychromatic_scene():
    data = json.loads(SCENE.read_text())
    data["materials"] = MATERIALS
    data.update(spectrum=SPECTRUM, n0=N0, seed=1)
    return load_scene(data, base_dir=SCENE.parent)


def median_ms(run, views) -> float:
    seconds = []
    for view in views:
        started = time.perf_counter()
        run(view)
        seconds.append(time.perf_counter() - started)
    return statistics.median(seconds) * 1e3


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None)
    parser.add_argument("--views", type=int, default=16)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = parser.parse_args(argv)

    scene = polychromatic_scene()
    imaging, names = scene.imaging, scene.material_names()
    table = attenuation_table({n: scene.materials[n].spec for n in names}, imaging.spectrum.energies_keV)
    projector = Projector(device=args.device)
    views = [int(v) for v in np.linspace(0, scene.geometry.views, args.views, endpoint=False)]
    paths = {}

    def project(view):
        out = projector.render(scene, views=[view], outputs=("line_integral", "path_length"))
        paths[view] = np.stack([out[f"path_length.{n}"][0] for n in names])

    def absorb_on(queue):
        readout = Readout(imaging.detector, imaging.n0, imaging.seed, i0=scene.i0)
        return lambda view: absorb(paths[view], table, imaging.spectrum, readout, view,
                                   kernels=DetectorKernels(queue) if queue is not None else None)

    project(views[0])  # warm-up: compile, tessellate
    absorb_on(None)(views[0])
    absorb_on(projector.queue)(views[0])
    row = {"views": len(views), "energy_bins": imaging.spectrum.bins, "materials": len(names), "n0": N0,
           "project_ms": median_ms(project, views), "absorb_numpy_ms": median_ms(absorb_on(None), views),
           "absorb_device_ms": median_ms(absorb_on(projector.queue), views)}
    print(f"{projector.device.name.strip()}: {row['energy_bins']} energy bins, {row['materials']} materials: "
          f"project {row['project_ms']:.1f} ms, absorb {row['absorb_numpy_ms']:.1f} ms (numpy), "
          f"{row['absorb_device_ms']:.1f} ms (on the device) per view")
    record = {"benchmark": "absorption", "scene": SCENE.name, "spectrum": SPECTRUM, "materials": MATERIALS,
              "machine": machine_info(projector.device), "results": [row]}
    print(f"wrote {write_result(args.out, f'absorption-{slug(projector.device.name)}', record)}")


if __name__ == "__main__":
    main()
