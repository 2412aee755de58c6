"""``render``: the one-call entry point of the compute engine.

Projectors (an OpenCL context with compiled programs and device buffers)
are kept per device and strategy, so a sweep of many calls compiles once.
A scene with a spectrum, a detector or a photon count (``Scene.imaging``)
is projected once into per-material path lengths, which then feed the
energy loop and the detector model (compute/physics/absorption.py, on the
projector's queue: compute/opencl/detector.py) directly.
Pixels that integrate several rays (``rays_per_pixel``, a finite
``focal_spot``) average the rays' expected signals before noise and the log.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from .errors import SceneError
from .geometry import exposure_offsets
from .opencl.cache import ContextCache
from .opencl.detector import DetectorKernels
from .opencl.projector import Projector, warn_blank_views
from .scene.model import MeshObject
from .shapes.volume import VolumeObject

COSINE_WEIGHTED = "cosine_weighted"
# label layers: the path length inside each object (one array per object, named by it) and the
# number (1-based, in the scene's order; 0: none) of the object with the longest path per pixel
OBJECT_PATH_LENGTH = "object_path_length"
LABEL = "label"
LABEL_OUTPUTS = (OBJECT_PATH_LENGTH, LABEL)
VIEW_CHUNK = 16  # views per projector call when pixels integrate several rays

_projectors = ContextCache("projectors")  # by device, then strategy and options; opencl.cache.release() drops them


def get_projector(device=None, strategy: str = "auto", **options) -> Projector:
    """The projector of ``device`` (a spec or a pyopencl device), made at the first call."""
    rest = (strategy, tuple(sorted(options.items())))
    return _projectors.get(str(device) if device is not None else None, rest,
                           lambda: Projector(device=device, strategy=strategy, **options))


def _physical_memory() -> int | None:
    """This machine's memory in bytes; None where the system does not say."""
    import os

    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return None


def _gigabytes(count: int) -> str:
    return f"{count / 1e9:.3g} GB"


def channels_per_pixel(scene, outputs) -> int:
    """float32 arrays per view that ``render`` returns for ``outputs`` (path lengths: one per
    material; a photon-counting detector: one per energy window)."""
    per_output = {"path_length": len(scene.material_names()) or 1, OBJECT_PATH_LENGTH: len(scene.objects),
                  LABEL: len(scene.objects)}  # the label is found from every object's path length
    count = sum(per_output.get(name, 1) for name in dict.fromkeys(("line_integral", *outputs)))
    detector = getattr(getattr(scene, "imaging", None), "detector", None)
    return count * max(1, len(getattr(detector, "thresholds_keV", ()) or ()))


def check_render_memory(scene, outputs, host_views: int, device_views: int, device=None) -> None:
    """Refuse, before anything is rendered, a render whose arrays cannot fit: ``host_views``
    views of every returned array in this machine's memory, and the output buffers of a batch
    of ``device_views`` views (each ray of a pixel, ``rays_per_pixel`` squared of them) on
    ``device``. A ``SceneError`` names the field to change and the bytes needed."""
    geometry = scene.geometry
    width, height = geometry.width, geometry.height
    pixels = width * height
    per_view = 4 * pixels * channels_per_pixel(scene, outputs)
    memory = _physical_memory()
    if memory is not None and host_views * per_view > memory:
        field = "field 'detector'" if per_view > memory else "field 'views' (or --views)"
        raise SceneError(
            f"{scene.source}: geometry: {field}: {host_views} view(s) of {width}x{height} pixels need "
            f"{_gigabytes(host_views * per_view)} for the rendered arrays, more than this machine's "
            f"{_gigabytes(memory)}; render fewer views at a time or a smaller detector")
    if device is None:
        return
    rays = int(getattr(scene, "rays_per_pixel", 1)) ** 2
    per_batch = 4 * pixels * rays * (device_views * (2 + len(scene.material_names())) + 1)  # outputs + list heads
    largest = 4 * pixels * rays * device_views * max(1, len(scene.material_names()))
    if per_batch > device.global_mem_size or largest > device.max_mem_alloc_size:
        raise SceneError(
            f"{scene.source}: geometry: field 'detector': {width}x{height} pixels"
            f"{f' x {rays} rays' if rays > 1 else ''} need {_gigabytes(per_batch)} of device buffers per batch "
            f"of {device_views} view(s), more than {device.name.strip()!r} holds ({_gigabytes(device.global_mem_size)}, "
            f"at most {_gigabytes(device.max_mem_alloc_size)} in one buffer); use a smaller detector")


