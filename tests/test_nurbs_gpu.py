"""OpenCL tessellation (compute/opencl/tessellation.py) against the float64 host meshes (max error in mm).

Runs on whatever OpenCL device is present (PoCL's CPU device in CI). The paper's
scattered-point variants (bench code) are checked in tests/test_tessellation_variants.py.
"""

from pathlib import Path

import numpy as np
import pytest

cl = pytest.importorskip("pyopencl")
cl_array = pytest.importorskip("pyopencl.array")

from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.opencl import tessellation as tcl  # noqa: E402
from xray_projector.compute.shapes.nurbs.basis import Direction, NurbsSurface, TimeModel  # noqa: E402
from xray_projector.compute.shapes.nurbs.surface import NurbsObject  # noqa: E402
from xray_projector.compute.shapes.nurbs.library import ELLIPSOID_SPEC, ellipsoid_net, surface_from_spec  # noqa: E402

SAMPLES = Path(__file__).resolve().parent.parent / "sample_scenes"
BOUND_FLOAT32 = 1e-4  # mm, for objects ~100 mm from their local origin


@pytest.fixture(scope="module")
def queue(opencl_device):
    ctx = cl.Context([opencl_device])
    return cl.CommandQueue(ctx, properties=cl.command_queue_properties.PROFILING_ENABLE)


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


def test_times_side_by_side_equal_each_time_alone_bit_for_bit(queue):
    """``vertices_into_times``: consecutive prepared times in one launch per stage, others (out of
    order, unprepared) time by time; every time's block equals ``vertices_into`` of that time."""
    objects = mixed_moving_objects()
    batch = tcl.BatchTessellation(queue, objects, np.array([12.5, -7.25, 30.0]))
    prepared = (0.0, 0.31, 0.9, 1.7, 2.2)
    batch.prepare_times(prepared)
    step = batch.vertex_count + 7  # a gap between the time slices, as the static block leaves
    for times, launches in ((prepared[1:4], 3), ((1.7, 0.31), 6), ((0.9, 1.05), 6)):
        together = cl_array.zeros(queue, (2 + step * len(times), 4), np.float64)
        assert len(batch.vertices_into_times(together.data, times, 2, step)) == launches
        for k, t in enumerate(times):
            alone = cl_array.zeros(queue, (2 + step * len(times), 4), np.float64)
            batch.vertices_into(alone.data, t, 2 + k * step)
            block = slice(2 + k * step, 2 + k * step + batch.vertex_count)
            np.testing.assert_array_equal(together.get()[block], alone.get()[block], err_msg=f"t={t}")
            assert np.abs(together.get()[block]).max() > 1.0


def test_projector_tessellates_a_batch_of_moving_surfaces_in_three_launches(opencl_device):
    from xray_projector.compute.opencl.projector import Projector

    scene = load_scene(SAMPLES / "heart_phantom.json")
    projector = Projector(device_tessellation=True, batch_views=3, profile=True)
    projector.render(scene, views=[0, 1, 2, 3, 4])  # batches of three and two consecutive times
    assert len(projector.stats.stage_ms["tessellate"]) == 3 * 2
