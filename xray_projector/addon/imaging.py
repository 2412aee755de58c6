"""Imaging settings -> the scene file's imaging fields (docs/scene-format.md).

``check_imaging`` refuses values the engine would refuse, with the name of
the setting at fault, before anything is extracted; ``scene_fields`` gives
the top-level scene-file fields (``spectrum``, ``energy_keV``, ``detector``,
``n0``, ``seed``, ``inverse_square``, ``rays_per_pixel``, ``focal_spot``). At the defaults it
gives none, so a scene renders exactly as before these settings existed.
No ``bpy`` here: paths are resolved by the caller's ``resolve``.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

from ..compute.checks import finite_number, whole_number
from ..compute.physics.focal_spot import AUTO as AUTO_SAMPLES
from ..compute.physics.scatter import GEOMETRIC_PRIMARY_TRANSMISSION, GRID_FIELDS
from ..compute.physics.tube import CATHODE_SIDES as ENGINE_CATHODE_SIDES
from ..compute.scene.model import DEFAULT_ENERGY_KEV
from .errors import SettingsError
from .setting_table import IMAGING_PROPERTIES

IMAGING_MODES = ("MONOCHROMATIC", "DETECTOR")
SPECTRUM_SOURCES = ("MONOCHROMATIC", "CSV", "TUBE")
DETECTOR_KINDS = {"ENERGY_INTEGRATING": "energy_integrating", "PHOTON_COUNTING": "photon_counting"}
FOCAL_SPOT_SHAPES = {"UNIFORM": "uniform", "GAUSSIAN": "gaussian"}
NO_HEEL = "NONE"  # the tube's cathode side when the heel effect is off
CATHODE_SIDES = tuple(side.upper() for side in ENGINE_CATHODE_SIDES)  # the engine's sides, as enum items
MAX_RAYS_PER_PIXEL = 16
MAX_FOCAL_SPOT_SAMPLES = 8

# the grid's strip and interspace materials the panel offers, as the scene file's material specs
GRID_STRIP_MATERIALS = {"LEAD": GRID_FIELDS["strip_material"].default, "TUNGSTEN": {"composition": "W", "density": 19.3}}
GRID_INTERSPACES = {"AIR": GRID_FIELDS["interspace_material"].default,
                    "ALUMINIUM": {"composition": "Al", "density": 2.7}}
THRESHOLDS_LABEL = "photon-counting thresholds (keV)"
_EXAMPLE = "e.g. \"20, 50\""


# --------------------------------------------------------------------------- checks


def _fail(message: str):
    raise SettingsError(message)


def _number_setting(value, label: str, **limits) -> float:
    return finite_number(value, label, error=SettingsError, **limits)


def _integer_setting(value, label: str, low: int, high: int | None = None) -> int:
    return whole_number(value, label, minimum=low, maximum=high, error=SettingsError)


def _flag_setting(value, label: str) -> bool:
    if not isinstance(value, bool):
        _fail(f"{label} must be true or false, found {value!r}")
    return value


def _choice(value, allowed, label: str) -> str:
    if value not in allowed:
        _fail(f"{label} must be one of {', '.join(allowed)}, found {value!r}")
    return value


def parse_thresholds(value) -> tuple[float, ...]:
    """Photon-counting thresholds from ``"20, 50"`` (commas, an optional keV unit) or a sequence.

    Empty entries are skipped (a trailing comma is harmless); everything else
    must be a number, and the energies must be non-negative and increasing,
    as the engine's detector model requires.
    """
    if isinstance(value, str):
        numbers = []
        for part in value.split(","):
            text = re.sub(r"(?i)\s*kev\s*$", "", part.strip())
            if not text:
                continue
            try:
                numbers.append(float(text))
            except ValueError:
                _fail(f"{THRESHOLDS_LABEL}: {part.strip()!r} is not a number in {value!r}; "
                      f"give energies in keV separated by commas, {_EXAMPLE}")
    else:
        try:
            numbers = [float(v) for v in value]
        except (TypeError, ValueError):
            _fail(f"{THRESHOLDS_LABEL} must be numbers in keV, found {value!r}")
    if not numbers:
        _fail(f"{THRESHOLDS_LABEL}: a photon-counting detector needs at least one threshold, {_EXAMPLE}")
    if not all(math.isfinite(t) and t >= 0 for t in numbers):
        _fail(f"{THRESHOLDS_LABEL} must be finite, non-negative energies, found {_listed(numbers)}")
    for low, high in zip(numbers, numbers[1:]):
        if high <= low:
            _fail(f"{THRESHOLDS_LABEL} must increase from one to the next, found {_listed(numbers)} "
                  f"({high:g} does not exceed {low:g})")
    return tuple(numbers)


def _listed(numbers) -> str:
    return ", ".join(f"{t:g}" for t in numbers)


def check_imaging(s) -> None:
    """Raise ``SettingsError`` naming the first imaging setting the engine would refuse.

    Only settings that reach the scene file are checked: a stale tube voltage
    does not block a render from a CSV spectrum.
    """
    _choice(s.imaging, IMAGING_MODES, "imaging")
    _integer_setting(s.rays_per_pixel, "rays per pixel", 1, MAX_RAYS_PER_PIXEL)
    if s.use_focal_spot:
        _choice(s.focal_spot_shape, tuple(FOCAL_SPOT_SHAPES), "focal spot shape")
        for size in s.focal_spot_size:
            _number_setting(size, "focal spot size (mm)", minimum=0)  # 0 along one axis is a line focus
        if not s.focal_spot_auto_samples:
            _integer_setting(s.focal_spot_samples, "focal spot samples", 1, MAX_FOCAL_SPOT_SAMPLES)
    if s.imaging != "DETECTOR":
        return
    _check_spectrum(s)
    _choice(s.detector_kind, tuple(DETECTOR_KINDS), "detector kind")
    if s.detector_kind == "PHOTON_COUNTING":
        parse_thresholds(s.thresholds_kev)
    efficiency = _number_setting(s.detector_efficiency, "detector efficiency")
    if not 0 < efficiency <= 1:
        _fail(f"detector efficiency must lie in (0, 1], found {efficiency:g}")
    _number_setting(s.psf_sigma, "detector blur (psf sigma, pixels)", minimum=0)
    if s.use_scatter:
        if not s.scatter_auto_cells:
            _integer_setting(s.scatter_cell_px, "scatter cell size (pixels)", 1)
        if s.use_scatter_grid:
            _grid_settings(scatter_field(s)["grid"], lambda field, why: _fail(f"{field}: {why}"))
    if s.use_noise:
        _number_setting(s.n0, "photons per pixel (n0)", positive=True)
        _integer_setting(s.seed, "noise seed", 0)
        _number_setting(s.electronic_noise, "electronic noise", minimum=0)


def _check_spectrum(s) -> None:
    _choice(s.spectrum_source, SPECTRUM_SOURCES, "spectrum source")
    if s.spectrum_source == "MONOCHROMATIC":
        _number_setting(s.energy_kev, "energy (keV)", positive=True)
        return
    _number_setting(s.bin_width_kev, "spectrum bin width (keV)", positive=True)
    if s.spectrum_source == "CSV":
        if not str(s.spectrum_csv).strip():
            _fail("spectrum: the source is a CSV file but no CSV file is chosen")
        return
    _number_setting(s.tube_kvp, "tube voltage (kVp)", positive=True)
    angle = _number_setting(s.tube_anode_angle, "anode angle (degrees)")
    if not 0 < angle < 90:
        _fail(f"anode angle must lie between 0 and 90 degrees, found {angle:g}")
    _number_setting(s.tube_filter_al, "aluminium filtration (mm)", minimum=0)
    _number_setting(s.tube_filter_cu, "copper filtration (mm)", minimum=0)
    _choice(s.tube_cathode_side, (NO_HEEL, *CATHODE_SIDES), "tube cathode side")


# --------------------------------------------------------------------------- scene-file fields


def scene_fields(s, resolve=str) -> dict:
    """The imaging fields of settings ``s`` (already checked) for the top level of a scene dict.

    ``resolve(path)`` turns the CSV setting into an absolute path (Blender's
    ``//`` convention lives in addon.extract).
    """
    fields: dict = {}
    if s.imaging == "DETECTOR":
        fields.update(_detector_model_fields(s, resolve))
    elif float(s.energy_kev) != DEFAULT_ENERGY_KEV:
        fields["energy_keV"] = float(s.energy_kev)  # the energy of the preset materials' μ
    if int(s.rays_per_pixel) != 1:
        fields["rays_per_pixel"] = int(s.rays_per_pixel)
    if s.use_focal_spot:
        fields["focal_spot"] = {
            "size_mm": [float(s.focal_spot_size[0]), float(s.focal_spot_size[1])],
            "shape": FOCAL_SPOT_SHAPES[s.focal_spot_shape],
            "samples": AUTO_SAMPLES if s.focal_spot_auto_samples else int(s.focal_spot_samples),
        }
    return fields


def _detector_model_fields(s, resolve) -> dict:
    # "spectrum" is always written in this mode: it is what makes the engine use the detector model.
    fields: dict = {"spectrum": spectrum_field(s, resolve)}
    if s.spectrum_source == "MONOCHROMATIC" and float(s.energy_kev) != DEFAULT_ENERGY_KEV:
        fields["energy_keV"] = float(s.energy_kev)  # materials given by composition use the same energy
    detector = detector_field(s)
    if detector:
        fields["detector"] = detector
    if s.use_scatter:
        fields["scatter"] = scatter_field(s)
    if s.use_noise:
        fields["n0"] = float(s.n0)
        if int(s.seed) != 0:
            fields["seed"] = int(s.seed)
        if s.inverse_square:  # the fall-off changes only the noise, so it is written only with it
            fields["inverse_square"] = True
    return fields


def material_energy(s) -> float:
    """The energy (keV) at which the panels show the materials' μ: the monochromatic energy, or the
    engine's default energy beside a CSV or tube spectrum (whose bins each use their own)."""
    if s.imaging == "DETECTOR" and s.spectrum_source != "MONOCHROMATIC":
        return DEFAULT_ENERGY_KEV
    return float(s.energy_kev)


def spectrum_field(s, resolve=str):
    """The ``spectrum`` value: keV, a CSV file or a tube, with the bin width."""
    if s.spectrum_source == "MONOCHROMATIC":
        return float(s.energy_kev)
    if s.spectrum_source == "CSV":
        path = Path(resolve(str(s.spectrum_csv)))
        if not path.is_file():
            _fail(f"spectrum: CSV file {path} does not exist")
        if s.spectrum_lines:  # lines are not binned: the engine refuses a bin width beside them
            return {"csv": str(path), "continuum": False}
        return {"csv": str(path), "bin_width_keV": float(s.bin_width_kev)}
    filtration = {name: float(mm) for name, mm in (("Al", s.tube_filter_al), ("Cu", s.tube_filter_cu)) if mm > 0}
    tube = {"kvp": float(s.tube_kvp), "anode_angle_deg": float(s.tube_anode_angle), "filtration_mm": filtration}
    if s.tube_cathode_side != NO_HEEL:
        tube["cathode_side"] = s.tube_cathode_side.lower()
    return {"tube": tube, "bin_width_keV": float(s.bin_width_kev)}


def scatter_field(s) -> dict:
    """The ``scatter`` object: the engine's coarse cells unless a size is set, and the grid if any."""
    scatter: dict = {}
    if not s.scatter_auto_cells:
        scatter["cell_px"] = int(s.scatter_cell_px)
    if not s.scatter_multiple:
        scatter["multiple"] = False
    if s.use_scatter_grid:
        scatter["grid"] = {"ratio": float(s.grid_ratio), "lines_per_cm": float(s.grid_lines_per_cm)}
        if s.grid_penetrable:
            scatter["grid"].update(strip_um=float(s.grid_strip_um),
                                   strip_material=GRID_STRIP_MATERIALS[_choice(
                                       s.grid_strip_material, tuple(GRID_STRIP_MATERIALS), "grid strips")],
                                   interspace_material=GRID_INTERSPACES[_choice(
                                       s.grid_interspace, tuple(GRID_INTERSPACES), "grid interspace")])
        else:
            scatter["grid"]["primary_transmission"] = float(s.grid_primary_transmission)
    return scatter


def detector_field(s) -> dict:
    """The ``detector`` object without its defaults (empty: an ideal energy-integrating detector)."""
    detector: dict = {}
    if s.detector_kind == "PHOTON_COUNTING":
        detector["kind"] = DETECTOR_KINDS["PHOTON_COUNTING"]
        detector["thresholds_keV"] = list(parse_thresholds(s.thresholds_kev))
    if float(s.detector_efficiency) != 1.0:
        detector["efficiency"] = float(s.detector_efficiency)
    if float(s.psf_sigma) > 0:
        detector["psf_sigma_px"] = float(s.psf_sigma)
    # electronic noise is drawn only with photon noise (compute.physics.absorption), so it is written only then
    if s.use_noise and float(s.electronic_noise) > 0:
        detector["electronic_noise"] = float(s.electronic_noise)
    return detector




# --------------------------------------------------------------------------- scene-file fields -> settings

# The imaging properties an import sets; the Settings field names are the property names.
IMAGING_SETTINGS = IMAGING_PROPERTIES
# Any of these makes the engine use the detector model (docs/scene-format.md).
_DETECTOR_MODEL_FIELDS = ("spectrum", "detector", "n0", "seed", "scatter")


def imaging_settings(data: dict, base_dir=".") -> tuple[dict, list[str]]:
    """The inverse of ``scene_fields``: settings values (keV, mm, degrees) from a scene dict's imaging fields.

    Returns the values and one warning per field the panel cannot hold; such a
    field is left out and the rest is kept, so an import never fails on it.
    A CSV path is resolved against ``base_dir`` (the scene file's folder).
    """
    values: dict = {}
    notes: list[str] = []

    def skip(field: str, why: str):
        notes.append(f"{field} not carried over: {why}")

    readers = (
        ("spectrum", lambda v: _spectrum_settings(v, Path(base_dir), skip)),
        ("detector", lambda v: _detector_settings(v, skip)),
        ("n0", lambda v: {"use_noise": True, "n0": _number_setting(v, "photons per pixel (n0)", positive=True)}),
        ("inverse_square", lambda v: {"inverse_square": True} if _flag_setting(v, "inverse_square") else {}),
        ("seed", lambda v: {"seed": _integer_setting(v, "noise seed", 0)}),
        ("rays_per_pixel", lambda v: {"rays_per_pixel": _integer_setting(v, "rays per pixel", 1, MAX_RAYS_PER_PIXEL)}),
        ("focal_spot", lambda v: _focal_spot_settings(v, skip)),
        ("scatter", lambda v: _scatter_settings(v, skip)),
    )
    for field, read in readers:
        if field in data:
            try:
                values.update(read(data[field]))
            except SettingsError as error:
                skip(field, str(error))
    if any(field in data for field in _DETECTOR_MODEL_FIELDS):
        values["imaging"] = "DETECTOR"
    _energy_settings(data, values, skip)
    # the panel writes these only with photon noise, as the engine draws them only then
    if not values.get("use_noise"):
        for field, key in (("seed", "seed"), ("detector.electronic_noise", "electronic_noise"),
                           ("inverse_square", "inverse_square")):
            if values.pop(key, None) is not None:
                skip(field, "it takes effect only with photon noise (n0), which the file does not set")
    return values, notes


def _energy_settings(data: dict, values: dict, skip) -> None:
    # The panel has one energy: the monochromatic spectrum's or, without the detector model, the one at
    # which the materials are evaluated; it is written as energy_keV.
    if "energy_keV" not in data:
        return
    try:
        energy = _number_setting(data["energy_keV"], "energy_keV", positive=True)
    except SettingsError as error:
        skip("energy_keV", str(error))
        return
    if values.get("imaging") != "DETECTOR":
        values["energy_kev"] = energy  # monochromatic imaging: the energy of the materials' μ
    elif values.get("spectrum_source", "MONOCHROMATIC") != "MONOCHROMATIC":
        skip("energy_keV", "the panel cannot set an energy besides a CSV or tube spectrum")
    elif "energy_kev" in values and values["energy_kev"] != energy:
        skip("energy_keV", f"the panel's energy is the spectrum's, {values['energy_kev']:g} keV")
    else:
        values["energy_kev"] = energy


def _unknown_keys(spec: dict, known, field: str, skip) -> None:
    for key in spec:
        if key not in known:
            skip(f"{field}.{key}", "the panel has no such setting")


def _object(value, field: str) -> dict:
    if not isinstance(value, dict):
        _fail(f"{field} must be an object, found {value!r}")
    return value


def _spectrum_settings(value, base_dir: Path, skip) -> dict:
    if not isinstance(value, dict) or set(value) == {"energy_keV"}:
        energy = value["energy_keV"] if isinstance(value, dict) else value
        return {"spectrum_source": "MONOCHROMATIC", "energy_kev": _number_setting(energy, "spectrum energy (keV)", positive=True)}
    if "energies_keV" in value or "photons" in value:
        _fail("the panel takes a spectrum as a CSV file, not inline energies and photons; "
              "write them to a CSV file of 'keV, photons' rows")
    binned = value.get("bin_width_keV", 1.0)
    width = {"bin_width_kev": _number_setting(1.0 if binned is None else binned, "spectrum bin width (keV)",
                                              positive=True)}
    if "csv" in value:
        _unknown_keys(value, ("csv", "bin_width_keV", "continuum"), "spectrum", skip)
        path = Path(str(value["csv"])).expanduser()
        path = path if path.is_absolute() else base_dir / path
        lines = value.get("continuum") is False or ("bin_width_keV" in value and value["bin_width_keV"] is None)
        return {"spectrum_source": "CSV", "spectrum_csv": str(path.absolute()), "spectrum_lines": lines,
                **({} if lines else width)}
    if "tube" in value:
        _unknown_keys(value, ("tube", "bin_width_keV"), "spectrum", skip)
        return {"spectrum_source": "TUBE", **_tube_settings(_object(value["tube"], "spectrum.tube"), skip), **width}
    _fail(f"the spectrum must be a number, a CSV file or a tube, found keys {', '.join(map(str, value))}")


def _tube_settings(tube: dict, skip) -> dict:
    _unknown_keys(tube, ("kvp", "anode_angle_deg", "filtration_mm", "target", "cathode_side"), "spectrum.tube", skip)
    if str(tube.get("target", "W")).upper() != "W":
        skip("spectrum.tube.target", "the panel's tube has a tungsten (W) target")
    angle = _number_setting(tube.get("anode_angle_deg", 12.0), "anode angle (degrees)")
    if not 0 < angle < 90:
        _fail(f"anode angle must lie between 0 and 90 degrees, found {angle:g}")
    values = {"tube_kvp": _number_setting(tube.get("kvp"), "tube voltage (kVp)", positive=True), "tube_anode_angle": angle}
    if "cathode_side" in tube:
        values["tube_cathode_side"] = _choice(str(tube["cathode_side"]).upper(), CATHODE_SIDES, "tube cathode side")
    # a metal missing from the file means no filter of it, not the panel's default 2.5 mm Al
    filtration = _object(tube.get("filtration_mm", {}), "spectrum.tube.filtration_mm")
    for name, mm in filtration.items():
        if name in ("Al", "Cu"):
            values[f"tube_filter_{name.lower()}"] = _number_setting(mm, f"{name} filtration (mm)", minimum=0)
        else:
            skip(f"spectrum.tube.filtration_mm.{name}", "the panel filters with Al and Cu only")
    values.setdefault("tube_filter_al", 0.0)
    values.setdefault("tube_filter_cu", 0.0)
    return values


def _detector_settings(value, skip) -> dict:
    spec = _object(value, "detector")
    _unknown_keys(spec, ("kind", "thresholds_keV", "efficiency", "psf_sigma_px", "psf_kernel", "electronic_noise"),
                  "detector", skip)
    if "psf_kernel" in spec:
        skip("detector.psf_kernel", "the panel's blur is a Gaussian (psf_sigma_px) only")
    kinds = {kind: name for name, kind in DETECTOR_KINDS.items()}
    values = {"detector_kind": kinds[_choice(spec.get("kind", "energy_integrating"), tuple(kinds), "detector kind")]}
    if values["detector_kind"] == "PHOTON_COUNTING":
        # repr keeps every digit, so the thresholds parse back to the very same numbers
        values["thresholds_kev"] = ", ".join(repr(t) for t in parse_thresholds(spec.get("thresholds_keV", ())))
    elif "thresholds_keV" in spec:
        skip("detector.thresholds_keV", "thresholds apply to a photon-counting detector only")
    if "efficiency" in spec:
        efficiency = _number_setting(spec["efficiency"], "detector efficiency")
        if not 0 < efficiency <= 1:
            _fail(f"detector efficiency must lie in (0, 1], found {efficiency:g}")
        values["detector_efficiency"] = efficiency
    if "psf_sigma_px" in spec:
        values["psf_sigma"] = _number_setting(spec["psf_sigma_px"], "detector blur (psf sigma, pixels)", minimum=0)
    if "electronic_noise" in spec:
        values["electronic_noise"] = _number_setting(spec["electronic_noise"], "electronic noise", minimum=0)
    return values


def _scatter_settings(value, skip) -> dict:
    spec = _object(value, "scatter")
    _unknown_keys(spec, ("enabled", "cell_px", "grid", "multiple"), "scatter", skip)
    if spec.get("enabled", True) is False:
        return {}
    values = {"use_scatter": True, "scatter_auto_cells": "cell_px" not in spec,
              "scatter_multiple": _flag_setting(spec.get("multiple", True), "scatter.multiple")}
    if "cell_px" in spec:
        values["scatter_cell_px"] = _integer_setting(spec["cell_px"], "scatter cell size (pixels)", 1)
    if "grid" in spec:
        grid = _object(spec["grid"], "scatter.grid")
        _unknown_keys(grid, [field.name for field in GRID_FIELDS], "scatter.grid", skip)
        values.update(use_scatter_grid=True, **_grid_settings(grid, skip))
    return values


def _grid_settings(grid: dict, skip) -> dict:
    """The grid's settings; a strip or interspace material the panel does not offer is ``skip``ped."""
    values = {"grid_ratio": _number_setting(grid.get("ratio"), "grid ratio", positive=True),
              "grid_lines_per_cm": _number_setting(grid.get("lines_per_cm"), "grid lines per cm", positive=True)}
    if "strip_um" not in grid:
        transmission = grid.get("primary_transmission", GEOMETRIC_PRIMARY_TRANSMISSION)
        return {**values, "grid_primary_transmission": _transmission(transmission)}
    strip = _number_setting(grid["strip_um"], "grid strip thickness (um)", positive=True)
    pitch_um = 1e4 / values["grid_lines_per_cm"]
    if strip >= pitch_um:
        _fail(f"grid strip thickness must lie below the pitch, {pitch_um:g} um, found {strip:g}")
    values.update(grid_penetrable=True, grid_strip_um=strip)
    for field, setting, offered in (("strip_material", "grid_strip_material", GRID_STRIP_MATERIALS),
                                    ("interspace_material", "grid_interspace", GRID_INTERSPACES)):
        choice = [name for name, spec in offered.items() if spec == grid.get(field, GRID_FIELDS[field].default)]
        if choice:
            values[setting] = choice[0]
        else:
            skip(f"scatter.grid.{field}", f"the panel offers {', '.join(offered)} only")
    return values


def _transmission(value) -> float:
    transmission = _number_setting(value, "grid primary transmission")
    if not 0 < transmission <= 1:
        _fail(f"grid primary transmission must lie in (0, 1], found {transmission:g}")
    return transmission


def _focal_spot_settings(value, skip) -> dict:
    spec = _object(value, "focal_spot")
    _unknown_keys(spec, ("size_mm", "shape", "samples"), "focal_spot", skip)
    size = spec.get("size_mm", [0.8, 0.8])
    size = [size, size] if isinstance(size, (int, float)) else list(size)  # one number: a square spot
    if len(size) != 2:
        _fail(f"focal spot size must be one size or a pair [u, v] in mm, found {spec.get('size_mm')!r}")
    shapes = {shape: name for name, shape in FOCAL_SPOT_SHAPES.items()}
    return {
        "use_focal_spot": True,
        "focal_spot_size": tuple(_number_setting(mm, "focal spot size (mm)", minimum=0) for mm in size),
        "focal_spot_shape": shapes[_choice(spec.get("shape", "uniform"), tuple(shapes), "focal spot shape")],
        **_focal_spot_samples_settings(spec.get("samples", AUTO_SAMPLES)),
    }


def _focal_spot_samples_settings(samples) -> dict:
    """``"auto"`` (the engine's default) or a count n (n x n source positions)."""
    if samples == AUTO_SAMPLES:
        return {"focal_spot_auto_samples": True}
    return {"focal_spot_auto_samples": False,
            "focal_spot_samples": _integer_setting(samples, "focal spot samples", 1, MAX_FOCAL_SPOT_SAMPLES)}
