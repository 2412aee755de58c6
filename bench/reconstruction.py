"""Table 3 of the paper: how much the projector disturbs a CT reconstruction.

    python bench/reconstruction.py [--device SPEC] [--workers N]
        [--views 360] [--voxels 256] [--detector-scale 1] [--reference-views all]

The heart phantom (sample_scenes/heart_phantom.json, 23 cubic NURBS surfaces)
as a static scene: every surface is tessellated once at t = 0 (float64 host
evaluation, the scene's default chord tolerance, 0.05 mm for 0.75 mm pixels)
and the same closed triangle meshes go to every projector, so the
comparison measures projection alone. Geometry: the scene's circle, SID 800,
SDD 1200 mm, 640 x 480 pixels of 0.75 mm, here 360 views over 360 degrees
with all view times 0. Materials are fixed mu at 70 keV (water 0.01929/mm x
density: blood 1.06, heart 1.05, contrast 4.0); no noise.

Projections (noise-free line integrals) from

* ``ours``: ``Projector()`` defaults: double depth, local strategy;
* ``reference``: the float64 ray caster (compute/reference.py), per view,
  in ``--workers`` processes; results are cached per view in
  bench/results/.cache/ (keyed by the meshes, the view's matrix and the
  reference's source), so reruns are cheap;
* ``integer_depth``: ``Projector(depth_quantum_mm=0.5, depth_precision="float")``,
  the paper's "depth as integer" z-buffer contrast.

Each is reconstructed by FDK (compute/reconstruction/fdk.py: cosine and redundancy weights,
Shepp-Logan ramp filter in float64 numpy, OpenCL float32 backprojection on
the same device as the projector) onto ``--voxels``^3 voxels spanning 256 mm
(1 mm at 256), and converted to HU with ``water_calibration`` at 70 keV
(mu_water 0.019288/mm, mu_air 2.108e-5/mm).

Region of interest: a sphere in the left-ventricle blood pool. The LV blood
surface's centre, orientation and semi-axes are read from
sample_scenes/make_heart_phantom.py (``chamber(...)`` for ``lv_blood``);
radius ``--roi-fraction`` (0.4) x the smallest semi-axis (25 mm), i.e. 10 mm;
the centre lies on the LV long axis, as close to the mid-plane z = 0 as
keeps every triangle of every object at least radius + margin away (margin
max(5 mm, 2 voxels)); winding numbers confirm the centre's owning object is
``lv_blood``. Statistics are over voxel centres inside the sphere; std has
ddof = 1.

Reported per variant: ROI mean and standard deviation (HU), the standard
deviation of the difference volume (variant - reference) in the ROI, the
max |line-integral difference| to the reference per view, and run times
(projection, filtering, backprojection). Targets (issue 5): ours within
0.05 HU of the reference's std and 0.1 HU of its mean.

``--views``, ``--voxels`` and ``--detector-scale`` (detector 640/s x 480/s
pixels of 0.75 s mm) give a reduced run. ``--reference-views N`` runs the
reference on N evenly spaced views only (line integral differences, no
reference reconstruction); 0 skips it. ``--filter`` picks another FDK window
(``hann`` shows how much of the ROI's spread is the filter's upper band).
Any of these, or ``--tolerance``, makes the JSON say ``"reduced": true``.

Writes bench/results/reconstruction-<device>.json and prints a table.
Full size on 2 CPU cores (PoCL): about 9 minutes, 4 once the reference is
cached (three 256^3 backprojections of about 65 s each). On a GPU
host with 16 cores (``--workers 16``), estimated from per-view timings
(reference about 1.3 s per view on one core, projection about 2 ms per
view, host filtering about 6 s per variant): a few minutes, mostly the
reference.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.machinery
import importlib.util
import json
import multiprocessing
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from xray_projector.compute import geometry as geometry_module
from xray_projector.compute import reference as reference_module
from xray_projector.compute.reconstruction.fdk import Calibration, VolumeGrid, backproject_opencl, filter_projections, water_calibration
from xray_projector.compute.loading import load_scene
from xray_projector.compute.scene.model import MeshObject

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SCENE_PATH = ROOT / "sample_scenes" / "heart_phantom.json"
PHANTOM_SCRIPT = ROOT / "sample_scenes" / "make_heart_phantom.py"
RESULTS_DIR = HERE / "results"
CACHE_DIR = RESULTS_DIR / ".cache"
ENERGY_KEV = 70.0
FULL_DETECTOR = (640, 480)
FULL_PIXEL_MM = 0.75
FULL_VIEWS = 360
FULL_VOXELS = 256
FOV_MM = 256.0
# fallback when xraylib (water_calibration) is missing: facts.md values
MU_WATER_70KEV = 0.01929
MU_AIR_70KEV = 2.1e-5

PAPER_TABLE3 = {
    "depth as integer": {"mean_hu": 59.4, "std_hu": 8.76, "runtime_s": 77.9},
    "no anti alias": {"mean_hu": 59.5, "std_hu": 2.50, "runtime_s": 77.9},
    "4x anti alias": {"mean_hu": 60.5, "std_hu": 0.735, "runtime_s": 2428.1},
    "proposed": {"mean_hu": 60.5, "std_hu": 0.468, "runtime_s": 98.5},
    "CPU": {"mean_hu": 60.9, "std_hu": 0.404, "runtime_s": 14.2 * 3600},
}
TARGET_STD_HU = 0.05  # |std(ours) - std(reference)|
TARGET_MEAN_HU = 0.1  # |mean(ours) - mean(reference)|

# name, description, Projector options
VARIANTS = [
    ("ours", "Projector defaults: double depth, local strategy", {}),
    ("integer_depth", "depth as integer: depth_quantum_mm=0.5, depth_precision='float'",
     {"depth_quantum_mm": 0.5, "depth_precision": "float"}),
]


@dataclass
class Settings:
    views: int = FULL_VIEWS
    voxels: int = FULL_VOXELS
    detector_scale: float = 1.0
    fov_mm: float = FOV_MM
    tolerance_mm: float | None = None  # None: the scene's default (0.1 pixel at the isocentre)
    filter: str = "shepp-logan"
    roi_fraction: float = 0.4
    device: str | None = None
    reference_views: int | None = None  # None: all views; 0: no reference
    workers: int = 1
    cache_dir: str | None = None  # None: no cache

    @property
    def reduced(self) -> bool:
        return (self.views, self.voxels, self.detector_scale, self.fov_mm) != (FULL_VIEWS, FULL_VOXELS, 1.0, FOV_MM) \
            or self.tolerance_mm is not None or self.filter != "shepp-logan" or (self.reference_views is not None and self.reference_views < self.views)

    @property
    def detector(self) -> tuple[int, int]:
        return tuple(max(1, int(round(n / self.detector_scale))) for n in FULL_DETECTOR)

    @property
    def pixel_mm(self) -> float:
        return FULL_PIXEL_MM * self.detector_scale

    @property
    def voxel_mm(self) -> float:
        return self.fov_mm / self.voxels


def say(*args):
    print(*args, flush=True)


# --------------------------------------------------------------------------- scene


def build_scene(settings: Settings):
    """The heart phantom, static at t = 0, as closed triangle meshes."""
    data = json.loads(SCENE_PATH.read_text(encoding="utf-8"))
    geometry = data["geometry"]
    geometry.update(
        views=int(settings.views), start_angle=0.0, arc=360.0,
        detector=list(settings.detector), pixel_size=[settings.pixel_mm, settings.pixel_mm],
        times=[0.0] * int(settings.views),
    )
    if settings.tolerance_mm is not None:
        for obj in data["objects"]:
            obj["tolerance_mm"] = float(settings.tolerance_mm)
    scene = load_scene(data, base_dir=SCENE_PATH.parent)
    scene.source = f"{SCENE_PATH.name} (static, t = 0)"
    frozen = []
    for obj in scene.objects:
        vertices, triangles = obj.mesh_at(0.0)
        frozen.append(MeshObject(obj.name, obj.material, obj.priority, np.array(vertices, dtype=np.float64),
                                 np.array(triangles, dtype=np.int64)))
    scene.objects = frozen
    return scene


def _load_module(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def lv_nominal() -> dict:
    """Centre, rotation and semi-axes of the LV blood pool at t = 0, as the phantom script builds it.

    ``surfaces_at(0)`` is run with ``chamber`` wrapped, so the arguments of the
    call that produced ``lv_blood`` are read, not copied; the script's
    ``scaled`` then adds the sway ``shift(0)`` (the scale factor is 1 at t = 0).
    """
    module = _load_module(PHANTOM_SCRIPT, "_heart_phantom_script")
    calls = []
    original = module.chamber

    def recording(center, radii, rotation, t, scale_fn, *args, **kwargs):
        net = original(center, radii, rotation, t, scale_fn, *args, **kwargs)
        calls.append((net, np.asarray(center, float), np.asarray(radii, float), np.asarray(rotation, float),
                      float(scale_fn(t))))
        return net

    module.chamber = recording
    try:
        nets = module.surfaces_at(0.0)
    finally:
        module.chamber = original
    for net, center, radii, rotation, scale in calls:
        if net is nets["lv_blood"]:
            return {"center": center + np.asarray(module.shift(0.0), float), "semi_axes": radii,
                    "rotation": rotation, "scale": scale}
    raise RuntimeError(f"{PHANTOM_SCRIPT.name}: lv_blood is not made by chamber()")


def distance_to_mesh(point, vertices, triangles) -> float:
    """Smallest Euclidean distance from ``point`` to the triangles (mm)."""
    p = np.asarray(point, dtype=np.float64)
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    nn = np.einsum("ij,ij->i", n, n)
    inside = np.ones(len(a), dtype=bool)
    for q0, q1 in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(q1 - q0, p - q0), n) >= 0
    inside &= nn > 0
    plane = np.abs(np.einsum("ij,ij->i", p - a, n)) / np.sqrt(np.where(nn > 0, nn, 1.0))
    best = np.where(inside, plane, np.inf)
    for q0, q1 in ((a, b), (b, c), (c, a)):
        e = q1 - q0
        ee = np.einsum("ij,ij->i", e, e)
        t = np.clip(np.einsum("ij,ij->i", p - q0, e) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(p - (q0 + t[:, None] * e), axis=1))
    return float(best.min())


def winding_number(point, vertices, triangles) -> float:
    """Generalised winding number of a closed, outward mesh about ``point`` (1 inside, 0 outside)."""
    p = np.asarray(point, dtype=np.float64)
    a, b, c = (vertices[triangles[:, k]] - p for k in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", a, c) * lb
           + np.einsum("ij,ij->i", b, c) * la)
    return float(np.sum(2.0 * np.arctan2(det, den)) / (4.0 * np.pi))


def choose_roi(scene, voxel_mm: float, fraction: float = 0.4, margin_mm: float | None = None) -> dict:
    """A sphere in the LV blood pool: on the LV long axis, as near z = 0 as the clearance allows.

    Clearance counts the surfaces that can bound a different material inside
    the pool: ``lv_blood``'s own and those of objects with at least its
    priority and another material (the coronaries). Lower-priority surfaces
    (myocardia) and same-material ones of equal or higher priority (other
    blood pools, vessels: the inferior vena cava runs through the LV) are
    hidden there. Winding numbers confirm that the centre is inside
    ``lv_blood`` and that its owning object is made of blood.
    """
    lv = lv_nominal()
    radius = fraction * float(lv["semi_axes"].min())
    margin = max(5.0, 2.0 * voxel_mm) if margin_mm is None else float(margin_mm)
    long_axis = int(np.argmax(lv["semi_axes"]))
    axis = lv["rotation"][:, long_axis]
    center0 = lv["center"]
    pool = next(o for o in scene.objects if o.name == "lv_blood")
    relevant = [o for o in scene.objects
                if o is pool or (o.priority >= pool.priority and o.material != pool.material)]
    meshes = {o.name: o.mesh_at(0.0) for o in scene.objects}

    def place(margin):
        # s: offset along the long axis; from the point at z = 0 back towards the LV centre
        s_mid = -center0[2] / axis[2] if abs(axis[2]) > 1e-9 else 0.0
        half_length = max(0.0, float(lv["semi_axes"][long_axis]) - radius - margin)
        s_mid = float(np.clip(s_mid, -half_length, half_length))
        for s in np.linspace(s_mid, 0.0, 41):
            center = center0 + s * axis
            distances = {o.name: distance_to_mesh(center, *meshes[o.name]) for o in relevant}
            nearest = min(distances, key=distances.get)
            if distances[nearest] >= radius + margin:
                return s, center, distances, nearest
        return None

    found = place(margin)
    if found is None and margin_mm is None and margin > 5.0:
        margin = 5.0  # very coarse voxels: fall back to the fixed margin
        found = place(margin)
    if found is None:
        raise RuntimeError(f"no LV ROI of radius {radius:.1f} mm with {margin:.1f} mm margin fits on the LV axis")
    s, center, distances, nearest = found
    order = {o.name: k for k, o in enumerate(scene.objects)}
    containing = [o for o in scene.objects if winding_number(center, *meshes[o.name]) > 0.5]
    owner = min(containing, key=lambda o: (-o.priority, order[o.name])) if containing else None
    if pool not in containing or owner is None or owner.material != pool.material:
        raise RuntimeError(f"the LV ROI centre {center} is not blood inside 'lv_blood' "
                           f"(inside: {[o.name for o in containing]})")
    hidden = sorted((round(distance_to_mesh(center, *meshes[o.name]), 2), o.name) for o in scene.objects
                    if o not in relevant)
    return {
        "shape": "sphere",
        "center_mm": [round(float(x), 4) for x in center],
        "radius_mm": radius,
        "margin_mm": margin,
        "clearance_mm": round(distances[nearest], 3),
        "nearest_boundary": nearest,
        "inside": [o.name for o in containing],
        "owner": owner.name,
        "owner_material": owner.material,
        "hidden_surfaces_within_radius": [name for d, name in hidden if d < radius + margin],
        "offset_along_lv_axis_mm": round(float(s), 3),
        "lv_center_mm": [round(float(x), 4) for x in center0],
        "lv_semi_axes_mm": [float(x) for x in lv["semi_axes"]],
        "lv_long_axis": [round(float(x), 6) for x in axis],
        "rule": f"radius {fraction:g} x smallest LV semi-axis; centre on the LV long axis, nearest to z = 0 with "
                f"every surface that can bound another material >= radius + margin away",
    }


def roi_mask(grid: VolumeGrid, roi: dict) -> np.ndarray:
    xs, ys, zs = grid.axes()
    cx, cy, cz = roi["center_mm"]
    r2 = (xs[None, None, :] - cx) ** 2 + (ys[None, :, None] - cy) ** 2 + (zs[:, None, None] - cz) ** 2
    return r2 <= roi["radius_mm"] ** 2


def calibration() -> tuple[Calibration, str]:
    try:
        from xray_projector.compute.physics.spectrum import Spectrum

        return water_calibration(Spectrum.monochromatic(ENERGY_KEV)), "water_calibration(70 keV), xraylib"
    except ImportError:
        return Calibration(MU_WATER_70KEV, MU_AIR_70KEV), "constants (xraylib missing)"


# --------------------------------------------------------------------------- reference projections

_WORKER = {}


def _worker_init(scene):
    _WORKER["scene"] = scene


def _reference_one(k: int):
    t0 = time.perf_counter()
    result = reference_module.reference_view(_WORKER["scene"], k)
    return k, result["line_integral"], int(result["unpaired"]), time.perf_counter() - t0


def scene_digest(scene) -> str:
    """Hash of everything a reference view depends on except its matrix."""
    h = hashlib.sha256()
    for module in (reference_module, geometry_module):
        h.update(Path(module.__file__).read_bytes())
    h.update(repr((scene.geometry.width, scene.geometry.height, float(scene.i0))).encode())
    for obj in scene.objects:
        vertices, triangles = obj.mesh_at(0.0)
        h.update(repr((obj.name, obj.material, obj.priority, float(scene.materials[obj.material].mu))).encode())
        h.update(np.ascontiguousarray(vertices, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(triangles, dtype=np.int64).tobytes())
    return h.hexdigest()[:16]


def _view_file(folder: Path, matrix) -> Path:
    key = hashlib.sha256(np.ascontiguousarray(matrix, dtype=np.float64).tobytes()).hexdigest()[:16]
    return folder / f"view-{key}.npz"


def reference_projections(scene, views, workers: int = 1, cache_dir=None, label="reference") -> dict:
    """Float64 reference line integrals of ``views``: (len(views), H, W), from the cache where possible."""
    geometry = scene.geometry
    views = [int(v) for v in views]
    out = np.empty((len(views), geometry.height, geometry.width), dtype=np.float64)
    seconds = np.zeros(len(views))
    unpaired = np.zeros(len(views), dtype=np.int64)
    folder = None
    missing = list(range(len(views)))
    if cache_dir is not None:
        cache_dir = Path(cache_dir)
        cache_dir.mkdir(parents=True, exist_ok=True)
        ignore = cache_dir / ".gitignore"
        if not ignore.exists():
            ignore.write_text("# reference projections cached by bench/reconstruction.py\n*\n")
        folder = cache_dir / f"reference-{scene_digest(scene)}"
        folder.mkdir(exist_ok=True)
        missing = []
        for slot, v in enumerate(views):
            path = _view_file(folder, geometry.matrices[v])
            try:
                with np.load(path) as cached:
                    out[slot] = cached["line_integral"]
                    unpaired[slot] = int(cached["unpaired"])
                    seconds[slot] = float(cached["seconds"])
            except (OSError, KeyError, ValueError):
                missing.append(slot)
    cached_count = len(views) - len(missing)
    say(f"{label}: {len(views)} views, {cached_count} from the cache, {len(missing)} to compute"
        + (f" with {workers} worker(s)" if missing else ""))
    t0 = time.perf_counter()

    def store(slot, line, bad, sec):
        out[slot] = line
        unpaired[slot] = bad
        seconds[slot] = sec
        if folder is not None:
            path = _view_file(folder, geometry.matrices[views[slot]])
            tmp = path.with_suffix(".tmp")
            with open(tmp, "wb") as f:
                np.savez_compressed(f, line_integral=line, unpaired=np.int64(bad), seconds=np.float64(sec))
            os.replace(tmp, path)

    done = 0
    step = max(1, len(missing) // 20)

    def report():
        if done % step == 0 or done == len(missing):
            elapsed = time.perf_counter() - t0
            eta = elapsed / done * (len(missing) - done)
            say(f"  {label}: {done}/{len(missing)} views, {elapsed:.0f} s, about {eta:.0f} s left")

    # spawned workers import this module by name: possible when run as a script or from sys.path
    if workers > 1 and __name__ != "__main__" and importlib.machinery.PathFinder.find_spec(__name__) is None:
        say(f"{label}: this module is not importable by worker processes; using one process")
        workers = 1
    if missing and workers <= 1:
        _worker_init(scene)
        try:
            for slot in missing:
                _, line, bad, sec = _reference_one(views[slot])
                store(slot, line, bad, sec)
                done += 1
                report()
        finally:
            _WORKER.clear()
    elif missing:
        by_view = {views[slot]: slot for slot in missing}
        saved = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
        os.environ.update({k: "1" for k in saved})  # one core per worker process
        try:
            context = multiprocessing.get_context("spawn")
            with context.Pool(min(workers, len(missing)), initializer=_worker_init, initargs=(scene,)) as pool:
                for v, line, bad, sec in pool.imap_unordered(_reference_one, list(by_view), chunksize=1):
                    store(by_view[v], line, bad, sec)
                    done += 1
                    report()
        finally:
            for k, value in saved.items():
                if value is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = value
    wall = time.perf_counter() - t0
    return {"line_integral": out, "seconds_per_view": seconds, "unpaired": unpaired, "wall_s": wall,
            "computed": len(missing), "cached": cached_count}


# --------------------------------------------------------------------------- one variant


def reconstruct(projections, geometry, grid, queue, filter_name):
    t0 = time.perf_counter()
    q = filter_projections(projections, geometry, filter_name, dtype=np.float32)
    t1 = time.perf_counter()
    volume = backproject_opencl(q, geometry, grid, queue)
    t2 = time.perf_counter()
    return volume, t1 - t0, t2 - t1


def roi_stats(hu, mask) -> dict:
    values = hu[mask]
    return {"mean_hu": float(values.mean()), "std_hu": float(values.std(ddof=1)), "voxels": int(values.size)}


def line_integral_differences(projections, reference, reference_slots) -> dict:
    per_view = [float(np.max(np.abs(projections[v].astype(np.float64) - reference[k])))
                for k, v in enumerate(reference_slots)]
    return {
        "views_compared": len(per_view),
        "max": float(np.max(per_view)),
        "median": float(np.median(per_view)),
        "mean": float(np.mean(per_view)),
        "per_view_max": [float(f"{x:.4g}") for x in per_view],
    }


@dataclass
class Run:
    settings: Settings
    scene: object = None
    grid: VolumeGrid = None
    roi: dict = None
    mask: np.ndarray = None
    calibration: Calibration = None
    device: object = None
    results: dict = field(default_factory=dict)
    volumes: dict = field(default_factory=dict)


def run(settings: Settings, keep_volumes: bool = False) -> Run:
    """The whole experiment; returns the numbers (``Run.results``) and, optionally, the HU volumes."""
    from xray_projector.compute.opencl.projector import Projector

    state = Run(settings)
    t_start = time.perf_counter()
    t0 = time.perf_counter()
    scene = build_scene(settings)
    state.scene = scene
    geometry = scene.geometry
    triangles = sum(len(o.triangles) for o in scene.objects)
    n = settings.voxels
    state.grid = VolumeGrid((n, n, n), (settings.voxel_mm,) * 3)
    say(f"scene: {len(scene.objects)} surfaces, {triangles} triangles at t = 0 ({time.perf_counter() - t0:.1f} s); "
        f"{geometry.views} views, detector {geometry.width}x{geometry.height} of {settings.pixel_mm:g} mm; "
        f"volume {n}^3 of {settings.voxel_mm:g} mm")
    state.roi = choose_roi(scene, settings.voxel_mm, settings.roi_fraction)
    state.mask = roi_mask(state.grid, state.roi)
    roi = state.roi
    say(f"LV ROI: sphere r = {roi['radius_mm']:g} mm at {roi['center_mm']} ({int(state.mask.sum())} voxels), "
        f"clearance {roi['clearance_mm']:.1f} mm (nearest boundary: {roi['nearest_boundary']}); "
        f"centre inside {roi['inside']}, material {roi['owner_material']}")
    state.calibration, cal_source = calibration()
    expected = float(state.calibration.to_hu(scene.materials["blood"].mu))

    if settings.reference_views is None or settings.reference_views >= geometry.views:
        ref_slots = list(range(geometry.views))
    elif settings.reference_views <= 0:
        ref_slots = []
    else:
        ref_slots = sorted(set(np.linspace(0, geometry.views, settings.reference_views, endpoint=False).astype(int)))
    reference = None
    if ref_slots:
        reference = reference_projections(scene, ref_slots, settings.workers, settings.cache_dir)
        if reference["unpaired"].sum():
            say(f"WARNING: the reference has {int(reference['unpaired'].sum())} unpaired rays")

    variants = {}
    queue = None
    hu_volumes = {}
    for name, description, options in VARIANTS:
        t0 = time.perf_counter()
        projector = Projector(device=settings.device, **options)
        projector.render(scene, views=[0])  # build, allocate, warm up
        setup = time.perf_counter() - t0
        if queue is None:
            queue = projector.queue
            state.device = projector.device
            say(f"device: {projector.device.name.strip()} ({projector.device.platform.name.strip()})")
        t0 = time.perf_counter()
        last = [0]

        def progress(done, total, name=name, t0=t0):
            tenth = done * 10 // total
            if tenth > last[0]:
                last[0] = tenth
                say(f"  {name}: {done}/{total} views, {time.perf_counter() - t0:.1f} s")

        projections = projector.render(scene, progress=progress)["line_integral"]
        projection_s = time.perf_counter() - t0
        unpaired = int(projector.stats.unpaired_pixels)
        volume, filter_s, backprojection_s = reconstruct(projections, geometry, state.grid, queue, settings.filter)
        hu = state.calibration.to_hu(volume)
        entry = {
            "description": description,
            "projector_options": options,
            **roi_stats(hu, state.mask),
            "unpaired_pixels": unpaired,
            "times_s": {"setup": setup, "projection": projection_s, "projection_ms_per_view": projection_s * 1e3 / geometry.views,
                        "filtering": filter_s, "backprojection": backprojection_s,
                        "total": projection_s + filter_s + backprojection_s},
        }
        if reference is not None:
            entry["line_integral_difference"] = line_integral_differences(projections, reference["line_integral"], ref_slots)
        variants[name] = entry
        hu_volumes[name] = hu
        say(f"{name}: mean {entry['mean_hu']:.3f} HU, std {entry['std_hu']:.3f} HU; projection {projection_s:.1f} s, "
            f"filter {filter_s:.1f} s, backprojection {backprojection_s:.1f} s")
        del projections, projector

    if reference is not None and len(ref_slots) == geometry.views:
        volume, filter_s, backprojection_s = reconstruct(reference["line_integral"], geometry, state.grid, queue,
                                                         settings.filter)
        hu = state.calibration.to_hu(volume)
        proj_cpu = float(reference["seconds_per_view"].sum())
        variants["reference"] = {
            "description": "float64 ray caster (compute/reference.py), one view per process",
            **roi_stats(hu, state.mask),
            "unpaired_pixels": int(reference["unpaired"].sum()),
            "times_s": {"projection": proj_cpu, "projection_note": "sum of per-view seconds on one core each "
                        "(when computed; cached views keep their original time)",
                        "projection_wall_this_run": reference["wall_s"], "workers": settings.workers,
                        "views_computed_this_run": reference["computed"], "views_from_cache": reference["cached"],
                        "filtering": filter_s, "backprojection": backprojection_s,
                        "total": proj_cpu + filter_s + backprojection_s},
        }
        hu_volumes["reference"] = hu
        say(f"reference: mean {variants['reference']['mean_hu']:.3f} HU, std {variants['reference']['std_hu']:.3f} HU")
        for name in list(variants):
            if name != "reference":
                d = (hu_volumes[name] - hu)[state.mask]
                variants[name]["difference_to_reference"] = {"mean_hu": float(d.mean()), "std_hu": float(d.std(ddof=1))}
        ours, ref = variants["ours"], variants["reference"]
        targets = {
            "std_difference_hu": ours["std_hu"] - ref["std_hu"],
            "mean_difference_hu": ours["mean_hu"] - ref["mean_hu"],
            "std_within_0.05": abs(ours["std_hu"] - ref["std_hu"]) <= TARGET_STD_HU,
            "mean_within_0.1": abs(ours["mean_hu"] - ref["mean_hu"]) <= TARGET_MEAN_HU,
        }
    elif reference is not None:
        variants["reference"] = {"description": f"float64 ray caster on {len(ref_slots)} views only: no reconstruction",
                                 "unpaired_pixels": int(reference["unpaired"].sum()),
                                 "times_s": {"projection": float(reference["seconds_per_view"].sum())}}
        targets = None
    else:
        targets = None

    if keep_volumes:
        state.volumes = hu_volumes
    s = settings
    state.results = {
        "benchmark": "reconstruction (paper Table 3)",
        "reduced": s.reduced,
        "settings": {
            "scene": "sample_scenes/heart_phantom.json, static at t = 0, meshes tessellated once (float64)",
            "triangles": triangles,
            "chord_tolerance_mm": s.tolerance_mm if s.tolerance_mm is not None else "scene default (0.1 pixel at isocentre)",
            "views": geometry.views, "arc_deg": 360.0, "sid_mm": 800.0, "sdd_mm": 1200.0,
            "detector": [geometry.width, geometry.height], "pixel_mm": s.pixel_mm,
            "volume": [n, n, n], "voxel_mm": s.voxel_mm, "filter": s.filter, "energy_keV": ENERGY_KEV, "noise": None,
            "reference_views": len(ref_slots), "workers": s.workers,
        },
        "calibration": {"mu_water_per_mm": state.calibration.mu_water, "mu_air_per_mm": state.calibration.mu_air,
                        "source": cal_source},
        "blood_expected_hu": expected,
        "roi": {**roi, "voxels": int(state.mask.sum())},
        "variants": variants,
        "targets": targets,
        "paper_table3": PAPER_TABLE3,
        "wall_s": time.perf_counter() - t_start,
    }
    return state


# --------------------------------------------------------------------------- output


def print_table(results: dict) -> None:
    v = results["variants"]
    say("")
    say(f"blood expected {results['blood_expected_hu']:.2f} HU; ROI {results['roi']['voxels']} voxels "
        f"(sphere r {results['roi']['radius_mm']:g} mm at {results['roi']['center_mm']})")
    head = (f"{'variant':14} {'mean HU':>9} {'std HU':>8} {'diff std':>9} {'max|dp|':>9} {'proj s':>8} "
            f"{'filter s':>9} {'bp s':>7} {'total s':>8}")
    say(head)
    for name in ("reference", "ours", "integer_depth"):
        if name not in v or "mean_hu" not in v[name]:
            continue
        e = v[name]
        diff = e.get("difference_to_reference", {}).get("std_hu")
        dp = e.get("line_integral_difference", {}).get("max")
        t = e["times_s"]
        say(f"{name:14} {e['mean_hu']:9.3f} {e['std_hu']:8.3f} {'-' if diff is None else f'{diff:.3f}':>9} "
            f"{'-' if dp is None else f'{dp:.2e}':>9} {t['projection']:8.1f} {t['filtering']:9.1f} "
            f"{t['backprojection']:7.1f} {t['total']:8.1f}")
    paper = results["paper_table3"]
    say("paper: " + "; ".join(f"{k} {p['mean_hu']} / {p['std_hu']} HU" for k, p in paper.items()))
    t = results["targets"]
    if t:
        say(f"targets: std(ours) - std(ref) = {t['std_difference_hu']:+.3f} HU "
            f"({'ok' if t['std_within_0.05'] else 'MISSED'}, limit 0.05); "
            f"mean(ours) - mean(ref) = {t['mean_difference_hu']:+.3f} HU "
            f"({'ok' if t['mean_within_0.1'] else 'MISSED'}, limit 0.1)")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None, help="OpenCL device spec (default: the projector's default)")
    parser.add_argument("--views", type=int, default=FULL_VIEWS)
    parser.add_argument("--voxels", type=int, default=FULL_VOXELS, help="voxels per axis over 256 mm")
    parser.add_argument("--detector-scale", type=float, default=1.0,
                        help="detector 640/s x 480/s pixels of 0.75 s mm")
    parser.add_argument("--tolerance", type=float, default=None, help="chord tolerance, mm (default: the scene's)")
    parser.add_argument("--filter", default="shepp-logan", help="FDK window: shepp-logan (the paper's), ram-lak, "
                        "cosine, hann")
    parser.add_argument("--reference-views", default="all",
                        help="'all', or N evenly spaced views for the reference (no reference FDK then), 0: none")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes for the reference")
    parser.add_argument("--no-cache", action="store_true", help="do not read or write bench/results/.cache")
    parser.add_argument("--out", default=str(RESULTS_DIR))
    args = parser.parse_args(argv)
    ref_views = None if args.reference_views == "all" else int(args.reference_views)
    settings = Settings(views=args.views, voxels=args.voxels, detector_scale=args.detector_scale,
                        tolerance_mm=args.tolerance, filter=args.filter, device=args.device, reference_views=ref_views,
                        workers=max(1, args.workers), cache_dir=None if args.no_cache else str(CACHE_DIR))
    state = run(settings)
    sys.path.insert(0, str(HERE))
    from machine import machine_info, slug, write_result

    record = {**state.results, "machine": machine_info(state.device)}
    path = write_result(args.out, f"reconstruction-{slug(state.device.name)}", record)
    print_table(state.results)
    say(f"{'REDUCED run' if state.results['reduced'] else 'full-size run'}; total {state.results['wall_s']:.0f} s; "
        f"wrote {path}")


if __name__ == "__main__":
    main()