def render(scene, device=None, outputs=("line_integral",), views=None, strategy="auto", progress=None, **options):
    """Project ``scene``; returns float32 arrays of shape (views, H, W).

    ``outputs`` may name ``line_integral`` (always returned), ``intensity``,
    ``path_length`` (one array ``path_length.<material>`` in mm per material)
    ``cosine_weighted`` (the line integral times the cosine of the ray's angle
    to the principal ray, the paper's option), the label layers
    ``object_path_length`` (``object_path_length.<object>`` in mm per object) and
    ``label`` (the 1-based number of the object with the longest path, 0 where
    none) and, for scenes with imaging settings, ``counts``; a scene with ``"scatter"`` always gets
    ``scatter``, the scatter estimate's share of ``intensity`` (docs/physics.md). Without imaging
    settings the line integral is sum(mu * L) and the intensity
    i0 * exp(-line_integral); with them both come from the detector model,
    the line integral as -ln(I / I_flat). ``device`` is a spec for
    ``compute.opencl.device.choose_device`` or a pyopencl device.
    """
    projector = get_projector(device, strategy, **options)
    count = scene.geometry.views if views is None else len(views)
    check_render_memory(scene, outputs, count, min(count, projector.batch_views), projector.device)
    return render_on(projector, scene, views, outputs, progress)


def render_on(projector: Projector, scene, views=None, outputs=("line_integral",), progress=None,
              prepared=None, warn_blank: bool = True) -> dict:
    """``render`` on a given projector (for callers that hold one per device); ``prepared``:
    ``projector.prepare(scene)``, for callers that render one scene in several calls;
    ``warn_blank=False``: no warning for views that draw no triangle (an interactive view
    looking away from every object is no fault)."""
    quiet = {} if warn_blank else {"warn_blank": False}
    views = list(range(scene.geometry.views)) if views is None else [int(v) for v in views]
    wanted = tuple(o for o in outputs if o != COSINE_WEIGHTED and o not in LABEL_OUTPUTS)
    if COSINE_WEIGHTED in outputs and "line_integral" not in wanted:
        wanted = ("line_integral", *wanted)
    instantaneous = len(exposure_offsets(scene.geometry)) == 1  # one sample: the view's own time
    if scene.rays_per_pixel == 1 and scene.focal_spot is None and scene.imaging is None and instantaneous:
        out = projector.render(scene, views=views, outputs=wanted, progress=progress, prepared=prepared, **quiet)
    else:
        out = _integrated(projector, scene, views, wanted, progress, prepared or projector.prepare(scene), warn_blank)
    if COSINE_WEIGHTED in outputs:
        out[COSINE_WEIGHTED] = _cosine_weighted(scene.geometry, views, out["line_integral"])
    if any(o in LABEL_OUTPUTS for o in outputs):
        out.update(_label_layers(projector, scene, views, outputs, warn_blank))
    return out


def _per_object_scene(scene):
    """The scene with a material of its own for each object (of the same mu): the resolve
    kernel's per-material path lengths are then per object, priorities deciding overlaps as they
    do between materials. Path lengths are geometry alone, so imaging settings are dropped."""
    import copy
    from dataclasses import replace

    objects, materials = [], {}
    for k, obj in enumerate(scene.objects):
        # a volume's own path length is the length of its box where it wins, whatever its voxels hold
        own = MeshObject(obj.name, obj.material, obj.priority, *obj.mesh_at(0.0)) if isinstance(obj, VolumeObject) \
            else copy.copy(obj)
        own.material = f"object{k}"
        materials[own.material] = scene.materials[obj.material]
        objects.append(own)
    return replace(scene, objects=objects, materials=materials, imaging=None)


