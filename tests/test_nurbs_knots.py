"""Knot vectors from Blender's flags, explicit knots, and the basis functions."""

import itertools

import numpy as np
import pytest

from xray_projector.compute.shapes.nurbs.basis import Direction, NurbsError, blender_knot_problem, blender_knots


def rule_from_facts(points, order, endpoint, bezier, cyclic):
    """Blender's calcknots as written in shared/notes/facts.md, built run by run.

    Inner values repeat ``order-1`` times for Bezier, else once; the first value
    repeats ``head`` times; the last ``tail`` knots repeat the spacing of the
    first ``tail`` knots after the last full value. Cyclic + endpoint starts
    with one knot below the repeated head (Blender's offset).
    """
    length = points + order + (order - 1 if cyclic else 0)
    inner = order - 1 if bezier else 1
    head = order - int(cyclic) if endpoint else (min(2, order - 1) if bezier else 1)
    tail = 2 * order - 1 if cyclic else (order if endpoint else 0)
    body = []
    value = 0
    if endpoint and cyclic:
        body.append(0.0)
        value = 1
    runs = itertools.chain([head], itertools.repeat(inner))
    for run in runs:
        for _ in range(run):
            if len(body) == length - tail:
                break
            body.append(float(value))
        else:
            value += 1
            continue
        break
    # ``value`` moved on only if the last run completed, as Blender's counter does
    knots = list(body)
    for i in range(tail):
        knots.append(value + (knots[i] - knots[0]))
    return np.array(knots)


# literal vectors, checked against Blender 4.5 (bpy) tessellation
LITERAL = [
    ((5, 4, True, False, False), [0, 0, 0, 0, 1, 2, 2, 2, 2]),  # facts.md
    ((5, 4, False, True, False), [0, 0, 1, 1, 1, 2, 2, 2, 3]),  # facts.md
    ((5, 4, False, False, False), [0, 1, 2, 3, 4, 5, 6, 7, 8]),
    ((5, 4, False, False, True), [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]),
    ((5, 4, True, False, True), [0, 1, 1, 1, 2, 3, 4, 4, 4, 5, 6, 7]),
    ((8, 3, False, True, True), [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6]),
    ((9, 3, True, True, False), [0, 0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 4]),
    ((6, 4, True, True, True), [0, 1, 1, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4]),
    ((5, 3, True, True, False), [0, 0, 0, 1, 1, 2, 2, 2]),
    ((2, 2, True, False, False), [0, 0, 1, 1]),
]


@pytest.mark.parametrize("args,expected", LITERAL)
def test_literal_knot_vectors(args, expected):
    assert blender_knots(*args).tolist() == [float(x) for x in expected]


def _valid_by_facts(points, order, endpoint, bezier, cyclic):
    if points < 2 or points < order:
        return False
    if bezier and cyclic and points % (order - 1):
        return False
    if bezier and not cyclic and not endpoint and points <= order:
        return False
    return True


FLAGS = list(itertools.product([False, True], repeat=3))


@pytest.mark.parametrize("order", [2, 3, 4, 5, 6])
@pytest.mark.parametrize("endpoint,bezier,cyclic", FLAGS)
def test_every_flag_combination(order, endpoint, bezier, cyclic):
    checked = 0
    for points in range(1, 16):
        valid = _valid_by_facts(points, order, endpoint, bezier, cyclic)
        problem = blender_knot_problem(points, order, endpoint, bezier, cyclic)
        assert (problem is None) == valid, (points, problem)
        if not valid:
            with pytest.raises(NurbsError):
                blender_knots(points, order, endpoint, bezier, cyclic)
            continue
        knots = blender_knots(points, order, endpoint, bezier, cyclic)
        assert len(knots) == points + order + (order - 1 if cyclic else 0)
        np.testing.assert_array_equal(knots, rule_from_facts(points, order, endpoint, bezier, cyclic))
        assert np.all(np.diff(knots) >= 0)
        d = Direction.from_blender(points, order, endpoint, bezier, cyclic)
        lo, hi = d.domain
        assert lo == knots[order - 1]
        assert hi == knots[points + order - 1 if cyclic else points]
        # partition of unity over Blender's range; each basis non-negative
        t = np.linspace(lo, hi, 97)
        m = d.basis_matrix(t)
        np.testing.assert_allclose(m.sum(axis=1), 1.0, atol=1e-13)
        assert m.min() >= -1e-15
        checked += 1
    assert checked > 0


