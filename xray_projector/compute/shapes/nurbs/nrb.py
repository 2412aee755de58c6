"""XCAT-style .nrb text files: named NURBS surfaces with explicit knots.

Layout of one surface (surfaces follow each other; blank lines and lines
starting with ``#`` are ignored)::

    lv_blood                      <- name (any text that is not a number)
    31 :M  number of control points in U direction
    12 :N  number of control points in V direction
    U Knot Vector                 <- header, then m + order_u values, one per line
    0
    ...
    V Knot Vector                 <- header, then n + order_v values
    ...
    Control Points                <- header, then m * n lines "x y z" (or "x y z w")
    -12.5 30.25 4.0
    ...

* The order of each direction is the knot count minus the point count
  (XCAT surfaces are cubic: order 4, m + 4 knots).
* Control point order: **u varies fastest** ("v-major"): line k (0-based) is
  the point u = k % m, v = k // m, like Blender's ``v * point_count_u + u``.
  ``read_nrb(..., point_order="v_fastest")`` reads files written the other
  way round (line k is u = k // n, v = k % n).
* A fourth column is a weight (an extension: XCAT files are non-rational).
  ``write_nrb`` writes it only when some weight differs from 1.
* ``write_nrb`` writes every number with Python's shortest round-trip
  ``repr``, so reading the file back gives exactly the same knots, points
  and weights. A cyclic direction (not expressible in .nrb) is written
  unwrapped, as the equivalent open surface: its knots in Blender's wrapped
  form and the first ``order - 1`` points repeated at the end; that is the
  same surface (same points for every parameter), read back as non-cyclic.

Every malformed file raises ``SceneError`` naming the file and line.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import SceneError
from .basis import Direction, NurbsError, NurbsPatch, NurbsSurface, TimeModel

__all__ = ["NrbSurface", "read_nrb", "write_nrb", "parse_nrb"]

_COUNT = re.compile(r"^\s*([+-]?\d+)\s*(?::\s*([MNmn])\b)?(.*)$")


@dataclass(eq=False)
class NrbSurface:
    """One surface of an .nrb file: name, knots and control net (m, n, 4)."""

    name: str
    knots_u: np.ndarray
    knots_v: np.ndarray
    control_points: np.ndarray  # (m, n, 4): x, y, z, weight

    @property
    def shape(self) -> tuple[int, int]:
        return self.control_points.shape[0], self.control_points.shape[1]

    @property
    def order(self) -> tuple[int, int]:
        m, n = self.shape
        return len(self.knots_u) - m, len(self.knots_v) - n

    def directions(self) -> tuple[Direction, Direction]:
        m, n = self.shape
        ku, kv = self.order
        return Direction.from_knots(m, ku, self.knots_u), Direction.from_knots(n, kv, self.knots_v)

    def patch(self) -> NurbsPatch:
        du, dv = self.directions()
        return NurbsPatch(self.control_points, du, dv)

    def surface(self) -> NurbsSurface:
        """A static ``NurbsSurface`` (one key at t = 0)."""
        du, dv = self.directions()
        return NurbsSurface(self.control_points[None], du, dv, TimeModel([0.0]), name=self.name)

    def scene_object(self, material: str, priority: int = 0, control_points=None) -> dict:
        """A "nurbs_surface" scene object dict for this surface."""
        cp = self.control_points[None] if control_points is None else control_points
        return {
            "name": self.name,
            "type": "nurbs_surface",
            "material": material,
            "priority": priority,
            "control_points": cp.tolist() if isinstance(cp, np.ndarray) else cp,
            "order": list(self.order),
            "knots_u": self.knots_u.tolist(),
            "knots_v": self.knots_v.tolist(),
        }

    @classmethod
    def from_patch(cls, name: str, patch) -> "NrbSurface":
        """From a ``NurbsPatch`` (or a static ``NurbsSurface``); cyclic directions unwrapped."""
        if isinstance(patch, NurbsSurface):
            net = patch.keyed[0]
            du, dv = patch.u, patch.v
        else:
            net, du, dv = patch.net, patch.u, patch.v
        net = np.asarray(net, dtype=np.float64)
        if du.cyclic:
            net = np.concatenate([net, net[: du.order - 1]], axis=0)
        if dv.cyclic:
            net = np.concatenate([net, net[:, : dv.order - 1]], axis=1)
        return cls(name, np.array(du.knots, dtype=np.float64), np.array(dv.knots, dtype=np.float64), net)


class _Lines:
    def __init__(self, text: str, where: str):
        self.items = []
        for number, raw in enumerate(text.splitlines(), start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            self.items.append((number, line))
        self.pos = 0
        self.where = where
        self.last = len(text.splitlines())

    def peek(self):
        return self.items[self.pos] if self.pos < len(self.items) else (None, None)

    def take(self, what: str):
        if self.pos >= len(self.items):
            raise SceneError(f"{self.where}:{self.last}: unexpected end of file, expected {what}")
        item = self.items[self.pos]
        self.pos += 1
        return item

    def error(self, number, message):
        return SceneError(f"{self.where}:{number}: {message}")


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def _is_header(line: str, axis: str) -> bool:
    low = line.lower()
    if axis == "control":
        return low.startswith("control")
    return low.startswith(axis) and "knot" in low


def _read_count(lines: _Lines, expected_tag: str):
    number, line = lines.take(f"the number of control points ('<count> :{expected_tag}')")
    match = _COUNT.match(line)
    if not match:
        raise lines.error(number, f"expected the number of control points ('<count> :{expected_tag}'), found {line!r}")
    count = int(match.group(1))
    tag = (match.group(2) or "").upper()
    if tag and tag != expected_tag:
        raise lines.error(number, f"expected ':{expected_tag}' here, found ':{tag}'")
    if count < 2:
        raise lines.error(number, f"the number of control points must be at least 2, found {count}")
    return number, count


def _read_knots(lines: _Lines, axis: str, count: int, name: str):
    number, line = lines.take(f"the {axis.upper()} knot vector header")
    if not _is_header(line, axis):
        raise lines.error(number, f"expected '{axis.upper()} Knot Vector', found {line!r}")
    values = []
    following = "v" if axis == "u" else "control"
    following_text = "V Knot Vector" if axis == "u" else "Control Points"
    while True:
        n2, l2 = lines.peek()
        if n2 is None:
            raise lines.error(lines.last, f"unexpected end of file in the {axis.upper()} knot vector of surface {name!r}")
        if _is_header(l2, following):
            break
        if len(l2.split()) != 1 or not _is_number(l2):
            raise lines.error(n2, f"expected a knot value or {following_text!r}, found {l2!r}")
        value = float(l2)
        if values and value < values[-1]:
            raise lines.error(n2, f"surface {name!r}: the {axis.upper()} knot vector must not decrease ({value!r} after {values[-1]!r})")
        values.append(value)
        lines.pos += 1
    if len(values) < count + 2:
        raise lines.error(
            number,
            f"surface {name!r}: the {axis.upper()} knot vector has {len(values)} values; {count} control points "
            f"need at least {count + 2} (points + order, order >= 2)",
        )
    knots = np.array(values)
    if not np.all(np.isfinite(knots)):
        raise lines.error(number, f"surface {name!r}: the {axis.upper()} knot vector holds NaN or infinite values")
    return number, knots


def parse_nrb(text: str, where: str = "<nrb>", point_order: str = "u_fastest") -> list[NrbSurface]:
    """Surfaces from .nrb text (see the module docstring)."""
    if point_order not in ("u_fastest", "v_fastest"):
        raise ValueError(f"point_order must be 'u_fastest' or 'v_fastest', found {point_order!r}")
    lines = _Lines(text, where)
    surfaces = []
    while lines.peek()[0] is not None:
        number, name = lines.take("a surface name")
        if _is_number(name.split()[0]):
            raise lines.error(number, f"expected a surface name, found the number {name!r}")
        _, m = _read_count(lines, "M")
        _, n = _read_count(lines, "N")
        ku_line, knots_u = _read_knots(lines, "u", m, name)
        kv_line, knots_v = _read_knots(lines, "v", n, name)
        head_line, header = lines.take("'Control Points'")
        if not _is_header(header, "control"):
            raise lines.error(head_line, f"expected 'Control Points', found {header!r}")
        rows = []
        columns = None
        for k in range(m * n):
            pn, pl = lines.take(f"control point {k + 1} of {m * n} of surface {name!r}")
            parts = pl.split()
            try:
                row = [float(x) for x in parts]
            except ValueError:
                raise lines.error(pn, f"control point {k + 1} of {m * n} of surface {name!r}: expected 'x y z', found {pl!r}") from None
            if len(row) not in (3, 4):
                raise lines.error(pn, f"control point {k + 1} of surface {name!r}: expected 3 numbers (x y z) or 4 (x y z w), found {len(row)}")
            if columns is None:
                columns = len(row)
            elif len(row) != columns:
                raise lines.error(pn, f"control point {k + 1} of surface {name!r}: {len(row)} numbers, the first point had {columns}")
            if not all(np.isfinite(row)):
                raise lines.error(pn, f"control point {k + 1} of surface {name!r} is not finite")
            if len(row) == 4 and row[3] <= 0:
                raise lines.error(pn, f"control point {k + 1} of surface {name!r}: weight {row[3]!r} must be positive")
            rows.append(row if len(row) == 4 else row + [1.0])
        flat = np.array(rows, dtype=np.float64)
        if point_order == "u_fastest":
            net = flat.reshape(n, m, 4).transpose(1, 0, 2).copy()
        else:
            net = flat.reshape(m, n, 4).copy()
        surface = NrbSurface(name, knots_u, knots_v, net)
        try:
            Direction.from_knots(m, surface.order[0], knots_u)
        except NurbsError as exc:
            raise lines.error(ku_line, f"surface {name!r}: U knot vector: {exc}") from None
        try:
            Direction.from_knots(n, surface.order[1], knots_v)
        except NurbsError as exc:
            raise lines.error(kv_line, f"surface {name!r}: V knot vector: {exc}") from None
        surfaces.append(surface)
    if not surfaces:
        raise SceneError(f"{where}: no surface found (the file is empty)")
    return surfaces


def read_nrb(path, point_order: str = "u_fastest") -> list[NrbSurface]:
    """Every surface of an .nrb file, in file order."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read .nrb file: {exc}") from None
    return parse_nrb(text, str(path), point_order)


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest text that reads back to the same double


