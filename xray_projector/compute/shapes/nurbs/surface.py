"""Scene objects of type "nurbs_surface" (docs/nurbs.md).

``read_nurbs_object`` turns the JSON object into a ``NurbsObject``, which
meets the scene object contract of docs/architecture.md: ``name``,
``material``, ``priority``, ``is_static`` and ``mesh_at(time)`` returning a
closed, outward-oriented triangle mesh. Its sampling grid is either given
("grid": [U, V], equal parameter steps like Blender) or chosen from a chord
tolerance the first time a mesh is asked for (``grid`` attribute; change the
tolerance with ``set_tolerance`` or ``apply_default_tolerance(scene)``).
"""

from __future__ import annotations

import logging

import numpy as np

from ...checks import DataFolder, Field, Fields, FieldSet, finite_number, load_npy, numeric_array, shown
from ...errors import SceneError
from ...geometry import point_box
from .basis import Direction, NurbsError, NurbsSurface, TimeModel, rational_grid
from .grid import DEFAULT_TOLERANCE_MM, Grid, choose_grid, tolerance_for_geometry, uniform_grid
from .mesh import MeshTopology, build_topology
from ...scene.model import OBJECT_FIELDS, read_material_and_priority

log = logging.getLogger(__name__)

__all__ = ["NurbsObject", "read_nurbs_object", "apply_default_tolerance", "KNOT_MODES", "NURBS_FIELDS"]

KNOT_MODES = {
    "uniform": (False, False),
    "endpoint": (True, False),
    "bezier": (False, True),
    "endpoint+bezier": (True, True),
    "bezier+endpoint": (True, True),
}

MAX_GRID = 4096  # samples along u or v: 4096 x 4096 is already 16.8 M vertices per surface

NURBS_FIELDS = FieldSet(
    "nurbs_surface",
    Field("control_points", "`(keys, nu, nv, 4)` points `(x, y, z, weight)` in mm, one net per time key "
                            "(`(nu, nv, 4)` for one key; weight 1 may be left out): nested lists or a `.npy` file",
          required=True),
    Field("order", "`[order_u, order_v]`, integers (degree + 1)", required=True),
    Field("knots_u", "an explicit knot vector along u (instead of `knot_mode`)"),
    Field("knots_v", "an explicit knot vector along v"),
    Field("knot_mode", "Blender's knot rule per direction: a mode or `[u_mode, v_mode]` of "
                       f"{', '.join(f'`{mode}`' for mode in KNOT_MODES)}, or null; default `uniform`"),
    Field("cyclic", "`[u, v]` booleans: the surface closes on itself along that direction", default=[False, False]),
    Field("times", "one time per key of `control_points` (needed with several keys)"),
    Field("time_mode", '`"clamp"` or `"cyclic"`: times outside the keys (docs/nurbs.md)', default="clamp"),
    Field("time_interpolation", '`"interpolating"` (through every keyed shape) or `"approximating"` (keys are '
                                "B-spline coefficients)", default="interpolating"),
    Field("period", "the cyclic period; default the key span plus one key step"),
    Field("grid", f"`[U, V]` samples with equal parameter steps (like Blender), each at most {MAX_GRID}; default: "
                  "chosen from the chord tolerance"),
    Field("tolerance_mm", "chord tolerance (mm, positive) of the automatic grid; default a tenth of a detector "
                          "pixel at the isocentre"),
    extends=OBJECT_FIELDS,
)


