"""Nothing of zero size reaches the OpenCL runtime (issue 11).

Spec-strict runtimes (Debian's PoCL 6.0) reject zero-byte reads, writes and
fills with INVALID_VALUE; PoCL 3.0 lets them pass. tests/conftest.py wraps
pyopencl for the whole suite so that such calls fail on any runtime; these
tests check the wrappers themselves, and render the scenes that used to
enqueue empty uploads (every object moving: no static vertex block) and
their counterpart (every object static) against closed-form chords.
"""

import numpy as np
import pytest

cl = pytest.importorskip("pyopencl")

from analytic import box_chord, circular_geometry, ellipsoid_chord, pixel_rays, scene_dict  # noqa: E402
from xray_projector.compute import load_scene  # noqa: E402
from xray_projector.compute.opencl.device import MIN_BUFFER_BYTES, choose_device, enqueue_copy, new_buffer  # noqa: E402
from xray_projector.compute.shapes.nurbs.library import ELLIPSOID_SPEC, ellipsoid_net  # noqa: E402
from xray_projector.compute.shapes.primitives import box  # noqa: E402
from xray_projector.compute.opencl.projector import Projector  # noqa: E402

TOL_MM = 1e-3  # float rounding allowed on a chord
TESSELLATION_MM = 0.05  # the NURBS objects' chord tolerance ("tolerance_mm")


@pytest.fixture(scope="module")
def queue():
    context = cl.Context([choose_device()])
    return cl.CommandQueue(context)


@pytest.fixture(scope="module")
def fill_kernel(queue):
    program = cl.Program(queue.context, "__kernel void fill(__global int *a) { a[get_global_id(0)] = 7; }").build()
    return cl.Kernel(program, "fill")


def test_conftest_rejects_every_zero_size_enqueue(queue, fill_kernel, strict_violations):
    mf = cl.mem_flags
    buf = cl.Buffer(queue.context, mf.READ_WRITE, 64)
    empty = np.zeros(0, dtype=np.int32)
    calls = {
        "clEnqueueWriteBuffer": lambda: cl.enqueue_copy(queue, buf, empty),
        "clEnqueueReadBuffer": lambda: cl.enqueue_copy(queue, empty, buf),
        "clEnqueueCopyBuffer": lambda: cl.enqueue_copy(queue, buf, buf, byte_count=0),
        "clEnqueueFillBuffer": lambda: cl.enqueue_fill_buffer(queue, buf, np.int32(0), 0, 0),
        "clEnqueueNDRangeKernel": lambda: fill_kernel(queue, (0,), None, buf),
        "clCreateBuffer": lambda: cl.Buffer(queue.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=empty),
    }
    codes = {"clEnqueueNDRangeKernel": cl.status_code.INVALID_GLOBAL_WORK_SIZE,
             "clCreateBuffer": cl.status_code.INVALID_BUFFER_SIZE}
    for routine, call in calls.items():
        with pytest.raises(cl.LogicError, match=routine) as info:
            call()
        assert info.value.code == codes.get(routine, cl.status_code.INVALID_VALUE), routine
    with pytest.raises(cl.LogicError, match="clEnqueueNDRangeKernel"):
        cl.enqueue_nd_range_kernel(queue, fill_kernel, (4, 0), None)
    assert [v.split(":")[0] for v in strict_violations] == [*calls, "clEnqueueNDRangeKernel"]
    strict_violations.clear()  # provoked on purpose: not a failure of this test
    # what is not empty goes through, with its values
    fill_kernel(queue, (16,), None, buf)
    fill_kernel(queue, (0,), None, buf, allow_empty_ndrange=True)  # pyopencl enqueues a marker instead
    out = np.zeros(16, dtype=np.int32)
    cl.enqueue_copy(queue, out, buf)
    np.testing.assert_array_equal(out, 7)


def test_device_helpers_enqueue_nothing_empty(queue):
    mf = cl.mem_flags
    empty = np.zeros(0, dtype=np.float64)
    blank = new_buffer(queue.context, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=empty)
    assert blank.size == MIN_BUFFER_BYTES
    assert new_buffer(queue.context, mf.READ_WRITE, 0).size == MIN_BUFFER_BYTES
    enqueue_copy(queue, blank, empty).wait()  # a marker, no transfer
    enqueue_copy(queue, empty, blank).wait()
    values = np.arange(5, dtype=np.float64) * 1.5
    buf = new_buffer(queue.context, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=values)
    assert buf.size == values.nbytes
    out = np.zeros(3)
    enqueue_copy(queue, out, buf, src_offset=16)
    np.testing.assert_array_equal(out, [3.0, 4.5, 6.0])


