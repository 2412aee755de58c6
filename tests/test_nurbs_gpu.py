"""OpenCL tessellation variants against the float64 evaluator (max error in mm).

Runs on whatever OpenCL device is present (PoCL's CPU device in CI); the
texture-filter bound is the paper's level (0.028 mm in 3-D on a 2009 GPU)
since hardware interpolation weights have only 8 fractional bits.
"""

from pathlib import Path

import numpy as np
import pytest

cl = pytest.importorskip("pyopencl")
cl_array = pytest.importorskip("pyopencl.array")

from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.opencl import tessellation as tcl  # noqa: E402
from xray_projector.compute.shapes.nurbs.basis import Direction, NurbsPatch, NurbsSurface, TimeModel  # noqa: E402
from xray_projector.compute.shapes.nurbs.surface import NurbsObject  # noqa: E402
from xray_projector.compute.shapes.nurbs.library import ELLIPSOID_SPEC, ellipsoid_net, surface_from_spec  # noqa: E402

SAMPLES = Path(__file__).resolve().parent.parent / "sample_scenes"
BOUND_FLOAT32 = 1e-4  # mm, for objects ~100 mm from their local origin
BOUND_TEXTURE = 0.05  # mm


@pytest.fixture(scope="module")
def queue(opencl_device):
    ctx = cl.Context([opencl_device])
    return cl.CommandQueue(ctx, properties=cl.command_queue_properties.PROFILING_ENABLE)


def splines():
    rng = np.random.default_rng(11)
    offset = np.array([300.0, -200.0, 150.0])  # far from the world origin on purpose
    curve = np.concatenate([rng.normal(0, 20, (12, 3)) + offset, np.ones((12, 1))], axis=1)
    du = Direction.from_blender(12, 4)
    net = np.zeros((12, 8, 4))
    net[..., :3] = rng.normal(0, 20, (12, 8, 3)) + offset
    net[..., 3] = 1
    dv = Direction.from_blender(8, 4, cyclic=True)
    keys = np.zeros((9, 10, 6, 4))
    keys[..., :3] = rng.normal(0, 20, (9, 10, 6, 3)) + offset
    keys[..., 3] = 1
    surf = NurbsSurface(keys, Direction.from_blender(10, 4, cyclic=True), Direction.from_blender(6, 4),
                        TimeModel(np.linspace(0, 0.8, 9), "cyclic"))
    return curve, du, net, dv, surf


def max_step(points) -> float:
    """Largest difference (mm) between neighbouring control points along any axis."""
    xyz = np.asarray(points)[..., :3]
    steps = [np.abs(np.diff(xyz, axis=a)).max() for a in range(xyz.ndim - 1) if xyz.shape[a] > 1]
    return float(max(steps))


def texture_bound(points, dims) -> float:
    """Hardware linear filtering rounds the fraction to 1/256: each of the
    ``dims`` nested interpolations may be off by half that of one step."""
    return BOUND_FLOAT32 + dims * max_step(points) / 512.0


@pytest.mark.parametrize("method", tcl.METHODS)
def test_scattered_points_all_variants(queue, method):
    curve, du, net, dv, surf = splines()
    rng = np.random.default_rng(0)
    n = 20000
    if method == "image":
        bound = max(texture_bound(curve, 1), texture_bound(net, 2), texture_bound(surf.coefficients, 3))
    else:
        bound = BOUND_FLOAT32
    # 1-D
    u = rng.uniform(*du.domain, n)
    data = tcl.upload_curve(queue, curve, du)
    m = du.basis_matrix(u)
    truth = (m @ (curve[:, :3] * curve[:, 3:])) / (m @ curve[:, 3:])
    err1 = np.linalg.norm(tcl.evaluate_points(queue, data, u, method=method) - truth, axis=1).max()
    # 2-D
    v = rng.uniform(*dv.domain, n)
    data = tcl.upload_patch(queue, net, du, dv)
    err2 = np.linalg.norm(tcl.evaluate_points(queue, data, u, v, method=method) - NurbsPatch(net, du, dv).evaluate(u, v), axis=1).max()
    # 3-D: u, v, time (cyclic, interpolating)
    uu = rng.uniform(*surf.u.domain, n)
    vv = rng.uniform(*surf.v.domain, n)
    tt = rng.uniform(-0.5, 2.0, n)
    data = tcl.upload_surface(queue, surf)
    err3 = np.linalg.norm(tcl.evaluate_points(queue, data, uu, vv, tt, method=method) - surf.evaluate(uu, vv, tt), axis=1).max()
    print(method, err1, err2, err3)
    assert max(err1, err2, err3) < bound