class NurbsObject:
    """A (possibly moving) NURBS surface object of a scene."""

    def __init__(
        self,
        name: str,
        material: str,
        priority: int,
        surface: NurbsSurface,
        grid: tuple[int, int] | None = None,
        tolerance_mm: float | None = None,
        label: str | None = None,
    ):
        self.name = name
        self.material = material
        self.priority = int(priority)
        self.surface = surface
        self.label = label or f"object {name!r}"
        self.grid_request = None if grid is None else (int(grid[0]), int(grid[1]))
        self._tolerance = float(tolerance_mm) if tolerance_mm is not None else None
        self._tolerance_given = tolerance_mm is not None  # by the scene file
        self._grid: Grid | None = None
        self._topology: MeshTopology | None = None
        self._static_mesh = None
        self._basis = None

    # -- contract ------------------------------------------------------------

    @property
    def is_static(self) -> bool:
        return self.surface.is_static

    @property
    def tolerance_mm(self) -> float:
        """Chord tolerance used when the grid is chosen automatically."""
        return self._tolerance if self._tolerance is not None else DEFAULT_TOLERANCE_MM

    def set_tolerance(self, tolerance_mm: float, *, override: bool = True) -> None:
        """Set the chord tolerance (mm); the grid is chosen again on next use.

        With ``override=False`` a tolerance given in the scene file stays.
        Has no effect on an object whose scene gives an explicit "grid".
        """
        if not override and self._tolerance_given:
            return
        tolerance_mm = float(tolerance_mm)
        if not tolerance_mm > 0:
            raise ValueError(f"tolerance must be positive, found {tolerance_mm}")
        if self._tolerance == tolerance_mm and self._grid is not None:
            return
        self._tolerance = tolerance_mm
        if self.grid_request is None:
            self._grid = None
            self._topology = None
            self._static_mesh = None

    @property
    def grid(self) -> Grid:
        """The sampling grid (chosen on first use when not given)."""
        if self._grid is None:
            if self.grid_request is not None:
                self._grid = uniform_grid(self.surface, *self.grid_request)
            else:
                self._grid = choose_grid(self.surface, self.tolerance_mm, label=self.label)
            log.info("%s: tessellation grid %s", self.label, self._grid.describe())
        return self._grid

    def set_grid(self, grid: Grid | tuple[int, int]) -> None:
        """Use this grid (a ``Grid`` or (U, V) counts with equal steps)."""
        if not isinstance(grid, Grid):
            grid = uniform_grid(self.surface, int(grid[0]), int(grid[1]))
        self._grid = grid
        self._topology = None
        self._static_mesh = None

    @property
    def topology(self) -> MeshTopology:
        if self._topology is None:
            g = self.grid
            surf = self.surface
            bu = surf.u.basis_matrix(g.u)
            bv = surf.v.basis_matrix(g.v)
            grids = [rational_grid(net, bu, bv) for net in surf.coefficients]
            if surf.is_static:
                grids = grids[:1]
            self._topology = build_topology(grids, surf.cyclic, label=self.label)
        return self._topology

    def samples_at(self, time: float) -> np.ndarray:
        """Surface samples (U, V, 3) on the grid at ``time``."""
        g = self.grid
        if self._basis is None or self._basis[0] is not g:
            self._basis = (g, self.surface.u.basis_matrix(g.u), self.surface.v.basis_matrix(g.v))
        _, bu, bv = self._basis
        return rational_grid(self.surface.net_at(float(time)), bu, bv)

    def mesh_at(self, time: float) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (N, 3) float64 mm and triangles (M, 3) int64, closed and outward."""
        if self.is_static and self._static_mesh is not None:
            return self._static_mesh
        topo = self.topology
        vertices = topo.vertices(self.samples_at(time))
        mesh = (vertices, topo.triangles)
        if self.is_static:
            self._static_mesh = mesh
        return mesh

    def bounds(self) -> np.ndarray:
        """(2, 3): a box holding the surface at every time.

        The net at any time blends the time coefficients with cubic B-spline
        weights (non-negative, summing to one), and a NURBS surface with
        positive weights lies in the convex hull of its net, so the box of
        all coefficients' points holds every tessellation at every time.
        """
        return point_box(self.surface.coefficients[..., :3].reshape(-1, 3))

    def with_control_points(self, control_points) -> "NurbsObject":
        """The same object with other keyed control points ((keys, nu, nv, 4)) but this one's
        grid and triangles: the tessellation as a fixed function of the control points (a
        moved pole point must not change the mesh's connectivity), as gradients see it."""
        surface = self.surface
        moved = NurbsObject(self.name, self.material, self.priority,
                            NurbsSurface(control_points, surface.u, surface.v, surface.time, name=surface.name),
                            label=self.label)
        moved._grid = self.grid
        moved._topology = self.topology
        return moved

    @property
    def triangle_count(self) -> int:
        return len(self.topology.triangles)

    def __repr__(self) -> str:
        return f"NurbsObject({self.name!r}, material={self.material!r}, priority={self.priority}, {self.surface.describe()})"


# ---------------------------------------------------------------------------
# Reading the JSON object
# ---------------------------------------------------------------------------


def _read_control_points(fields: Fields) -> np.ndarray:
    field = fields.label("control_points")
    value = fields.value("control_points")
    if isinstance(value, str):
        array = load_npy(fields.folder.resolve(value, field), field).astype(np.float64)
    else:
        array = numeric_array(value, field, "a keys x nu x nv x 4 nested list of numbers (x, y, z, weight)")
    if array.ndim == 3:
        array = array[None]
    if array.ndim != 4 or array.shape[3] not in (3, 4) or min(array.shape) == 0:
        raise SceneError(f"{field} must have shape (keys, nu, nv, 4) (x, y, z, weight), found {array.shape}")
    if not np.all(np.isfinite(array)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(array))[0])
        raise SceneError(f"{field}: entry {list(bad)} is not finite (NaN or infinity)")
    if array.shape[3] == 3:
        array = np.concatenate([array, np.ones(array.shape[:3] + (1,))], axis=3)
    if np.any(array[..., 3] <= 0):
        k, i, j = (int(x) for x in np.argwhere(array[..., 3] <= 0)[0])
        raise SceneError(f"{field}: weight of key {k}, point [{i}, {j}] is {array[k, i, j, 3]!r}; weights must be positive")
    return array