@pytest.mark.parametrize(
    "points,order,flags,words",
    [
        (1, 2, (False, False, False), "at least two"),
        (3, 4, (True, False, False), "at least 4 control points"),
        (5, 4, (False, True, True), "multiple of 3"),
        (4, 4, (False, True, False), "more than 4"),
        (7, 3, (True, True, True), "multiple of 2"),
        (4, 1, (False, False, False), "order must be"),
    ],
)
def test_invalid_combinations_are_rejected_clearly(points, order, flags, words):
    with pytest.raises(NurbsError, match=words):
        blender_knots(points, order, *flags)


def cox_de_boor(i, k, t, knots):
    """Textbook recursion, order k (degree k-1), right-open intervals."""
    if k == 1:
        return 1.0 if knots[i] <= t < knots[i + 1] else 0.0
    a = 0.0 if knots[i + k - 1] == knots[i] else (t - knots[i]) / (knots[i + k - 1] - knots[i]) * cox_de_boor(i, k - 1, t, knots)
    b = 0.0 if knots[i + k] == knots[i + 1] else (knots[i + k] - t) / (knots[i + k] - knots[i + 1]) * cox_de_boor(i + 1, k - 1, t, knots)
    return a + b


@pytest.mark.parametrize("order", [2, 3, 4, 5, 6])
def test_basis_matches_textbook_recursion(order):
    rng = np.random.default_rng(order)
    points = order + 4
    inner = np.sort(rng.uniform(0, 1, points - order))
    knots = np.concatenate([np.zeros(order), inner, np.ones(order)])
    if order > 2:
        knots[order + 1] = knots[order]  # a double knot
    d = Direction.from_knots(points, order, knots)
    t = rng.uniform(0, 1, 40)
    m = d.basis_matrix(t)
    for row, x in zip(m, t):
        ref = [cox_de_boor(i, order, x, knots) for i in range(points)]
        np.testing.assert_allclose(row, ref, atol=1e-13)


def test_cyclic_basis_wraps_control_points():
    d = Direction.from_blender(6, 4, cyclic=True)
    assert d.n_basis == 9
    first, values = d.basis(np.array([d.domain[1] - 1e-9]))
    idx = d.control_index(first)
    assert set(idx.ravel().tolist()) <= set(range(6))
    # the closing end equals the start: the curve is periodic
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(6, 3))
    m0 = d.basis_matrix([d.domain[0]])
    m1 = d.basis_matrix([d.domain[1]])
    np.testing.assert_allclose(m0 @ pts, m1 @ pts, atol=1e-13)


def test_explicit_knot_errors():
    with pytest.raises(NurbsError, match="needs 8 values"):
        Direction.from_knots(4, 4, [0, 0, 0, 1, 1, 1, 1])
    with pytest.raises(NurbsError, match="must not decrease"):
        Direction.from_knots(4, 4, [0, 0, 0, 0, 1, 0.5, 1, 1])
    with pytest.raises(NurbsError, match="repeats 4 times"):
        Direction.from_knots(8, 4, [0, 0, 0, 0, 0.5, 0.5, 0.5, 0.5, 1, 1, 1, 1])
    with pytest.raises(NurbsError, match="empty"):
        Direction.from_knots(4, 4, [0, 0, 0, 0, 0, 0, 0, 0])
    with pytest.raises(NurbsError, match="seam would not close"):
        Direction.from_knots(5, 3, [0, 1, 2, 3, 4, 5, 6, 7, 8, 9.5], cyclic=True)
    # Blender's own cyclic vectors are accepted as explicit knots
    k = blender_knots(6, 4, endpoint=True, cyclic=True)
    assert Direction.from_knots(6, 4, k, cyclic=True).domain == Direction.from_blender(6, 4, True, False, True).domain
