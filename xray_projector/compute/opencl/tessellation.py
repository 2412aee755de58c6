"""OpenCL tessellation of NURBS surfaces (kernels/tessellate.cl).

The device computes float32 vertices **relative to a local origin** chosen in
float64 on the host (default: the centre of the control points' bounding
box), so vertices keep float32's precision for their small offsets and the
projector can consume them without a host round trip.

Host API
--------
``upload_surface(queue, surface, origin=None) -> SurfaceData``
    Copies the time coefficients of a ``compute.shapes.nurbs.basis.NurbsSurface``
    (positions minus ``origin``, weights), its knot vectors and orders.
``upload_grid(queue, grid, topology=None) -> DeviceGrid``
    The parameters of a ``compute.shapes.nurbs.grid.Grid``; with a
    ``compute.shapes.nurbs.mesh.MeshTopology`` the output is the mesh vertex list
    (pole merges and cap centres applied) that ``topology.triangles`` indexes.
``tessellate_on_device(queue, surface_data, t, grid, out=None) -> pyopencl.array.Array``
    (N, 3) float32 vertices at time ``t`` relative to ``surface_data.origin``:
    N = grid U*V (no topology) or the mesh's vertex count. The returned
    array carries the kernels' last event (``out.events``); profiling events
    of the call are in ``surface_data.last_events``.
``DeviceTessellation(queue, nurbs_object, origin=None)``
    The three above for a scene's ``NurbsObject``: ``vertices_at(t)``,
    ``triangles`` (int32 device array, constant), ``origin``.
``BatchTessellation(queue, nurbs_objects, origin=None, offsets=None)``
    Many objects at once (what the projector uses): three launches for
    any number of surfaces and of consecutive prepared times, double4 vertices
    written straight into a caller's buffer (``vertices_into(buffer, t, base)``,
    ``vertices_into_times(buffer, times, base, base_step)``) at ``base + offsets[k]``;
    ``prepare_times(times)`` uploads the time taps of a whole sweep once. Bit-identical to ``tessellate_on_device`` with the
    same origin.

``upload_coefficients(queue, coefficients, du, dv, time, dims, origin=None)``
    The general upload behind ``upload_surface``: the paper's scattered-point
    variants of Table 1 (1-D curves, 2-D patches, 3-D surfaces) upload through
    it in bench/tessellation_variants.py, benchmark code outside the package.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..shapes.nurbs.basis import Direction, NurbsSurface, TimeModel
from .device import kernel as device_kernel
from .device import new_kernel
from .device import program as device_program

KERNEL_FILE = "tessellate.cl"

__all__ = [
    "SurfaceData",
    "DeviceGrid",
    "DeviceTessellation",
    "BatchTessellation",
    "upload_surface",
    "upload_coefficients",
    "upload_grid",
    "tessellate_on_device",
    "span_range",
]


def _cl():
    import pyopencl as cl
    import pyopencl.array as cl_array

    return cl, cl_array


def _types():
    import pyopencl.cltypes as cltypes

    return cltypes


def program(context, order_u: int = 4, order_v: int = 4):
    """The tessellation program built for these orders (cached per context: ``device.program``)."""
    return device_program(context, (KERNEL_FILE,), _options(order_u, order_v))


def _options(order_u: int, order_v: int) -> tuple[str, ...]:
    return (f"-DKU={order_u}", f"-DKV={order_v}")


@dataclass(eq=False)
class SurfaceData:
    """A spline's coefficients and knots on the device."""

    queue: object
    dims: int
    origin: np.ndarray  # float64 (3,)
    u: Direction
    v: Direction | None
    time: TimeModel | None
    coefficients: np.ndarray  # float64 host copy (K, nu, nv, 4), positions absolute
    coeffs_dev: object  # float4 [K][nu][nv], positions relative to origin
    knots_u_dev: object
    knots_v_dev: object
    net_dev: object  # scratch: the net at one time
    last_events: list = field(default_factory=list)

    @property
    def orders(self) -> tuple[int, int]:
        return self.u.order, (self.v.order if self.v is not None else 2)

    @property
    def shape(self) -> tuple[int, int, int]:
        k, nu, nv = self.coefficients.shape[:3]
        return k, nu, nv

    def program(self):
        return program(self.queue.context, *self.orders)

    def kernel(self, name: str):
        """One kernel object per program and name (pyopencl warns on re-retrieval)."""
        return device_kernel(self.queue.context, (KERNEL_FILE,), name, _options(*self.orders))