def write_nrb(path, surfaces, point_order: str = "u_fastest") -> None:
    """Write surfaces (``NrbSurface``, or ``(name, NurbsPatch | static NurbsSurface)``
    pairs) to an .nrb file that ``read_nrb`` reads back exactly."""
    if point_order not in ("u_fastest", "v_fastest"):
        raise ValueError(f"point_order must be 'u_fastest' or 'v_fastest', found {point_order!r}")
    out = []
    for item in surfaces:
        if not isinstance(item, NrbSurface):
            name, patch = item
            item = NrbSurface.from_patch(name, patch)
        name = str(item.name).strip() or "surface"
        if "\n" in name or _is_number(name.split()[0]) or name.startswith("#"):
            raise ValueError(f"surface name {item.name!r} cannot be written as an .nrb name line")
        net = np.asarray(item.control_points, dtype=np.float64)
        m, n = net.shape[:2]
        rational = bool(np.any(net[..., 3] != 1.0))
        out.append(name)
        out.append(f"{m} :M Number of control points in U direction")
        out.append(f"{n} :N Number of control points in V direction")
        out.append("U Knot Vector")
        out.extend(_fmt(k) for k in item.knots_u)
        out.append("V Knot Vector")
        out.extend(_fmt(k) for k in item.knots_v)
        out.append("Control Points")
        flat = net.transpose(1, 0, 2).reshape(-1, 4) if point_order == "u_fastest" else net.reshape(-1, 4)
        for p in flat:
            cols = p if rational else p[:3]
            out.append(" ".join(_fmt(c) for c in cols))
    Path(path).write_text("\n".join(out) + "\n", encoding="utf-8")
