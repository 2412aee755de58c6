"""X-ray material presets: mass attenuation at 70 keV and density.

Values are monochromatic at 70 keV, total attenuation with coherent
scattering (NIST-derived; see the physics notes in docs/blender.md). The
linear attenuation the engine uses is ``mu = mu_rho * density / 10`` in 1/mm
(cm^2/g times g/cm^3 gives 1/cm).
"""

from __future__ import annotations

import re
from dataclasses import dataclass


@dataclass(frozen=True)
class Preset:
    identifier: str  # enum identifier in Blender
    label: str
    mu_rho: float  # cm^2/g at 70 keV
    density: float  # g/cm^3
    description: str

    @property
    def mu(self) -> float:
        """Linear attenuation in 1/mm at the preset's density."""
        return mu_from(self.mu_rho, self.density)


def mu_from(mu_rho: float, density: float) -> float:
    """Linear attenuation in 1/mm from cm^2/g and g/cm^3."""
    return mu_rho * density / 10.0


PRESETS: tuple[Preset, ...] = (
    Preset("SOFT_TISSUE", "Soft Tissue", 0.1916, 1.0, "ICRU-44 soft tissue, water-like at 1.0 g/cm³"),
    Preset("WATER", "Water", 0.1929, 1.0, "Liquid water, 1.0 g/cm³"),
    Preset("BLOOD", "Blood", 0.1921, 1.06, "Whole blood, 1.06 g/cm³"),
    Preset("HEART", "Heart Tissue", 0.1929, 1.05, "Myocardium as water-like material at 1.05 g/cm³ (as in the paper)"),
    Preset("ADIPOSE", "Adipose Tissue", 0.1875, 0.95, "Fat, 0.95 g/cm³"),
    Preset("BONE", "Cortical Bone", 0.2570, 1.92, "Cortical bone, 1.92 g/cm³"),
    Preset("CONTRAST", "Contrast (Dense Water)", 0.1929, 4.0, "Contrast agent as dense water at 4.0 g/cm³ (as in the paper)"),
)
PRESET_BY_ID = {p.identifier: p for p in PRESETS}
CUSTOM = "CUSTOM"
DEFAULT = "SOFT_TISSUE"


def enum_items() -> list[tuple[str, str, str]]:
    items = [
        (p.identifier, p.label, f"{p.description}: μ = {p.mu:.5f} /mm at 70 keV") for p in PRESETS
    ]
    items.append((CUSTOM, "Custom", "Give the linear attenuation μ (1/mm) directly"))
    return items


def safe_name(text: str) -> str:
    """A material name usable in file and EXR channel names (letters, digits, _ and -)."""
    cleaned = re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_")
    return cleaned or "material"


def resolve(material: str, custom_mu: float, use_density: bool, density: float, object_name: str,
            custom_name: str = "") -> tuple[str, float]:
    """Scene-file material name and mu (1/mm) of one object's settings."""
    if material == CUSTOM:
        name = safe_name(custom_name) if custom_name.strip() else f"custom_{safe_name(object_name)}"
        return name, float(custom_mu)
    preset = PRESET_BY_ID.get(material)
    if preset is None:
        raise KeyError(material)
    name = preset.identifier.lower()
    if use_density and abs(density - preset.density) > 1e-12:
        tag = f"{density:.6g}".replace(".", "p").replace("-", "m")
        return f"{name}_rho{tag}", mu_from(preset.mu_rho, float(density))
    return name, preset.mu
