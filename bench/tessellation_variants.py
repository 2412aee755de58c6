"""The paper's scattered-point spline evaluation variants (Table 1), on an OpenCL device.

Benchmark code, not the package's: the projector tessellates through
``compute.opencl.tessellation`` (grid and batch kernels). Here splines are
evaluated at scattered (u, v, t) points by one of

* ``"direct"`` - variant (a): spans, Cox-de Boor basis and the rational
  tensor sum in float32, time by the 4-tap cubic B-spline;
* ``"lerp8"`` - variant (b): uniform cubic B-splines by the paper's
  reformulation into 2 / 4 / 8 linear interpolations, plain arithmetic;
* ``"image"`` - variant (b) with the texture unit's linear filter
  (image2d / image3d, CLK_FILTER_LINEAR).

``upload_curve`` (1-D), ``upload_patch`` (2-D) or the package's
``upload_surface`` (3-D: u, v, time) put a spline on the device;
``points_kernel(data, method)`` returns a launcher and ``evaluate_points``
runs one and returns float64 world coordinates. Variant (b) needs order 4,
equally spaced knots (Blender "uniform", cyclic or not) and all weights 1;
other splines raise ``ValueError``.

The kernels are bench/kernels/tessellation_variants.cl, built through the
package's program loader from that path (it includes kernels/tessellate.cl).
bench/tessellation.py times them; tests/test_tessellation_variants.py checks
them against the float64 evaluator (tests/conftest.py puts bench/ on sys.path).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xray_projector.compute.opencl.device import kernel as device_kernel
from xray_projector.compute.opencl.tessellation import SurfaceData, span_range, upload_coefficients
from xray_projector.compute.shapes.nurbs.basis import Direction, NurbsSurface, TimeModel

KERNEL_PATH = Path(__file__).resolve().parent / "kernels" / "tessellation_variants.cl"
METHODS = ("direct", "lerp8", "image")
_LERP_DATA = weakref.WeakKeyDictionary()  # SurfaceData -> its _LerpData, built once


def upload_patch(queue, net, du: Direction, dv: Direction, origin=None) -> SurfaceData:
    """A static surface patch (nu, nv, 4): internal dimension 2."""
    net = np.asarray(net, dtype=np.float64)
    return upload_coefficients(queue, net[None], du, dv, None, 2, origin)


def upload_curve(queue, points, du: Direction, origin=None) -> SurfaceData:
    """A curve (n, 4) (x, y, z, weight): internal dimension 1."""
    points = np.asarray(points, dtype=np.float64)
    if points.shape[1] == 3:
        points = np.concatenate([points, np.ones((len(points), 1))], axis=1)
    return upload_coefficients(queue, points[None, :, None, :], du, None, None, 1, origin)


def table1_splines():
    """The paper's three Table 1 splines, uniform cubic B-splines so that every variant applies:
    {"1-D": (curve (12, 4), du), "2-D": (net (12, 8, 4), du, dv), "3-D": NurbsSurface (31 x 12 x 35)}."""
    offset = np.array([60.0, -40.0, 25.0])
    k = np.arange(12)
    curve = np.stack([6.0 * k, 25.0 * np.sin(0.6 * k), 12.0 * np.cos(0.45 * k)], axis=1) + offset
    curve = np.concatenate([curve, np.ones((12, 1))], axis=1)
    du12 = Direction.from_blender(12, 4)  # uniform cubic, open
    j = np.arange(8)
    net2 = np.zeros((12, 8, 4))
    net2[..., :3] = curve[:, None, :3] + np.stack([np.zeros(8), 4.0 * j, 10.0 * np.sin(0.5 * j)], axis=1)[None]
    net2[..., 3] = 1.0
    dv8 = Direction.from_blender(8, 4)
    # 3-D: a beating, atrium-like tube: 31 around (cyclic), 12 along, 35 keys (cyclic)
    a = 2 * np.pi * np.arange(31) / 31
    b = np.linspace(-1.0, 1.0, 12)
    keys = []
    for t in range(35):
        phase = 2 * np.pi * t / 35
        radius = (24.0 + 3.0 * np.sin(phase)) * (1.0 - 0.35 * b**2)
        net = np.zeros((31, 12, 4))
        net[..., 0] = radius[None, :] * np.cos(a)[:, None] * (1 + 0.1 * np.cos(3 * a))[:, None]
        net[..., 1] = radius[None, :] * np.sin(a)[:, None]
        net[..., 2] = 30.0 * b[None, :] * (1.0 + 0.05 * np.cos(phase))
        net[..., :3] += offset
        net[..., 3] = 1.0
        keys.append(net)
    du31 = Direction.from_blender(31, 4, cyclic=True)
    dv12 = Direction.from_blender(12, 4)
    surf3 = NurbsSurface(np.stack(keys), du31, dv12, TimeModel(np.arange(35, dtype=float), "cyclic", "approximating"))
    return {"1-D": (curve, du12), "2-D": (net2, du12, dv8), "3-D": surf3}


def _kernel(data: SurfaceData, name: str):
    ku, kv = data.orders
    options = (f"-DKU={ku}", f"-DKV={kv}", f"-DDIMS={data.dims}")
    return device_kernel(data.queue.context, (str(KERNEL_PATH),), name, options)


def _cl():
    import pyopencl as cl
    import pyopencl.array as cl_array

    return cl, cl_array


def _types():
    import pyopencl.cltypes as cltypes

    return cltypes


def _uniform_map(d: Direction) -> tuple[float, float]:
    """Index-coordinate map (in the padded lerp8 array) of a uniform cubic direction."""
    if d.order != 4:
        raise ValueError(f"lerp8 needs cubic (order 4) directions, found order {d.order}")
    steps = np.diff(d.knots)
    h = steps[0]
    if not (h > 0 and np.allclose(steps, h, rtol=1e-12, atol=0)):
        raise ValueError("lerp8 needs equally spaced knots (Blender 'uniform'); this direction has "
                         + ("endpoint/Bezier or explicit non-uniform knots" if d.flags is None or any(d.flags) else "uneven knots"))
    k0 = d.knots[0]
    # basis i is beta((u - k0)/h - 2 - i); padded index = i + 1
    return 1.0 / h, -k0 / h - 2.0 + 1.0


def _pad_axis(n: int, cyclic: bool) -> np.ndarray:
    idx = np.arange(-1, n + 3)
    return np.mod(idx, n) if cyclic else np.clip(idx, 0, n - 1)


@dataclass(eq=False)
class _LerpData:
    array: np.ndarray  # float32 [t][v][u][4]
    buffer: object
    image: object
    maps: tuple


def _lerp_data(data: SurfaceData) -> _LerpData:
    if data in _LERP_DATA:
        return _LERP_DATA[data]
    cl, cl_array = _cl()
    coeffs = data.coefficients
    if not np.allclose(coeffs[..., 3], 1.0, rtol=0, atol=1e-9):
        raise ValueError("lerp8 evaluates non-rational B-splines: all weights must be 1")
    mu = _uniform_map(data.u)
    rel = coeffs.copy()
    rel[..., :3] -= data.origin
    arr = rel.transpose(0, 2, 1, 3)  # [t][v][u]
    arr = arr[:, :, _pad_axis(arr.shape[2], data.u.cyclic)]
    mv = (0.0, 0.0)
    mt = (0.0, 0.0)
    if data.dims >= 2:
        mv = _uniform_map(data.v)
        arr = arr[:, _pad_axis(arr.shape[1], data.v.cyclic)]
    if data.dims >= 3:
        arr = arr[_pad_axis(arr.shape[0], data.time.mode == "cyclic")]
        mt = (1.0, 1.0)  # key coordinate s -> padded index s + 1
    arr = np.ascontiguousarray(arr.astype(np.float32))
    buf = cl_array.to_device(data.queue, arr.view(_types().float4).reshape(-1))
    fmt = cl.ImageFormat(cl.channel_order.RGBA, cl.channel_type.FLOAT)
    mf = cl.mem_flags
    make_image = getattr(cl, "create_image", cl.Image)
    if data.dims == 3:
        image = make_image(data.queue.context, mf.READ_ONLY | mf.COPY_HOST_PTR, fmt,
                         shape=(arr.shape[2], arr.shape[1], arr.shape[0]), hostbuf=arr)
    else:
        flat = np.ascontiguousarray(arr[0])
        image = make_image(data.queue.context, mf.READ_ONLY | mf.COPY_HOST_PTR, fmt,
                         shape=(flat.shape[1], flat.shape[0]), hostbuf=flat)
    _LERP_DATA[data] = _LerpData(arr, buf, image, (mu, mv, mt))
    return _LERP_DATA[data]


def points_kernel(data: SurfaceData, method: str = "direct"):
    """A launcher ``run(pu, pv, ps, out, count) -> event`` for scattered points.

    ``pu``, ``pv``, ``ps`` are float32 device arrays of u, v and the key
    coordinate (``data.time.key_coordinate(t)``); unused ones may be any
    array. ``out`` is a float32 device array of ``3 * count``.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, found {method!r}")
    queue = data.queue
    k, nu, nv = data.shape
    if method == "direct":
        fu, lu = span_range(data.u)
        fv, lv = span_range(data.v)
        mode = 1 if data.time is not None and data.time.mode == "cyclic" else 0
        knl = _kernel(data, "direct_points")
        cu = int(data.u.cyclic)
        cv = int(data.v.cyclic) if data.v is not None else 0

        def run(pu, pv, ps, out, count, wait_for=None):
            return knl(queue, (count,), None, data.coeffs_dev.data, np.int32(k), np.int32(mode), np.int32(nu), np.int32(nv),
                       data.knots_u_dev.data, np.int32(fu), np.int32(lu), np.int32(cu),
                       data.knots_v_dev.data, np.int32(fv), np.int32(lv), np.int32(cv),
                       pu.data, pv.data, ps.data, np.int32(count), out.data, wait_for=wait_for,
                       allow_empty_ndrange=True)

        return run
    lerp = _lerp_data(data)
    maps = [_types().make_float2(*m) for m in lerp.maps]
    if method == "lerp8":
        knl = _kernel(data, "lerp8_points")
        nu_p, nv_p = lerp.array.shape[2], lerp.array.shape[1]

        def run(pu, pv, ps, out, count, wait_for=None):
            return knl(queue, (count,), None, lerp.buffer.data, np.int32(nu_p), np.int32(nv_p), *maps,
                       pu.data, pv.data, ps.data, np.int32(count), out.data, wait_for=wait_for,
                       allow_empty_ndrange=True)

        return run
    knl = _kernel(data, "image_points")

    def run(pu, pv, ps, out, count, wait_for=None):
        return knl(queue, (count,), None, lerp.image, *maps, pu.data, pv.data, ps.data, np.int32(count), out.data,
                   wait_for=wait_for, allow_empty_ndrange=True)

    return run


def evaluate_points(queue, data: SurfaceData, u, v=None, t=None, method: str = "direct") -> np.ndarray:
    """World coordinates (M, 3) float64 of the device evaluation at (u, v, t)."""
    _, cl_array = _cl()
    u = data.u.clip(np.atleast_1d(np.asarray(u, dtype=np.float64)))
    count = len(u)
    v = data.v.clip(np.broadcast_to(v, u.shape)) if data.v is not None and v is not None else np.zeros(count)
    if data.dims == 3:
        s = data.time.key_coordinate(np.broadcast_to(np.asarray(0.0 if t is None else t, dtype=np.float64), u.shape))
    else:
        s = np.zeros(count)
    pu = cl_array.to_device(queue, u.astype(np.float32))
    pv = cl_array.to_device(queue, np.ascontiguousarray(v, dtype=np.float32))
    ps = cl_array.to_device(queue, np.ascontiguousarray(s, dtype=np.float32))
    out = cl_array.empty(queue, 3 * count, np.float32)
    points_kernel(data, method)(pu, pv, ps, out, count).wait()
    return out.get().reshape(-1, 3).astype(np.float64) + data.origin
