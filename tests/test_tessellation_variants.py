"""The paper's scattered-point evaluation variants (bench/tessellation_variants.py, benchmark
code outside the package) against the float64 evaluator (max error in mm).

Runs on whatever OpenCL device is present (PoCL's CPU device in CI); the
texture-filter bound is the paper's level (0.028 mm in 3-D on a 2009 GPU)
since hardware interpolation weights have only 8 fractional bits. bench/ is on
sys.path through tests/conftest.py.
"""

import numpy as np
import pytest

cl = pytest.importorskip("pyopencl")

import tessellation_variants as variants  # noqa: E402

from xray_projector.compute.opencl.tessellation import upload_surface  # noqa: E402
from xray_projector.compute.shapes.nurbs.basis import Direction, NurbsPatch, NurbsSurface, TimeModel  # noqa: E402

BOUND_FLOAT32 = 1e-4  # mm, for objects ~100 mm from their local origin
BOUND_TEXTURE = 0.05  # mm


@pytest.fixture(scope="module")
def queue(opencl_device):
    return cl.CommandQueue(cl.Context([opencl_device]))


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


@pytest.mark.parametrize("method", variants.METHODS)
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
    data = variants.upload_curve(queue, curve, du)
    m = du.basis_matrix(u)
    truth = (m @ (curve[:, :3] * curve[:, 3:])) / (m @ curve[:, 3:])
    err1 = np.linalg.norm(variants.evaluate_points(queue, data, u, method=method) - truth, axis=1).max()
    # 2-D
    v = rng.uniform(*dv.domain, n)
    data = variants.upload_patch(queue, net, du, dv)
    err2 = np.linalg.norm(variants.evaluate_points(queue, data, u, v, method=method) - NurbsPatch(net, du, dv).evaluate(u, v), axis=1).max()
    # 3-D: u, v, time (cyclic, interpolating)
    uu = rng.uniform(*surf.u.domain, n)
    vv = rng.uniform(*surf.v.domain, n)
    tt = rng.uniform(-0.5, 2.0, n)
    data = upload_surface(queue, surf)
    err3 = np.linalg.norm(variants.evaluate_points(queue, data, uu, vv, tt, method=method) - surf.evaluate(uu, vv, tt), axis=1).max()
    print(method, err1, err2, err3)
    assert max(err1, err2, err3) < bound


def test_smooth_surface_texture_variant_is_within_paper_accuracy(queue):
    # the paper's 3-D case, a smooth beating tube (31 x 12 x 35): the texture path stays below 0.05 mm
    surf = variants.table1_splines()["3-D"]
    rng = np.random.default_rng(1)
    n = 20000
    u = rng.uniform(*surf.u.domain, n)
    v = rng.uniform(*surf.v.domain, n)
    t = rng.uniform(0, 35, n)
    data = upload_surface(queue, surf)
    truth = surf.evaluate(u, v, t)
    for method in variants.METHODS:
        err = np.linalg.norm(variants.evaluate_points(queue, data, u, v, t, method=method) - truth, axis=1).max()
        assert err < (BOUND_TEXTURE if method == "image" else BOUND_FLOAT32), (method, err)


def test_direct_handles_rational_orders_and_explicit_knots(queue):
    rng = np.random.default_rng(3)
    du = Direction.from_knots(7, 3, [0, 0, 0, 0.2, 0.5, 0.5, 0.8, 1, 1, 1])
    dv = Direction.from_blender(7, 5, endpoint=True, bezier=False)
    net = rng.normal(0, 30, (7, 7, 4)) + 500.0
    net[..., 3] = rng.uniform(0.4, 2.5, (7, 7))
    data = variants.upload_patch(queue, net, du, dv)
    u = rng.uniform(0, 1, 5000)
    v = rng.uniform(*dv.domain, 5000)
    err = np.linalg.norm(variants.evaluate_points(queue, data, u, v) - NurbsPatch(net, du, dv).evaluate(u, v), axis=1).max()
    assert err < BOUND_FLOAT32
    for method in ("lerp8", "image"):
        with pytest.raises(ValueError, match="cubic|uniform|weights"):
            variants.points_kernel(data, method)