def span_range(d: Direction | None) -> tuple[int, int]:
    """The first and last non-empty knot span of ``d``: the range the kernels' span search covers."""
    if d is None:
        return 0, 0
    return d._first_span, d._last_span


def upload_coefficients(queue, coefficients, du, dv, time, dims: int, origin=None) -> SurfaceData:
    """A spline's coefficients (keys, nu, nv, 4) with its directions (``dv`` None for a curve),
    time model (None unless ``dims`` is 3) and internal dimension ``dims``."""
    cl, cl_array = _cl()
    coefficients = np.asarray(coefficients, dtype=np.float64)
    if origin is None:
        xyz = coefficients[..., :3].reshape(-1, 3)
        origin = 0.5 * (xyz.min(axis=0) + xyz.max(axis=0))
    origin = np.asarray(origin, dtype=np.float64).reshape(3)
    rel = coefficients.copy()
    rel[..., :3] -= origin
    coeffs_dev = cl_array.to_device(queue, np.ascontiguousarray(rel.astype(np.float32)).view(_types().float4).reshape(-1))
    knots_u = cl_array.to_device(queue, du.knots.astype(np.float32))
    knots_v = cl_array.to_device(queue, (dv.knots if dv is not None else np.zeros(2)).astype(np.float32))
    net = cl_array.empty(queue, coefficients.shape[1] * coefficients.shape[2], _types().float4)
    return SurfaceData(queue, dims, origin, du, dv, time, coefficients, coeffs_dev, knots_u, knots_v, net)


def upload_surface(queue, surface: NurbsSurface, origin=None) -> SurfaceData:
    """A time-variant (or static) surface: internal dimension 3 (u, v, time)."""
    return upload_coefficients(queue, surface.coefficients, surface.u, surface.v, surface.time, 3, origin)


# ---------------------------------------------------------------------------
# Grids and tessellation


@dataclass(eq=False)
class DeviceGrid:
    shape: tuple[int, int]
    params_u: object
    params_v: object
    samples: object  # float [U*V*3] scratch (with topology) or None
    source: object = None
    cap_start: object = None
    cap_members: object = None
    n_source: int = 0
    n_caps: int = 0

    @property
    def vertex_count(self) -> int:
        if self.source is None:
            return self.shape[0] * self.shape[1]
        return self.n_source + self.n_caps


def upload_grid(queue, grid, topology=None, surface_data: SurfaceData | None = None) -> DeviceGrid:
    """Grid parameters (and the mesh topology's gather lists) on the device."""
    _, cl_array = _cl()
    u = np.asarray(grid.u, dtype=np.float64)
    v = np.asarray(grid.v, dtype=np.float64)
    if surface_data is not None:
        u = surface_data.u.clip(u)
        v = surface_data.v.clip(v)
    pu = cl_array.to_device(queue, u.astype(np.float32))
    pv = cl_array.to_device(queue, v.astype(np.float32))
    shape = (len(u), len(v))
    if topology is None:
        return DeviceGrid(shape, pu, pv, None)
    if tuple(topology.shape) != shape:
        raise ValueError(f"topology is for a {topology.shape} grid, not {shape}")
    samples = cl_array.empty(queue, shape[0] * shape[1] * 3, np.float32)
    source = cl_array.to_device(queue, topology.source.astype(np.int32))
    caps = topology.caps
    start = np.concatenate([[0], np.cumsum([len(c) for c in caps])]).astype(np.int32)
    members = np.concatenate(caps).astype(np.int32) if caps else np.zeros(1, np.int32)
    return DeviceGrid(
        shape,
        pu,
        pv,
        samples,
        source,
        cl_array.to_device(queue, start),
        cl_array.to_device(queue, members),
        len(topology.source),
        len(caps),
    )


