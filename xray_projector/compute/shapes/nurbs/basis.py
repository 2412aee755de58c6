"""Float64 NURBS model: knot vectors, basis functions, rational surfaces, time.

This module is the numerical truth for everything spline-shaped in the engine
(docs/nurbs.md). It has three layers:

* ``Direction``: one parametric direction of a tensor-product surface: its
  order, number of control points, full knot vector and whether it is cyclic.
  ``Direction.from_blender`` builds the knot vector from Blender's flags with
  exactly Blender's rule (``blender_knots``), ``Direction.from_knots`` takes an
  explicit one (XCAT .nrb files). ``Direction.basis`` evaluates the non-zero
  B-spline basis functions with the Cox-de Boor recurrence.
* ``NurbsPatch``: a static rational surface, control net (nu, nv, 4) holding
  Cartesian x, y, z and the weight w (Blender's ``SplinePoint.co``).
* ``TimeModel`` and ``NurbsSurface``: control nets at keyed times, blended by
  a uniform cubic B-spline in the "key coordinate" (the paper's Eq. 3).

Conventions
-----------
* Control points are indexed ``[u, v]``: ``points[i, j]`` is control point i
  along u and j along v (Blender stores the same point at index
  ``j * point_count_u + i``).
* A cyclic direction wraps its control points the way Blender does: basis
  function i (0 <= i < points + order - 1) weighs control point ``i % points``.
* The parameter range of a direction is Blender's: ``[k[order-1], k[points]]``,
  cyclic ``[k[order-1], k[points+order-1]]``; for a cyclic direction the end of
  the range is the start again.
* Time interpolation blends the Cartesian control points and the weights
  separately: the surface at time t is the NURBS of the blended net. A row of
  control points that coincides in every key (a pole) therefore stays a pole.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ...errors import SceneError

__all__ = [
    "NurbsError",
    "Direction",
    "NurbsPatch",
    "TimeModel",
    "NurbsSurface",
    "blender_knots",
    "blender_knot_problem",
    "cubic_bspline_weights",
    "cubic_bspline_slopes",
    "rational_grid_vjp",
]


class NurbsError(SceneError):
    """An invalid NURBS definition (bad knots, orders, weights or times)."""


# ---------------------------------------------------------------------------
# Knot vectors
# ---------------------------------------------------------------------------


def blender_knot_problem(points: int, order: int, endpoint: bool = False, bezier: bool = False, cyclic: bool = False) -> str | None:
    """Why Blender would refuse this direction, or None if it is valid.

    Blender's rules: at least two points; at least ``order`` points; Bezier and
    cyclic needs ``points % (order - 1) == 0``; Bezier without endpoint needs
    more points than the order. (Blender silently clamps an order above the
    point count; here that is refused instead, so a scene means one thing.)
    """
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 2:
        return f"order must be an integer >= 2, found {order!r}"
    if isinstance(points, bool) or not isinstance(points, (int, np.integer)):
        return f"the number of control points must be an integer, found {points!r}"
    if points < 2:
        return f"at least two control points are needed, found {points}"
    if points < order:
        return f"order {order} needs at least {order} control points, found {points} (Blender would lower the order to {points})"
    if bezier:
        if cyclic:
            remainder = points % (order - 1)
            if remainder:
                return (
                    f"Bezier + cyclic with order {order} needs a multiple of {order - 1} control points, "
                    f"found {points} ({order - 1 - remainder} more needed)"
                )
        elif not endpoint and points <= order:
            return (
                f"Bezier without endpoint with order {order} needs more than {order} control points, "
                f"found {points} ({order + 1 - points} more needed)"
            )
    return None


def blender_knots(points: int, order: int, endpoint: bool = False, bezier: bool = False, cyclic: bool = False) -> np.ndarray:
    """The knot vector Blender generates for these flags (its ``calcknots``).

    Inner knots repeat ``order - 1`` times for Bezier, else once. The first
    value repeats ``order - cyclic`` times with endpoint, else
    ``min(2, order - 1)`` times for Bezier, else once. The last
    ``2 * order - 1`` knots (cyclic) or ``order`` knots (endpoint) repeat the
    spacing of the first ones. Length ``points + order`` (+ ``order - 1``
    when cyclic). Raises ``NurbsError`` for combinations Blender refuses.
    """
    problem = blender_knot_problem(points, order, endpoint, bezier, cyclic)
    if problem:
        raise NurbsError(problem)
    order = int(order)
    points = int(points)
    repeat_inner = order - 1 if bezier else 1
    if endpoint:
        head = order - (1 if cyclic else 0)
    else:
        head = min(2, order - 1) if bezier else 1
    tail = 2 * order - 1 if cyclic else (order if endpoint else 0)
    count = points + order + (order - 1 if cyclic else 0)
    knots = np.zeros(count, dtype=np.float64)
    value = 0.0
    start = 0
    if endpoint and cyclic:
        # A cyclic endpoint vector starts with a single knot one step below
        # the repeated one, so the copied tail repeats that step too.
        knots[0] = value
        value += 1.0
        start = 1
    remaining = head
    for i in range(start, count - tail):
        knots[i] = value
        remaining -= 1
        if remaining == 0:
            value += 1.0
            remaining = repeat_inner
    first = count - tail
    for i in range(tail):
        knots[first + i] = value + (knots[i] - knots[0])
    return knots


# ---------------------------------------------------------------------------
# One parametric direction
# ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Direction:
    """Order, control point count and full knot vector of one direction."""

    order: int
    points: int
    knots: np.ndarray
    cyclic: bool = False
    flags: tuple | None = None  # (endpoint, bezier) when built from Blender's flags
    _first_span: int = field(init=False, repr=False)
    _last_span: int = field(init=False, repr=False)

    def __post_init__(self):
        knots = np.asarray(self.knots, dtype=np.float64)
        object.__setattr__(self, "knots", knots)
        knots.setflags(write=False)
        p = self.order - 1
        n = self.n_basis
        nonempty = np.nonzero(knots[p:n] < knots[p + 1 : n + 1])[0] + p
        if nonempty.size == 0:
            raise NurbsError("the parameter range is empty: knots[order-1] == knots[end]")
        object.__setattr__(self, "_first_span", int(nonempty[0]))
        object.__setattr__(self, "_last_span", int(nonempty[-1]))

    # -- construction ------------------------------------------------------

    @classmethod
    def from_blender(cls, points: int, order: int, endpoint=False, bezier=False, cyclic=False) -> "Direction":
        knots = blender_knots(points, order, endpoint, bezier, cyclic)
        return cls(int(order), int(points), knots, bool(cyclic), (bool(endpoint), bool(bezier)))

    @classmethod
    def from_knots(cls, points: int, order: int, knots, cyclic: bool = False) -> "Direction":
        """An explicit knot vector: ``points + order`` values (non-cyclic) or
        ``points + 2 * order - 1`` values in Blender's wrapped form (cyclic)."""
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 2:
            raise NurbsError(f"order must be an integer >= 2, found {order!r}")
        if points < order:
            raise NurbsError(f"order {order} needs at least {order} control points, found {points}")
        try:
            knots = np.array(knots, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise NurbsError("the knot vector must be a list of numbers") from None
        expected = points + order + (order - 1 if cyclic else 0)
        if knots.size != expected:
            form = "points + 2*order - 1 (cyclic, wrapped form)" if cyclic else "points + order"
            raise NurbsError(f"the knot vector needs {expected} values ({form} = {points}, {order}), found {knots.size}")
        if not np.all(np.isfinite(knots)):
            raise NurbsError("the knot vector holds NaN or infinite values")
        steps = np.diff(knots)
        if np.any(steps < 0):
            bad = int(np.argmax(steps < 0)) + 1
            raise NurbsError(f"the knot vector must not decrease (knot {bad}: {knots[bad]!r} < {knots[bad - 1]!r})")
        p = order - 1
        n = points + (order - 1 if cyclic else 0)
        lo, hi = knots[p], knots[n]
        if not hi > lo:
            raise NurbsError(f"the parameter range [knots[{p}], knots[{n}]] = [{lo}, {hi}] is empty")
        inner = knots[(knots > lo) & (knots < hi)]
        if inner.size:
            values, counts = np.unique(inner, return_counts=True)
            if counts.max() >= order:
                v = values[int(np.argmax(counts))]
                raise NurbsError(
                    f"knot {v!r} repeats {counts.max()} times inside the range; at most order-1 = {order - 1} "
                    "keeps the surface continuous"
                )
        if cyclic:
            period = hi - lo
            scale = max(abs(lo), abs(hi), period)
            # The seam closes only when the knot spacing repeats with the period.
            if not np.allclose(steps[points : points + 2 * order - 2], steps[: 2 * order - 2], rtol=0, atol=1e-9 * scale):
                raise NurbsError(
                    "a cyclic knot vector must repeat its spacing after `points` knots "
                    "(knots[i + points] - knots[i] constant), or the seam would not close"
                )
        return cls(int(order), int(points), knots, bool(cyclic), None)

    # -- properties ----------------------------------------------------------

    @property
    def degree(self) -> int:
        return self.order - 1

    @property
    def n_basis(self) -> int:
        """Basis functions: the control points plus the wrapped ones if cyclic."""
        return self.points + (self.order - 1 if self.cyclic else 0)

    @property
    def domain(self) -> tuple[float, float]:
        """Blender's evaluation range ``[k[order-1], k[n_basis]]``."""
        return float(self.knots[self.order - 1]), float(self.knots[self.n_basis])

    @property
    def period(self) -> float:
        lo, hi = self.domain
        return hi - lo

    def breaks(self) -> np.ndarray:
        """Distinct knot values inside the range, ends included."""
        lo, hi = self.domain
        k = self.knots
        return np.unique(k[(k >= lo) & (k <= hi)])

    def kinks(self) -> np.ndarray:
        """Knot values inside the range where the surface may be only C0.

        A knot of multiplicity ``order - 1`` leaves position continuity alone;
        a tessellation should put a grid line there.
        """
        lo, hi = self.domain
        k = self.knots
        if self.cyclic:
            # multiplicities at the seam count wrapped knots; use one period
            inner = k[(k >= lo) & (k < hi)]
        else:
            inner = k[(k > lo) & (k < hi)]
        if inner.size == 0:
            return inner
        values, counts = np.unique(inner, return_counts=True)
        return values[counts >= self.order - 1]

    # -- evaluation ----------------------------------------------------------

    def clip(self, t) -> np.ndarray:
        lo, hi = self.domain
        return np.clip(np.asarray(t, dtype=np.float64), lo, hi)

    def spans(self, t: np.ndarray) -> np.ndarray:
        """Knot span index s with knots[s] <= t < knots[s+1] (last span at the end)."""
        s = np.searchsorted(self.knots, t, side="right") - 1
        return np.clip(s, self._first_span, self._last_span)

    def basis(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Non-zero basis functions at parameters ``t``.

        Returns ``(first, values)``: ``values[m, r]`` is basis function
        ``first[m] + r`` at ``t[m]`` (r < order). Basis function index b weighs
        control point ``b % points`` (cyclic) or ``b``. Parameters outside the
        range are clamped to it.
        """
        t = self.clip(np.atleast_1d(t)).ravel()
        k = self.knots
        p = self.degree
        s = self.spans(t)
        n = np.zeros((t.size, p + 1), dtype=np.float64)
        n[:, 0] = 1.0
        left = np.empty((t.size, p + 1))
        right = np.empty((t.size, p + 1))
        for j in range(1, p + 1):
            left[:, j] = t - k[s + 1 - j]
            right[:, j] = k[s + j] - t
            saved = np.zeros(t.size)
            for r in range(j):
                # denominator >= knots[s+1] - knots[s] > 0 inside a non-empty span
                temp = n[:, r] / (right[:, r + 1] + left[:, j - r])
                n[:, r] = saved + right[:, r + 1] * temp
                saved = left[:, j - r] * temp
            n[:, j] = saved
        return s - p, n

    def control_index(self, first: np.ndarray) -> np.ndarray:
        """(M, order) control point indices for basis functions ``first + r``."""
        idx = first[:, None] + np.arange(self.order)[None, :]
        return idx % self.points if self.cyclic else idx

    def basis_matrix(self, t) -> np.ndarray:
        """Dense (M, points) matrix of basis values, cyclic wrap folded in."""
        first, values = self.basis(t)
        matrix = np.zeros((values.shape[0], self.points))
        rows = np.repeat(np.arange(values.shape[0]), self.order)
        np.add.at(matrix, (rows, self.control_index(first).ravel()), values.ravel())
        return matrix

    def uniform_parameters(self, count: int) -> np.ndarray:
        """``count`` equally spaced parameters as Blender samples them: both
        ends when open, the start but not the (repeated) end when cyclic."""
        lo, hi = self.domain
        if self.cyclic:
            return lo + (hi - lo) * np.arange(count) / count
        return np.linspace(lo, hi, count)

    def describe(self) -> str:
        if self.flags is not None:
            endpoint, bezier = self.flags
            names = [n for n, on in (("endpoint", endpoint), ("bezier", bezier), ("cyclic", self.cyclic)) if on]
            return f"order {self.order}, {self.points} points, {'+'.join(names) or 'uniform'}"
        return f"order {self.order}, {self.points} points, explicit knots{' (cyclic)' if self.cyclic else ''}"


# ---------------------------------------------------------------------------
# Static rational surface
# ---------------------------------------------------------------------------


def _check_net(net: np.ndarray, where: str = "control points") -> np.ndarray:
    net = np.asarray(net, dtype=np.float64)
    if net.ndim != 3 or net.shape[2] not in (3, 4):
        raise NurbsError(f"{where} must have shape (nu, nv, 4), found {net.shape}")
    if net.shape[2] == 3:
        net = np.concatenate([net, np.ones(net.shape[:2] + (1,))], axis=2)
    if not np.all(np.isfinite(net)):
        raise NurbsError(f"{where} hold NaN or infinite values")
    if np.any(net[..., 3] <= 0):
        i, j = np.argwhere(net[..., 3] <= 0)[0]
        raise NurbsError(f"{where}: weight of point [{i}, {j}] is {net[i, j, 3]!r}; weights must be positive")
    return net


def rational_grid(net: np.ndarray, bu: np.ndarray, bv: np.ndarray) -> np.ndarray:
    """Surface points (..., U, V, 3) on a tensor grid from dense basis matrices (U, I) and (V, J)
    and a control net (..., I, J, 4) of points and weights (leading axes: several nets at once,
    e.g. one per time)."""
    homogeneous = np.concatenate([net[..., :3] * net[..., 3:], net[..., 3:]], axis=-1)
    # Two matrix products: einsum's contraction-path search cost more than the sums
    # themselves for nets this small (a sixth of a CPU sweep's host time).
    h = np.tensordot(np.tensordot(bu, homogeneous, axes=(1, -3)), bv, axes=(-2, 1))  # (U, ..., 4, V)
    h = np.swapaxes(np.moveaxis(h, 0, -3), -1, -2)  # (..., U, V, 4)
    return h[..., :3] / h[..., 3:]


def rational_grid_vjp(net: np.ndarray, bu: np.ndarray, bv: np.ndarray, grad_points: np.ndarray) -> np.ndarray:
    """The gradient (I, J, 4) by the control net (points and weights) of ``sum(grad_points *
    rational_grid(net, bu, bv))``: the transpose of ``rational_grid``'s derivative.

    With homogeneous points h = bu H bv^T (H = (w P, w)) and x = h_xyz / h_w the chain is
    dx = (dh_xyz - x dh_w) / h_w, then dH through the two basis matrices, then
    d(w P) = w dP + P dw.
    """
    homogeneous = np.concatenate([net[..., :3] * net[..., 3:], net[..., 3:]], axis=2)
    h = np.tensordot(np.tensordot(bu, homogeneous, axes=(1, 0)), bv, axes=(1, 1)).transpose(0, 2, 1)
    points = h[..., :3] / h[..., 3:]
    grad_h = np.concatenate([grad_points, -np.sum(grad_points * points, axis=2, keepdims=True)], axis=2) / h[..., 3:]
    grad_homogeneous = np.tensordot(np.tensordot(bu.T, grad_h, axes=(1, 0)), bv.T, axes=(1, 1)).transpose(0, 2, 1)
    weights = net[..., 3:]
    grad_weights = np.sum(grad_homogeneous[..., :3] * net[..., :3], axis=2, keepdims=True) + grad_homogeneous[..., 3:]
    return np.concatenate([grad_homogeneous[..., :3] * weights, grad_weights], axis=2)


def _rational_points(net: np.ndarray, du: Direction, dv: Direction, u, v) -> np.ndarray:
    """Surface points at scattered parameter pairs (sparse tensor sums)."""
    u = np.atleast_1d(np.asarray(u, dtype=np.float64)).ravel()
    v = np.atleast_1d(np.asarray(v, dtype=np.float64)).ravel()
    fu, nu = du.basis(u)
    fv, nv = dv.basis(v)
    iu = du.control_index(fu)  # (M, ku)
    iv = dv.control_index(fv)  # (M, kv)
    homogeneous = np.concatenate([net[..., :3] * net[..., 3:], net[..., 3:]], axis=2)
    local = homogeneous[iu[:, :, None], iv[:, None, :]]  # (M, ku, kv, 4)
    h = np.einsum("mi,mijc,mj->mc", nu, local, nv)
    return h[:, :3] / h[:, 3:]


@dataclass(eq=False)
class NurbsPatch:
    """A static tensor-product NURBS surface."""

    net: np.ndarray  # (nu, nv, 4): x, y, z, weight
    u: Direction
    v: Direction

    def __post_init__(self):
        self.net = _check_net(self.net)
        if self.net.shape[:2] != (self.u.points, self.v.points):
            raise NurbsError(
                f"control net has {self.net.shape[0]} x {self.net.shape[1]} points but the knot vectors "
                f"describe {self.u.points} x {self.v.points}"
            )

    def evaluate_grid(self, u, v) -> np.ndarray:
        """Points (len(u), len(v), 3) on the tensor grid of parameters."""
        return rational_grid(self.net, self.u.basis_matrix(u), self.v.basis_matrix(v))

    def evaluate(self, u, v) -> np.ndarray:
        """Points (M, 3) at parameter pairs ``(u[m], v[m])``."""
        u, v = np.broadcast_arrays(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64))
        return _rational_points(self.net, self.u, self.v, u.ravel(), v.ravel())


# ---------------------------------------------------------------------------
# Time
# ---------------------------------------------------------------------------


def cubic_bspline_weights(lam) -> np.ndarray:
    """Uniform cubic B-spline weights of the 4 coefficients around ``floor(s)``.

    For ``s = l + lam`` the weights of coefficients ``l-1, l, l+1, l+2`` are
    ``beta(lam+1), beta(lam), beta(lam-1), beta(lam-2)`` (paper, Eq. 2).
    """
    lam = np.asarray(lam, dtype=np.float64)
    m = 1.0 - lam
    return np.stack(
        [m**3 / 6.0, (3.0 * lam**3 - 6.0 * lam**2 + 4.0) / 6.0, (-3.0 * lam**3 + 3.0 * lam**2 + 3.0 * lam + 1.0) / 6.0, lam**3 / 6.0],
        axis=-1,
    )


def cubic_bspline_slopes(lam) -> np.ndarray:
    """The derivatives by ``lam`` of ``cubic_bspline_weights(lam)``."""
    lam = np.asarray(lam, dtype=np.float64)
    m = 1.0 - lam
    return np.stack([-0.5 * m**2, 1.5 * lam**2 - 2.0 * lam, -1.5 * lam**2 + lam + 0.5, 0.5 * lam**2], axis=-1)


class TimeModel:
    """Keyed times -> weights of the time coefficients (a uniform cubic B-spline).

    Time t maps to the key coordinate s (s = k at key time k) through a
    monotone C1 cubic (exactly affine when the keys are equally spaced); the
    value at s blends coefficients ``floor(s)-1 .. floor(s)+2`` with the
    uniform cubic B-spline weights. ``interpolating`` prefilters the keyed
    values into coefficients so the spline passes through every key;
    ``approximating`` uses the keyed values as coefficients (the paper's form).

    * ``clamp``: times outside ``[t_0, t_last]`` are clamped; coefficient
      indices are clamped to ``0..K-1`` (edge replication, like a texture's
      CLAMP_TO_EDGE).
    * ``cyclic``: time is periodic with ``period`` (default ``K`` steps of the
      mean key spacing, i.e. the key after the last one is the first again);
      coefficient indices wrap modulo K.
    """

    MODES = ("clamp", "cyclic")
    INTERPOLATIONS = ("interpolating", "approximating")

    def __init__(self, times=(0.0,), mode: str = "clamp", interpolation: str = "interpolating", period: float | None = None):
        times = np.array(times, dtype=np.float64).reshape(-1)
        if times.size == 0:
            raise NurbsError("at least one key time is needed")
        if not np.all(np.isfinite(times)):
            raise NurbsError("key times must be finite")
        if times.size > 1 and np.any(np.diff(times) <= 0):
            bad = int(np.argmax(np.diff(times) <= 0)) + 1
            raise NurbsError(f"key times must increase strictly (time {bad}: {times[bad]!r} after {times[bad - 1]!r})")
        if mode not in self.MODES:
            raise NurbsError(f"time mode must be one of {', '.join(self.MODES)}, found {mode!r}")
        if interpolation not in self.INTERPOLATIONS:
            raise NurbsError(f"time interpolation must be one of {', '.join(self.INTERPOLATIONS)}, found {interpolation!r}")
        self.times = times
        self.mode = mode
        self.interpolation = interpolation
        k = times.size
        if mode == "cyclic" and k > 1:
            span = times[-1] - times[0]
            default = span * k / (k - 1)
            if period is None:
                period = default
            period = float(period)
            if not (math.isfinite(period) and period > span):
                raise NurbsError(f"the period must exceed the key span {span!r} (last key - first key), found {period!r}")
        elif mode == "cyclic":
            period = float(period) if period is not None else None
        else:
            period = None
        self.period = period
        self._build_map()

    @property
    def keys(self) -> int:
        return self.times.size

    @property
    def is_static(self) -> bool:
        return self.times.size == 1

    # -- the map from time to key coordinate --------------------------------

    def _build_map(self):
        k = self.keys
        if k == 1:
            self._nodes = self.times.copy()
            self._slopes = np.zeros(1)
            return
        nodes = self.times.copy()
        if self.mode == "cyclic":
            nodes = np.append(nodes, self.times[0] + self.period)
        h = np.diff(nodes)
        secant = 1.0 / h  # key coordinate advances by 1 per interval
        m = len(nodes)
        d = np.empty(m)

        def blend(h0, h1, s0, s1):
            # Fritsch-Butland weighted harmonic mean: monotone, exact for equal steps
            w0 = 2.0 * h1 + h0
            w1 = h1 + 2.0 * h0
            return (w0 + w1) / (w0 / s0 + w1 / s1)

        for i in range(1, m - 1):
            d[i] = blend(h[i - 1], h[i], secant[i - 1], secant[i])
        if self.mode == "cyclic":
            d[0] = d[-1] = blend(h[-1], h[0], secant[-1], secant[0])
        else:
            d[0] = secant[0]
            d[-1] = secant[-1]
        self._nodes = nodes
        self._slopes = d
        self._uniform = bool(np.allclose(h, h[0], rtol=1e-12, atol=0))

    def wrap(self, t) -> np.ndarray:
        """Time folded into the keyed range (clamped or taken modulo the period)."""
        t = np.asarray(t, dtype=np.float64)
        if self.keys == 1:
            return np.full_like(t, self.times[0])
        if self.mode == "cyclic":
            return self.times[0] + np.mod(t - self.times[0], self.period)
        return np.clip(t, self.times[0], self.times[-1])

    def key_coordinate(self, t) -> np.ndarray:
        """The key coordinate s(t): s = k at key time k, in [0, K-1] (clamp) or [0, K) (cyclic)."""
        t = self.wrap(t)
        if self.keys == 1:
            return np.zeros_like(t)
        nodes = self._nodes
        i = np.clip(np.searchsorted(nodes, t, side="right") - 1, 0, len(nodes) - 2)
        h = nodes[i + 1] - nodes[i]
        x = (t - nodes[i]) / h
        if self._uniform:
            s = i + x
        else:
            d0 = self._slopes[i] * h
            d1 = self._slopes[i + 1] * h
            # cubic Hermite from (0, 0, d0) to (1, 1, d1)
            x2 = x * x
            x3 = x2 * x
            s = i + (-2.0 * x3 + 3.0 * x2) + d0 * (x3 - 2.0 * x2 + x) + d1 * (x3 - x2)
        if self.mode == "cyclic":
            s = np.where(s >= self.keys, s - self.keys, s)
        return s

    def taps_at_coordinate(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Coefficient indices (..., 4) and weights (..., 4) at key coordinate s."""
        s = np.asarray(s, dtype=np.float64)
        k = self.keys
        if k == 1:
            shape = s.shape + (4,)
            idx = np.zeros(shape, dtype=np.int64)
            w = np.zeros(shape)
            w[..., 1] = 1.0
            return idx, w
        l = np.floor(s)
        if self.mode == "clamp":
            l = np.minimum(l, k - 1)
        lam = s - l
        idx = l.astype(np.int64)[..., None] + np.arange(-1, 3)
        idx = np.mod(idx, k) if self.mode == "cyclic" else np.clip(idx, 0, k - 1)
        return idx, cubic_bspline_weights(lam)

    def taps(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Coefficient indices and weights at time(s) t."""
        return self.taps_at_coordinate(self.key_coordinate(t))

    def key_coordinate_rate(self, t) -> np.ndarray:
        """ds/dt of ``key_coordinate``: 0 where a clamped time stands still (outside the keys)
        and for one key."""
        t = np.asarray(t, dtype=np.float64)
        if self.keys == 1:
            return np.zeros_like(t)
        if self.mode == "clamp":
            moving = (t >= self.times[0]) & (t <= self.times[-1])
        else:
            moving = np.ones(t.shape, dtype=bool)
        t = self.wrap(t)
        nodes = self._nodes
        i = np.clip(np.searchsorted(nodes, t, side="right") - 1, 0, len(nodes) - 2)
        h = nodes[i + 1] - nodes[i]
        if self._uniform:
            rate = 1.0 / h
        else:
            x = (t - nodes[i]) / h
            d0 = self._slopes[i] * h
            d1 = self._slopes[i + 1] * h
            rate = ((-6.0 * x * x + 6.0 * x) + d0 * (3.0 * x * x - 4.0 * x + 1.0) + d1 * (3.0 * x * x - 2.0 * x)) / h
        return np.where(moving, rate, 0.0)

    def tap_rates(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Coefficient indices (..., 4) and the time derivatives (..., 4) of their weights at t."""
        s = self.key_coordinate(t)
        idx, _ = self.taps_at_coordinate(s)
        if self.keys == 1:
            return idx, np.zeros(idx.shape)
        lam = s - np.minimum(np.floor(s), self.keys - 1) if self.mode == "clamp" else s - np.floor(s)
        return idx, cubic_bspline_slopes(lam) * self.key_coordinate_rate(t)[..., None]

    def _prefilter_matrix(self) -> np.ndarray | None:
        """A with A @ coefficients = keyed values; None where the keys are the coefficients."""
        k = self.keys
        if k == 1 or self.interpolation == "approximating":
            return None
        idx, w = self.taps_at_coordinate(np.arange(k, dtype=np.float64))
        a = np.zeros((k, k))
        for row in range(k):
            np.add.at(a[row], idx[row], w[row])
        return a

    def prefilter(self, values: np.ndarray) -> np.ndarray:
        """Time coefficients (K, ...) from keyed values (K, ...)."""
        values = np.asarray(values, dtype=np.float64)
        a = self._prefilter_matrix()
        if a is None:
            return values.copy()
        return np.linalg.solve(a, values.reshape(self.keys, -1)).reshape(values.shape)

    def prefilter_vjp(self, grad_coefficients: np.ndarray) -> np.ndarray:
        """Gradient by the keyed values from one by the coefficients (``prefilter`` transposed)."""
        grad_coefficients = np.asarray(grad_coefficients, dtype=np.float64)
        a = self._prefilter_matrix()
        if a is None:
            return grad_coefficients.copy()
        flat = grad_coefficients.reshape(self.keys, -1)
        return np.linalg.solve(a.T, flat).reshape(grad_coefficients.shape)

    def sample_times(self) -> np.ndarray:
        """Times that bracket the motion: every key and the midpoint between neighbours."""
        if self.keys == 1:
            return self.times.copy()
        mids = 0.5 * (self._nodes[:-1] + self._nodes[1:])
        out = np.concatenate([self.times, mids])
        return np.sort(self.wrap(out))

    def describe(self) -> dict:
        return {
            "times": self.times.tolist(),
            "time_mode": self.mode,
            "time_interpolation": self.interpolation,
            "period": self.period,
        }


# ---------------------------------------------------------------------------
# Time-variant surface
# ---------------------------------------------------------------------------


class NurbsSurface:
    """A tensor-product NURBS surface whose control net moves over time.

    ``control_points``: (K, nu, nv, 4) keyed nets (x, y, z, weight), or
    (nu, nv, 4) for a static surface. The surface at time t is the NURBS of
    ``sum_k w_k(t) * coefficients[idx_k(t)]`` (positions and weights blended
    separately).
    """

    def __init__(self, control_points, u: Direction, v: Direction, time: TimeModel | None = None, name: str = ""):
        cp = np.asarray(control_points, dtype=np.float64)
        if cp.ndim == 3:
            cp = cp[None]
        if cp.ndim != 4 or cp.shape[3] not in (3, 4):
            raise NurbsError(f"control points must have shape (keys, nu, nv, 4), found {cp.shape}")
        if cp.shape[3] == 3:
            cp = np.concatenate([cp, np.ones(cp.shape[:3] + (1,))], axis=3)
        if time is None:
            time = TimeModel(np.arange(cp.shape[0], dtype=np.float64))
        if time.keys != cp.shape[0]:
            raise NurbsError(f"{cp.shape[0]} keyed control nets but {time.keys} key times")
        for k in range(cp.shape[0]):
            _check_net(cp[k], f"control points of key {k}")
        if cp.shape[1:3] != (u.points, v.points):
            raise NurbsError(
                f"control nets have {cp.shape[1]} x {cp.shape[2]} points but the directions describe "
                f"{u.points} x {v.points}"
            )
        self.name = name
        self.u = u
        self.v = v
        self.time = time
        self.keyed = cp
        self.coefficients = time.prefilter(cp)
        if np.any(self.coefficients[..., 3] <= 0):
            raise NurbsError(
                "prefiltering the keyed weights in time gives a non-positive weight; use "
                "time_interpolation 'approximating' or weights that vary less between keys"
            )

    @property
    def is_static(self) -> bool:
        return self.time.is_static

    @property
    def cyclic(self) -> tuple[bool, bool]:
        return self.u.cyclic, self.v.cyclic

    def net_at(self, t: float) -> np.ndarray:
        """The (nu, nv, 4) control net at time t."""
        idx, w = self.time.taps(float(t))
        return np.einsum("k,kijc->ijc", w, self.coefficients[idx])

    def evaluate_grid(self, u, v, t: float = 0.0) -> np.ndarray:
        return rational_grid(self.net_at(t), self.u.basis_matrix(u), self.v.basis_matrix(v))

    def evaluate(self, u, v, t=0.0) -> np.ndarray:
        """Points (M, 3) at (u[m], v[m], t[m]) (t may be a scalar)."""
        u, v, t = np.broadcast_arrays(
            np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64), np.asarray(t, dtype=np.float64)
        )
        u, v, t = u.ravel(), v.ravel(), t.ravel()
        if t.size and np.all(t == t[0]):
            return _rational_points(self.net_at(t[0]), self.u, self.v, u, v)
        out = np.empty((u.size, 3))
        idx, w = self.time.taps(t)  # (M, 4)
        fu, nu = self.u.basis(u)
        fv, nv = self.v.basis(v)
        iu = self.u.control_index(fu)
        iv = self.v.control_index(fv)
        coef = self.coefficients
        # blend time taps per local control point, then the rational tensor sum
        local = np.einsum("mk,mkijc->mijc", w, coef[idx[:, :, None, None], iu[:, None, :, None], iv[:, None, None, :]])
        hw = local[..., 3:]
        num = np.einsum("mi,mijc,mj->mc", nu, local[..., :3] * hw, nv)
        den = np.einsum("mi,mij,mj->m", nu, hw[..., 0], nv)
        out[:] = num / den[:, None]
        return out

    def control_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounding box of every coefficient net (contains the surface at all times)."""
        xyz = self.coefficients[..., :3].reshape(-1, 3)
        return xyz.min(axis=0), xyz.max(axis=0)

    def describe(self) -> str:
        return f"u: {self.u.describe()}; v: {self.v.describe()}; {self.time.keys} key(s), {self.time.mode}"
