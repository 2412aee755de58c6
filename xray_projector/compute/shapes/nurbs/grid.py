"""Sampling grids for NURBS surfaces: given, from a chord tolerance, or the paper's rule.

A grid is the list of u parameters and the list of v parameters the surface
is sampled at (the mesh has the tensor product of both). Cyclic directions
list the start but not the (repeated) end.

Chord error
    The distance between the true surface and the triangle mesh, measured per
    triangle as the distance of surface points at the parameters of its edge
    midpoints and centroid from the triangle's plane (the sagitta). This is
    the geometric error that moves ray entry/exit points, unlike a
    parametric deviation, which also counts harmless sliding along the surface.

``choose_grid`` equidistributes that error: starting from a few samples per
knot span it measures the error of every cell at several times, estimates
how many sub-intervals each column and row needs (the error of a chord falls
with the square of its length), places grid lines so each interval carries
the same share (non-uniform parameter spacing, dense where the surface bends)
and repeats until the measured error is below the tolerance. Knots where the
surface is only C0 (Bezier joints, order 2) are always grid lines.

The tolerance default is a tenth of a detector pixel at the isocentre
(``pixel_size * sid / sdd``, 0.05 mm for 0.75 mm pixels, SID 800, SDD 1200).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from .basis import Direction, NurbsSurface, rational_grid

log = logging.getLogger(__name__)

DEFAULT_PIXEL_FRACTION = 0.1
DEFAULT_TOLERANCE_MM = 0.05  # 0.1 * 0.75 mm * 800 / 1200
MEASURE_POINTS = 2**18  # grid points of all times measured in one pass (its arrays: about 100 MB)

__all__ = [
    "Grid",
    "CellErrors",
    "uniform_grid",
    "cell_errors",
    "chord_error",
    "choose_grid",
    "paper_rule_grid",
    "isocenter_pixel_mm",
    "tolerance_for_geometry",
    "DEFAULT_TOLERANCE_MM",
    "DEFAULT_PIXEL_FRACTION",
]


@dataclass
class Grid:
    """Parameters sampled along u and v, and how they were chosen."""

    u: np.ndarray
    v: np.ndarray
    cyclic: tuple[bool, bool] = (False, False)
    method: str = "given"  # "given" | "tolerance" | "paper_rule"
    tolerance_mm: float | None = None
    error_mm: float | None = None  # measured max chord error, when known
    iterations: int = 0
    notes: list = field(default_factory=list)

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.u), len(self.v)

    @property
    def cells(self) -> tuple[int, int]:
        cu = len(self.u) if self.cyclic[0] else len(self.u) - 1
        cv = len(self.v) if self.cyclic[1] else len(self.v) - 1
        return cu, cv

    @property
    def triangles(self) -> int:
        """Triangles before caps and pole merging: two per cell."""
        cu, cv = self.cells
        return 2 * cu * cv

    def describe(self) -> str:
        text = f"{self.shape[0]} x {self.shape[1]} ({self.method}"
        if self.tolerance_mm is not None:
            text += f", tolerance {self.tolerance_mm:.4g} mm"
        if self.error_mm is not None:
            text += f", chord error {self.error_mm:.4g} mm"
        return text + ")"


def _extended(params: np.ndarray, direction: Direction) -> np.ndarray:
    """Parameters with the closing one appended for a cyclic direction."""
    if direction.cyclic:
        return np.append(params, params[0] + direction.period)
    return params


def uniform_grid(surface: NurbsSurface, count_u: int, count_v: int) -> Grid:
    """Blender-like equal parameter steps: ``count`` samples per direction."""
    for count, d, name in ((count_u, surface.u, "U"), (count_v, surface.v, "V")):
        if count < (3 if d.cyclic else 2):
            raise ValueError(f"grid {name} = {count} is too small (>= 2, >= 3 along a cyclic direction)")
    return Grid(
        surface.u.uniform_parameters(int(count_u)),
        surface.v.uniform_parameters(int(count_v)),
        surface.cyclic,
        "given",
    )


@dataclass
class CellErrors:
    """Chord errors (mm) per cell, max over the times measured.

    ``along_u``: at the midpoints of the cell's u edges; ``along_v``: of its
    v edges; ``inner``: at the diagonal's midpoint and the two centroids
    (each from the plane of its own triangle).
    """

    along_u: np.ndarray
    along_v: np.ndarray
    inner: np.ndarray

    @property
    def max(self) -> float:
        return float(max(self.along_u.max(), self.along_v.max(), self.inner.max()))


def _plane_distance(points, origin, normal, valid):
    d = np.einsum("...c,...c->...", points - origin, normal)
    return np.where(valid, d, 0.0)


class _Sampler:
    """Basis matrices for a grid's samples, edge midpoints and centroids."""

    def __init__(self, surface: NurbsSurface, u, v):
        du, dv = surface.u, surface.v
        ue = _extended(np.asarray(u, dtype=np.float64), du)
        ve = _extended(np.asarray(v, dtype=np.float64), dv)
        ua, ub = ue[:-1], ue[1:]
        va, vb = ve[:-1], ve[1:]
        self.surface = surface
        self.bu = {
            "e": du.basis_matrix(ue),
            "m": du.basis_matrix(0.5 * (ua + ub)),
            "1": du.basis_matrix(ua + (ub - ua) / 3),
            "2": du.basis_matrix(ua + 2 * (ub - ua) / 3),
        }
        self.bv = {
            "e": dv.basis_matrix(ve),
            "m": dv.basis_matrix(0.5 * (va + vb)),
            "1": dv.basis_matrix(va + (vb - va) / 3),
            "2": dv.basis_matrix(va + 2 * (vb - va) / 3),
        }
        self.shape = (len(ua), len(va))

    def measure(self, times) -> dict:
        """Signed sagittas per cell for T1 (suffix 1) and T2 (suffix 2) at each of ``times``:
        arrays (T, cu, cv), every time in one pass (per time, the calls' overhead was most of
        choosing a grid: about 4 s of the heart phantom's scene preparation)."""
        nets = np.stack([self.surface.net_at(float(t)) for t in np.atleast_1d(times)])  # (T, I, J, 4)

        def ev(a, b):  # (T, U, V, 3)
            return rational_grid(nets, self.bu[a], self.bv[b])

        g = ev("e", "e")
        mu = ev("m", "e")  # (cu, cv+1): midpoints of u edges
        mv = ev("e", "m")  # (cu+1, cv): midpoints of v edges
        c = ev("m", "m")  # cell centres = midpoints of the diagonals
        c1 = ev("2", "1")  # centroid of T1 = (00, 10, 11)
        c2 = ev("1", "2")  # centroid of T2 = (00, 11, 01)
        p00, p10, p11, p01 = g[:, :-1, :-1], g[:, 1:, :-1], g[:, 1:, 1:], g[:, :-1, 1:]
        flat = g.reshape(len(g), -1, 3)
        scale = np.maximum((flat.max(axis=1) - flat.min(axis=1)).max(axis=1), 1e-300)[:, None, None]
        n1 = np.cross(p10 - p00, p11 - p00)
        n2 = np.cross(p11 - p00, p01 - p00)
        a1 = np.linalg.norm(n1, axis=-1)
        a2 = np.linalg.norm(n2, axis=-1)
        # degenerate triangles (at poles) have no area to be wrong about; their
        # edges belong to neighbouring triangles that are measured
        ok1 = a1 > 1e-14 * scale * scale
        ok2 = a2 > 1e-14 * scale * scale
        n1 = n1 / np.where(ok1, a1, 1.0)[..., None]
        n2 = n2 / np.where(ok2, a2, 1.0)[..., None]
        out = {
            "u1": _plane_distance(mu[:, :, :-1], p00, n1, ok1),  # bottom u edge
            "v1": _plane_distance(mv[:, 1:, :], p00, n1, ok1),  # right v edge
            "d1": _plane_distance(c, p00, n1, ok1),
            "c1": _plane_distance(c1, p00, n1, ok1),
            "u2": _plane_distance(mu[:, :, 1:], p00, n2, ok2),  # top u edge
            "v2": _plane_distance(mv[:, :-1, :], p00, n2, ok2),  # left v edge
            "d2": _plane_distance(c, p00, n2, ok2),
            "c2": _plane_distance(c2, p00, n2, ok2),
        }
        return out

    def time_chunks(self, times) -> list[np.ndarray]:
        """``times`` in pieces whose points stay within MEASURE_POINTS (memory of a pass)."""
        times = np.atleast_1d(np.asarray(times, dtype=np.float64))
        per_time = (self.shape[0] + 1) * (self.shape[1] + 1)
        step = max(1, MEASURE_POINTS // per_time)
        return [times[k : k + step] for k in range(0, len(times), step)]


def _errors_of(m: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    eu = np.maximum(np.abs(m["u1"]), np.abs(m["u2"]))
    ev = np.maximum(np.abs(m["v1"]), np.abs(m["v2"]))
    inner = np.max(np.abs(np.stack([m["d1"], m["c1"], m["d2"], m["c2"]])), axis=0)
    return eu, ev, inner


def cell_errors(surface: NurbsSurface, u: np.ndarray, v: np.ndarray, times) -> CellErrors:
    """Measure the chord error of every cell of the grid at each of ``times``."""
    sampler = _Sampler(surface, u, v)
    out_u = np.zeros(sampler.shape)
    out_v = np.zeros(sampler.shape)
    out_i = np.zeros(sampler.shape)
    for chunk in sampler.time_chunks(times):
        eu, ev, inner = _errors_of(sampler.measure(chunk))
        np.maximum(out_u, eu.max(axis=0), out=out_u)
        np.maximum(out_v, ev.max(axis=0), out=out_v)
        np.maximum(out_i, inner.max(axis=0), out=out_i)
    return CellErrors(out_u, out_v, out_i)


def _factors(su, sv, sd, target):
    """Sub-intervals per cell in u and v so one triangle's error meets ``target``.

    Model: sagittas scale with the square of the interval, the bilinear
    (twist) part x = sd - su - sv with the product, and
    |x| / (ru rv) <= |x| / 2 (1 / ru^2 + 1 / rv^2). The diagonal's error is
    bounded by the sum of both directions' shares, so each gets half the
    budget, unless the surface is saddle-shaped without twist (then the two
    terms cancel on the diagonal and each may use all of it).
    """
    x = sd - su - sv
    eu = np.abs(su) + 0.5 * np.abs(x)
    ev = np.abs(sv) + 0.5 * np.abs(x)
    saddle = (su * sv < 0) & (np.abs(x) < 0.1 * np.maximum(np.abs(su), np.abs(sv)))
    budget = np.where(saddle, target, 0.5 * target)
    return np.sqrt(eu / budget), np.sqrt(ev / budget)


def chord_error(surface: NurbsSurface, grid: Grid, times=None) -> float:
    """Max chord error (mm) of the grid's triangles over ``times`` (default: keys and midpoints)."""
    if times is None:
        times = surface.time.sample_times()
    return cell_errors(surface, grid.u, grid.v, times).max


def _initial_parameters(direction: Direction, per_span: int) -> np.ndarray:
    breaks = direction.breaks()
    pieces = [np.linspace(a, b, per_span + 1)[:-1] for a, b in zip(breaks[:-1], breaks[1:])]
    params = np.concatenate(pieces)
    if not direction.cyclic:
        params = np.append(params, breaks[-1])
    return params


def _redistribute(params_ext: np.ndarray, factor: np.ndarray, direction: Direction, minimum: int) -> np.ndarray:
    """New parameters: interval k of ``params_ext`` gets ``factor[k]`` sub-intervals' worth.

    Kinks (C0 knots) stay grid lines; the count between two kinks is the
    rounded-up sum of the factors, placed by inverting their running sum.
    """
    lo, hi = params_ext[0], params_ext[-1]
    kinks = direction.kinks()
    fixed = np.unique(np.concatenate([[lo, hi], kinks[(kinks > lo) & (kinks < hi)]]))
    cumulative = np.concatenate([[0.0], np.cumsum(factor)])
    out = []
    for a, b in zip(fixed[:-1], fixed[1:]):
        fa, fb = np.interp([a, b], params_ext, cumulative)
        count = max(1, int(math.ceil((fb - fa) - 1e-9)))
        targets = fa + (fb - fa) * np.arange(count) / count
        out.append(np.interp(targets, cumulative, params_ext))
    params = np.concatenate(out)
    if not direction.cyclic:
        params = np.append(params, hi)
    need = minimum - len(params)
    if need > 0:
        # too few: split the longest intervals
        for _ in range(need):
            ext = _extended(params, direction) if direction.cyclic else params
            k = int(np.argmax(np.diff(ext)))
            params = np.sort(np.append(params, 0.5 * (ext[k] + ext[k + 1])))
    return params


def choose_grid(
    surface: NurbsSurface,
    tolerance_mm: float = DEFAULT_TOLERANCE_MM,
    time_samples=None,
    *,
    max_points: int = 2048,
    max_iterations: int = 10,
    safety: float = 0.8,
    initial_per_span: int = 4,
    label: str = "surface",
) -> Grid:
    """The grid with few samples whose chord error stays below ``tolerance_mm``.

    ``time_samples``: times to check (default: every key and the midpoints
    between keys). Returns a ``Grid`` with ``error_mm`` the measured maximum;
    if the tolerance cannot be met within ``max_points`` per direction the
    best grid found is returned with a warning in ``notes``.
    """
    tolerance_mm = float(tolerance_mm)
    if not tolerance_mm > 0:
        raise ValueError(f"tolerance must be positive, found {tolerance_mm}")
    times = surface.time.sample_times() if time_samples is None else np.atleast_1d(np.asarray(time_samples, dtype=np.float64))
    du, dv = surface.u, surface.v
    u = _initial_parameters(du, initial_per_span)
    v = _initial_parameters(dv, initial_per_span)
    min_u = 3 if du.cyclic else 2
    min_v = 3 if dv.cyclic else 2
    best = None
    history = []
    target = safety * tolerance_mm
    floor = 1e-3
    emax = float("inf")
    iteration = 0
    accepted = 0
    for iteration in range(1, max_iterations + 1):
        sampler = _Sampler(surface, u, v)
        ru = np.zeros(sampler.shape)
        rv = np.zeros(sampler.shape)
        emax = 0.0
        for chunk in sampler.time_chunks(times):
            m = sampler.measure(chunk)
            eu, ev, inner = _errors_of(m)
            emax = max(emax, float(eu.max()), float(ev.max()), float(inner.max()))
            for k in ("1", "2"):
                fu, fv = _factors(m["u" + k], m["v" + k], m["d" + k], target)
                np.maximum(ru, fu.max(axis=0), out=ru)
                np.maximum(rv, fv.max(axis=0), out=rv)
            # centroids beyond the model: refine both directions there
            extra = np.sqrt(np.where(inner > tolerance_mm, inner / target, 0.0)).max(axis=0)
            np.maximum(ru, extra, out=ru)
            np.maximum(rv, extra, out=rv)
        cu, cv = sampler.shape
        history.append((len(u), len(v), round(emax, 6)))
        if emax <= tolerance_mm:
            if best is None or cu * cv < best[3]:
                best = (u, v, emax, cu * cv, iteration)
            accepted += 1
            if emax >= 0.9 * tolerance_mm or accepted >= 3:
                break  # met, and close to the tolerance
            # met with room to spare: aim closer to the tolerance next pass
            target = 0.95 * tolerance_mm
        elif best is not None:
            break  # the tighter attempt failed; keep the grid that met it
        fu = np.maximum(ru.max(axis=1), floor)
        fv = np.maximum(rv.max(axis=0), floor)
        new_u = _redistribute(_extended(u, du), fu, du, min_u)
        new_v = _redistribute(_extended(v, dv), fv, dv, min_v)
        capped = False
        if len(new_u) > max_points:
            new_u = _redistribute(_extended(u, du), fu * (max_points / len(new_u)), du, min_u)
            capped = True
        if len(new_v) > max_points:
            new_v = _redistribute(_extended(v, dv), fv * (max_points / len(new_v)), dv, min_v)
            capped = True
        if len(new_u) == len(u) and len(new_v) == len(v) and np.allclose(new_u, u) and np.allclose(new_v, v):
            break
        if capped and best is None and iteration > 3:
            break
        u, v = new_u, new_v
    notes = []
    if best is None:
        # keep the last measured grid
        best = (u, v, emax, None, iteration)
        note = (
            f"{label}: chord tolerance {tolerance_mm:.4g} mm not met; grid {len(u)} x {len(v)} "
            f"has {emax:.4g} mm (max {max_points} samples per direction)"
        )
        notes.append(note)
        log.warning(note)
    u, v, emax, _, it = best
    grid = Grid(u, v, surface.cyclic, "tolerance", tolerance_mm, float(emax), it, notes)
    log.info("%s: grid %s after %d passes %s", label, grid.describe(), len(history), history)
    return grid


def paper_rule_grid(surface: NurbsSurface, voxel_mm: float = 1.0, times=None) -> Grid:
    """The paper's rule of thumb: U = V = longest bounding-box edge / voxel size.

    Equal parameter steps in both directions; the bounding box covers the
    surface over ``times`` (default: keys and midpoints).
    """
    if times is None:
        times = surface.time.sample_times()
    probe_u = surface.u.uniform_parameters(64)
    probe_v = surface.v.uniform_parameters(64)
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for t in np.atleast_1d(times):
        pts = surface.evaluate_grid(probe_u, probe_v, float(t)).reshape(-1, 3)
        lo = np.minimum(lo, pts.min(axis=0))
        hi = np.maximum(hi, pts.max(axis=0))
    longest = float((hi - lo).max())
    count = max(4, int(math.ceil(longest / voxel_mm)))
    grid = uniform_grid(surface, count, count)
    grid.method = "paper_rule"
    return grid


def isocenter_pixel_mm(geometry) -> float:
    """Detector pixel size projected to the isocentre (mm).

    Circular and helical geometries: ``pixel_size * sid / sdd`` (the smaller pixel side).
    Matrix geometries: the footprint of one pixel at the world origin seen in
    the first view.
    """
    desc = getattr(geometry, "description", {}) or {}
    du, dv = geometry.pixel_size
    if desc.get("type") in ("circular", "helical") and "sid" in desc and "sdd" in desc:
        return float(min(du, dv) * float(desc["sid"]) / float(desc["sdd"]))
    m = np.asarray(geometry.matrices[0], dtype=np.float64)
    source = -np.linalg.solve(m[:, :3], m[:, 3])
    # pixel footprint at the origin: step one pixel in u and v and intersect with
    # the plane through the origin perpendicular to the ray
    hom = m @ np.array([0.0, 0.0, 0.0, 1.0])
    uv = hom[:2] / hom[2]
    m_inv = np.linalg.inv(m[:, :3])
    axis = -source / max(np.linalg.norm(source), 1e-300)

    def hit(p):
        d = m_inv @ np.array([p[0], p[1], 1.0])
        s = np.dot(-source, axis) / np.dot(d, axis)
        return source + s * d

    center = hit(uv)
    step_u = np.linalg.norm(hit(uv + [1.0, 0.0]) - center)
    step_v = np.linalg.norm(hit(uv + [0.0, 1.0]) - center)
    return float(min(step_u, step_v))


def tolerance_for_geometry(geometry, fraction: float = DEFAULT_PIXEL_FRACTION) -> float:
    """Default chord tolerance: ``fraction`` of a detector pixel at the isocentre (mm)."""
    return float(fraction) * isocenter_pixel_mm(geometry)