def test_smooth_surface_texture_variant_is_within_paper_accuracy(queue):
    # a smooth beating tube like the paper's 3-D case: the texture path stays below 0.05 mm
    a = 2 * np.pi * np.arange(31) / 31
    b = np.linspace(-1.0, 1.0, 12)
    keys = []
    for t in range(35):
        phase = 2 * np.pi * t / 35
        radius = (24.0 + 3.0 * np.sin(phase)) * (1.0 - 0.35 * b**2)
        net = np.zeros((31, 12, 4))
        net[..., 0] = radius[None, :] * np.cos(a)[:, None] + 60
        net[..., 1] = radius[None, :] * np.sin(a)[:, None] - 40
        net[..., 2] = 30.0 * b[None, :] * (1.0 + 0.05 * np.cos(phase)) + 25
        net[..., 3] = 1.0
        keys.append(net)
    surf = NurbsSurface(np.stack(keys), Direction.from_blender(31, 4, cyclic=True), Direction.from_blender(12, 4),
                        TimeModel(np.arange(35.0), "cyclic", "approximating"))
    rng = np.random.default_rng(1)
    n = 20000
    u = rng.uniform(*surf.u.domain, n)
    v = rng.uniform(*surf.v.domain, n)
    t = rng.uniform(0, 35, n)
    data = tcl.upload_surface(queue, surf)
    truth = surf.evaluate(u, v, t)
    for method in tcl.METHODS:
        err = np.linalg.norm(tcl.evaluate_points(queue, data, u, v, t, method=method) - truth, axis=1).max()
        assert err < (BOUND_TEXTURE if method == "image" else BOUND_FLOAT32), (method, err)


def test_direct_handles_rational_orders_and_explicit_knots(queue):
    rng = np.random.default_rng(3)
    du = Direction.from_knots(7, 3, [0, 0, 0, 0.2, 0.5, 0.5, 0.8, 1, 1, 1])
    dv = Direction.from_blender(7, 5, endpoint=True, bezier=False)
    net = rng.normal(0, 30, (7, 7, 4)) + 500.0
    net[..., 3] = rng.uniform(0.4, 2.5, (7, 7))
    data = tcl.upload_patch(queue, net, du, dv)
    u = rng.uniform(0, 1, 5000)
    v = rng.uniform(*dv.domain, 5000)
    err = np.linalg.norm(tcl.evaluate_points(queue, data, u, v) - NurbsPatch(net, du, dv).evaluate(u, v), axis=1).max()
    assert err < BOUND_FLOAT32
    for method in ("lerp8", "image"):
        with pytest.raises(ValueError, match="cubic|uniform|weights"):
            tcl.points_kernel(data, method)


def test_tessellate_on_device_matches_mesh_at(queue):
    scene = load_scene(SAMPLES / "heart_phantom.json")
    objects = [o for o in scene.objects if o.name in ("lv_myocardium", "aorta", "rca_coronary", "pulmonary_trunk")]
    sphere = NurbsObject("ball", "water", 0, surface_from_spec(ellipsoid_net((40, -30, 20), (60, 50, 40)), ELLIPSOID_SPEC))
    objects.append(sphere)
    for o in objects:
        o.set_grid((40, 24) if o is not sphere else o.grid)
        dev = tcl.DeviceTessellation(queue, o)
        assert dev.vertex_count == o.topology.vertex_count
        np.testing.assert_array_equal(dev.triangles.get(), o.topology.triangles)
        for t in (0.0, 0.31, 1.7):
            got = dev.vertices_at(t)
            assert got.shape == (dev.vertex_count, 3) and got.dtype == np.float32
            ref = o.mesh_at(t)[0]
            err = np.abs(got.get().astype(np.float64) + dev.origin - ref).max()
            assert err < BOUND_FLOAT32, (o.name, t, err)
        # raw grid samples without a topology
        grid = tcl.upload_grid(queue, o.grid, None, dev.data)
        raw = tcl.tessellate_on_device(queue, dev.data, 0.5, grid).get().astype(np.float64) + dev.origin
        np.testing.assert_allclose(raw.reshape(o.grid.shape + (3,)), o.samples_at(0.5), atol=BOUND_FLOAT32)
        assert len(dev.data.last_events) == 2


