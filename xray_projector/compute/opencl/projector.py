"""The append-buffer projector: scene meshes in, per-view line integrals out.

Per view, on the device: project the vertices (kernels/project.cl), draw
every triangle into a per-pixel linked list of crossings
(kernels/rasterize.cl), then sort and resolve each pixel's list into path
lengths (kernels/resolve.cl). Views go in batches: each stage's launch draws
several views of a batch side by side (the launch's last dimension; as many as
the memory budget holds), and the host reads back the batch's images and five
counters per view in one go. The
counters prove that nothing was dropped: a view whose append buffer or
scratch pool overflowed is re-run with more room, or in detector tiles when
the room needed exceeds the memory budget. A result never silently lacks
crossings.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from .blas_threads import one_blas_thread_on_cpu
from .device import (build_program, choose_device, draws_row_spans, draws_views_side_by_side, enqueue_copy, is_gpu,
                     large_triangle_pixels, new_kernel, rasterize_strategy, uses_pinned_staging)
from .volumes import VOLUME_BIT, VolumeTables, volume_numbers, volume_tables
from ..errors import DeviceError, SceneError
from ..geometry import box_corners, column_matrices, orientation_sign, point_box, reaching_behind

log = logging.getLogger(__name__)

FRAGMENT_BYTES = 12  # struct Fragment in kernels/fragments.h
GRADIENT_FRAGMENT_BYTES = 16  # with -DFRAGMENT_TRIANGLE: the gradient program's fragments keep their triangle
GRADIENT_RECORD_DOUBLES = 9  # per fragment, kernels/gradient.cl: the three corners' gradients
VIEW_PARAMS = 32  # doubles per view, kernels/project.cl
COLUMN_LINE = 29  # in a cylindrical view's column blocks: the flat u of the column's line (kernels/rasterize.cl)
COUNTERS_PER_VIEW = 5  # kernels/fragments.h, as the indices below
COUNTER_TAIL, COUNTER_SCRATCH, COUNTER_LARGE, COUNTER_UNPAIRED, COUNTER_STRADDLING = range(COUNTERS_PER_VIEW)
TILE_COUNTERS = 3  # the first three counters (tail, scratch, large) start again in each tile of a tiled view
NULL_NODE = 0xFFFFFFFF
STRATEGIES = ("auto", "local", "global")  # auto: the device's own (device.rasterize_strategy)
KERNEL_FILES = ("fragments.h", "project.cl", "rasterize.cl", "resolve.cl")
GRADIENT_FILES = KERNEL_FILES + ("gradient.cl",)


@dataclass
class PackedMeshes:
    """All objects of a scene, concatenated for the device.

    Static objects' vertices come first (``static_count`` of them, shared by
    every view); moving objects' vertices follow and are replaced for every
    scene time (``moving``: object index, offset after the static block,
    count).
    """

    vertices: np.ndarray  # (N, 4) float64, relative to the local origin, at the packing time
    triangles: np.ndarray  # (M, 4) uint32: three corners and the object index
    static_count: int
    moving: list[tuple[int, int, int]]
    runs: np.ndarray  # (objects, 3) int64 in packing order: object index, first triangle, triangle count
    vertex_runs: np.ndarray  # (objects, 3) int64 in packing order: object index, first vertex, vertex count

    @property
    def moving_count(self) -> int:
        return len(self.vertices) - self.static_count


@dataclass
class ViewStats:
    fragments: int = 0
    scratch_words: int = 0
    unpaired_pixels: int = 0
    tiles: int = 1
    reruns: int = 0
    drawn_triangles: int = 0  # after object culling
    view: int = -1  # the scene's view index


@dataclass
class RenderStats:
    views: list[ViewStats] = field(default_factory=list)
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    # (start, end) of every profiled command on the device clock, in ns: the device's timeline
    spans: list[tuple[int, int]] = field(default_factory=list)

    @property
    def unpaired_pixels(self) -> int:
        return sum(v.unpaired_pixels for v in self.views)

    @property
    def blank_views(self) -> list[int]:
        """The scene views of the last render where no triangle covered a pixel centre."""
        return [v.view for v in self.views if v.fragments == 0]


def column_stats(stats: RenderStats, views: list[int], width: int) -> RenderStats:
    """The statistics of a render of one-column views (``Projector._render_columns``), per scene
    view: its columns' counts summed, its most tiles."""
    merged = []
    for k, view in enumerate(views):
        own = stats.views[k * width:(k + 1) * width]
        merged.append(ViewStats(fragments=sum(c.fragments for c in own), scratch_words=max(c.scratch_words for c in own),
                                unpaired_pixels=sum(c.unpaired_pixels for c in own), tiles=max(c.tiles for c in own),
                                reruns=sum(c.reruns for c in own), drawn_triangles=sum(c.drawn_triangles for c in own),
                                view=view))
    return RenderStats(views=merged, stage_ms=stats.stage_ms, spans=stats.spans)


def warn_blank_views(source: str, views) -> None:
    """One warning naming the views that drew no triangle (their images are empty)."""
    views = sorted(views)
    if not views:
        return
    shown = ", ".join(map(str, views[:20])) + (f" and {len(views) - 20} more" if len(views) > 20 else "")
    log.warning("%s: view%s %s: no triangle drawn (every object is off the detector or behind the source); "
                "the image%s empty", source, "s" if len(views) > 1 else "", shown,
                "s are" if len(views) > 1 else " is")


@dataclass(eq=False)
class PreparedScene:
    """``Projector.prepare``'s result: what the renders of one scene share."""

    objects: list  # the scene's object list, to check a render is given its own scene
    times: np.ndarray  # view times the tessellation state was prepared for
    objects_table: np.ndarray
    mu: np.ndarray
    materials: list[str]
    origin: np.ndarray
    packed: PackedMeshes
    tessellators: dict
    corners: np.ndarray  # (objects, 8, 3): boxes for culling and each view's depth reference
    volumes: VolumeTables  # the voxel volumes' tables (kernels/resolve.cl)