def nurbs_ellipsoid(name, material, keys, times=None):
    """A NURBS object of exact ellipsoids: ``keys`` [(centre, radii)], one per time of ``times``."""
    obj = {
        "name": name,
        "type": "nurbs_surface",
        "material": material,
        "control_points": [ellipsoid_net(c, r).tolist() for c, r in keys],
        "tolerance_mm": TESSELLATION_MM,
        **ELLIPSOID_SPEC,
    }
    if times is not None:
        obj.update(times=list(times), time_mode="clamp", time_interpolation="interpolating")
    return obj


def assert_ellipsoid_paths(got, o, d, center, radii):
    """The tessellated ellipsoid lies inside the exact one (its vertices are on it) and holds
    the one scaled down by twice the chord tolerance: each pixel's path between the two."""
    radii = np.asarray(radii, dtype=np.float64)
    outer = ellipsoid_chord(o, d, center, radii)
    inner = ellipsoid_chord(o, d, center, radii * (1.0 - 2.0 * TESSELLATION_MM / radii.min()))
    assert np.all(got <= outer + TOL_MM)
    assert np.all(got >= inner - TOL_MM)
    assert np.count_nonzero(inner > 5.0) > 50  # really in view


# Two time-variant ellipsoids, keyed at 0, 0.5 and 1: each view sits at a key time, where
# the surface is the keyed ellipsoid exactly. They move by tens of mm, so a view drawn at
# the wrong time (or with the wrong vertex block) misses the bounds by far.
TIMES = (0.0, 0.5, 1.0)
BALL = [((-30.0, 0.0, 0.0), (24.0, 24.0, 24.0)), ((-10.0, 10.0, 5.0), (20.0, 26.0, 22.0)),
        ((0.0, -5.0, -10.0), (28.0, 18.0, 20.0))]
EGG = [((35.0, 0.0, 15.0), (12.0, 12.0, 16.0)), ((38.0, -10.0, 20.0), (14.0, 10.0, 14.0)),
       ((45.0, 15.0, 15.0), (10.0, 10.0, 10.0))]
DETECTOR = (100, 80)


@pytest.mark.parametrize("device_tessellation", [False, True], ids=["host", "device"])
def test_scene_of_moving_objects_only_matches_closed_form(device_tessellation):
    """No static object: the static vertex block is empty (the upload PoCL 6.0 rejected)."""
    geometry = circular_geometry(detector=DETECTOR, views=3, times=list(TIMES))
    data = scene_dict([], {"water": 0.02, "blood": 0.03}, geometry)
    data["objects"] = [nurbs_ellipsoid("ball", "water", BALL, TIMES), nurbs_ellipsoid("egg", "blood", EGG, TIMES)]
    scene = load_scene(data)
    assert not any(obj.is_static for obj in scene.objects)
    projector = Projector(device_tessellation=device_tessellation)  # all three views (three times) in one batch
    out = projector.render(scene, outputs=("line_integral", "path_length"))
    assert projector.stats.unpaired_pixels == 0
    for view, t in enumerate(TIMES):
        o, d = pixel_rays(scene.geometry.matrices[view], *DETECTOR)
        assert_ellipsoid_paths(out["path_length.water"][view], o, d, *BALL[view])
        assert_ellipsoid_paths(out["path_length.blood"][view], o, d, *EGG[view])
        np.testing.assert_allclose(out["line_integral"][view],
                                   0.02 * out["path_length.water"][view] + 0.03 * out["path_length.blood"][view],
                                   rtol=1e-5, atol=1e-5)


def test_scene_of_static_objects_only_matches_closed_form():
    """The counterpart: nothing moves (no moving vertex block); a mesh box and a NURBS ellipsoid."""
    corner_lo, corner_hi = np.array([-45.0, 30.0, -20.0]), np.array([-5.0, 70.0, 25.0])
    vertices, triangles = box(corner_lo, corner_hi)
    geometry = circular_geometry(detector=DETECTOR, views=2, times=[0.0, 3.0])
    data = scene_dict([("box", "bone", 0, vertices, triangles)], {"water": 0.02, "bone": 0.05}, geometry)
    data["objects"].append(nurbs_ellipsoid("ball", "water", BALL[:1]))
    scene = load_scene(data)
    assert all(obj.is_static for obj in scene.objects)
    projector = Projector()
    out = projector.render(scene, outputs=("line_integral", "path_length"))
    assert projector.stats.unpaired_pixels == 0
    for view in range(2):
        o, d = pixel_rays(scene.geometry.matrices[view], *DETECTOR)
        # the box and the ball are disjoint in space but overlap in the images of both views
        box_path = box_chord(o, d, corner_lo, corner_hi)
        assert np.count_nonzero((box_path > 5.0) & (ellipsoid_chord(o, d, *BALL[0]) > 5.0)) > 20
        np.testing.assert_allclose(out["path_length.bone"][view], box_path, rtol=0, atol=TOL_MM)
        assert_ellipsoid_paths(out["path_length.water"][view], o, d, *BALL[0])
        np.testing.assert_allclose(out["line_integral"][view],
                                   0.02 * out["path_length.water"][view] + 0.05 * box_path, rtol=1e-5, atol=1e-5)
