"""X-ray material presets: a tissue of the engine's material database and a density.

A preset is not a number: it becomes a scene-file material ``{"database": ..., "density": ...}``
(docs/scene-format.md, materials) that the engine evaluates with its material model
(``compute.physics.materials``: xraylib, ICRU-44 tissues in data/icru44_tissues.json) at the
scene's energy or over its spectrum, so the energy and spectrum change the attenuation. A custom
material stays a fixed μ in 1/mm. ``mu_at`` gives a material's μ at one energy for the panels.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

from ..compute.errors import SceneError


@dataclass(frozen=True)
class Preset:
    identifier: str  # enum identifier in Blender
    label: str
    database: str  # a name of the engine's material database
    density: float  # g/cm^3
    description: str

    def spec(self, density: float | None = None) -> dict:
        """The scene-file material at the preset's density or at ``density``."""
        return {"database": self.database, "density": float(self.density if density is None else density)}


PRESETS: tuple[Preset, ...] = (
    Preset("SOFT_TISSUE", "Soft Tissue", "soft_tissue", 1.0, "ICRU-44 soft tissue at 1.0 g/cm³ (water-like)"),
    Preset("WATER", "Water", "water", 1.0, "Liquid water, 1.0 g/cm³"),
    Preset("BLOOD", "Blood", "blood", 1.06, "ICRU-44 whole blood, 1.06 g/cm³"),
    Preset("HEART", "Heart Tissue", "water", 1.05, "Myocardium as water at 1.05 g/cm³ (as in the paper)"),
    Preset("ADIPOSE", "Adipose Tissue", "adipose", 0.95, "ICRU-44 adipose tissue (fat), 0.95 g/cm³"),
    Preset("BONE", "Cortical Bone", "cortical_bone", 1.92, "ICRU-44 cortical bone, 1.92 g/cm³"),
    Preset("CONTRAST", "Contrast (Dense Water)", "water", 4.0, "Contrast agent as water at 4.0 g/cm³ (as in the paper)"),
)
PRESET_BY_ID = {p.identifier: p for p in PRESETS}
CUSTOM = "CUSTOM"
DEFAULT = "SOFT_TISSUE"


def enum_items() -> list[tuple[str, str, str]]:
    items = [(p.identifier, p.label, f"{p.description}; μ follows the scene's energy") for p in PRESETS]
    items.append((CUSTOM, "Custom", "Give the linear attenuation μ (1/mm) directly, the same at every energy"))
    return items


def safe_name(text: str) -> str:
    """A material name usable in file and EXR channel names (letters, digits, _ and -)."""
    cleaned = re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_")
    return cleaned or "material"


def resolve(material: str, custom_mu: float, use_density: bool, density: float, owner_name: str,
            custom_name: str = "") -> tuple[str, dict]:
    """Scene-file material name and spec of one material setting (``owner_name``: the object or material)."""
    if material == CUSTOM:
        name = safe_name(custom_name) if custom_name.strip() else f"custom_{safe_name(owner_name)}"
        return name, {"mu": float(custom_mu)}
    preset = PRESET_BY_ID.get(material)
    if preset is None:
        raise KeyError(material)
    name = preset.identifier.lower()
    if use_density and abs(density - preset.density) > 1e-12:
        tag = f"{density:.6g}".replace(".", "p").replace("-", "m")
        return f"{name}_rho{tag}", preset.spec(float(density))
    return name, preset.spec()


def preset_of(spec: dict) -> tuple[str, float | None] | None:
    """The preset identifier and density override (None: the preset's own) of a scene-file spec, or None.

    The reverse of ``resolve`` for imports: the first preset with the spec's database; its density
    when the spec has the preset's or none.
    """
    if set(spec) - {"database", "density"} or "database" not in spec:
        return None
    density = spec.get("density")
    same_database = [p for p in PRESETS if p.database == spec["database"]]
    for preset in same_database:
        if density is None or abs(float(density) - preset.density) <= 1e-12:
            return preset.identifier, None
    return (same_database[0].identifier, float(density)) if same_database else None


def mu_at(spec: dict, energy_kev: float) -> float:
    """μ in 1/mm of a scene-file material spec at ``energy_kev`` (the engine's material model)."""
    return _mu_at(tuple(sorted(spec.items())), float(energy_kev))


@lru_cache(maxsize=256)
def _mu_at(items: tuple, energy_kev: float) -> float:
    from ..compute.physics.materials import material_from_spec

    return float(material_from_spec("preset", dict(items)).mu([energy_kev])[0])


def describe(spec: dict, energy_kev: float) -> str:
    """'μ = 0.02036 /mm at 70 keV', or why it cannot be computed (xraylib missing), for the panels."""
    try:
        return f"μ = {mu_at(spec, energy_kev):.5f} /mm at {energy_kev:g} keV"
    except SceneError as exc:
        return str(exc)