def label_legend(scene) -> str:
    """What the ``label`` layer's numbers mean: ``1 name, 2 name, ...`` (the scene's objects in order)."""
    return ", ".join(f"{k + 1} {obj.name}" for k, obj in enumerate(scene.objects))


def _label_layers(projector: Projector, scene, views, outputs, warn_blank: bool) -> dict:
    """``object_path_length.<object>`` (mm) and ``label`` (float32 object numbers) of ``views``."""
    paths = render_on(projector, _per_object_scene(scene), views, ("path_length",), warn_blank=warn_blank)
    stack = np.stack([paths[f"path_length.object{k}"] for k in range(len(scene.objects))])  # (objects, V, H, W)
    layers = {}
    if OBJECT_PATH_LENGTH in outputs:
        layers.update({f"{OBJECT_PATH_LENGTH}.{obj.name}": stack[k] for k, obj in enumerate(scene.objects)})
    if LABEL in outputs:
        layers[LABEL] = np.where(stack.max(axis=0) > 0, stack.argmax(axis=0) + 1, 0).astype(np.float32)
    return layers


def _cosine_weighted(geometry, views, line_integral) -> np.ndarray:
    """The paper's cosine-weighted projections: line integrals times cos of the ray's
    angle to the principal ray (depth along the principal axis instead of the ray; on a
    cylindrical detector along the column's radial direction)."""
    from .geometry import view_cosine_weights

    weights = [view_cosine_weights(geometry, v) for v in views]
    return (line_integral * np.stack(weights)).astype(np.float32)


def ray_sets(scene) -> list[tuple[object, float]]:
    """The geometries whose rays make up each pixel, with weights summing to 1:
    one per focal spot sample and sub-frame time of the exposure, each on the ``n x n``
    sub-pixel detector."""
    from .geometry import moved_source_geometry, subpixel_geometry, time_shifted_geometry

    spots = scene.focal_spot.positions() if scene.focal_spot is not None else [((0.0, 0.0), 1.0)]
    shifts = exposure_offsets(scene.geometry)
    sets = []
    for offset, weight in spots:
        geometry = scene.geometry if offset == (0.0, 0.0) else moved_source_geometry(scene.geometry, offset)
        if scene.rays_per_pixel > 1:
            geometry = subpixel_geometry(geometry, scene.rays_per_pixel)
        for shift in shifts:
            shifted = geometry if shift == 0.0 else time_shifted_geometry(geometry, float(shift))
            sets.append((shifted, weight / len(shifts)))
    return sets