def object_table(scene) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Per object (material index, rank); mu per material; material names.

    Ranks are unique: higher priority wins, among equals the object listed
    first. The resolve kernel compares ranks only. A volume's material index is its number
    among the volumes with VOLUME_BIT set (its materials are in its volume table).
    """
    materials = scene.material_names()
    index = {name: k for k, name in enumerate(materials)}
    order = sorted(range(len(scene.objects)), key=lambda k: (-scene.objects[k].priority, k))
    rank = np.empty(len(scene.objects), dtype=np.uint32)
    rank[order] = np.arange(len(order), 0, -1, dtype=np.uint32)
    volumes = volume_numbers(scene.objects)
    material = [VOLUME_BIT | volumes[k] if k in volumes else index[o.material] for k, o in enumerate(scene.objects)]
    table = np.array([[material[k], rank[k]] for k in range(len(scene.objects))], dtype=np.uint32)
    mu = np.array([scene.materials[m].mu for m in materials], dtype=np.float32)
    return table.reshape(-1, 2), mu, materials


def local_origin(scene) -> np.ndarray:
    """Centre of the scene's bounding box at its first view time (float64).

    Vertices are kept in float64 relative to it, so a scene far from the
    world origin keeps its digits; depths use each view's own reference
    (``depth_reference``).
    """
    t = float(scene.geometry.times[0]) if scene.geometry.views else 0.0
    boxes = np.array([point_box(obj.mesh_at(t)[0]) for obj in scene.objects], dtype=np.float64).reshape(-1, 2, 3)
    return (boxes[:, 0].min(axis=0) + boxes[:, 1].max(axis=0)) / 2.0


def pack_meshes(scene, time: float, origin: np.ndarray) -> PackedMeshes:
    """Every object's mesh at ``time`` in one vertex and one triangle array, static objects
    first, written in place (the blocks' concatenation and the copy into the (N, 4) layout
    were most of a large mesh scene's set-up)."""
    order = [k for k, o in enumerate(scene.objects) if o.is_static]
    order += [k for k, o in enumerate(scene.objects) if not o.is_static]
    meshes = [(k, *scene.objects[k].mesh_at(time)) for k in order]
    vertex_count = sum(len(v) for _, v, _ in meshes)
    if vertex_count >= 2**31:
        raise SceneError(f"{scene.source}: {vertex_count} vertices exceed the projector's 31-bit indices")
    vertices = np.empty((vertex_count, 4), dtype=np.float64)
    vertices[:, 3] = 0.0
    triangles = np.empty((sum(len(t) for _, _, t in meshes), 4), dtype=np.uint32)
    moving, runs, vertex_runs = [], [], []
    offset = first_triangle = static_count = 0
    for k, mesh_vertices, mesh_triangles in meshes:
        if scene.objects[k].is_static:
            static_count += len(mesh_vertices)
        else:
            moving.append((k, offset - static_count, len(mesh_vertices)))
        np.subtract(mesh_vertices, origin, out=vertices[offset : offset + len(mesh_vertices), :3])
        block = triangles[first_triangle : first_triangle + len(mesh_triangles)]
        block[:, :3] = mesh_triangles + offset
        block[:, 3] = k
        runs.append((k, first_triangle, len(mesh_triangles)))
        vertex_runs.append((k, offset, len(mesh_vertices)))
        first_triangle += len(mesh_triangles)
        offset += len(mesh_vertices)
    return PackedMeshes(vertices, triangles, static_count, moving,
                        np.array(runs, dtype=np.int64).reshape(-1, 3), np.array(vertex_runs, dtype=np.int64).reshape(-1, 3))


def object_corners(scene) -> np.ndarray:
    """(objects, 8, 3): the corners of a box holding each object at every scene time."""
    boxes = np.array([obj.bounds() for obj in scene.objects], dtype=np.float64)  # (objects, 2, 3)
    # a margin for float32 device tessellation rounding just outside the exact box
    pad = 1e-3 + 1e-6 * np.abs(boxes).max(axis=(1, 2))
    boxes = boxes + np.stack([-pad, pad], axis=1)[:, :, None]
    return box_corners(boxes)


def visible_objects(corners: np.ndarray, matrices: np.ndarray, width: int, height: int, u_bounds=None):
    """Per view of a batch ((n, 3, 4) matrices) and object: may it draw a pixel of the view
    (``keep``), and is its box wholly in front of the source (``in_front``)? Two (n, objects)
    boolean arrays, worked out for the whole batch at once (per view, the reductions' calls
    cost more than their arithmetic); each view's corners are projected by the same (8, 3) @
    (3, 3) products as alone.

    Not kept when its box lies entirely behind the source plane, or entirely
    in front of it and projecting beyond one detector edge: a box wholly in
    front projects inside the convex hull of its projected corners, so no
    pixel centre can be hit. Boxes crossing the source plane are kept (the
    kernel reports straddling triangles).

    ``u_bounds`` ((n, 2), a cylindrical view's first and last column line in its flat view's
    u, ``column_parameters``) replaces the detector's ``(0, width - 1)``: the flat u grows
    with the angle about the cylinder's axis, so a box beyond one of them misses every column.
    """
    m = np.asarray(matrices, dtype=np.float64)
    h = corners[None] @ np.swapaxes(m[:, None, :, :3], -1, -2) + m[:, None, None, :, 3]  # (n, objects, 8, 3)
    w = h[..., 2]
    in_front = np.all(w > 0, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = h[..., 0] / w, h[..., 1] / w
    u_lo, u_hi = (0, width - 1) if u_bounds is None else (u_bounds[:, :1, None], u_bounds[:, 1:, None])
    off_detector = in_front & (np.all(u < u_lo, axis=-1) | np.all(u > u_hi, axis=-1)
                               | np.all(v < 0, axis=-1) | np.all(v > height - 1, axis=-1))
    return ~(off_detector | np.all(w <= 0, axis=-1)), in_front


def depth_reference(corners: np.ndarray, visible, origin: np.ndarray) -> np.ndarray:
    """The point a view measures depths from: the centre of the boxes of the objects it draws
    (``visible_objects``), of those wholly in front of the source when there are any (a box
    crossing the source plane belongs to an object beside the source, as load_scene refuses
    any reaching behind it), else the local origin. Depths are float32, so an object outside
    the view, however far, costs the others no digits."""
    keep, in_front = visible
    chosen = keep & in_front if (keep & in_front).any() else keep
    if not chosen.any():
        return origin
    seen = corners[chosen].reshape(-1, 3)
    return (seen.min(axis=0) + seen.max(axis=0)) / 2.0


def visible_runs(packed: PackedMeshes, keep: np.ndarray):
    """Object culling for one view: ``(runs, triangles)`` with ``runs`` (R, 2) uint32 of
    (first triangle, work-items before it) over the objects ``keep`` marks
    (``visible_objects``). Neighbouring kept objects merge into one run.
    """
    runs, items = [], 0
    for obj, first, count in packed.runs:
        if not keep[obj] or count == 0:
            continue
        if runs and runs[-1][2] == first:  # continues the previous run
            runs[-1][2] = first + count
        else:
            runs.append([first, items, first + count])
        items += count
    table = np.array([(first, before) for first, before, _ in runs] or [(0, 0)], dtype=np.uint32)
    return table, items


def inverses_and_sources(matrices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``inv(M)`` and the source position (``geometry.source_position``) of each of a batch's
    (n, 3, 4) matrices, in one LAPACK call each: called per view, these two small solves
    were most of the host's per-view work. The same routine (LU with partial pivoting) per
    matrix, so the values are those of one call per view, bit for bit."""
    m = np.asarray(matrices, dtype=np.float64)
    return np.linalg.inv(m[:, :, :3]), -np.linalg.solve(m[:, :, :3], m[:, :, 3:])[..., 0]


def view_parameters(matrix: np.ndarray, origin: np.ndarray, detector: tuple[int, int],
                    reference: np.ndarray, inverse: np.ndarray, source: np.ndarray) -> np.ndarray:
    """The VIEW_PARAMS doubles of one view, relative to the local origin; depths measured
    from ``reference`` (``depth_reference``); ``inverse`` and ``source`` from
    ``inverses_and_sources``."""
    p = np.asarray(matrix, dtype=np.float64)
    shifted = p.copy()
    shifted[:, 3] = p[:, :3] @ origin + p[:, 3]
    params = np.zeros(VIEW_PARAMS, dtype=np.float64)
    params[0:12] = shifted.ravel()
    params[12:21] = inverse.ravel()
    params[21:24] = source - origin
    params[24] = orientation_sign(p)
    params[25] = float(sum(detector))  # scales the rasterizer's edge rounding tolerance
    params[26:29] = np.asarray(reference, dtype=np.float64) - source
    return params


def column_parameters(geometry, view: int, origin: np.ndarray) -> np.ndarray:
    """(W, VIEW_PARAMS): a cylindrical view's column blocks for kernels/rasterize.cl's
    rasterize_columns, each the one-column flat view of ``geometry.column_matrices`` (its
    exact rays) as ``view_parameters`` lays it out, and at COLUMN_LINE the view's flat u of
    the column's line of pixel centres. The depth reference ([26:29]) is left to the caller:
    it follows from culling, which needs the column lines first."""
    flat = geometry.matrices[view]
    columns = column_matrices(flat, geometry.width, geometry.pixel_size, geometry.detector_radius)
    inverses, sources = inverses_and_sources(columns)
    blocks = np.zeros((len(columns), VIEW_PARAMS), dtype=np.float64)
    moved = columns.copy()
    moved[:, :, 3] += np.einsum("cij,j->ci", columns[:, :, :3], origin)
    blocks[:, 0:12] = moved.reshape(-1, 12)
    blocks[:, 12:21] = inverses.reshape(-1, 9)
    blocks[:, 21:24] = sources - origin
    blocks[:, 24] = np.sign(np.linalg.det(columns[:, :, :3]))
    blocks[:, 25] = 1.0 + geometry.height  # the edge rounding scale of a one-column view
    line = inverses[:, :, 2] @ flat[:, :3].T  # the direction of each column's centre at v = 0, in the flat view
    blocks[:, COLUMN_LINE] = line[:, 0] / line[:, 2]
    return blocks


def row_bands(height: int, count: int) -> list[tuple[int, int]]:
    """Split rows into ``count`` bands of nearly equal height: (y0, rows)."""
    edges = np.linspace(0, height, count + 1).round().astype(int)
    return [(int(a), int(b - a)) for a, b in zip(edges[:-1], edges[1:]) if b > a]


@dataclass
class _Targets:
    """A render's host arrays, (views, ...) in render order, and the detector's sizes."""

    width: int
    height: int
    n_materials: int
    line: np.ndarray
    inten: np.ndarray | None  # (views, H, W), when intensities are wanted
    paths: np.ndarray | None  # (views, materials, H, W), when path lengths are wanted

    @property
    def pixels(self) -> int:
        return self.width * self.height

    @property
    def want_intensity(self) -> bool:
        return self.inten is not None

    @property
    def want_paths(self) -> bool:
        return self.paths is not None


@dataclass
class _HostBatch:
    """The host's part of one batch, worked out while the device draws the batch before it
    (``Projector._host_batch``): scene views, their rows in the render's arrays, one slice of
    the moving block per distinct time (``slices``: time -> slice), the moving vertices the
    host evaluates (``blocks``: (vertex offset, (count, 4) float64)), view parameters, each
    view's visible runs (``visible_runs``) and, on a cylindrical detector, its column blocks
    (``columns``: (views, W, VIEW_PARAMS), ``column_parameters``)."""

    views: list[int]
    slots: list[int]
    slices: dict
    shifts: list[int]
    blocks: list[tuple[int, np.ndarray]]
    params: np.ndarray
    run_tables: list[tuple[np.ndarray, int]]
    columns: np.ndarray | None = None


@dataclass
class _Batch:
    """One batch of views: scene view indices, their rows in the render's arrays, the
    vertex shift of each view's moving block, view parameters and visible runs
    (``_upload_runs``: per view (offset, runs, triangles)); a cylindrical detector's column
    blocks (``_HostBatch.columns``)."""

    views: list[int]
    slots: list[int]
    shifts: list[int]
    params: np.ndarray
    runs: list[tuple[int, int, int]]
    columns: np.ndarray | None = None

    @property
    def draws(self) -> np.ndarray:
        """(views, 4) uint32, the kernels' ``draws`` table (kernels/fragments.h): per view its
        moving-vertex shift, first run, runs and visible triangles."""
        return np.array([(shift, *runs) for shift, runs in zip(self.shifts, self.runs)], dtype=np.uint32).reshape(-1, 4)


@dataclass
class _Drawn:
    """A batch whose first pass is enqueued (``Projector._draw_batch``), its counters on their
    way to ``counters`` (``counters_read``: the read's event), not yet checked (``_settle``):
    its host part (to upload again for a redraw), buffers, the pools' sizes it was drawn with
    (fragments, scratch words) and each view slot's tiles."""

    host: "_HostBatch"
    batch: "_Batch"
    bufs: "_GroupBuffers"
    counters: np.ndarray
    counters_read: object
    sizes: tuple[int, int]
    tiles: dict


@dataclass
class _GroupBuffers:
    """The device buffers a batch's tiles draw with: view parameters, its ``draws`` table,
    counters, the scene's object and mu tables, the images, and a cylindrical detector's
    column blocks (None on a flat one)."""

    params: object
    draws: object
    counters: object
    objects: object
    mu: object
    line: object
    intensity: object
    paths: object
    columns: object = None


@dataclass
class _Pools:
    """One pass over a batch: the append buffer (``capacity`` fragments) and the sort
    scratch pool (``scratch_words`` words), each a launch's slot's share of its buffer."""

    nodes: object
    capacity: int
    scratch: object
    scratch_words: int


@dataclass
class _Tile:
    """Rows ``y0`` to ``y0 + rows`` and columns ``x0`` to ``x0 + width`` of view slots ``k``
    to ``k + slots`` of the batch, drawn side by side in one launch per stage; ``checked``:
    the (one) view is drawn in tiles; ``runs``: the (offset, count, triangles) in the ``runs``
    buffer of each of its views."""

    k: int
    slots: int
    x0: int
    y0: int
    width: int
    rows: int
    checked: bool
    runs: list[tuple[int, int, int]]

    @property
    def triangles(self) -> int:
        """The most visible triangles of its views: the launch's first dimension."""
        return max(triangles for _, _, triangles in self.runs)


class Projector:
    """Holds the context, compiled programs and reusable device buffers."""

    gradients = False  # GradientProjector: fragments keep their triangle, and the backward kernel

    def __init__(
        self,
        device=None,
        strategy: str = "auto",
        batch_views: int = 8,
        private_capacity: int = 64,
        max_fragments: int | None = None,
        initial_fragments_per_pixel: float = 8.0,
        min_fragments: int = 2**16,
        profile: bool = False,
        depth_precision: str = "double",
        device_tessellation: bool | None = None,
        depth_quantum_mm: float | None = None,
        cull_objects: bool = True,
    ):
        import pyopencl as cl

        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, not {strategy!r}")
        self.cl = cl
        self.device = device if isinstance(device, cl.Device) else choose_device(device)
        self.context = cl.Context([self.device])
        props = cl.command_queue_properties.PROFILING_ENABLE if profile else 0
        self.queue = cl.CommandQueue(self.context, properties=props)
        self.profile = profile
        self.strategy = rasterize_strategy(self.device) if strategy == "auto" else strategy
        self.batch_views = max(1, int(batch_views))
        self.private_capacity = int(private_capacity)
        if depth_precision not in ("float", "double"):
            raise ValueError(f"depth_precision must be 'float' or 'double', not {depth_precision!r}")
        options = [f"-DPRIVATE_CAPACITY={self.private_capacity}",
                   f"-DLARGE_TRIANGLE_PIXELS={large_triangle_pixels(self.device)}"]
        if depth_precision == "double":
            options.append("-DDEPTH_DOUBLE")
        if draws_row_spans(self.device):
            options.append("-DROW_SPANS")
        if depth_quantum_mm:
            # Only to reproduce the paper's integer-depth contrast (Tables 2 and 3).
            options.append(f"-DDEPTH_QUANTUM={float(depth_quantum_mm)!r}")
        # The gradient program's fragments keep their triangle (GradientProjector); the
        # forward program's stay 12 bytes, so rendering without gradients costs what it did.
        self.fragment_bytes = GRADIENT_FRAGMENT_BYTES if self.gradients else FRAGMENT_BYTES
        if self.gradients:
            options.append("-DFRAGMENT_TRIANGLE")
        self.program = build_program(self.context, GRADIENT_FILES if self.gradients else KERNEL_FILES, tuple(options))
        names = ["project_vertices", "rasterize_global", "rasterize_local", "rasterize_large", "rasterize_columns",
                 "resolve"]
        self.kernels = {name: new_kernel(self.program, name)
                        for name in names + (["resolve_gradient"] if self.gradients else [])}
        # The append buffer may take a quarter of the device memory (and no
        # more than one allocation allows); views needing more are tiled.
        device_limit = min(self.device.max_mem_alloc_size, self.device.global_mem_size // 4) // self.fragment_bytes
        self.node_budget = int(min(max_fragments, device_limit) if max_fragments else device_limit)
        self.fragments_per_pixel = float(initial_fragments_per_pixel)
        self.min_fragments = int(min_fragments)
        self.group_size = 64
        # Work-groups that share the large triangles of a view: a few per compute unit.
        self.large_group_size = 64
        self.large_groups = 4 * self.device.max_compute_units
        self._buffers: dict[str, tuple[int, object]] = {}
        # Moving NURBS surfaces are tessellated on a GPU (float32, no host round
        # trip); on a CPU device the float64 host evaluation is as fast.
        self.device_tessellation = is_gpu(self.device) if device_tessellation is None else bool(device_tessellation)
        self.cull_objects = bool(cull_objects)
        self.stats = RenderStats()
        self._i0 = 1.0
        self._vertex_buffer = None
        self._resident = None  # the PreparedScene whose tables and meshes the device holds
        self._origin = np.zeros(3)
        self._events = []
        self._reads = []  # the running render's non-blocking image read-backs
        # Copies through host-pinned memory (opencl/staging.py), made at the first render;
        # the attribute may be set before a render to compare both ways.
        self.pinned_staging = uses_pinned_staging(self.device)
        self._pinned = None
        # Views drawn side by side in one launch per stage (the device rule); the attribute may be
        # set before a render to compare both ways.
        self.side_by_side = draws_views_side_by_side(self.device)

    # -- device memory -------------------------------------------------

    def _buffer(self, name: str, nbytes: int):
        """A device buffer of at least ``nbytes``, reused across views and runs."""
        nbytes = max(int(nbytes), 16)
        have = self._buffers.get(name)
        if have is None or have[0] < nbytes:
            self._buffers[name] = (nbytes, self.cl.Buffer(self.context, self.cl.mem_flags.READ_WRITE, nbytes))
        return self._buffers[name][1]

    @property
    def device_bytes(self) -> int:
        """Bytes of device memory the projector holds now (its peak so far)."""
        return sum(size for size, _ in self._buffers.values())

    @property
    def pinned_bytes(self) -> int:
        """Bytes of host-pinned staging memory the projector holds now (opencl/staging.py)."""
        return 0 if self._pinned is None else self._pinned.nbytes

    def _upload(self, name: str, array: np.ndarray):
        array = np.ascontiguousarray(array)
        buf = self._buffer(name, array.nbytes)
        self._write(buf, array)
        return buf

    def _write(self, buffer, array: np.ndarray, dst_offset: int = 0) -> None:
        """Write ``array`` to ``buffer`` at ``dst_offset`` bytes without waiting: through pinned
        staging where the device rule says so, else straight from the host array."""
        if self.pinned_staging:
            self._staging_buffers().uploads.write(buffer, array, dst_offset)
        else:
            enqueue_copy(self.queue, buffer, array, dst_offset=dst_offset, is_blocking=False)

    def _staging_buffers(self):
        """The projector's pinned staging (opencl/staging.py), made once."""
        if self._pinned is None:
            from .staging import PinnedStaging

            self._pinned = PinnedStaging(self.queue)
        return self._pinned

    def release_staging(self) -> None:
        """Unmap and free the pinned staging buffers (made again by the next render that uses them)."""
        if self._pinned is not None:
            self._pinned.release()
            self._pinned = None

    def _timed(self, stage: str, event):
        if self.profile:
            self._events.append((stage, event))

    # -- rendering ------------------------------------------------------

    def prepare(self, scene) -> "PreparedScene":
        """What every render of ``scene`` shares: tables, packed meshes, tessellation
        state and culling boxes. Pass it to ``render(prepared=...)`` to render chunks of
        one sweep (or the same views on other geometries with the same times: focal
        spot samples, sub-pixel rays) without redoing that work and its uploads."""
        objects, mu, materials = object_table(scene)
        origin = local_origin(scene)
        times = np.asarray(scene.geometry.times, dtype=np.float64)
        packed = pack_meshes(scene, float(times[0]) if len(times) else 0.0, origin)
        return PreparedScene(scene.objects, times.copy(), objects, mu, materials, origin, packed,
                             self._tessellators(scene, packed, origin),
                             object_corners(scene), volume_tables(scene, origin, {m: k for k, m in enumerate(materials)}))

    @one_blas_thread_on_cpu
    def render(self, scene, views=None, outputs=("line_integral",), progress=None,
               prepared: "PreparedScene | None" = None, warn_blank: bool = True) -> dict[str, np.ndarray]:
        """Project ``views`` (default all) of ``scene``; float32 arrays (views, H, W).

        Views that draw no triangle are named in a warning (``warn_blank=False``: not,
        for callers that render each view several times and warn once themselves;
        ``stats.blank_views`` lists them)."""
        geometry = scene.geometry
        views = list(range(geometry.views)) if views is None else [int(v) for v in views]
        for v in views:
            if not 0 <= v < geometry.views:
                raise SceneError(f"{scene.source}: view {v} does not exist (the scene has {geometry.views})")
        if geometry.cylindrical and volume_numbers(scene.objects):
            # the resolve kernel marches volumes along the view's flat rays: one-column views
            return self._render_columns(scene, views, outputs, progress, prepared, warn_blank)
        width, height = geometry.width, geometry.height
        want_paths = any(o == "path_length" or o.startswith("path_length.") for o in outputs)
        want_intensity = "intensity" in outputs
        unknown = [o for o in outputs if o not in ("line_integral", "intensity") and not o.startswith("path_length")]
        if unknown:
            raise SceneError(f"unknown output {unknown[0]!r} (known: line_integral, intensity, path_length)")
        if prepared is None:
            prepared = self.prepare(scene)
        elif prepared.objects is not scene.objects or not np.array_equal(prepared.times, geometry.times):
            raise ValueError("prepared belongs to another scene (other objects or view times)")
        materials, origin, packed = prepared.materials, prepared.origin, prepared.packed
        tessellators = prepared.tessellators
        self._origin = origin
        self.stats = RenderStats(views=[ViewStats(view=v) for v in views])
        self._events = []
        line = np.empty((len(views), height, width), dtype=np.float32)
        inten = np.empty_like(line) if want_intensity else None
        paths = np.empty((len(views), len(materials), height, width), dtype=np.float32) if want_paths else None

        self._i0 = float(scene.i0)
        if self._resident is not prepared:
            # The scene's tables and meshes stay on the device until another scene is rendered.
            self._upload("objects", prepared.objects_table)
            self._upload("mu", prepared.mu)
            self._upload("triangles", packed.triangles)
            self._vertex_buffer = self._upload("vertices", packed.vertices)
            self._upload("volume params", prepared.volumes.params)
            self._upload("volume dims", prepared.volumes.dims)
            self._upload("volume data", prepared.volumes.data)
            self._resident = prepared
        objects_buf, mu_buf = self._buffer("objects", 0), self._buffer("mu", 0)
        targets = _Targets(width, height, len(materials), line, inten, paths)
        self._reads = []
        if self._pinned is not None:
            self._pinned.reads.discard()  # a failed render's read-backs, not for these arrays
        host, drawn = self._host_batch(scene, prepared, views, 0), None
        while host is not None:
            if packed.moving:
                self._place_moving(packed, tessellators, host)
            runs = self._upload_runs(host.run_tables)
            batch = _Batch(host.views, host.slots, host.shifts, host.params, runs, host.columns)
            previous, drawn = drawn, self._draw_batch(packed, host, batch, targets, objects_buf, mu_buf)
            if previous is not None:  # the device draws this batch while the last one is checked
                self._settle(scene, packed, tessellators, previous, targets)
                if progress is not None:
                    progress(previous.host.slots[-1] + 1, len(views))
            # The next batch's host work (NURBS evaluation, culling, view parameters) runs
            # while the device draws this one.
            host = self._host_batch(scene, prepared, views, host.slots[-1] + 1)
        if drawn is not None:
            self._settle(scene, packed, tessellators, drawn, targets)
            if progress is not None:
                progress(len(views), len(views))
        for event in self._reads:
            event.wait()
        self._reads = []
        if self._pinned is not None:
            self._pinned.reads.land()
        results = {"line_integral": line}
        if want_intensity:
            results["intensity"] = inten
        if want_paths:
            for m, name in enumerate(materials):
                results[f"path_length.{name}"] = paths[:, m]
        self._collect_profile()
        if self.stats.unpaired_pixels:
            log.warning(
                "%s: %d pixels had unpaired entries/exits, their path lengths are unreliable "
                "(an open or inside-out mesh, or the source inside an object)",
                scene.source, self.stats.unpaired_pixels,
            )
        if warn_blank:
            warn_blank_views(scene.source, self.stats.blank_views)
        return results

    def _render_columns(self, scene, views, outputs, progress, prepared, warn_blank: bool) -> dict[str, np.ndarray]:
        """A cylindrical detector's views, each as W one-column flat views (``geometry.view_columns``:
        exact rays, every pixel in one view only, so the flat rasteriser's watertight inclusion
        holds), drawn W times as many to a batch and put back side by side. Only for scenes
        with volumes: the others draw all columns of a view in one launch (rasterize_columns)."""
        from dataclasses import replace

        from ..geometry import view_columns

        geometry, width = scene.geometry, scene.geometry.width
        if prepared is None:
            prepared = self.prepare(scene)
        elif prepared.objects is not scene.objects or not np.array_equal(prepared.times, geometry.times):
            raise ValueError("prepared belongs to another scene (other objects or view times)")
        columns = replace(scene, geometry=view_columns(geometry, views))
        by_column = replace(prepared, times=columns.geometry.times)
        if self._resident is prepared:
            self._resident = by_column  # the same tables and meshes: no second upload
        per_view = None if progress is None else (lambda done, _total: progress(done // width, len(views)))
        batch_views = self.batch_views
        self.batch_views = batch_views * width  # one batch draws as many pixels as batch_views flat views
        try:
            images = self.render(columns, None, outputs, per_view, by_column, warn_blank=False)
        finally:
            self.batch_views = batch_views
            if self._resident is by_column:
                self._resident = prepared  # what the device holds, for the next render of this scene
        self.stats = column_stats(self.stats, views, width)
        if warn_blank:
            warn_blank_views(scene.source, self.stats.blank_views)
        # (views * W, ..., H, 1) -> (views, ..., H, W)
        return {key: np.ascontiguousarray(np.moveaxis(image.reshape(len(views), width, *image.shape[1:-1]), 1, -1))
                for key, image in images.items()}

    def _host_batch(self, scene, prepared: PreparedScene, views: list[int], start: int) -> "_HostBatch | None":
        """The host's part of the batch of ``views`` beginning at ``start`` (None past the end)."""
        batch = views[start : start + self.batch_views]
        if not batch:
            return None
        geometry, packed, corners, origin = scene.geometry, prepared.packed, prepared.corners, prepared.origin
        detector = (geometry.width, geometry.height)
        times = [float(geometry.times[v]) for v in batch]
        # One copy of the moving objects' vertices per distinct time of the batch.
        slices = {t: k for k, t in enumerate(dict.fromkeys(times))} if packed.moving else {}
        shifts = [slices[t] * packed.moving_count if packed.moving else 0 for t in times]
        matrices = geometry.matrices[batch]
        columns, u_bounds = None, None
        if geometry.cylindrical:
            columns = np.stack([column_parameters(geometry, v, origin) for v in batch])
            u_bounds = columns[:, [0, -1], COLUMN_LINE]
        visible = list(zip(*visible_objects(corners, matrices, *detector, u_bounds)))  # per view (keep, in_front)
        references = [depth_reference(corners, seen, origin) for seen in visible]
        params = np.stack([view_parameters(matrix, origin, detector, reference, *solved)
                           for matrix, reference, *solved in zip(matrices, references, *inverses_and_sources(matrices))])
        if columns is not None:
            # each column's depth reference, from its source ([21:24], relative to the origin)
            columns[:, :, 26:29] = (np.asarray(references) - origin)[:, None, :] - columns[:, :, 21:24]
        if not self.cull_objects:
            tables = [(np.zeros((1, 2), dtype=np.uint32), len(packed.triangles))] * len(visible)
        else:
            # Most views of a batch keep the same objects: one table per set of them.
            kept = [keep.tobytes() for keep, _ in visible]
            table_of = {key: visible_runs(packed, keep) for key, (keep, _) in dict(zip(kept, visible)).items()}
            tables = [table_of[key] for key in kept]
        blocks = self._moving_blocks(scene, packed, prepared.tessellators, slices, origin)
        return _HostBatch(batch, list(range(start, start + len(batch))), slices, shifts, blocks, params, tables,
                          columns)

    def _upload_runs(self, tables: list[tuple[np.ndarray, int]]) -> list[tuple[int, int, int]]:
        """Each view's visible triangle runs in one buffer, a table shared by several views
        (``_host_batch``) once: per view (offset, runs, triangles)."""
        distinct = list({id(table): table for table, _ in tables}.values())
        offsets = dict(zip(map(id, distinct), np.cumsum([0] + [len(t) for t in distinct]).tolist()))
        self._upload("runs", np.concatenate(distinct))
        return [(offsets[id(t)], len(t), items) for t, items in tables]

    def _tessellators(self, scene, packed, origin) -> dict:
        """Device tessellation of the moving NURBS objects, when enabled:
        ``{"batch": BatchTessellation, "objects": their indices}`` (empty when not).

        One batch holds them all, with each object's vertex offset in the
        moving block, and the time taps of every view time already uploaded.
        """
        if not (self.device_tessellation and packed.moving):
            return {}
        from ..shapes.nurbs.surface import NurbsObject
        from .tessellation import BatchTessellation

        chosen = [(k, offset) for k, offset, _ in packed.moving if isinstance(scene.objects[k], NurbsObject)]
        if not chosen:
            return {}
        batch = BatchTessellation(self.queue, [scene.objects[k] for k, _ in chosen], origin,
                                  offsets=[offset for _, offset in chosen])
        if scene.geometry.views:
            batch.prepare_times(np.asarray(scene.geometry.times, dtype=np.float64))
        return {"batch": batch, "objects": frozenset(k for k, _ in chosen)}

    @staticmethod
    def _moving_blocks(scene, packed, tessellators, slices: dict, origin) -> list[tuple[int, np.ndarray]]:
        """The moving vertices the host evaluates (all but the device-tessellated NURBS
        surfaces): (vertex offset in the buffer, (count, 4) float64 block), objects and time
        slices that follow each other in the buffer joined into one block, so a batch's
        host-evaluated vertices go up in one copy, not one per object and time."""
        on_device = tessellators.get("objects", frozenset())
        runs = []  # [first vertex, meshes, vertices]
        for time, k_slice in slices.items():
            base = packed.static_count + k_slice * packed.moving_count
            for index, offset, count in packed.moving:
                if index in on_device:
                    continue
                mesh, _ = scene.objects[index].mesh_at(time)
                if runs and runs[-1][0] + runs[-1][2] == base + offset:
                    runs[-1][1].append(mesh)
                    runs[-1][2] += count
                else:
                    runs.append([base + offset, [mesh], count])
        blocks = []
        for first, meshes, count in runs:
            block = np.zeros((count, 4), dtype=np.float64)
            block[:, :3] = np.concatenate(meshes) - origin
            blocks.append((first, block))
        return blocks

    def _place_moving(self, packed, tessellators, host: _HostBatch):
        """Fill one copy of the moving objects' vertices per scene time of ``host``'s batch.

        NURBS surfaces are tessellated on the device straight into the vertex
        buffer, all of them and all the batch's times at once (three launches); the other
        moving objects' blocks (``_moving_blocks``) are uploaded. (With no static
        object the static block is empty: enqueue_copy then copies nothing.)
        """
        vertices = self._buffer("vertices", (packed.static_count + packed.moving_count * len(host.slices)) * 32)
        if vertices is not self._vertex_buffer:
            # A larger buffer was allocated: the static block must be uploaded again.
            self._write(vertices, packed.vertices[: packed.static_count])
            self._vertex_buffer = vertices
        batch = tessellators.get("batch")
        if batch is not None:  # slice k of the batch's times at static_count + k * moving_count
            for ev in batch.vertices_into_times(vertices, list(host.slices), packed.static_count, packed.moving_count):
                self._timed("tessellate", ev)
        for first, block in host.blocks:
            self._write(vertices, block, dst_offset=first * 32)

    def _draw_batch(self, packed, host: _HostBatch, batch: _Batch, targets: _Targets, objects_buf, mu_buf) -> "_Drawn":
        """Enqueue the first pass over ``batch``: its views drawn side by side, as many to a
        launch as the pools fit (``_slots_per_launch``), with the current pool sizes, its counters
        and images read back without waiting. ``_settle`` looks at the counters once the next
        batch is enqueued too, so the device never waits for the host between batches; it
        redraws the views that overflowed."""
        n = len(batch.views)
        bufs = self._group_buffers(batch, targets, objects_buf, mu_buf)
        sizes = (int(min(self.node_budget, max(self.min_fragments, self.fragments_per_pixel * targets.pixels))),
                 int(max(self.min_fragments, targets.pixels // 4)))
        tiles = {k: [(0, targets.height)] for k in range(n)}
        self.cl.enqueue_fill_buffer(self.queue, bufs.counters, np.uint32(0), 0, n * COUNTERS_PER_VIEW * 4)
        per_launch = self._slots_per_launch(packed, targets, sizes, n)
        for first in range(0, n, per_launch):
            slots = range(first, min(n, first + per_launch))
            pools = self._pools(sizes, len(slots))
            self._project(packed, bufs, first, len(slots))
            self._draw_tile(packed, targets, bufs, pools, _Tile(first, len(slots), 0, 0, targets.width, targets.height,
                                                                False, [batch.runs[k] for k in slots]))
            self.queue.flush()  # the device starts on these views while the host enqueues the next
        counters = self._counter_array(n)
        counters_read = enqueue_copy(self.queue, counters, bufs.counters, is_blocking=False)
        self._read_images(targets, bufs, batch.slots, range(n))
        return _Drawn(host, batch, bufs, counters, counters_read, sizes, tiles)

    def _slots_per_launch(self, packed, targets: _Targets, sizes: tuple[int, int], n: int) -> int:
        """How many of a batch's ``n`` views one launch draws side by side: each takes its own
        pools of ``sizes`` (fragments, scratch words) and its own projected vertices, list heads
        and large-triangle list, and together they stay within the memory budget (the append
        buffer and the scratch pool) and one allocation (the others). At least one; one
        without ``side_by_side`` (``device.draws_views_side_by_side``: CPU devices)."""
        if not self.side_by_side:
            return 1
        capacity, scratch_words = sizes
        budget = self.node_budget * self.fragment_bytes
        alloc = self.device.max_mem_alloc_size
        shares = ((budget, capacity * self.fragment_bytes), (budget, scratch_words * 8),
                  (alloc, targets.pixels * 4), (alloc, len(packed.vertices) * 16), (alloc, len(packed.triangles) * 4))
        return max(1, min([n] + [limit // max(1, share) for limit, share in shares]))

    def _pools(self, sizes: tuple[int, int], slots: int) -> _Pools:
        """The append buffer and sort scratch of a launch of ``slots`` views, ``sizes`` each."""
        capacity, scratch_words = sizes
        return _Pools(self._buffer("nodes", slots * capacity * self.fragment_bytes), capacity,
                      self._buffer("scratch", slots * scratch_words * 8), scratch_words)

    def _group_buffers(self, batch: _Batch, targets: _Targets, objects_buf, mu_buf) -> _GroupBuffers:
        """Upload a batch's view parameters, draws table (and column blocks); its counters and image buffers."""
        n, pixels = len(batch.views), targets.pixels
        return _GroupBuffers(
            self._upload("params", batch.params),
            self._upload("draws", batch.draws),
            self._buffer("counters", n * COUNTERS_PER_VIEW * 4),  # zeroed before the batch is drawn
            objects_buf, mu_buf,
            self._buffer("line", n * pixels * 4),
            self._buffer("intensity", n * pixels * 4 if targets.want_intensity else 4),
            self._buffer("paths", n * targets.n_materials * pixels * 4 if targets.want_paths else 4),
            None if batch.columns is None else self._upload("columns", batch.columns))

    def _project(self, packed, bufs: _GroupBuffers, first: int, slots: int) -> None:
        """Project every vertex for view slots ``first`` to ``first + slots``, each into its own
        part of the ``screen`` buffer."""
        vertices = len(packed.vertices)
        ev = self.kernels["project_vertices"](
            self.queue, (_round_up(vertices, 64), slots), None,
            self._buffer("vertices", 0), np.uint32(vertices), np.uint32(packed.static_count), bufs.draws,
            bufs.params, np.uint32(first), self._buffer("screen", slots * vertices * 16),
        )
        self._timed("project", ev)

    def _draw_views(self, packed, targets: _Targets, bufs: _GroupBuffers, batch: _Batch, slots, tiles: dict,
                    sizes: tuple[int, int]) -> dict:
        """Redraw view slots ``slots`` of ``batch``, one at a time, each in its ``tiles``, with pools
        of ``sizes`` (fragments, scratch words); per slot, the fragments of a view drawn in tiles
        (checked tile by tile), else 0."""
        pools = self._pools(sizes, 1)
        tiled = {}
        for k in slots:
            self.cl.enqueue_fill_buffer(self.queue, bufs.counters, np.uint32(0), k * COUNTERS_PER_VIEW * 4,
                                        COUNTERS_PER_VIEW * 4)
            self._project(packed, bufs, k, 1)
            tiled[k] = sum(self._draw_tile(packed, targets, bufs, pools,
                                           _Tile(k, 1, 0, y0, targets.width, rows, len(tiles[k]) > 1, [batch.runs[k]]))
                           for y0, rows in tiles[k])
        return tiled

    def _counter_array(self, n: int) -> np.ndarray:
        """Host memory for a batch's counters: pinned with pinned staging (a read into pageable
        memory makes NVIDIA's host wait for it), else a plain array."""
        if not self.pinned_staging:
            return np.zeros((n, COUNTERS_PER_VIEW), dtype=np.uint32)
        return self._staging_buffers().counters(n, COUNTERS_PER_VIEW)

    def _read_images(self, targets: _Targets, bufs: _GroupBuffers, slots: list[int], which) -> None:
        """Read view slots ``which`` of the batch at render rows ``slots`` back without waiting
        (render waits for every read once the last batch is settled), one copy per output and
        run of consecutive slots; a redrawn view's later read lands after its first one."""
        wanted = []
        for first, count in _consecutive_runs(list(which)):
            rows = slice(slots[first], slots[first] + count)
            for array, buffer in ((targets.line, bufs.line), (targets.inten, bufs.intensity),
                                  (targets.paths, bufs.paths)):
                if array is not None:
                    wanted.append((array[rows], buffer, first * array[0].nbytes))
        if self.pinned_staging:
            events = self._staging_buffers().reads.read(wanted)  # device -> pinned; a copier thread lands them
        else:
            events = [enqueue_copy(self.queue, dest, buffer, src_offset=offset, is_blocking=False)
                      for dest, buffer, offset in wanted]
            self._reads += events
        for event in events:
            self._timed("read back", event)

    def _settle(self, scene, packed, tessellators, drawn: "_Drawn", targets: _Targets) -> None:
        """Check a drawn batch's counters (their read was enqueued behind its first pass) and
        redraw, synchronously, the views whose lists or sort scratch overflowed, with grown
        pools (or in bands of rows); their images are read again."""
        drawn.counters_read.wait()
        counters = np.array(drawn.counters)
        batch, tiles, sizes = drawn.batch, drawn.tiles, drawn.sizes
        pending, tiled, redrawn = list(range(len(batch.views))), {}, set()
        while True:
            retry, sizes = self._check_counters(scene, packed, batch, counters, pending, tiles, tiled, sizes)
            if not retry:
                break
            if not redrawn:
                self._restore_batch(packed, tessellators, drawn)  # the next batch's uploads replaced this one's
            redrawn.update(retry)
            pending = retry
            counters = np.zeros((len(batch.views), COUNTERS_PER_VIEW), dtype=np.uint32)
            tiled = self._draw_views(packed, targets, drawn.bufs, batch, pending, tiles, sizes)
            enqueue_copy(self.queue, counters, drawn.bufs.counters)
        if redrawn:
            self._read_images(targets, drawn.bufs, batch.slots, sorted(redrawn))
        self.fragments_per_pixel = max(self.fragments_per_pixel, max(self.stats.views[i].fragments
                                                                     for i in batch.slots) * 1.25 / targets.pixels)

    def _check_counters(self, scene, packed, batch: _Batch, counters, pending, tiles, tiled, sizes):
        """Record the stats of view slots ``pending``; (slots to redraw, the pool sizes they need)."""
        drawn_with, (capacity, scratch_words) = sizes, sizes
        retry = []
        for k in pending:
            stat = self.stats.views[batch.slots[k]]
            tail, scratch_used = int(counters[k, COUNTER_TAIL]), int(counters[k, COUNTER_SCRATCH])
            if counters[k, COUNTER_STRADDLING]:
                planes = batch.params[k][None] if batch.columns is None else batch.columns[k]
                raise SceneError(self._straddling_message(scene, packed, planes, batch.views[k]))
            stat.fragments, stat.scratch_words = tail, scratch_used
            stat.drawn_triangles = batch.runs[k][2]
            stat.unpaired_pixels = int(counters[k, COUNTER_UNPAIRED])
            stat.tiles = len(tiles[k])
            if len(tiles[k]) > 1:
                stat.fragments = tiled[k]
                continue  # tiled views are checked tile by tile in _draw_tile
            if tail > drawn_with[0] or scratch_used > drawn_with[1]:
                stat.reruns += 1
                retry.append(k)
                # capacity and scratch_words only ever grow, so they already cover earlier views' needs
                capacity, scratch_words, tiles[k] = self._grow(tail, capacity, scratch_used, scratch_words,
                                                                scene.geometry.height, tiles[k])
        return retry, (capacity, scratch_words)

    def _restore_batch(self, packed, tessellators, drawn: "_Drawn") -> None:
        """Upload a settled batch's moving vertices, runs, view parameters, draws table and
        column blocks again before redrawing some of its views (the parameters, table and
        columns into the buffers the batch was drawn with)."""
        if packed.moving:
            self._place_moving(packed, tessellators, drawn.host)
        self._upload_runs(drawn.host.run_tables)
        self._write(drawn.bufs.params, drawn.batch.params)
        self._write(drawn.bufs.draws, drawn.batch.draws)
        if drawn.batch.columns is not None:
            self._write(drawn.bufs.columns, drawn.batch.columns)

    def _grow(self, tail, capacity, scratch_used, scratch_words, height, tiles):
        """New capacities after an overflow; bands of rows if the budget is too small."""
        if scratch_used > scratch_words:
            scratch_words = int(scratch_used * 1.25) + 1024
            if scratch_words * 8 > self.node_budget * self.fragment_bytes:
                raise DeviceError(
                    f"a single view needs {scratch_words * 8 / 2**20:.0f} MiB of sort scratch for its longest "
                    f"pixel lists, over the memory budget; lower the scene complexity or raise the budget"
                )
        if tail > capacity:
            wanted = int(tail * 1.1) + 1024
            if wanted <= self.node_budget:
                capacity = wanted
            else:
                capacity = self.node_budget
                tiles = row_bands(height, min(height, int(np.ceil(wanted / self.node_budget)) + 1))
        return capacity, scratch_words, tiles

    def _draw_tile(self, packed, targets: _Targets, bufs: _GroupBuffers, pools: _Pools, tile: _Tile):
        """Rasterize and resolve one tile of view slots ``tile.k`` to ``tile.k + tile.slots``
        (side by side, ``_Tile``), the vertices projected (``_project``). Returns the fragments
        drawn when the (one) view is ``tile.checked`` (drawn in tiles), else 0 (the counters tell).

        A view drawn in several tiles resets its tail, scratch and large-triangle counts before
        each tile and is checked after it, splitting the tile further when it still overflows.
        """
        cl = self.cl
        k, slots, checked = tile.k, tile.slots, tile.checked
        band = [(tile.y0, tile.rows)]
        drawn = 0
        while band:
            ty0, rows = band.pop(0)
            if checked:
                cl.enqueue_fill_buffer(self.queue, bufs.counters, np.uint32(0), k * COUNTERS_PER_VIEW * 4,
                                       TILE_COUNTERS * 4)
            heads = self._buffer("heads", slots * tile.width * rows * 4)
            cl.enqueue_fill_buffer(self.queue, heads, np.uint32(NULL_NODE), 0, slots * tile.width * rows * 4)
            if bufs.columns is None:
                self._rasterize_flat(packed, bufs, pools, tile, (ty0, rows), heads)
            else:
                self._rasterize_columns(packed, bufs, pools, tile, (ty0, rows), heads)
            if checked:
                used = self._tile_counters(bufs, k)
                if used[0] > pools.capacity and rows > 1:
                    half = rows // 2
                    band[:0] = [(ty0, half), (ty0 + half, rows - half)]
                    continue
                if used[0] > pools.capacity:
                    raise DeviceError(
                        f"one detector row needs {int(used[0])} fragments, more than the memory budget allows "
                        f"({pools.capacity}); raise the budget"
                    )
                drawn += int(used[0])
            self._resolve(targets, bufs, pools, tile, (ty0, rows), heads)
            if checked:
                used = self._tile_counters(bufs, k)
                if used[1] > pools.scratch_words:
                    raise DeviceError(
                        f"the sort scratch pool ({pools.scratch_words} words) is too small for a tiled view "
                        f"needing {int(used[1])}; raise the memory budget"
                    )
        return drawn

    def _tile_counters(self, bufs: _GroupBuffers, k: int) -> np.ndarray:
        """View slot ``k``'s tail and scratch counters, read now (a tiled view's check)."""
        used = np.zeros(2, dtype=np.uint32)
        enqueue_copy(self.queue, used, bufs.counters, src_offset=k * COUNTERS_PER_VIEW * 4)
        return used

    def _resolve(self, targets: _Targets, bufs: _GroupBuffers, pools: _Pools, tile: _Tile, band, heads) -> None:
        """Sort and resolve the lists of rows ``band`` = (y0, rows) of the tile's view slots into
        their images."""
        ty0, rows = band
        ev = self.kernels["resolve"](
            self.queue, (_round_up(tile.width, 16), _round_up(rows, 4), tile.slots), (16, 4, 1),
            pools.nodes, np.uint32(pools.capacity), heads, np.int32(tile.x0), np.int32(ty0), np.int32(tile.width),
            np.int32(rows), np.int32(targets.width), np.uint32(targets.pixels), np.uint32(tile.k), bufs.objects,
            bufs.mu, np.uint32(targets.n_materials), np.float32(self._i0), bufs.line, bufs.intensity,
            np.int32(targets.want_intensity), bufs.paths, np.int32(targets.want_paths), pools.scratch,
            np.uint32(pools.scratch_words), bufs.counters, bufs.params, self._buffer("volume params", 0),
            self._buffer("volume dims", 0), self._buffer("volume data", 0),
        )
        self._timed("resolve", ev)

    def _rasterize_flat(self, packed, bufs: _GroupBuffers, pools: _Pools, tile: _Tile, band, heads):
        """Draw the visible triangles of the tile's view slots into rows ``band`` = (y0, rows) of
        the tile: small triangles a work-item each, then the large ones a work-group each."""
        ty0, rows = band
        vertices, triangles = len(packed.vertices), len(packed.triangles)
        large = self._buffer("large", tile.slots * triangles * 4)  # each slot's list; the counts are counters
        geometry_args = (self._buffer("vertices", 0), np.uint32(packed.static_count), self._buffer("screen", 0),
                         np.uint32(vertices), bufs.params, np.uint32(tile.k),
                         np.int32(tile.x0), np.int32(ty0), np.int32(tile.width), np.int32(rows))
        output_args = (pools.nodes, np.uint32(pools.capacity), heads, bufs.counters, large, np.uint32(triangles))
        if tile.triangles:
            ev = self.kernels["rasterize_" + self.strategy](
                self.queue, (_round_up(tile.triangles, self.group_size), tile.slots), (self.group_size, 1),
                self._buffer("triangles", 0), self._buffer("runs", 0), bufs.draws, *geometry_args, *output_args,
            )
            self._timed("rasterize", ev)
        ev = self.kernels["rasterize_large"](
            self.queue, (self.large_groups * self.large_group_size, tile.slots), (self.large_group_size, 1),
            self._buffer("triangles", 0), bufs.draws, *geometry_args, *output_args, np.int32(self.strategy == "local"),
        )
        self._timed("rasterize", ev)

    def _rasterize_columns(self, packed, bufs: _GroupBuffers, pools: _Pools, tile: _Tile, band, heads):
        """A cylindrical view's ``_rasterize_flat``: one launch draws every column, each triangle
        in the planes of the columns it spans (kernels/rasterize.cl, rasterize_columns); its
        tiles are bands of whole rows."""
        ty0, rows = band
        if not tile.triangles:
            return
        ev = self.kernels["rasterize_columns"](
            self.queue, (_round_up(tile.triangles, self.group_size), tile.slots), (self.group_size, 1),
            self._buffer("triangles", 0), self._buffer("runs", 0), bufs.draws, self._buffer("vertices", 0),
            np.uint32(packed.static_count), self._buffer("screen", 0), np.uint32(len(packed.vertices)), bufs.columns,
            np.uint32(tile.k), np.int32(tile.width), np.int32(ty0), np.int32(rows), pools.nodes,
            np.uint32(pools.capacity), heads, bufs.counters,
        )
        self._timed("rasterize", ev)

    def _straddling_message(self, scene, packed, blocks, view) -> str:
        """Names the objects with a triangle crossing the source plane of one of ``blocks``, (n,
        VIEW_PARAMS) parameter blocks: the view's own, or a cylindrical view's columns (a
        triangle over 90 degrees of fan reaches behind some column's plane)."""
        p = blocks[:, :12].reshape(-1, 3, 4)
        w = (packed.vertices[:, :3].astype(np.float64) @ p[:, 2, :3].T + p[:, 2, 3]).min(axis=1)
        tri = packed.triangles
        names = sorted({scene.objects[int(o)].name for o in tri[reaching_behind(w, tri[:, :3]), 3]})
        plane = ("a column's plane through the source" if len(blocks) > 1
                 else "the plane through the source parallel to the detector")
        return (f"{scene.source}: view {view}: object(s) {', '.join(map(repr, names))} reach behind the source "
                f"(they cross {plane}); move them in front of the source")

    def _collect_profile(self):
        if not self.profile:
            return
        for stage, ev in self._events:
            ev.wait()
            start, end = ev.profile.start, ev.profile.end
            self.stats.stage_ms.setdefault(stage, []).append((end - start) * 1e-6)
            self.stats.spans.append((start, end))
        self._events = []


class GradientProjector(Projector):
    """A projector whose fragments keep their triangle, with the backward pass of the
    resolve (compute/gradients.py, docs/gradients.md)."""

    gradients = True

    def backward_view(self, scene, view: int, sensitivity, prepared: "PreparedScene") -> tuple[dict, np.ndarray]:
        """One view's forward and the backward pass of its resolve (kernels/gradient.cl).

        Renders ``view`` (line integral and path lengths), calls ``sensitivity(result)``
        for the (materials, H, W) derivative of the weighted output by each material's
        path length per pixel, and returns ``(result, gradient)``: the gradient (packed
        vertices, 3) float64 of the weighted output by the packed vertices at the view's
        time (``prepared.packed.vertex_runs`` says whose). Each fragment's record is summed
        in (triangle, pixel) order, one fixed order: the result is deterministic.
        """
        result = self.render(scene, views=[view], outputs=("line_integral", "path_length"), prepared=prepared,
                             warn_blank=False)
        stat = self.stats.views[0]
        if stat.tiles > 1:
            raise DeviceError(f"{scene.source}: view {view}: {stat.fragments} fragments need the detector in tiles, "
                              "which the device gradient does not follow; use device='reference'")
        geometry, packed = scene.geometry, prepared.packed
        gradient = np.zeros((len(packed.vertices), 3))
        tail = stat.fragments
        if tail == 0:
            return result, gradient
        pixels = geometry.width * geometry.height
        weights = np.ascontiguousarray(sensitivity(result), dtype=np.float32).reshape(-1)
        records = self._buffer("gradient records", tail * GRADIENT_RECORD_DOUBLES * 8)
        record_pixels = self._buffer("gradient pixels", tail * 4)
        counters = self._upload("gradient counters", np.zeros(4, dtype=np.uint32))
        ev = self.kernels["resolve_gradient"](
            self.queue, (_round_up(geometry.width, 16), _round_up(geometry.height, 4)), (16, 4),
            self._buffer("nodes", 0), self._buffer("heads", 0), np.int32(0), np.int32(0), np.int32(geometry.width),
            np.int32(geometry.height), np.int32(geometry.width), np.uint32(pixels), self._buffer("params", 0),
            self._buffer("objects", 0), self._upload("sensitivity", weights), self._buffer("triangles", 0),
            self._buffer("vertices", 0), np.uint32(packed.static_count), np.uint32(0), records, record_pixels, counters,
        )
        self._timed("gradient", ev)
        host = {"records": np.empty((tail, GRADIENT_RECORD_DOUBLES)), "pixels": np.empty(tail, dtype=np.uint32),
                "nodes": np.empty((tail, GRADIENT_FRAGMENT_BYTES // 4), dtype=np.uint32),
                "counters": np.empty(4, dtype=np.uint32)}
        for name, buffer in (("records", records), ("pixels", record_pixels), ("nodes", self._buffer("nodes", 0)),
                             ("counters", counters)):
            enqueue_copy(self.queue, host[name], buffer)
        self._collect_profile()
        if host["counters"][1]:
            raise DeviceError(f"{scene.source}: view {view}: {int(host['counters'][1])} pixels have more crossings "
                              "than the device gradient holds per pixel (128); use device='reference'")
        triangle = host["nodes"][:, 3].astype(np.int64)
        order = np.argsort(triangle * pixels + host["pixels"], kind="stable")  # (triangle, pixel) is unique
        corners = packed.triangles[triangle[order], :3].astype(np.int64)
        records = host["records"][order]
        for i in range(3):
            for axis in range(3):
                gradient[:, axis] += np.bincount(corners[:, i], weights=records[:, 3 * i + axis],
                                                 minlength=len(gradient))
        return result, gradient


def _consecutive_runs(slots: list[int]) -> list[tuple[int, int]]:
    """Sorted view slots as (first, count) runs of consecutive ones."""
    runs = []
    for k in slots:
        if runs and runs[-1][0] + runs[-1][1] == k:
            runs[-1][1] += 1
        else:
            runs.append([k, 1])
    return [(first, count) for first, count in runs]


def _round_up(n: int, m: int) -> int:
    return max(m, (int(n) + m - 1) // m * m)
