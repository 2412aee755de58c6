"""A detector's converter layer: the energy a photon leaves in it, K-fluorescence escape included.

A photon of energy E falls normally on a slab of thickness ``t`` of total attenuation
``mu(E)`` and interacts at depth ``x`` with density ``mu exp(-mu x)``, so ``eta = 1 - exp(-mu t)``.
Every interaction deposits E, except that a photoelectric absorption in the K shell of an
element (``xraylib.CS_Photo_Partial``) is followed, with the fluorescence yield
``omega_K``, by a K line ``l`` (``RadRate``, ``LineEnergy``) emitted isotropically; it leaves
the slab through either face uncollided with probability

    P(x) = 1/2 int_0^1 [exp(-mu_l x / c) + exp(-mu_l (t - x) / c)] dc,

``mu_l`` the layer's attenuation at the line, and then takes ``E_l`` with it. The depth
integral of ``mu exp(-mu x) P(x)`` over ``[0, t]`` is closed-form for each direction cosine ``c``
(``escape_integral``); the integral over ``c`` is a Gauss-Legendre sum. Not modelled: Compton
and Rayleigh photons leaving the layer (their whole energy counts), fluorescence after
L-shell vacancies (below 8 keV here, nearly all reabsorbed) and of light elements
(``MIN_K_EDGE_KEV``), a reabsorbed line's own
fluorescence, oblique incidence, the optical stage (light spread, Swank noise of the light
yield) and electron escape (docs/physics.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ..errors import SceneError
from .materials import MaterialSpec, _xraylib, mean_transmission

# Shorthands for the usual scintillators: their NIST compound names in xraylib (density 4.51 and 7.44 g/cm^3)
CONVERTER_NAMES = {"CsI": "Cesium Iodide", "Gd2O2S": "Gadolinium Oxysulfide"}
# every single K transition xraylib knows (KL1 ... KP5); the grouped macros (KA_LINE, ...) would count twice
K_TRANSITIONS = tuple(f"K{shell}{sub}_LINE" for shell, subs in (("L", 3), ("M", 5), ("N", 7), ("O", 7), ("P", 5))
                      for sub in range(1, subs + 1))
# Elements whose K edge lies below this emit K lines (O 0.5, S 2.3 keV in Gd2O2S) that the layer absorbs
# within micrometres; their lines are left out (xraylib's K-shell cross sections of light elements also end
# below 150 keV).
MIN_K_EDGE_KEV = 5.0
DIRECTION_NODES = 64  # Gauss-Legendre nodes over the direction cosine: the integrand is smooth there


@dataclass(frozen=True)
class KLine:
    element: int
    energy_keV: float
    yield_per_k_vacancy: float  # omega_K times the line's radiative rate


@dataclass(frozen=True)
class ConverterLayer:
    """A converter slab of ``material`` (a composition ``MaterialSpec``), ``thickness_mm`` thick."""

    material: MaterialSpec
    thickness_mm: float
    lines: tuple = field(default=(), compare=False)
    # escape probabilities by energy grid: Detector.response asks for the same bins once per view
    _escapes: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self):
        if self.material.kind != "composition":
            raise SceneError(f"detector: field 'material' needs a composition (elements), not a {self.material.kind}")
        if not (self.thickness_mm > 0 and np.isfinite(self.thickness_mm)):
            raise SceneError(f"detector: field 'thickness_mm' must be a positive number of mm, found {self.thickness_mm!r}")
        object.__setattr__(self, "lines", k_lines(self.material.elements))

    def efficiency(self, energies_keV) -> np.ndarray:
        """eta(E) = 1 - exp(-mu t): the fraction of incident photons that interact."""
        return -np.expm1(-self.material.mu(energies_keV) * self.thickness_mm)

    def escape(self, energies_keV) -> tuple[np.ndarray, np.ndarray]:
        """(lines, energies) arrays: per incident photon of each energy, the probability that
        each K line escapes, and the lines' energies (keV)."""
        energies = np.atleast_1d(np.asarray(energies_keV, dtype=np.float64))
        key = energies.tobytes()
        if key not in self._escapes:
            self._escapes[key] = self._escape(energies)
        probability, line_energies = self._escapes[key]
        return probability.copy(), line_energies.copy()

    def _escape(self, energies: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mu = self.material.mu(energies)
        line_energies = np.array([line.energy_keV for line in self.lines])
        probability = np.zeros((len(self.lines), energies.size))
        if not self.lines:
            return probability, line_energies
        k_share = self._k_photo_share(energies, mu)
        mu_lines = self.material.mu(line_energies)
        for i, line in enumerate(self.lines):
            share = k_share[line.element] * line.yield_per_k_vacancy
            probability[i] = share * escape_integral(mu, mu_lines[i], self.thickness_mm)
        return probability, line_energies

    def deposited_moments(self, energies_keV) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(eta, mean, second moment) of the energy (keV) left in the layer per incident photon."""
        energies = np.asarray(energies_keV, dtype=np.float64)
        eta = self.efficiency(energies)
        probability, lines = self.escape(energies)
        lost = probability * lines[:, None]
        mean = energies * eta - lost.sum(axis=0)
        second = energies**2 * eta - (probability * (energies[None, :]**2 - (energies[None, :] - lines[:, None])**2)).sum(axis=0)
        return eta, mean, second

    def _k_photo_share(self, energies, mu) -> dict:
        """Per element: the probability that an interaction is a K-shell photoabsorption in it."""
        xrl = _xraylib()
        share = {}
        for z, w in zip(self.material.elements, self.material.mass_fractions):
            if not any(line.element == z for line in self.lines):
                continue
            edge = xrl.EdgeEnergy(z, xrl.K_SHELL)
            partial = np.array([xrl.CS_Photo_Partial(z, xrl.K_SHELL, float(e)) if e > edge else 0.0 for e in energies])
            share[z] = self.material.density * w * partial / 10.0 / mu
        return share


def escape_integral(mu, mu_line, thickness_mm) -> np.ndarray:
    """int_0^t mu exp(-mu x) P(x) dx for the slab escape probability P of the module docstring.

    For one direction cosine ``c`` and ``b = mu_line / c``, the front face gives
    ``mu (1 - exp(-(mu + b) t)) / (mu + b) = mu t g((mu + b) t)`` and the back face
    ``mu (exp(-mu t) - exp(-b t)) / (b - mu) = mu t exp(-min(mu, b) t) g(|b - mu| t)``,
    ``g(a) = (1 - exp(-a)) / a`` (``materials.mean_transmission``), finite where ``b = mu``."""
    mu = np.asarray(mu, dtype=np.float64)[..., None]
    c, weights = _direction_rule()
    b = mu_line / c
    t = thickness_mm
    front = mu * t * mean_transmission((mu + b) * t)
    back = mu * t * np.exp(-np.minimum(mu, b) * t) * mean_transmission(np.abs(b - mu) * t)
    return 0.5 * ((front + back) @ weights)


@lru_cache(maxsize=1)
def _direction_rule() -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(DIRECTION_NODES)
    return 0.5 * (x + 1.0), 0.5 * w


@lru_cache(maxsize=16)
def k_lines(elements: tuple) -> tuple:
    """The K lines of the elements whose K edge reaches ``MIN_K_EDGE_KEV``."""
    xrl = _xraylib()
    lines = []
    for z in elements:
        if xrl.EdgeEnergy(z, xrl.K_SHELL) < MIN_K_EDGE_KEV:
            continue
        omega = xrl.FluorYield(z, xrl.K_SHELL)
        for name in K_TRANSITIONS:
            try:
                rate, energy = xrl.RadRate(z, getattr(xrl, name)), xrl.LineEnergy(z, getattr(xrl, name))
            except ValueError:
                continue  # a transition that this element does not have
            if rate > 0 and energy > 0:
                lines.append(KLine(int(z), float(energy), float(omega * rate)))
    return tuple(lines)