def tessellate_on_device(queue, surface_data: SurfaceData, t: float, grid: DeviceGrid, out=None, wait_for=None):
    """Vertices (N, 3) float32 at time ``t``, relative to ``surface_data.origin``.

    Three kernels: blend the time coefficients into the net at ``t`` (taps
    and weights computed in float64 on the host), evaluate the grid (variant
    (a)), and, with a topology, gather the mesh vertices and cap centres.
    """
    cl, cl_array = _cl()
    data = surface_data
    if data.dims != 3 or data.v is None:
        raise ValueError("tessellate_on_device needs a surface from upload_surface")
    k, nu, nv = data.shape
    idx, w = data.time.taps(float(t))
    idx4 = _types().make_int4(*[int(i) for i in idx])
    w4 = _types().make_float4(*[float(x) for x in w])
    events = []
    ev = data.kernel("blend_time")(queue, (nu * nv,), None, data.coeffs_dev.data, np.int32(nu * nv), idx4, w4, data.net_dev.data,
                         wait_for=wait_for)
    events.append(ev)
    U, V = grid.shape
    n_out = grid.vertex_count
    if out is None:
        out = cl_array.empty(queue, (n_out, 3), np.float32)
    elif out.shape != (n_out, 3) or out.dtype != np.float32:
        raise ValueError(f"out must be a ({n_out}, 3) float32 array")
    target = out if grid.source is None else grid.samples
    fu, lu = span_range(data.u)
    fv, lv = span_range(data.v)
    ev = data.kernel("eval_grid")(
        queue, (U, V), None, data.net_dev.data, np.int32(nu), np.int32(nv),
        data.knots_u_dev.data, np.int32(fu), np.int32(lu), np.int32(data.u.cyclic),
        data.knots_v_dev.data, np.int32(fv), np.int32(lv), np.int32(data.v.cyclic),
        grid.params_u.data, np.int32(U), grid.params_v.data, np.int32(V), target.data,
        wait_for=[ev],
    )
    events.append(ev)
    if grid.source is not None:
        ev = data.kernel("gather_vertices")(queue, (grid.n_source,), None, grid.samples.data, grid.source.data,
                                  np.int32(grid.n_source), out.data, wait_for=[ev])
        events.append(ev)
        if grid.n_caps:
            ev = data.kernel("cap_centers")(queue, (grid.n_caps,), None, out.data, np.int32(grid.n_source),
                                  grid.cap_start.data, grid.cap_members.data, np.int32(grid.n_caps), wait_for=[ev])
            events.append(ev)
    out.add_event(ev)
    data.last_events = events
    return out


class DeviceTessellation:
    """A scene ``NurbsObject`` ready to tessellate on the device every frame."""

    def __init__(self, queue, nurbs_object, origin=None):
        _, cl_array = _cl()
        self.queue = queue
        self.object = nurbs_object
        self.data = upload_surface(queue, nurbs_object.surface, origin)
        topo = nurbs_object.topology
        self.grid = upload_grid(queue, nurbs_object.grid, topo, self.data)
        self.triangles = cl_array.to_device(queue, topo.triangles.astype(np.int32))
        self.triangle_count = len(topo.triangles)
        self.vertex_count = topo.vertex_count

    @property
    def origin(self) -> np.ndarray:
        return self.data.origin

    def vertices_at(self, t: float, out=None, wait_for=None):
        """(N, 3) float32 device array relative to ``origin``; indexes match ``triangles``."""
        return tessellate_on_device(self.queue, self.data, t, self.grid, out, wait_for)


# ---------------------------------------------------------------------------
# All moving surfaces of a scene at once


_SURF_FIELDS = 24  # kernels/tessellate.cl, SURF_FIELDS and the S_* field indices


def _time_key(tm: TimeModel):
    """TimeModels with equal keys give equal taps (the interpolation only shapes the coefficients)."""
    return (tm.times.tobytes(), tm.mode, tm.period)


def _prefix(counts) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]).astype(np.int32)


@dataclass
class _SurfaceArrays:
    """The host arrays of a ``BatchTessellation``'s surfaces, one block per surface, and
    the per-surface table of where each block starts."""

    table: np.ndarray  # (surfaces, _SURF_FIELDS) int32
    coeffs: list
    knots: list
    params: list
    source: list
    cap_start: list
    members: list
    nets: list  # control points per surface
    verts: list  # mesh vertices evaluated per surface
    caps: list  # cap centres per surface
    n_net: int
    n_source: int


def _check_surfaces(objects, surfaces) -> None:
    for o, sf in zip(objects, surfaces):
        if sf.v is None or sf.time is None:
            raise ValueError(f"{getattr(o, 'name', o)!r}: a time-variant surface (u, v, time) is needed")
        for d in (sf.u, sf.v):
            if not 2 <= d.order <= 8:
                raise ValueError(f"{getattr(o, 'name', o)!r}: orders 2..8 only, found {d.order}")