def test_vertices_are_relative_to_the_origin(queue):
    s = surface_from_spec(ellipsoid_net((1000.0, 0.0, 0.0), (10, 10, 10)), ELLIPSOID_SPEC)
    o = NurbsObject("far", "water", 0, s, grid=(16, 9))
    dev = tcl.DeviceTessellation(queue, o)
    np.testing.assert_allclose(dev.origin, [1000.0, 0.0, 0.0], atol=1e-9)
    local = dev.vertices_at(0.0).get()
    assert np.abs(local).max() < 11.0
    np.testing.assert_allclose(local + dev.origin, o.mesh_at(0)[0], atol=2e-6)


def mixed_moving_objects():
    """The heart's 23 moving surfaces plus a rational order-3 ellipsoid with poles
    (clamped, unevenly keyed time) and a rational order-6 x 2 sheet with
    explicit knots (cyclic, approximating time)."""
    scene = load_scene(SAMPLES / "heart_phantom.json")
    objects = [o for o in scene.objects if not o.is_static]
    nets = np.stack([ellipsoid_net((40, -30, 20), (60 * s, 50, 40 / s)) for s in (1.0, 1.1, 0.9)])
    ball = surface_from_spec(nets, ELLIPSOID_SPEC, times=[0.0, 0.4, 1.5], time_mode="clamp")
    objects.append(NurbsObject("ball", "water", 0, ball, grid=(24, 13)))
    rng = np.random.default_rng(5)
    keys = rng.normal(0, 15, (4, 8, 6, 4)) + np.array([-20.0, 35.0, 10.0, 0.0])
    keys[..., 3] = rng.uniform(0.5, 2.0, (4, 8, 6))
    du = Direction.from_blender(8, 6, endpoint=True)
    dv = Direction.from_knots(6, 2, [0, 0, 0.1, 0.3, 0.6, 0.9, 1, 1])
    sheet = NurbsSurface(keys, du, dv, TimeModel(np.arange(4) * 0.25, "cyclic", "approximating"))
    objects.append(NurbsObject("sheet", "water", 0, sheet, grid=(17, 11)))
    return objects


def test_batch_tessellation_equals_per_surface_bit_for_bit(queue):
    objects = mixed_moving_objects()
    orders = {(o.surface.u.order, o.surface.v.order) for o in objects}
    assert {(4, 4), (3, 3), (6, 2)} <= orders
    assert any(o.topology.caps for o in objects) and any(o.topology.merged for o in objects)
    origin = np.array([12.5, -7.25, 30.0])
    # gaps between the objects' blocks, as other moving objects leave in the projector
    offsets = np.cumsum([0] + [o.topology.vertex_count + 5 for o in objects[:-1]])
    batch = tcl.BatchTessellation(queue, objects, origin, offsets=offsets)
    singles = [tcl.DeviceTessellation(queue, o, origin) for o in objects]
    times = (0.0, 0.31, 0.9, 1.7)
    batch.prepare_times(times[:2])  # prepared and unprepared times take different paths
    base = 3
    n = base + batch.vertex_count
    dst = cl_array.zeros(queue, (n, 4), np.float64)
    for t in times:
        events = batch.vertices_into(dst.data, t, base)
        assert len(events) == 3  # blend, vertices, caps: whatever the number of surfaces
        got = dst.get()
        assert np.all(got[:, 3] == 0)
        for o, single, off in zip(objects, singles, offsets):
            block = got[base + off : base + off + single.vertex_count, :3]
            ref = single.vertices_at(t).get()
            # float32 values stored exactly in double, equal to the per-surface result bit for bit
            np.testing.assert_array_equal(block, ref.astype(np.float64), err_msg=f"{o.name} at t={t}")
            err = np.abs(block + origin - o.mesh_at(t)[0]).max()
            assert err < BOUND_FLOAT32, (o.name, t, err)
    # vertices_at: consecutive blocks, the default offsets
    plain = tcl.BatchTessellation(queue, objects[-2:], origin)
    got = plain.vertices_at(0.31).get()
    assert got.shape == (plain.vertex_count, 4)
    for o, single, off in zip(objects[-2:], singles[-2:], plain.offsets):
        np.testing.assert_array_equal(got[off : off + single.vertex_count, :3], single.vertices_at(0.31).get())


def test_projector_tessellates_all_moving_surfaces_in_three_launches_per_time(opencl_device):
    from xray_projector.compute.opencl.projector import Projector

    scene = load_scene(SAMPLES / "heart_phantom.json")
    projector = Projector(device_tessellation=True, batch_views=3, profile=True)
    projector.render(scene, views=[0, 1, 2])
    assert len(projector.stats.stage_ms["tessellate"]) == 3 * 3
