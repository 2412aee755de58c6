"""The time model: cubic B-spline through keyed shapes, clamp and cyclic."""

import numpy as np
import pytest

from xray_projector.compute.shapes.nurbs.basis import Direction, NurbsError, NurbsSurface, TimeModel, cubic_bspline_weights


def keyed_values(k, rng):
    return rng.normal(size=(k, 3, 2))


def blend(model, coeffs, t):
    idx, w = model.taps(t)
    return np.einsum("k,k...->...", w, coeffs[idx])


@pytest.mark.parametrize("mode", ["clamp", "cyclic"])
@pytest.mark.parametrize("times", [[0.0, 0.25, 0.5, 0.75], [0.0, 0.1, 0.45, 0.5, 0.9, 1.3], [2.0, 3.0]])
def test_interpolating_passes_through_every_key(mode, times):
    rng = np.random.default_rng(len(times))
    model = TimeModel(times, mode, "interpolating")
    values = keyed_values(len(times), rng)
    coeffs = model.prefilter(values)
    for k, t in enumerate(times):
        np.testing.assert_allclose(blend(model, coeffs, t), values[k], rtol=0, atol=1e-12)


def test_weights_are_the_uniform_cubic_bspline():
    lam = np.linspace(0, 1, 11)
    w = cubic_bspline_weights(lam)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-15)
    assert w.min() >= 0
    np.testing.assert_allclose(w[0], [1 / 6, 4 / 6, 1 / 6, 0.0])
    # the paper's beta(u), Eq. 2
    beta = lambda x: np.where(np.abs(x) >= 2, 0, np.where(np.abs(x) >= 1, (2 - np.abs(x)) ** 3 / 6, 2 / 3 - 0.5 * x**2 * (2 - np.abs(x))))
    np.testing.assert_allclose(w, np.stack([beta(lam + 1), beta(lam), beta(lam - 1), beta(lam - 2)], axis=1), atol=1e-15)


def test_approximating_is_the_papers_form():
    rng = np.random.default_rng(2)
    times = [0.0, 1.0, 2.0, 3.0, 4.0]
    model = TimeModel(times, "cyclic", "approximating")
    values = keyed_values(5, rng)
    coeffs = model.prefilter(values)
    np.testing.assert_array_equal(coeffs, values)
    np.testing.assert_allclose(blend(model, coeffs, 2.0), (values[1] + 4 * values[2] + values[3]) / 6, atol=1e-14)


def test_cyclic_wraps_smoothly():
    rng = np.random.default_rng(3)
    times = [0.0, 0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875]
    model = TimeModel(times, "cyclic")
    assert model.period == pytest.approx(1.0)
    coeffs = model.prefilter(keyed_values(8, rng))
    f = lambda t: blend(model, coeffs, t)
    np.testing.assert_allclose(f(0.3), f(1.3), atol=1e-12)
    np.testing.assert_allclose(f(0.3), f(-2.7), atol=1e-12)
    # value, first and second derivative continuous across the period boundary
    h = 1e-4
    left = [f(1.0 - h), f(1.0 - 2 * h), f(1.0 - 3 * h)]
    right = [f(1.0 + h), f(1.0 + 2 * h), f(1.0 + 3 * h)]
    at = f(1.0)
    np.testing.assert_allclose(f(1.0 - 1e-12), f(1e-12), atol=1e-9)
    d_left = (3 * at - 4 * left[0] + left[1]) / (2 * h)
    d_right = (-3 * at + 4 * right[0] - right[1]) / (2 * h)
    np.testing.assert_allclose(d_left, d_right, atol=1e-5 * max(1.0, np.abs(d_left).max()))
    dd_left = (at - 2 * left[0] + left[1]) / h**2
    dd_right = (at - 2 * right[0] + right[1]) / h**2
    np.testing.assert_allclose(dd_left, dd_right, rtol=2e-2, atol=1e-2 * np.abs(dd_left).max())


def test_non_uniform_keys_stay_c1():
    rng = np.random.default_rng(4)
    times = [0.0, 0.1, 0.45, 0.5, 0.9]
    for mode in ("clamp", "cyclic"):
        model = TimeModel(times, mode)
        coeffs = model.prefilter(keyed_values(5, rng))
        f = lambda t: blend(model, coeffs, t)
        h = 1e-6
        for t in times[1:-1] + ([model.times[0] + model.period] if mode == "cyclic" else []):
            d_left = (f(t) - f(t - h)) / h
            d_right = (f(t + h) - f(t)) / h
            np.testing.assert_allclose(d_left, d_right, atol=1e-3 * max(1.0, np.abs(d_left).max()))
        s = model.key_coordinate(np.linspace(times[0], times[-1], 500))
        assert np.all(np.diff(s) > 0)  # monotone map from time to key coordinate


def test_clamp_holds_the_end_shapes():
    rng = np.random.default_rng(5)
    model = TimeModel([1.0, 2.0, 4.0], "clamp")
    values = keyed_values(3, rng)
    coeffs = model.prefilter(values)
    np.testing.assert_allclose(blend(model, coeffs, -10.0), values[0], atol=1e-12)
    np.testing.assert_allclose(blend(model, coeffs, 99.0), values[2], atol=1e-12)


def test_surface_passes_through_keyed_shapes():
    rng = np.random.default_rng(6)
    u = Direction.from_blender(6, 4, cyclic=True)
    v = Direction.from_blender(5, 3, endpoint=True)
    keys = rng.normal(size=(4, 6, 5, 4))
    keys[..., 3] = rng.uniform(0.5, 1.5, (4, 6, 5))
    s = NurbsSurface(keys, u, v, TimeModel([0.0, 0.3, 0.6, 0.9], "cyclic"))
    pu, pv = u.uniform_parameters(9), v.uniform_parameters(7)
    for k, t in enumerate([0.0, 0.3, 0.6, 0.9]):
        np.testing.assert_allclose(s.net_at(t), keys[k], atol=1e-12)
        ref = NurbsSurface(keys[k], u, v).evaluate_grid(pu, pv)
        np.testing.assert_allclose(s.evaluate_grid(pu, pv, t), ref, atol=1e-12)
    # scattered (u, v, t) evaluation agrees with per-time grids
    t = np.array([0.05, 0.4, 0.77, 1.13])
    uu = np.full(4, pu[3])
    vv = np.full(4, pv[2])
    pts = s.evaluate(uu, vv, t)
    for m in range(4):
        np.testing.assert_allclose(pts[m], s.evaluate_grid([pu[3]], [pv[2]], t[m])[0, 0], atol=1e-12)


def test_time_errors():
    with pytest.raises(NurbsError, match="increase strictly"):
        TimeModel([0.0, 1.0, 1.0])
    with pytest.raises(NurbsError, match="time mode"):
        TimeModel([0.0, 1.0], "loop")
    with pytest.raises(NurbsError, match="interpolation"):
        TimeModel([0.0, 1.0], "clamp", "linear")
    with pytest.raises(NurbsError, match="period"):
        TimeModel([0.0, 1.0], "cyclic", period=0.5)
    # weights that the prefilter would drive negative
    u = Direction.from_blender(4, 2, endpoint=True)
    keys = np.ones((3, 4, 4, 4))
    keys[1, ..., 3] = 0.02
    with pytest.raises(NurbsError, match="non-positive weight"):
        NurbsSurface(keys, u, u, TimeModel([0.0, 1.0, 2.0]))
    NurbsSurface(keys, u, u, TimeModel([0.0, 1.0, 2.0], interpolation="approximating"))