def _net_center(surfaces) -> np.ndarray:
    """The centre of the control points' bounding box: the default origin."""
    xyz = np.concatenate([np.asarray(sf.coefficients, dtype=np.float64)[..., :3].reshape(-1, 3) for sf in surfaces]) \
        if surfaces else np.zeros((1, 3))
    return 0.5 * (xyz.min(axis=0) + xyz.max(axis=0))


def _pack_surfaces(objects, surfaces, topologies, origin, offsets) -> _SurfaceArrays:
    """Every surface's coefficients (relative to ``origin``), knots, grid parameters and
    topology, concatenated, with the table of offsets the batch kernels read."""
    table = np.zeros((len(surfaces), _SURF_FIELDS), dtype=np.int32)
    coeffs, knots, params, source, cap_start, members = [], [], [], [], [], []
    n_coeff = n_net = n_knots = n_params = n_source = n_start = n_members = 0
    nets, verts, caps = [], [], []
    for s, (o, sf, topo) in enumerate(zip(objects, surfaces, topologies)):
        rel = np.asarray(sf.coefficients, dtype=np.float64).copy()
        rel[..., :3] -= origin
        k, nu, nv = rel.shape[:3]
        fu, lu = span_range(sf.u)
        fv, lv = span_range(sf.v)
        u = sf.u.clip(np.asarray(o.grid.u, dtype=np.float64))
        v = sf.v.clip(np.asarray(o.grid.v, dtype=np.float64))
        if tuple(topo.shape) != (len(u), len(v)):
            raise ValueError(f"topology is for a {topo.shape} grid, not {(len(u), len(v))}")
        starts = np.concatenate([[0], np.cumsum([len(c) for c in topo.caps], dtype=np.int64)])
        table[s] = [n_coeff, n_net, nu, nv, sf.u.order, sf.v.order,
                    n_knots, fu, lu, int(sf.u.cyclic), n_knots + len(sf.u.knots), fv, lv, int(sf.v.cyclic),
                    n_params, n_params + len(u), len(v), n_source, len(topo.source), n_start, len(topo.caps),
                    offsets[s], 0, 0]
        coeffs.append(rel.astype(np.float32).reshape(-1, 4))
        knots += [sf.u.knots.astype(np.float32), sf.v.knots.astype(np.float32)]
        params += [u.astype(np.float32), v.astype(np.float32)]
        source.append(np.asarray(topo.source, dtype=np.int32))
        cap_start.append((starts + n_members).astype(np.int32))
        if topo.caps:
            members.append(np.concatenate(topo.caps).astype(np.int32))
        n_coeff += k * nu * nv
        n_net += nu * nv
        n_knots += len(sf.u.knots) + len(sf.v.knots)
        n_params += len(u) + len(v)
        n_source += len(topo.source)
        n_start += len(starts)
        n_members += int(starts[-1])
        nets.append(nu * nv)
        verts.append(len(topo.source))
        caps.append(len(topo.caps))
    return _SurfaceArrays(table, coeffs, knots, params, source, cap_start, members, nets, verts, caps,
                          n_net, n_source)


