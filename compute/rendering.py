"""``render``: the one-call entry point of the compute engine.

Projectors (an OpenCL context with compiled programs and device buffers)
are kept per device and strategy, so a sweep of many calls compiles once.
A scene with a spectrum, a detector or a photon count (``Scene.imaging``)
is projected once into per-material path lengths, which then feed the
energy loop and the detector model (compute/absorption.py) directly.
"""

from __future__ import annotations

import numpy as np

from .projector import Projector

_projectors: dict[tuple, Projector] = {}


def get_projector(device=None, strategy: str = "local", **options) -> Projector:
    key = (str(device) if device is not None else None, strategy, tuple(sorted(options.items())))
    if key not in _projectors:
        _projectors[key] = Projector(device=device, strategy=strategy, **options)
    return _projectors[key]


def render(scene, device=None, outputs=("line_integral",), views=None, strategy="local", progress=None, **options):
    """Project ``scene``; returns float32 arrays of shape (views, H, W).

    ``outputs`` may name ``line_integral`` (always returned), ``intensity``,
    ``path_length`` (one array ``path_length.<material>`` in mm per material)
    and, for scenes with imaging settings, ``counts``. Without imaging
    settings the line integral is sum(mu * L) and the intensity
    i0 * exp(-line_integral); with them both come from the detector model,
    the line integral as -ln(I / I_flat). ``device`` is a spec for
    ``compute.device.choose_device`` or a pyopencl device.
    """
    return render_on(get_projector(device, strategy, **options), scene, views, outputs, progress)


def render_on(projector: Projector, scene, views=None, outputs=("line_integral",), progress=None) -> dict:
    """``render`` on a given projector (for callers that hold one per device)."""
    if scene.rays_per_pixel > 1:
        return _supersampled(projector, scene, views, outputs, progress)
    if scene.imaging is None:
        return projector.render(scene, views=views, outputs=outputs, progress=progress)
    views = list(range(scene.geometry.views)) if views is None else [int(v) for v in views]
    paths = projector.render(scene, views=views, outputs=("line_integral", "path_length"), progress=progress)
    return _detector_images(scene, views, paths, outputs)


def _detector_images(scene, views, paths, outputs) -> dict:
    from .absorption import absorb
    from .materials import attenuation_table

    imaging = scene.imaging
    names = scene.material_names()
    table = attenuation_table({n: scene.materials[n].spec or scene.materials[n] for n in names},
                              imaging.spectrum.energies_keV)
    wanted = list(dict.fromkeys(["line_integral", *(o for o in outputs if o in ("intensity", "counts"))]))
    images = {key: [] for key in wanted}
    for k, view in enumerate(views):
        stack = np.stack([paths[f"path_length.{n}"][k] for n in names])
        result = absorb(stack, table, imaging.spectrum, imaging.detector, imaging.n0, imaging.seed, view, i0=scene.i0)
        for key in wanted:
            images[key].append(result[key].astype(np.float32))
    out = {key: np.stack(value) for key, value in images.items()}
    if any(o == "path_length" or o.startswith("path_length.") for o in outputs):
        out.update({key: value for key, value in paths.items() if key.startswith("path_length.")})
    return out


def _supersampled(projector: Projector, scene, views, outputs, progress) -> dict:
    """``rays_per_pixel`` n > 1: n x n rays per pixel, averaging intensities.

    Each pixel's intensity is the mean of its rays' intensities (what a
    detector element integrates), the line integral is -ln of that mean
    relative to i0, and path lengths are the rays' mean (area averages).
    """
    from dataclasses import replace

    from .geometry import subpixel_geometry

    n = scene.rays_per_pixel
    fine = replace(scene, geometry=subpixel_geometry(scene.geometry, n), rays_per_pixel=1)
    want_paths = any(o == "path_length" or o.startswith("path_length.") for o in outputs)
    rays = projector.render(fine, views=views, outputs=("line_integral", "path_length") if want_paths
                            else ("line_integral",), progress=progress)
    height, width = scene.geometry.height, scene.geometry.width

    def pixel_mean(array):
        return array.reshape(len(array), height, n, width, n).mean(axis=(2, 4), dtype=np.float64)

    transmission = pixel_mean(np.exp(-rays["line_integral"].astype(np.float64)))
    out = {"line_integral": (-np.log(transmission)).astype(np.float32)}
    if "intensity" in outputs:
        out["intensity"] = (scene.i0 * transmission).astype(np.float32)
    if want_paths:
        out.update({key: pixel_mean(value).astype(np.float32) for key, value in rays.items()
                    if key.startswith("path_length.")})
    return out
