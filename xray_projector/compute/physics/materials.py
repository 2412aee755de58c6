"""Energy-dependent materials: linear attenuation mu(E) in 1/mm (docs/physics.md).

A scene material is described by one of these specs (``material_from_spec``):

* ``{"mu": 0.01929}``: a fixed linear attenuation in 1/mm, the same at every
  energy (the monochromatic model of scene format version 1).
* ``{"composition": "H2O", "density": 1.0}``: a chemical formula (xraylib's
  parser, e.g. ``"Ca10(PO4)6(OH)2"``) or a NIST compound name known to xraylib.
* ``{"composition": {"H": 0.111, "O": 0.889}, "density": 1.0}``: a mixture by
  mass fraction; keys are element symbols or formulas.
* ``{"composition": "icru44:blood"}``: a tissue of data/icru44_tissues.json;
  ``density`` defaults to the tissue's.
* ``{"database": "blood"}``: the same by name (also NIST compound names such as
  ``"Water, Liquid"``); an optional ``density`` overrides the tabulated one.
* ``{"iodine_mg_per_ml": 10, "base": "blood"}``: iodine contrast dissolved in a
  base material (a database name, default ``"water"``, or a nested spec).
* ``{"table": [[keV, mu_per_mm], ...]}``: a user table, interpolated log-log.

Mass attenuation comes from xraylib: ``CS_Total`` (photoelectric + coherent +
incoherent scattering, cm^2/g) per element, weighted by mass fraction, which is
what ``CS_Total_CP`` does for a compound. mu [1/mm] = density [g/cm^3] *
mu/rho [cm^2/g] / 10.

Every problem in a spec raises ``SceneError`` naming the material and field.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..checks import DataFolder, Field, Fields, FieldSet, finite_number, numeric_array, shown
from ..checks import rows as checked_rows
from ..errors import SceneError

log = logging.getLogger(__name__)

TISSUE_TABLE = Path(__file__).resolve().parents[2] / "data" / "icru44_tissues.json"
IODINE_Z = 53
SPEC_KINDS = ("mu", "composition", "database", "iodine_mg_per_ml", "table")


def _xraylib():
    try:
        import xraylib
    except ImportError as exc:  # pragma: no cover - xraylib is a pinned requirement
        raise SceneError(
            "energy-dependent materials need the xraylib package (pip install xraylib); "
            "only {'mu': ...} materials work without it"
        ) from exc
    return xraylib


@dataclass(frozen=True)
class MaterialSpec:
    """A material whose linear attenuation is known at every energy.

    ``kind`` is ``"constant"`` (``mu_constant`` at every energy),
    ``"composition"`` (``elements``/``mass_fractions``/``density``, xraylib)
    or ``"table"`` (``table`` rows of keV, 1/mm).
    """

    name: str
    kind: str
    mu_constant: float | None = None
    elements: tuple[int, ...] = ()
    mass_fractions: tuple[float, ...] = ()
    density: float | None = None  # g/cm^3
    table: np.ndarray | None = field(default=None, repr=False, compare=False)
    description: str = ""

    def mass_attenuation(self, energies_keV) -> np.ndarray:
        """mu/rho in cm^2/g (composition materials only)."""
        if self.kind != "composition":
            raise SceneError(f"material {self.name!r}: mass attenuation needs a composition, this material is a {self.kind}")
        energies = _energies(energies_keV, self.name)
        flat = _mass_attenuation(self.elements, self.mass_fractions, tuple(energies.ravel().tolist()), self.name)
        return flat.reshape(energies.shape).copy()

    def mu(self, energies_keV) -> np.ndarray:
        """Linear attenuation in 1/mm at each energy (keV), float64, same shape."""
        energies = _energies(energies_keV, self.name)
        if self.kind == "constant":
            return np.full(energies.shape, float(self.mu_constant))
        if self.kind == "composition":
            flat = _mass_attenuation(self.elements, self.mass_fractions, tuple(energies.ravel().tolist()), self.name)
            return (self.density * flat / 10.0).reshape(energies.shape)
        if self.kind == "table":
            return _loglog(self.table, energies, self.name)
        raise AssertionError(self.kind)

    def edges_keV(self) -> tuple[float, ...]:
        """The K and L1-L3 absorption edges (keV) of the material's elements, sorted; mu jumps
        there, so an energy bin must not straddle one (compute/physics/spectrum.py splits bins)."""
        if self.kind != "composition":
            return ()  # a constant or a user table has no known elements
        return _element_edges(self.elements)


MATERIAL_FIELDS = FieldSet(
    "material",
    Field("mu", "linear attenuation in 1/mm, a finite number `>= 0`, the same at every energy"),
    Field("composition", 'a chemical formula (`"H2O"`, `"Ca10(PO4)6(OH)2"`), a NIST compound name, '
                         '`"icru44:<tissue>"` or an object of mass fractions (`{"H": 0.111, "O": 0.889}`)'),
    Field("density", "g/cm³, positive: needed with a formula or mass fractions, else overrides the tabulated one"),
    Field("database", 'a tissue of data/icru44_tissues.json (`"blood"`) or a NIST compound name (`"Water, Liquid"`)'),
    Field("iodine_mg_per_ml", "iodine contrast in mg/ml (`>= 0`) dissolved in `base`"),
    Field("base", "with `iodine_mg_per_ml`: a database name or a material spec with a composition",
          default="water"),
    Field("table", "`[[keV, mu_per_mm], ...]` rows, or the path of a CSV file of them; interpolated log-log"),
)


def material_from_spec(name: str, spec, where: str | None = None, base_dir=None) -> MaterialSpec:
    """Turn a scene's material spec (see the module docstring) into a ``MaterialSpec``.

    ``base_dir``: the folder of a table's CSV file (a ``DataFolder``, or a path allowing any file).
    """
    label = f"{where}: material {shown(name)}" if where else f"material {shown(name)}"
    fields = Fields(spec, label, MATERIAL_FIELDS, DataFolder.of(base_dir),
                    example="{\"mu\": 0.01929} or {\"database\": \"blood\"}")
    kinds = [k for k in SPEC_KINDS if fields.has(k)]
    if not kinds:
        raise SceneError(
            f"{label}: needs one of the fields {', '.join(repr(k) for k in SPEC_KINDS)} "
            "(e.g. {\"mu\": 0.01929} in 1/mm, {\"database\": \"blood\"}, {\"composition\": \"H2O\", \"density\": 1.0})"
        )
    if len(kinds) > 1:
        raise SceneError(f"{label}: fields {' and '.join(repr(k) for k in kinds)} exclude each other; give one")
    material = _SPEC_READERS[kinds[0]](name, fields)
    fields.report_unused()
    return material


def _constant_material(name: str, fields: Fields) -> MaterialSpec:
    # The key chose this kind, so null is no absence here: finite_number names the field.
    mu = finite_number(fields.value("mu"), fields.label("mu"), minimum=0)
    if fields.has("density"):
        raise SceneError(f"{fields.where}: field 'density' has no meaning with a fixed 'mu'; give a 'composition' instead")
    return MaterialSpec(name, "constant", mu_constant=mu, description=f"mu = {mu} /mm at every energy")


def _database_material(name: str, fields: Fields) -> MaterialSpec:
    density = fields.number("density", positive=True, unit="g/cm^3")
    elements, fractions, default_density, title = _database_entry(fields.value("database"), fields.label("database"))
    density = default_density if density is None else density
    return MaterialSpec(name, "composition", elements=elements, mass_fractions=fractions, density=density,
                        description=f"{title}, {density} g/cm^3")


def _composition_spec(name: str, fields: Fields) -> MaterialSpec:
    density = fields.number("density", positive=True, unit="g/cm^3")
    return _composition_material(name, fields.value("composition"), density, fields.where)


def mean_transmission(a) -> np.ndarray:
    """(1 - exp(-a)) / a, 1 at a = 0: the transmission exp(-a u) of a layer of optical thickness
    ``a`` averaged over a uniform depth u in [0, 1] (a converter's escape, an anode's heel)."""
    a = np.asarray(a, dtype=np.float64)
    safe = np.where(a > 0, a, 1.0)
    return np.where(a > 1e-12, -np.expm1(-safe) / safe, 1.0 - a / 2)


def attenuation_table(materials: dict, energies_keV) -> np.ndarray:
    """mu in 1/mm, shape (n_materials, n_energies), rows in ``materials`` order.

    ``materials`` maps names to ``MaterialSpec`` (or to the scene's plain
    ``Material`` with a ``mu`` attribute, taken as energy independent).
    Call once per scene, for the materials the scene uses.
    """
    energies = _energies(energies_keV, "attenuation table").ravel()
    rows = []
    for name, material in materials.items():
        if isinstance(material, MaterialSpec):
            rows.append(material.mu(energies))
        elif hasattr(material, "mu") and not callable(material.mu):
            rows.append(np.full(energies.shape, float(material.mu)))
        else:
            raise SceneError(f"material {name!r}: not a MaterialSpec (found {type(material).__name__})")
    if not rows:
        return np.zeros((0, energies.size))
    return np.stack(rows)


def absorption_edges_keV(materials) -> tuple[float, ...]:
    """The K and L1-L3 edges (keV) of every composition material among ``materials`` (a dict
    of ``MaterialSpec`` or of the scene's ``Material`` carrying one as ``spec``), sorted."""
    edges = set()
    for material in materials.values():
        spec = material if isinstance(material, MaterialSpec) else getattr(material, "spec", None)
        if spec is not None:
            edges.update(spec.edges_keV())
    return tuple(sorted(edges))


def database_names() -> list[str]:
    """Names accepted by ``{"database": ...}`` and ``"icru44:..."`` from the tissue table."""
    return sorted(_tissues()[0])


# --------------------------------------------------------------------------- internals


def _energies(energies_keV, name: str) -> np.ndarray:
    try:
        energies = np.asarray(energies_keV, dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneError(f"{name}: energies must be numbers in keV, found {energies_keV!r}") from None
    if energies.size and (not np.all(np.isfinite(energies)) or energies.min() <= 0):
        raise SceneError(f"{name}: energies must be positive and finite (keV), found {energies.ravel()[:8]}")
    return energies


@lru_cache(maxsize=4096)
def _mass_attenuation(elements: tuple, fractions: tuple, energies: tuple, name: str) -> np.ndarray:
    xrl = _xraylib()
    out = np.zeros(len(energies))
    for z, w in zip(elements, fractions):
        for k, e in enumerate(energies):
            try:
                out[k] += w * xrl.CS_Total(int(z), float(e))
            except ValueError as exc:
                raise SceneError(
                    f"material {name!r}: xraylib has no attenuation for {xrl.AtomicNumberToSymbol(int(z))} at {e} keV "
                    f"({exc}); its tables cover about 0.1 to 800 keV"
                ) from None
    out.setflags(write=False)
    return out


EDGE_SHELLS = ("K_SHELL", "L1_SHELL", "L2_SHELL", "L3_SHELL")


@lru_cache(maxsize=256)
def _element_edges(elements: tuple) -> tuple[float, ...]:
    xrl = _xraylib()
    edges = set()
    for z in elements:
        for shell in EDGE_SHELLS:
            try:
                edges.add(float(xrl.EdgeEnergy(int(z), getattr(xrl, shell))))
            except ValueError:
                pass  # light elements have no L2/L3 (hydrogen no L) shell
    return tuple(sorted(edges))


def _loglog(table: np.ndarray, energies: np.ndarray, name: str) -> np.ndarray:
    e_tab, mu_tab = table[:, 0], table[:, 1]
    if energies.size:
        lo, hi = energies.min(), energies.max()
        tol = 1e-9 * e_tab[-1]
        if lo < e_tab[0] - tol or hi > e_tab[-1] + tol:
            raise SceneError(
                f"material {name!r}: field 'table' covers {e_tab[0]:g} to {e_tab[-1]:g} keV, "
                f"but energies {lo:g} to {hi:g} keV are needed (no extrapolation)"
            )
    if len(e_tab) == 1:
        return np.full(energies.shape, mu_tab[0])
    x = np.clip(energies, e_tab[0], e_tab[-1])
    k = np.clip(np.searchsorted(e_tab, x, side="right") - 1, 0, len(e_tab) - 2)
    e0, e1, m0, m1 = e_tab[k], e_tab[k + 1], mu_tab[k], mu_tab[k + 1]
    t = np.log(x / e0) / np.log(e1 / e0)
    positive = (m0 > 0) & (m1 > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        loglog = np.exp(np.log(np.where(positive, m0, 1.0)) * (1 - t) + np.log(np.where(positive, m1, 1.0)) * t)
    # a zero in the table: log-log is undefined there, fall back to linear in log E
    return np.where(positive, loglog, m0 * (1 - t) + m1 * t)


def _table_rows(fields: Fields) -> np.ndarray:
    """The table's rows, sorted by energy: inline, or from a CSV file inside the scene's folder."""
    label = fields.label("table")
    value = fields.value("table")
    if isinstance(value, str):
        rows = _csv_rows(fields.path("table"), label)
    else:
        rows = numeric_array(value, label, "a list of [keV, mu_per_mm] rows")
    if rows.size == 0:
        raise SceneError(f"{label} is empty: give at least one [keV, mu_per_mm] row")
    rows = checked_rows(rows, label, np.float64, 2)
    if rows[:, 0].min() <= 0:
        raise SceneError(f"{label}: energies must be positive (keV), row {int(np.argmin(rows[:, 0]))} has {rows[:, 0].min()}")
    if rows[:, 1].min() < 0:
        raise SceneError(f"{label}: mu must not be negative, row {int(np.argmin(rows[:, 1]))} has {rows[:, 1].min()}")
    order = np.argsort(rows[:, 0], kind="stable")
    rows = rows[order]
    if np.any(np.diff(rows[:, 0]) <= 0):
        raise SceneError(f"{label}: energies must be distinct, {rows[np.argmin(np.diff(rows[:, 0])), 0]} keV repeats")
    return rows


def _csv_rows(path: Path, label: str) -> np.ndarray:
    # numpy's message quotes the offending text: it is left out, the file may not be the user's own
    try:
        return np.loadtxt(path, delimiter=",", comments="#", ndmin=2)
    except OSError as exc:
        raise SceneError(f"{label}: cannot read {path}: {exc.strerror or 'no such file'}") from None
    except (ValueError, UnicodeDecodeError):
        raise SceneError(f"{label}: {path} is not a CSV file of two columns keV, mu (1/mm)") from None


def _table_material(name: str, fields: Fields) -> MaterialSpec:
    rows = _table_rows(fields)
    rows.setflags(write=False)
    return MaterialSpec(
        name, "table", table=rows,
        description=f"user table, {len(rows)} rows, {rows[0, 0]:g} to {rows[-1, 0]:g} keV",
    )


def _parse_formula(formula: str, label: str):
    """(elements, mass fractions, NIST density or None) of a formula or NIST compound name."""
    xrl = _xraylib()
    if not isinstance(formula, str) or not formula.strip():
        raise SceneError(f"{label} must be a chemical formula such as 'H2O', found {shown(formula)}")
    text = formula.strip()
    try:
        data = xrl.CompoundParser(text)
        return tuple(int(z) for z in data["Elements"]), tuple(float(w) for w in data["massFractions"]), None
    except ValueError:
        pass
    nist = _nist_names().get(_key(text))
    if nist is not None:
        data = xrl.GetCompoundDataNISTByName(nist)
        return tuple(int(z) for z in data["Elements"]), tuple(float(w) for w in data["massFractions"]), float(data["density"])
    raise SceneError(
        f"{label}: {text!r} is neither a chemical formula (element symbols are case sensitive: 'H2O', 'CaCO3') "
        "nor a NIST compound name known to xraylib"
    )


def _composition_material(name, value, density, label) -> MaterialSpec:
    field_label = f"{label}: field 'composition'"
    if isinstance(value, str) and value.lower().startswith("icru44:"):
        elements, fractions, default_density, title = _database_entry(value.split(":", 1)[1], field_label, tissues_only=True)
        density = default_density if density is None else density
        return MaterialSpec(name, "composition", elements=elements, mass_fractions=fractions, density=density,
                            description=f"{title}, {density} g/cm^3")
    if isinstance(value, str):
        elements, fractions, nist_density = _parse_formula(value, field_label)
        if density is None:
            density = nist_density
        if density is None:
            raise SceneError(f"{label}: field 'density' (g/cm^3) is required with the formula {shown(value)}")
        return MaterialSpec(name, "composition", elements=elements, mass_fractions=fractions, density=density,
                            description=f"{value}, {density} g/cm^3")
    if isinstance(value, dict):
        if not value:
            raise SceneError(f"{field_label} is empty: give mass fractions such as {{\"H\": 0.111, \"O\": 0.889}}")
        totals: dict[int, float] = {}
        fraction_sum = 0.0
        for part, weight in value.items():
            w = finite_number(weight, f"{field_label}[{shown(part)}]")
            if w < 0:
                raise SceneError(f"{field_label}[{shown(part)}]: mass fraction must not be negative, found {w}")
            fraction_sum += w
            elements, fractions, _ = _parse_formula(part, f"{field_label}[{shown(part)}]")
            for z, f in zip(elements, fractions):
                totals[z] = totals.get(z, 0.0) + w * f
        if fraction_sum <= 0:
            raise SceneError(f"{field_label}: mass fractions sum to zero")
        if abs(fraction_sum - 1.0) > 0.01:
            raise SceneError(f"{field_label}: mass fractions must sum to 1, found {fraction_sum:.6g}")
        if density is None:
            raise SceneError(f"{label}: field 'density' (g/cm^3) is required with a 'composition' by mass fraction")
        zs = tuple(sorted(totals))
        return MaterialSpec(name, "composition", elements=zs,
                            mass_fractions=tuple(totals[z] / fraction_sum for z in zs), density=density,
                            description=f"mixture {dict(value)}, {density} g/cm^3")
    raise SceneError(f"{field_label} must be a formula string, 'icru44:<tissue>' or an object of mass fractions, found {shown(value)}")


def _iodine_material(name: str, fields: Fields) -> MaterialSpec:
    """Iodine dissolved in a base: mu = mu_base + c * (mu/rho)_I, c in g/cm^3.

    The iodine adds mass without displacing base volume, so the density is
    rho_base + c/1000 (c in mg/ml) and the mass fractions follow.
    """
    label = fields.where
    concentration = finite_number(fields.value("iodine_mg_per_ml"), fields.label("iodine_mg_per_ml"), minimum=0)
    base = fields.value("base")
    if isinstance(base, str):
        base_spec = material_from_spec(f"{name}.base", {"database": base}, None)
    elif isinstance(base, dict):
        base_spec = material_from_spec(f"{name}.base", base, None, fields.folder)
    else:
        raise SceneError(f"{label}: field 'base' must be a database name such as 'blood' or a material spec, found {shown(base)}")
    if base_spec.kind != "composition":
        raise SceneError(f"{label}: field 'base' must have a composition and density (not a {base_spec.kind})")
    if fields.has("density"):
        raise SceneError(f"{label}: give the base's density inside 'base', e.g. {{\"database\": \"blood\", \"density\": 1.06}}")
    iodine = concentration / 1000.0  # g/cm^3
    density = base_spec.density + iodine
    totals = {z: w * base_spec.density / density for z, w in zip(base_spec.elements, base_spec.mass_fractions)}
    totals[IODINE_Z] = totals.get(IODINE_Z, 0.0) + iodine / density
    zs = tuple(sorted(totals))
    return MaterialSpec(name, "composition", elements=zs, mass_fractions=tuple(totals[z] for z in zs), density=density,
                        description=f"{concentration} mg I/ml in {base_spec.description}")


_SPEC_READERS = {"mu": _constant_material, "composition": _composition_spec, "database": _database_material,
                 "iodine_mg_per_ml": _iodine_material, "table": _table_material}


def _key(text: str) -> str:
    return " ".join(text.lower().replace("_", " ").replace("-", " ").split())


@lru_cache(maxsize=1)
def _tissues():
    """({key: (elements, fractions, density, title)}, {alias key: key})."""
    try:
        data = json.loads(TISSUE_TABLE.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise SceneError(f"cannot read the tissue table {TISSUE_TABLE}: {exc}") from None
    entries, aliases = {}, {}
    for key, entry in data["materials"].items():
        if "formula" in entry:
            elements, fractions, _ = _parse_formula(entry["formula"], f"{TISSUE_TABLE}: {key}")
        else:
            xrl = _xraylib()
            pairs = sorted((xrl.SymbolToAtomicNumber(s), float(w)) for s, w in entry["mass_fractions"].items())
            total = sum(w for _, w in pairs)
            elements = tuple(z for z, _ in pairs)
            fractions = tuple(w / total for _, w in pairs)
        entries[key] = (elements, fractions, float(entry["density"]), entry.get("name", key))
        for alias in [key, *entry.get("aliases", [])]:
            aliases[_key(alias)] = key
    return entries, aliases


@lru_cache(maxsize=1)
def _nist_names() -> dict:
    xrl = _xraylib()
    return {_key(n): n for n in xrl.GetCompoundDataNISTList()}


def _database_entry(name, label: str, tissues_only: bool = False):
    if not isinstance(name, str) or not name.strip():
        raise SceneError(f"{label} must be a material name such as 'blood', found {shown(name)}")
    entries, aliases = _tissues()
    key = aliases.get(_key(name))
    if key is not None:
        return entries[key]
    if not tissues_only:
        nist = _nist_names().get(_key(name))
        if nist is not None:
            data = _xraylib().GetCompoundDataNISTByName(nist)
            return (tuple(int(z) for z in data["Elements"]), tuple(float(w) for w in data["massFractions"]),
                    float(data["density"]), f"{nist} (NIST)")
    known = ", ".join(sorted(entries))
    more = "" if tissues_only else " or a NIST compound name known to xraylib such as 'Water, Liquid'"
    raise SceneError(f"{label}: unknown material {shown(name)} (known: {known}{more})")