def _direction(fields: Fields, axis: int, points: int, order: int, cyclic: bool, modes) -> Direction:
    label = fields.where
    name = "uv"[axis]
    knots_field = f"knots_{name}"
    try:
        if fields.has(knots_field):
            if modes is not None and modes[axis] is not None:
                raise SceneError(
                    f"{label}: give either {knots_field!r} or knot_mode[{axis}], not both (use null in knot_mode)"
                )
            knots = fields.value(knots_field)
            if isinstance(knots, str) or not isinstance(knots, (list, tuple)):
                raise SceneError(f"{label}: field {knots_field!r} must be a list of numbers")
            return Direction.from_knots(points, order, knots, cyclic)
        mode = "uniform" if modes is None or modes[axis] is None else modes[axis]
        if not isinstance(mode, str) or mode.lower() not in KNOT_MODES:
            raise SceneError(
                f"{label}: knot_mode[{axis}] must be one of {', '.join(repr(k) for k in KNOT_MODES)} or null, found {shown(mode)}"
            )
        endpoint, bezier = KNOT_MODES[mode.lower()]
        return Direction.from_blender(points, order, endpoint, bezier, cyclic)
    except NurbsError as exc:
        where = knots_field if fields.has(knots_field) else f"knot_mode/order/cyclic ({name} direction)"
        raise SceneError(f"{label}: {where}: {exc}") from None


def read_nurbs_object(obj: dict, label: str, folder: DataFolder, materials: dict) -> NurbsObject:
    """Read one scene object of type "nurbs_surface" (see docs/nurbs.md)."""
    fields = Fields(obj, label, NURBS_FIELDS, folder)
    material, priority = read_material_and_priority(fields, materials)
    cp = _read_control_points(fields)
    order = fields.pair("order", int)
    cyclic = _bool_pair(fields)
    modes = _knot_modes(fields)
    du = _direction(fields, 0, cp.shape[1], order[0], cyclic[0], modes)
    dv = _direction(fields, 1, cp.shape[2], order[1], cyclic[1], modes)
    try:
        time = TimeModel(_key_times(fields, cp.shape[0]), fields.string("time_mode"), fields.string("time_interpolation"),
                         fields.number("period"))
        surface = NurbsSurface(cp, du, dv, time, name=str(obj.get("name", "")))
    except NurbsError as exc:
        raise SceneError(f"{label}: {exc}") from None
    grid = _grid(fields, du, dv)
    tolerance = fields.number("tolerance_mm", positive=True)
    fields.report_unused()
    return NurbsObject(obj.get("name"), material, priority, surface, grid, tolerance, label)


def _bool_pair(fields: Fields) -> tuple[bool, bool]:
    value = fields.value("cyclic")
    if not isinstance(value, (list, tuple)) or len(value) != 2 or not all(isinstance(x, bool) for x in value):
        raise SceneError(f"{fields.label('cyclic')} must be a pair of booleans [u, v], found {shown(value)}")
    return bool(value[0]), bool(value[1])


def _knot_modes(fields: Fields):
    modes = fields.value("knot_mode")
    if isinstance(modes, str):
        return [modes, modes]
    if modes is not None and (not isinstance(modes, (list, tuple)) or len(modes) != 2):
        raise SceneError(f"{fields.label('knot_mode')} must be a pair [u_mode, v_mode], found {shown(modes)}")
    return modes


def _key_times(fields: Fields, keys: int) -> list[float]:
    if fields.has("times"):
        times = fields.items("times")
        times = [finite_number(t, fields.label("times")) for t in times]
    elif keys == 1:
        times = [0.0]
    else:
        raise SceneError(f"{fields.where}: {keys} keyed control nets need field 'times' (one time per key)")
    if len(times) != keys:
        raise SceneError(f"{fields.label('times')} has {len(times)} values but 'control_points' has {keys} keys")
    return times


def _grid(fields: Fields, du: Direction, dv: Direction) -> tuple[int, int] | None:
    grid = fields.pair("grid", int, maximum=MAX_GRID)
    if grid is None:
        return None
    for count, d, axis in ((grid[0], du, "U"), (grid[1], dv, "V")):
        need = 3 if d.cyclic else 2
        if count < need:
            raise SceneError(f"{fields.label('grid')}: {axis} = {count} is too small (at least {need})")
    return grid


def apply_default_tolerance(scene, fraction: float = 0.1) -> float:
    """Give every NURBS object of ``scene`` without its own "tolerance_mm" the
    default chord tolerance: ``fraction`` of a detector pixel at the isocentre.
    Returns the tolerance (mm)."""
    tolerance = tolerance_for_geometry(scene.geometry, fraction)
    for obj in scene.objects:
        if isinstance(obj, NurbsObject):
            obj.set_tolerance(tolerance, override=False)
    return tolerance