class BatchTessellation:
    """Every (moving) ``NurbsObject`` of a scene, tessellated together.

    Variant (a) in three launches whatever the number of surfaces (and of times whose
    taps follow each other, side by side in the launches' second dimension):
    ``batch_blend_time`` (all nets), ``batch_eval_vertices`` (every mesh
    vertex evaluated at its gathered grid sample) and ``batch_cap_centers``;
    the vertices go as double4 (x, y, z relative to ``origin``, 0) straight
    into a caller's buffer at ``base + offsets[k]``. The arithmetic is that of
    ``tessellate_on_device`` (float32 relative to the one ``origin``), so the
    result equals it bit for bit. Surfaces may differ in orders (2..8),
    weights, knots, grid and topology; all parameters live in device arrays
    built here once. Time taps are computed on the host in float64, one
    vectorised step per distinct time model; ``prepare_times`` uploads those
    of many times at once so that a call for a prepared time copies nothing.

    ``offsets``: vertex offset of each object in the destination block
    (default: one after the other). Profiling events of the last call are in
    ``last_events``.
    """

    def __init__(self, queue, nurbs_objects, origin=None, offsets=None):
        _, cl_array = _cl()
        self.queue = queue
        self.objects = list(nurbs_objects)
        surfaces = [o.surface for o in self.objects]
        _check_surfaces(self.objects, surfaces)
        if origin is None:
            origin = _net_center(surfaces)
        self.origin = np.asarray(origin, dtype=np.float64).reshape(3)
        topologies = [o.topology for o in self.objects]
        counts = [t.vertex_count for t in topologies]
        if offsets is None:
            offsets = _prefix(counts)[:-1]
        self.offsets = [int(x) for x in offsets]
        self.counts = counts
        self.vertex_count = max([a + b for a, b in zip(self.offsets, counts)], default=0)
        self.last_events: list = []

        arrays = _pack_surfaces(self.objects, surfaces, topologies, self.origin, self.offsets)
        self.surfaces = len(surfaces)
        self.net_total, self.vert_total, self.cap_total = arrays.n_net, arrays.n_source, sum(arrays.caps)
        self._upload_arrays(arrays)

        groups: dict = {}
        for s, sf in enumerate(surfaces):
            groups.setdefault(_time_key(sf.time), (sf.time, []))[1].append(s)
        self._groups = [(tm, np.array(rows)) for tm, rows in groups.values()]
        self._rows: dict = {}  # prepared time -> first int4 of its taps in _taps
        self._taps = None
        self._one = cl_array.empty(queue, 2 * max(self.surfaces, 1), _types().int4)
        self._bind_kernels(arrays.n_net, arrays.n_source)

    def _upload_arrays(self, host: _SurfaceArrays) -> None:
        """The surfaces' parameters in device arrays, and the blended nets' array."""
        _, cl_array = _cl()
        queue = self.queue

        def dev(arrays, dtype, width=1):
            a = np.concatenate(arrays).astype(dtype) if arrays else np.zeros(width, dtype)
            if a.size == 0:
                a = np.zeros(width, dtype)
            return cl_array.to_device(queue, np.ascontiguousarray(a))

        f4 = _types().float4
        self._table = dev([host.table.reshape(-1)], np.int32)
        self._coeffs = cl_array.to_device(queue, np.ascontiguousarray(
            np.concatenate(host.coeffs) if host.coeffs else np.zeros((1, 4), np.float32)).view(f4).reshape(-1))
        self._net = cl_array.empty(queue, max(host.n_net, 1), f4)
        self._knots = dev(host.knots, np.float32)
        self._params = dev(host.params, np.float32)
        self._source = dev(host.source, np.int32)
        self._cap_start = dev(host.cap_start, np.int32)
        self._members = dev(host.members, np.int32)
        self._net_starts = dev([_prefix(host.nets)], np.int32)
        self._vert_starts = dev([_prefix(host.verts)], np.int32)
        self._cap_prefix = dev([_prefix(host.caps)], np.int32)

    def _bind_kernels(self, n_net: int, n_source: int) -> None:
        """Own kernel objects and their arguments, the constant ones set here: per stage (kernel,
        arguments, global size), in launch order. The arguments are set in full at each launch:
        typed set_args is fast, where pyopencl's set_arg of one numpy scalar takes about 15 us."""
        prog = program(self.queue.context)
        S = np.int32(self.surfaces)
        self._stages = {
            "blend": (new_kernel(prog, "batch_blend_time"),
                      [self._coeffs.data, self._table.data, self._net_starts.data, S, np.int32(n_net),
                       self._one.data, np.int32(0), np.int32(2 * self.surfaces), self._net.data],
                      _round_up(n_net, 64)),
            "eval": (new_kernel(prog, "batch_eval_vertices"),
                     [self._net.data, np.int32(n_net), self._table.data, self._vert_starts.data, S,
                      np.int32(n_source), self._knots.data, self._params.data, self._source.data, np.uint32(0),
                      np.uint32(0), self._net.data],
                     _round_up(n_source, 64)),
            "caps": (new_kernel(prog, "batch_cap_centers"),
                     [self._table.data, self._cap_prefix.data, S, np.int32(self.cap_total),
                      self._cap_start.data, self._members.data, np.uint32(0), np.uint32(0), self._net.data],
                     _round_up(self.cap_total, 64)),
        }

    # -- time taps ----------------------------------------------------------

    def taps(self, times) -> np.ndarray:
        """Taps of every surface at each time: int32 (T, S, 8), indices then float32 weight bits."""
        times = np.atleast_1d(np.asarray(times, dtype=np.float64))
        out = np.zeros((len(times), self.surfaces, 8), dtype=np.int32)
        weights = out[..., 4:].view(np.float32)
        for tm, rows in self._groups:
            idx, w = tm.taps(times)
            out[:, rows, :4] = idx[:, None, :]
            weights[:, rows, :] = w.astype(np.float32)[:, None, :]
        return out

    def prepare_times(self, times) -> None:
        """Upload the taps of these times once; later calls at them copy nothing."""
        _, cl_array = _cl()
        times = [float(t) for t in dict.fromkeys(float(t) for t in np.atleast_1d(times))]
        if not times or not self.surfaces:
            return
        taps = self.taps(times)
        self._taps = cl_array.to_device(self.queue, np.ascontiguousarray(taps.reshape(-1, 4)).view(_types().int4).reshape(-1))
        self._rows = {t: 2 * self.surfaces * k for k, t in enumerate(times)}

    # -- tessellation ---------------------------------------------------------

    def vertices_into(self, dst, t: float, base: int = 0, wait_for=None) -> list:
        """Enqueue the vertices at time ``t`` into ``dst`` (a double4 buffer) at
        ``base + offsets[k]``; returns the kernel events (also ``last_events``)."""
        return self.vertices_into_times(dst, [t], base, 0, wait_for)

    def vertices_into_times(self, dst, times, base: int, base_step: int, wait_for=None) -> list:
        """Enqueue the vertices at each of ``times`` into ``dst``, time k's at ``base + k *
        base_step + offsets[j]``: all of them in one launch per stage when their taps follow each
        other in the prepared ones (a sweep's batch of consecutive views), else time by time.
        Returns the kernel events (also ``last_events``)."""
        times = [float(t) for t in times]
        if not self.surfaces or not times:
            self.last_events = []
            return []
        rows = [self._rows.get(t) for t in times]
        step = 2 * self.surfaces
        if None not in rows and rows == list(range(rows[0], rows[0] + step * len(rows), step)):
            events = self._launch(dst, self._taps.data, rows[0], base, base_step, len(times), wait_for)
        else:
            events = []
            for k, (t, first) in enumerate(zip(times, rows)):
                taps = self._taps.data if first is not None else self._upload_taps(t)
                events += self._launch(dst, taps, first or 0, base + k * base_step, 0, 1, events[-1:] or wait_for)
        self.last_events = events
        return events

    def _upload_taps(self, t: float):
        """The taps of an unprepared time ``t``, copied to the device now."""
        cl, _ = _cl()
        cl.enqueue_copy(self.queue, self._one.data, np.ascontiguousarray(self.taps([t])[0]), is_blocking=True)
        return self._one.data

    def _launch(self, dst, taps, taps_first: int, base: int, base_step: int, slots: int, wait_for) -> list:
        """The three stages for ``slots`` times side by side, each in its own net."""
        cl, _ = _cl()
        if self._net.size < slots * self.net_total:
            _, cl_array = _cl()
            self._net = cl_array.empty(self.queue, slots * max(self.net_total, 1), _types().float4)
        blend, evaluate, caps = (self._stages[name][1] for name in ("blend", "eval", "caps"))
        blend[5:7], blend[8] = [taps, taps_first], self._net.data
        evaluate[0], evaluate[9:12] = self._net.data, [base, base_step, dst]
        caps[6:9] = [base, base_step, dst]
        events, previous = [], wait_for
        for name, (kernel, args, size) in self._stages.items():
            if name == "caps" and not self.cap_total:
                continue
            kernel.set_args(*args)
            events.append(cl.enqueue_nd_range_kernel(self.queue, kernel, (size, slots), None, wait_for=previous))
            previous = events[-1:]
        return events

    def vertices_at(self, t: float):
        """(vertex_count, 4) float64 device array (x, y, z relative to ``origin``, 0) at time ``t``."""
        _, cl_array = _cl()
        out = cl_array.zeros(self.queue, (max(self.vertex_count, 1), 4), np.float64)
        events = self.vertices_into(out.data, t)
        if events:
            out.add_event(events[-1])
        return out


def _round_up(n: int, m: int) -> int:
    return max(m, (int(n) + m - 1) // m * m)