def _integrated(projector: Projector, scene, views, outputs, progress, prepared, warn_blank: bool = True) -> dict:
    """Pixels that integrate several rays (sub-pixel rays, focal spot samples), a detector
    model, or both.

    A detector element integrates photons, so what is averaged over a
    pixel's rays is the expected signal (the transmission without imaging
    settings), never line integrals; noise, blur and the log come after,
    on whole pixels. Path lengths are the rays' weighted means. Views go in
    chunks so the per-ray arrays stay small.
    """
    from dataclasses import replace

    want_paths = any(o == "path_length" or o.startswith("path_length.") for o in outputs)
    sets = ray_sets(scene)
    model = _DetectorModel(scene, getattr(projector, "queue", None)) if scene.imaging is not None else None
    scatter = model is not None and model.scatter is not None
    keep_paths = want_paths or scatter  # the scatter estimate starts from the pixels' path lengths
    # Without a detector model the projector's own intensity output, with i0 = 1, is the
    # rays' transmission, computed on the device.
    ray_scene = replace(scene, rays_per_pixel=1, focal_spot=None, i0=1.0)
    wanted = ("line_integral", "path_length") if model else ("line_integral", "intensity")
    if want_paths and not model:
        wanted += ("path_length",)
    chunks = [views[k:k + VIEW_CHUNK] for k in range(0, len(views), VIEW_CHUNK)]
    parts = []
    blank = []  # views none of whose rays drew a triangle: one warning for them all
    # (a stand-in for the projector, such as bench/pareto.py's reference, renders without the stats)
    own = isinstance(projector, Projector)
    quiet = {"warn_blank": False} if own else {}
    preparations = {scene.geometry.times.tobytes(): prepared}  # by view times: one per sub-frame of an exposure
    for number, chunk in enumerate(chunks):
        signal, paths = None, {}
        chunk_blank = set(chunk)
        for geometry, weight in sets:
            set_scene = replace(ray_scene, geometry=geometry)
            times = geometry.times.tobytes()
            if times not in preparations:
                preparations[times] = projector.prepare(set_scene) if own else None
            rays = projector.render(set_scene, views=chunk, outputs=wanted, prepared=preparations[times], **quiet)
            chunk_blank &= set(projector.stats.blank_views) if own else set()
            part = model.expected(rays) if model else rays["intensity"][:, None]
            signal = _accumulate(signal, part, weight, scene.rays_per_pixel)
            for key, value in rays.items():
                if keep_paths and key.startswith("path_length."):
                    paths[key] = _accumulate(paths.get(key), value, weight, scene.rays_per_pixel)
        scattered = model.add_scatter(signal, paths, chunk) if scatter else {}
        images = model.detect(signal, chunk, outputs) if model else _transmission_images(signal[:, 0], scene.i0, outputs)
        images.update(scattered)
        if want_paths:
            images.update({key: value.astype(np.float32) for key, value in paths.items()})
        parts.append(images)
        blank += chunk_blank
        if progress is not None:
            progress(min(len(views), (number + 1) * VIEW_CHUNK), len(views))
    if warn_blank:
        warn_blank_views(scene.source, blank)
    return {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}


def _accumulate(total, rays: np.ndarray, weight: float, n: int) -> np.ndarray:
    """``total + weight * (mean of each pixel's n x n rays)`` over the last two axes, float64.

    Summing the n^2 strided sub-images is several times faster than a mean over
    reshaped axes, which numpy reduces element by element.
    """
    blocks = rays.reshape(rays.shape[:-2] + (rays.shape[-2] // n, n, rays.shape[-1] // n, n))
    term = blocks[..., 0, :, 0].astype(np.float64)
    for a in range(n):
        for b in range(n):
            if a or b:
                term += blocks[..., a, :, b]
    term *= weight / (n * n)
    return term if total is None else total + term


def _transmission_images(transmission: np.ndarray, i0: float, outputs) -> dict:
    out = {"line_integral": (0.0 - np.log(transmission)).astype(np.float32)}  # 0 - : no -0.0 where nothing is hit
    if "intensity" in outputs:
        out["intensity"] = (i0 * transmission).astype(np.float32)
    return out


class _DetectorModel:
    """The scene's spectrum and detector, turning per-ray path lengths into detector images;
    the energy loop and the noise on the projector's OpenCL queue (numpy without one)."""

    def __init__(self, scene, queue=None):
        from .physics.absorption import Readout
        from .physics.materials import attenuation_table

        self.scene = scene
        self.queue = queue
        self.kernels = DetectorKernels(queue) if queue is not None else None
        self.imaging = scene.imaging
        self.scatter = self.imaging.scatter
        n0 = self.imaging.n0
        if n0 is not None and self.scatter is not None:
            # the grid absorbs a share of the primary, of the flat field's photons too
            n0 = n0 * self.scatter.primary_transmission
        self.readout = Readout(self.imaging.detector, n0, self.imaging.seed, i0=scene.i0,
                               spectral_weights=self.imaging.spectral_weights)
        self.names = scene.material_names()
        self.table = attenuation_table({n: scene.materials[n].spec or scene.materials[n] for n in self.names},
                                       self.imaging.spectrum.energies_keV)
        self.scatter_tables = self.scatter_estimate = None
        if self.scatter is not None:
            from .physics.scatter import scatter_tables

            self.scatter_tables = scatter_tables([scene.materials[n].spec for n in self.names],
                                                 self.imaging.spectrum, self.imaging.detector)

    def add_scatter(self, signal: np.ndarray, paths: dict, views) -> dict:
        """Add each view's scatter estimate to ``signal`` (views, 2, 1, H, W), per incident photon
        relative to the grid's primary transmission as the readout's ``n0`` carries it; returns the
        ``scatter`` output, its share of ``intensity``."""
        from .physics.absorption import flat_signal
        from .reference import ray_crossings

        geometry, transmission = self.scene.geometry, self.scatter.primary_transmission
        estimate = self._scatter_estimate()
        flat = flat_signal(self.imaging.spectrum, self.imaging.detector, self.imaging.spectral_weights)[0]
        shares = []
        for k, view in enumerate(views):
            stack = np.stack([paths[f"path_length.{n}"][k] for n in self.names])
            mean, var = estimate.view(stack, geometry.matrices[view],
                                      partial(ray_crossings, self.scene, view, estimate.grid.cell))
            signal[k, 0, 0] += mean / transmission
            signal[k, 1, 0] += var / transmission
            shares.append((self.scene.i0 * mean / transmission / flat).astype(np.float32))
        return {"scatter": np.stack(shares)}

    def _scatter_estimate(self):
        """The render's ``opencl.scatter.ScatterEstimate``, made at its first chunk of views."""
        if self.scatter_estimate is None:
            from .opencl.device import default_queue
            from .opencl.scatter import ScatterEstimate

            geometry = self.scene.geometry
            boxes = np.stack([obj.bounds() for obj in self.scene.objects])
            box = np.stack([boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)])
            self.scatter_estimate = ScatterEstimate(self.queue or default_queue(), self.scatter_tables, self.scatter,
                                                    geometry.width, geometry.height, geometry.pixel_size, box)
        return self.scatter_estimate

    def expected(self, rays: dict) -> np.ndarray:
        """(views, 2, channels, H, W): mean and variance of the signal per incident photon."""
        from .physics.absorption import signal_per_photon

        views = []
        for k in range(len(rays["line_integral"])):
            stack = np.stack([rays[f"path_length.{n}"][k] for n in self.names])
            views.append(np.stack(signal_per_photon(stack, self.table, self.imaging.spectrum, self.imaging.detector,
                                                    self.kernels, self.weights_for(stack.shape[1:]))))
        return np.stack(views)

    def weights_for(self, shape):
        """The heel effect's spectral weights for rays on a detector of ``shape`` (an n x n
        sub-pixel detector repeats each pixel's weights n times along each axis), or None."""
        weights = self.imaging.spectral_weights
        if weights is None:
            return None
        for axis, size in ((1, shape[0]), (2, shape[1])):
            if weights.shape[axis] > 1 and weights.shape[axis] != size:
                weights = np.repeat(weights, size // weights.shape[axis], axis=axis)
        return weights

    def view_readout(self, view: int):
        """The scan's readout, with the beam's fall-off across the detector in ``n0`` where asked for
        (the flat field is computed from the same ``n0``, so it falls off alike)."""
        from dataclasses import replace

        from .geometry import view_beam_falloff

        if not self.imaging.inverse_square or self.readout.n0 is None:
            return self.readout
        geometry = self.scene.geometry
        return replace(self.readout, n0=self.readout.n0 * view_beam_falloff(geometry, view))

    def detect(self, signal: np.ndarray, views, outputs) -> dict:
        from .physics.absorption import detect

        wanted = list(dict.fromkeys(["line_integral", *(o for o in outputs if o in ("intensity", "counts"))]))
        images = {key: [] for key in wanted}
        for k, view in enumerate(views):
            result = detect(signal[k, 0], signal[k, 1], self.imaging.spectrum, self.view_readout(view), view,
                            self.kernels)
            for key in wanted:
                images[key].append(result[key].astype(np.float32))
        return {key: np.stack(value) for key, value in images.items()}
