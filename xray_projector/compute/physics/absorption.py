"""Absorption and detector model: path lengths -> counts -> line integrals (docs/physics.md).

Per pixel, with ``L_m`` the path length (mm) through material ``m``, ``mu_mb``
its attenuation (1/mm) in energy bin ``b`` and ``f_b`` the spectrum's photon
fraction, the photons reaching the detector are (Lambert-Beer)

    lambda_b = n0 * f_b * exp(-sum_m mu_mb L_m).

Detector channels respond with weights ``R_cb`` per incident photon:
energy-integrating ``R_b = E_b eta_b / E_flat`` (signal in photon
equivalents of the flat field's mean detected energy ``E_flat``, so the flat
field reads ``n0 * sum_b eta_b f_b`` counts), photon-counting ``R_cb = eta_b``
for the bins inside threshold window ``c``. ``eta`` is the quantum efficiency.

The order of operations is fixed: expected counts -> Poisson noise ->
detector blur (point-spread kernel) -> Gaussian electronic noise -> flat-field
normalisation and log: ``line_integral = -ln(counts / flat)``,
``intensity = i0 * counts / flat``.

Noise is drawn from a counter-based generator (Philox4x32-10 keyed by the
seed; counter = (pixel, view, stream/channel, 0)), so every pixel of every
view has its own reproducible draw, independent of how views are batched.
kernels/absorption.cl draws the same numbers on an OpenCL device (compute/opencl/detector.py;
this module does not import OpenCL: its functions take the device half as ``kernels=``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..checks import Field, Fields, FieldSet, finite_number, numeric_array, rows
from ..errors import SceneError
from .converter import CONVERTER_NAMES, ConverterLayer
from .materials import material_from_spec

ENERGY_INTEGRATING = "energy_integrating"
PHOTON_COUNTING = "photon_counting"

# Poisson sampling: inversion below this mean, normal approximation above.
POISSON_INVERSION_MAX = 32.0

STREAM_COUNTS, STREAM_FLAT, STREAM_ELECTRONIC, STREAM_FLAT_ELECTRONIC = 0, 1, 2, 3


# --------------------------------------------------------------------------- detector


@dataclass
class Detector:
    """Detector response.

    kind: ``"energy_integrating"`` or ``"photon_counting"``.
    efficiency: quantum efficiency eta(E): ``None`` (1), a number, rows
        ``[[keV, eta], ...]`` (linear interpolation, clamped at the ends), or a
        callable of an energy array.
    thresholds_keV: photon counting only: window ``c`` counts photons with
        ``thresholds[c] <= E < thresholds[c+1]``, the last window is open above.
        A bin belongs to the window of its representative energy.
    psf_sigma_px: Gaussian point-spread function, standard deviation in pixels.
    psf_kernel: an explicit 2-D kernel (odd sizes), normalised to sum 1; wins
        over ``psf_sigma_px``.
    electronic_noise: standard deviation of additive Gaussian noise, in counts
        (photon equivalents).
    converter: a ``ConverterLayer`` (material and thickness): eta is its absorption and
        the signal the energy it keeps, K-fluorescence escape included (physics/converter.py);
        excludes ``efficiency``.
    """

    kind: str = ENERGY_INTEGRATING
    efficiency: object = None
    thresholds_keV: tuple = ()
    psf_sigma_px: float = 0.0
    psf_kernel: np.ndarray | None = None
    electronic_noise: float = 0.0
    converter: ConverterLayer | None = None

    def __post_init__(self):
        if self.converter is not None and self.efficiency is not None:
            raise SceneError("detector: fields 'material' and 'efficiency' exclude each other (a converter layer's "
                             "efficiency is its absorption); give one")
        if self.kind not in (ENERGY_INTEGRATING, PHOTON_COUNTING):
            raise SceneError(f"detector: field 'kind' must be {ENERGY_INTEGRATING!r} or {PHOTON_COUNTING!r}, found {self.kind!r}")
        thresholds = tuple(float(t) for t in self.thresholds_keV)
        if self.kind == PHOTON_COUNTING:
            if not thresholds:
                raise SceneError("detector: a photon-counting detector needs at least one threshold in 'thresholds_keV'")
            if any(t < 0 or not math.isfinite(t) for t in thresholds) or any(b <= a for a, b in zip(thresholds, thresholds[1:])):
                raise SceneError(f"detector: 'thresholds_keV' must be increasing, non-negative energies, found {list(thresholds)}")
        elif thresholds:
            raise SceneError("detector: 'thresholds_keV' applies to photon-counting detectors only")
        self.thresholds_keV = thresholds
        if not (math.isfinite(self.psf_sigma_px) and self.psf_sigma_px >= 0):
            raise SceneError(f"detector: 'psf_sigma_px' must be a non-negative number, found {self.psf_sigma_px!r}")
        if not (math.isfinite(self.electronic_noise) and self.electronic_noise >= 0):
            raise SceneError(f"detector: 'electronic_noise' must be a non-negative number, found {self.electronic_noise!r}")
        if self.psf_kernel is not None:
            kernel = np.asarray(self.psf_kernel, dtype=np.float64)
            if kernel.ndim != 2 or kernel.shape[0] % 2 == 0 or kernel.shape[1] % 2 == 0:
                raise SceneError(f"detector: 'psf_kernel' must be a 2-D array of odd sizes, found shape {kernel.shape}")
            if not np.all(np.isfinite(kernel)) or kernel.sum() <= 0:
                raise SceneError("detector: 'psf_kernel' must be finite with a positive sum")
            self.psf_kernel = kernel / kernel.sum()
        if isinstance(self.efficiency, (list, tuple)):
            table = np.asarray(self.efficiency, dtype=np.float64)
            if table.ndim != 2 or table.shape[1] != 2 or len(table) == 0:
                raise SceneError("detector: 'efficiency' rows must be [keV, eta] pairs")
            table = table[np.argsort(table[:, 0])]
            if np.any(table[:, 1] < 0) or np.any(table[:, 1] > 1):
                raise SceneError("detector: 'efficiency' values must lie in [0, 1]")
            self.efficiency = table
        elif isinstance(self.efficiency, (int, float)) and not isinstance(self.efficiency, bool):
            if not 0 < self.efficiency <= 1:
                raise SceneError(f"detector: 'efficiency' must lie in (0, 1], found {self.efficiency}")

    @property
    def channels(self) -> int:
        return len(self.thresholds_keV) if self.kind == PHOTON_COUNTING else 1

    def eta(self, energies_keV) -> np.ndarray:
        energies = np.asarray(energies_keV, dtype=np.float64)
        eff = self.efficiency
        if self.converter is not None:
            return self.converter.efficiency(energies)
        if eff is None:
            return np.ones_like(energies)
        if isinstance(eff, np.ndarray):
            return np.interp(energies, eff[:, 0], eff[:, 1])
        if callable(eff):
            values = np.asarray(eff(energies), dtype=np.float64) * np.ones_like(energies)
            if np.any(values < 0) or np.any(values > 1) or not np.all(np.isfinite(values)):
                raise SceneError("detector: the efficiency function must return values in [0, 1]")
            return values
        return np.full(energies.shape, float(eff))

    def response(self, spectrum) -> tuple[np.ndarray, np.ndarray]:
        """(R, Q), each (channels, bins): mean and variance weight per incident photon."""
        energies = spectrum.energies_keV
        if self.kind == ENERGY_INTEGRATING:
            eta, deposit, second = self.deposited_moments(energies)
            detected = float(np.dot(spectrum.fractions, eta))
            if detected <= 0:
                raise SceneError("detector: the efficiency is zero over the whole spectrum")
            e_flat = float(np.dot(spectrum.fractions, deposit)) / detected
            return (deposit / e_flat)[None, :], (second / e_flat**2)[None, :]
        r = self._windows(energies) * self.eta(energies)[None, :]
        if self.converter is not None:  # an escaping K line leaves E - E_line, counted in that window
            probability, lines = self.converter.escape(energies)
            r -= self._windows(energies) * probability.sum(axis=0)[None, :]
            for p, line in zip(probability, lines):
                r += self._windows(energies - line) * p[None, :]
        return r, r.copy()

    def split_keV(self) -> tuple[float, ...]:
        """Energies no spectrum bin may straddle: the photon-counting thresholds and the
        converter's absorption edges (``spectrum.spectrum_from_samples`` splits bins there)."""
        edges = self.converter.material.edges_keV() if self.converter is not None else ()
        return tuple(self.thresholds_keV) + edges

    def deposited_moments(self, energies_keV) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(eta, mean, second moment) of the energy (keV) a photon of each energy leaves: with a
        converter its absorbed energy, else the whole photon energy of every detected photon."""
        energies = np.asarray(energies_keV, dtype=np.float64)
        if self.converter is not None:
            return self.converter.deposited_moments(energies)
        eta = self.eta(energies)
        return eta, energies * eta, energies**2 * eta

    def _windows(self, energies) -> np.ndarray:
        """(channels, bins): 1 where an energy lies in a photon-counting window."""
        edges = list(self.thresholds_keV) + [np.inf]
        return np.stack([(energies >= lo) & (energies < hi) for lo, hi in zip(edges[:-1], edges[1:])]).astype(np.float64)


DETECTOR_FIELDS = FieldSet(
    "detector",
    Field("kind", f"`{ENERGY_INTEGRATING}` or `{PHOTON_COUNTING}`", default=ENERGY_INTEGRATING),
    Field("efficiency", "detection efficiency: a number in (0, 1], or `[[keV, eta], ...]` rows interpolated "
                        "linearly; default 1"),
    Field("thresholds_keV", "photon counting: increasing, non-negative energy thresholds; each starts a window",
          default=[]),
    Field("psf_sigma_px", "detector blur: the standard deviation of a Gaussian, pixels, `>= 0`", default=0.0),
    Field("psf_kernel", "an explicit blur kernel, a 2-D list of odd sizes, normalised to sum 1; wins over "
                        "`psf_sigma_px`"),
    Field("electronic_noise", "standard deviation of additive Gaussian noise, counts, `>= 0`", default=0.0),
    Field("material", f"a converter layer: {' or '.join(f'`{name}`' for name in CONVERTER_NAMES)} (xraylib's NIST "
                      "compounds, 4.51 and 7.44 g/cm³) or a material spec with a composition "
                      "([Materials](#materials)); the signal is the energy the layer absorbs, K-fluorescence "
                      "escape included (docs/physics.md); excludes `efficiency`"),
    Field("thickness_mm", "with `material`: the layer's thickness, mm, positive"),
)


def detector_from_spec(spec, scene: str = "") -> Detector:
    """A ``Detector`` from a scene's ``detector`` object (same field names); ``scene`` names the file."""
    if spec is None:
        return Detector()
    prefix = f"{scene}: " if scene else ""
    fields = Fields(spec, f"{prefix}detector", DETECTOR_FIELDS)
    thresholds = [finite_number(t, fields.label("thresholds_keV")) for t in fields.items("thresholds_keV")]
    kernel = fields.value("psf_kernel")
    values = dict(
        kind=fields.value("kind"),
        efficiency=_efficiency(fields),
        thresholds_keV=tuple(thresholds),
        psf_sigma_px=fields.number("psf_sigma_px", minimum=0),
        psf_kernel=None if kernel is None else numeric_array(kernel, fields.label("psf_kernel"), "a 2-D list of numbers"),
        electronic_noise=fields.number("electronic_noise", minimum=0),
        converter=_converter(fields),
    )
    fields.report_unused()
    try:
        return Detector(**values)
    except SceneError as exc:
        raise SceneError(f"{prefix}{exc}") from None


def _efficiency(fields: Fields):
    value = fields.value("efficiency")
    if value is None or not isinstance(value, list):
        return None if value is None else fields.number("efficiency")
    label = fields.label("efficiency")
    # a list, as Detector sorts and range-checks the rows of a list
    return rows(numeric_array(value, label, "[keV, eta] rows"), label, np.float64, 2).tolist()


def _converter(fields: Fields) -> ConverterLayer | None:
    spec = fields.value("material")
    thickness = fields.number("thickness_mm", positive=True, unit="mm")
    if spec is None:
        if thickness is not None:
            raise SceneError(f"{fields.label('thickness_mm')} needs a 'material' (the converter layer's)")
        return None
    if thickness is None:
        raise SceneError(f"{fields.label('material')} needs the layer's 'thickness_mm'")
    if isinstance(spec, str):
        spec = {"database": CONVERTER_NAMES.get(spec, spec)}
    material = material_from_spec("converter", spec, fields.label("material"))
    try:
        return ConverterLayer(material, thickness)
    except SceneError as exc:
        raise SceneError(f"{fields.where}: {str(exc).removeprefix('detector: ')}") from None


def layer_efficiency(material, thickness_mm: float):
    """eta(E) = 1 - exp(-mu(E) t) of a converter layer (e.g. CsI), a callable for ``Detector``."""
    if not (thickness_mm > 0):
        raise SceneError(f"detector: converter thickness must be positive (mm), found {thickness_mm!r}")
    return lambda energies: 1.0 - np.exp(-material.mu(energies) * thickness_mm)


# --------------------------------------------------------------------------- Lambert-Beer


def _check_inputs(path_lengths, attenuation, spectrum):
    lengths = np.asarray(path_lengths)
    if lengths.ndim == 2:
        lengths = lengths[None]
    if lengths.ndim != 3:
        raise SceneError(f"path lengths must have shape (materials, H, W), found {lengths.shape}")
    mu = np.asarray(attenuation, dtype=np.float64)
    if mu.ndim == 1:
        mu = mu[:, None]
    if mu.shape != (lengths.shape[0], spectrum.bins):
        raise SceneError(
            f"attenuation table has shape {mu.shape}, expected (materials, energy bins) = ({lengths.shape[0]}, {spectrum.bins})"
        )
    return lengths, mu


def bin_transmission(path_lengths, attenuation) -> np.ndarray:
    """exp(-sum_m mu_mb L_m): transmission per energy bin, (bins, H, W) float64."""
    lengths = np.asarray(path_lengths, dtype=np.float64)
    mu = np.asarray(attenuation, dtype=np.float64)
    return np.exp(-np.tensordot(mu, lengths, axes=(0, 0)))


def expected_signal(path_lengths, attenuation, spectrum, detector=None, n0=1.0, spectral_weights=None):
    """(mean, variance) of every channel, each (channels, H, W) float64, before noise and blur.

    ``spectral_weights``: (bins, H, W)-broadcastable factors on each bin's photons per pixel, for
    a beam whose spectrum changes across the detector (the heel effect, ``Readout``)."""
    detector = detector or Detector()
    lengths, mu = _check_inputs(path_lengths, attenuation, spectrum)
    r, q = detector.response(spectrum)
    fractions = spectrum.fractions if spectral_weights is None else _weighted_fractions(spectrum, spectral_weights)
    shape = lengths.shape[1:]
    mean = np.zeros((detector.channels, *shape))
    var = np.zeros((detector.channels, *shape))
    lengths64 = lengths.astype(np.float64, copy=False)
    for b in range(spectrum.bins):
        if not np.any(fractions[b]) or not np.any(r[:, b]):
            continue
        line = np.tensordot(mu[:, b], lengths64, axes=(0, 0)) if mu.shape[0] else np.zeros(shape)
        photons = fractions[b] * np.exp(-line)
        for c in range(detector.channels):
            if r[c, b]:
                mean[c] += r[c, b] * photons
                var[c] += q[c, b] * photons
    n0 = np.asarray(n0, dtype=np.float64)
    return mean * n0, var * n0


def signal_per_photon(path_lengths, attenuation, spectrum, detector=None, kernels=None, spectral_weights=None):
    """``expected_signal`` with ``n0 = 1``: with ``kernels`` (see ``absorb``) on their OpenCL device,
    or numpy without (always with ``spectral_weights``: the device's energy loop takes one spectrum)."""
    if kernels is None or spectral_weights is not None:
        return expected_signal(path_lengths, attenuation, spectrum, detector, spectral_weights=spectral_weights)
    return kernels.expected_signal(path_lengths, attenuation, spectrum, detector)


def _weighted_fractions(spectrum, spectral_weights) -> np.ndarray:
    """(bins, ...) photon fractions per pixel: the spectrum's times the weights."""
    weights = np.asarray(spectral_weights, dtype=np.float64)
    if weights.shape[0] != spectrum.bins:
        raise SceneError(f"spectral weights have {weights.shape[0]} bins, the spectrum {spectrum.bins}")
    return spectrum.fractions.reshape((-1,) + (1,) * (weights.ndim - 1)) * weights


def flat_signal(spectrum, detector=None, spectral_weights=None) -> np.ndarray:
    """Expected flat-field counts per incident photon, one per channel: (channels,), or with
    ``spectral_weights`` of shape (bins, ...) one per pixel, (channels, ...)."""
    detector = detector or Detector()
    r, _ = detector.response(spectrum)
    if spectral_weights is None:
        return r @ spectrum.fractions
    return np.tensordot(r, _weighted_fractions(spectrum, spectral_weights), axes=(1, 0))


@dataclass(frozen=True)
class Readout:
    """How a view's signal is read into images, the same for every view of a scan.

    detector: the ``Detector`` (``None``: an ideal energy-integrating one).
    n0: photons per pixel of the unattenuated beam (number or (H, W) array),
        summed over the spectrum, before the detector efficiency. ``None``:
        noise-free, no electronic noise, counts relative to ``n0 = 1``.
    seed: key of the noise generator (the view is its counter).
    i0: the unattenuated ``intensity``.
    flat_frames: ``None``: normalise by the noise-free flat field; ``k``: by the
        mean of ``k`` simulated noisy flat frames.
    min_counts: with noise, counts below this (in photon equivalents) are
        raised to it before the log, so no pixel gives an infinite line integral.
    spectral_weights: ``None``, or (bins, H or 1, W or 1) factors on each bin's
        photons per pixel relative to the spectrum's (a beam whose spectrum
        changes across the detector: the heel effect); the flat field has them too.
    """

    detector: Detector | None = None
    n0: object = None
    seed: int = 0
    i0: float = 1.0
    flat_frames: int | None = None
    min_counts: float = 0.5
    spectral_weights: np.ndarray | None = None

    def __post_init__(self):
        if self.detector is None:
            object.__setattr__(self, "detector", Detector())


def absorb(path_lengths, attenuation, spectrum, readout: Readout | None = None, view: int = 0, kernels=None) -> dict:
    """Detector images of one view from its path lengths.

    path_lengths: (materials, H, W) mm, rows in the order of ``attenuation``.
    attenuation: (materials, bins) 1/mm at ``spectrum.energies_keV``
        (``compute.physics.materials.attenuation_table``).
    readout: detector, photons, noise seed, flat field (``Readout``; ``None``: ``Readout()``).
    view: the counter of the noise generator.
    kernels: ``compute.opencl.detector.DetectorKernels(queue)``: compute the
        expected signal and draw the noise on that queue's OpenCL device
        (kernels/absorption.cl: the same sums and Poisson draws; exp and the
        normals agree to about 1e-15); ``None``: numpy. Any object with
        ``expected_signal``, ``compound_poisson`` and ``normal`` methods of
        this module's signatures will do.

    Returns float64 arrays, (H, W) for an energy-integrating detector and
    (channels, H, W) for a photon-counting one: ``line_integral``,
    ``intensity``, ``counts`` (after noise and blur), ``expected_counts``
    (noise-free, blurred) and ``flat``.
    """
    readout = readout or Readout()
    mean, var = signal_per_photon(path_lengths, attenuation, spectrum, readout.detector, kernels,
                                  readout.spectral_weights)
    return detect(mean, var, spectrum, readout, view, kernels)


def detect(mean, var, spectrum, readout: Readout | None = None, view: int = 0, kernels=None) -> dict:
    """``absorb`` from the expected signal per incident photon: ``(mean, var)``,
    each (channels, H, W), as ``expected_signal`` gives them with ``n0 = 1``.

    Callers that average several rays per pixel (sub-pixel rays, focal spot
    samples) average these first: noise and blur act on whole pixels.
    """
    readout = readout or Readout()
    detector, n0, seed = readout.detector, readout.n0, readout.seed
    noisy = n0 is not None
    if kernels is None:
        draw_poisson, draw_normal = compound_poisson, normal
    else:
        draw_poisson, draw_normal = kernels.compound_poisson, kernels.normal
    shape = mean.shape[1:]
    n0_map = np.broadcast_to(np.asarray(1.0 if n0 is None else n0, dtype=np.float64), shape)
    if noisy and (np.any(n0_map < 0) or not np.all(np.isfinite(n0_map))):
        raise SceneError(f"n0 (photons per pixel) must be finite and non-negative, found {n0!r}")
    mean, var = mean * n0_map[None], var * n0_map[None]
    flat_mean = _per_pixel(flat_signal(spectrum, detector, readout.spectral_weights), shape) * n0_map[None]
    expected = blur(mean, detector)
    if noisy:
        counts = draw_poisson(mean, var, seed, view, STREAM_COUNTS)
        counts = blur(counts, detector)
        if detector.electronic_noise > 0:
            counts = counts + detector.electronic_noise * draw_normal(shape, detector.channels, seed, view, STREAM_ELECTRONIC)
    else:
        counts = expected
    if noisy and readout.flat_frames:
        k = int(readout.flat_frames)
        fractions = spectrum.fractions if readout.spectral_weights is None else _weighted_fractions(
            spectrum, readout.spectral_weights)
        flat_var = _per_pixel(np.tensordot(detector.response(spectrum)[1], fractions, axes=(1, 0)), shape) * n0_map[None]
        flat = draw_poisson(flat_mean * k, flat_var * k, seed, view, STREAM_FLAT) / k
        flat = blur(flat, detector)
        if detector.electronic_noise > 0:
            flat = flat + detector.electronic_noise / math.sqrt(k) * draw_normal(shape, detector.channels, seed, view, STREAM_FLAT_ELECTRONIC)
    else:
        flat = blur(flat_mean, detector)
    floor = readout.min_counts if noisy else 1e-300
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.maximum(counts, floor) / np.maximum(flat, floor)
    out = {
        "line_integral": -np.log(ratio),
        "intensity": readout.i0 * counts / np.where(flat > 0, flat, np.inf),
        "counts": counts,
        "expected_counts": expected,
        "flat": flat,
    }
    if detector.kind == ENERGY_INTEGRATING:
        out = {k: v[0] for k, v in out.items()}
    return out


def _per_pixel(per_channel: np.ndarray, shape) -> np.ndarray:
    """(channels,) or (channels, ...) broadcast to (channels, H, W)."""
    values = per_channel.reshape(per_channel.shape + (1,) * (3 - per_channel.ndim))
    return np.broadcast_to(values, (per_channel.shape[0], *shape))


def stack_path_lengths(outputs: dict, names) -> np.ndarray:
    """(views, materials, H, W) from ``render``'s ``path_length.<material>`` arrays, in ``names`` order."""
    missing = [n for n in names if f"path_length.{n}" not in outputs]
    if missing:
        raise SceneError(f"path lengths missing for material(s) {', '.join(map(repr, missing))}")
    return np.stack([np.asarray(outputs[f"path_length.{n}"]) for n in names], axis=1)


def absorb_views(path_lengths, attenuation, spectrum, readout: Readout | None = None, first_view: int = 0,
                 kernels=None) -> dict:
    """``absorb`` for a stack (views, materials, H, W); view ``k`` uses counter ``first_view + k``."""
    stack = np.asarray(path_lengths)
    if stack.ndim != 4:
        raise SceneError(f"path lengths must have shape (views, materials, H, W), found {stack.shape}")
    results = [absorb(stack[k], attenuation, spectrum, readout, first_view + k, kernels) for k in range(len(stack))]
    return {key: np.stack([r[key] for r in results]) for key in results[0]}


def effective_mu(material, spectrum, detector=None, thickness_mm: float = 200.0) -> float:
    """mu (1/mm) a polychromatic measurement assigns to ``thickness_mm`` of ``material``:
    -ln(signal/flat) / thickness, noise-free. Equals mu(E) for one energy bin."""
    mu = np.atleast_2d(material.mu(spectrum.energies_keV))
    lengths = np.full((1, 1, 1), float(thickness_mm))
    mean, _ = expected_signal(lengths, mu, spectrum, detector or Detector())
    flat = flat_signal(spectrum, detector or Detector())
    return float(-np.log(mean[0, 0, 0] / flat[0]) / thickness_mm)


# --------------------------------------------------------------------------- blur


def _gaussian_kernel(sigma: float) -> np.ndarray:
    radius = max(1, int(math.ceil(3.5 * sigma)))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def _convolve_axis(image: np.ndarray, kernel: np.ndarray, axis: int) -> np.ndarray:
    radius = len(kernel) // 2
    pad = [(0, 0)] * image.ndim
    pad[axis] = (radius, radius)
    padded = np.pad(image, pad, mode="edge")
    out = np.zeros_like(image, dtype=np.float64)
    n = image.shape[axis]
    for t, weight in enumerate(kernel):
        out += weight * np.take(padded, np.arange(t, t + n), axis=axis)
    return out


def blur(image: np.ndarray, detector: Detector) -> np.ndarray:
    """The detector's point-spread function applied over the last two axes (edge padding)."""
    if detector.psf_kernel is not None:
        kernel = detector.psf_kernel
        ry, rx = kernel.shape[0] // 2, kernel.shape[1] // 2
        pad = [(0, 0)] * (image.ndim - 2) + [(ry, ry), (rx, rx)]
        padded = np.pad(image, pad, mode="edge")
        h, w = image.shape[-2:]
        out = np.zeros(image.shape, dtype=np.float64)
        for dy in range(kernel.shape[0]):
            for dx in range(kernel.shape[1]):
                if kernel[dy, dx]:
                    out += kernel[dy, dx] * padded[..., dy:dy + h, dx:dx + w]
        return out
    if detector.psf_sigma_px > 0:
        k = _gaussian_kernel(detector.psf_sigma_px)
        return _convolve_axis(_convolve_axis(image, k, image.ndim - 1), k, image.ndim - 2)
    return np.asarray(image, dtype=np.float64)


# --------------------------------------------------------------------------- counter-based noise

_M0, _M1 = np.uint64(0xD2511F53), np.uint64(0xCD9E8D57)
_W0, _W1 = np.uint64(0x9E3779B9), np.uint64(0xBB67AE85)
_MASK = np.uint64(0xFFFFFFFF)
_S32 = np.uint64(32)


def philox4x32(counter, key, rounds: int = 10):
    """Philox4x32 (Salmon et al., SC'11) on arrays: counter = 4 arrays, key = 2 words (uint32 values)."""
    c0, c1, c2, c3 = (np.asarray(c, dtype=np.uint64) & _MASK for c in counter)
    c0, c1, c2, c3 = np.broadcast_arrays(c0, c1, c2, c3)
    k0, k1 = np.uint64(int(key[0]) & 0xFFFFFFFF), np.uint64(int(key[1]) & 0xFFFFFFFF)
    for r in range(rounds):
        if r:
            k0 = (k0 + _W0) & _MASK
            k1 = (k1 + _W1) & _MASK
        p0 = _M0 * c0
        p1 = _M1 * c2
        c0, c1, c2, c3 = ((p1 >> _S32) ^ c1 ^ k0), (p1 & _MASK), ((p0 >> _S32) ^ c3 ^ k1), (p0 & _MASK)
    return c0, c1, c2, c3


def _key(seed: int) -> tuple[int, int]:
    seed = int(seed)
    if seed < 0:
        raise SceneError(f"the noise seed must be a non-negative integer, found {seed}")
    return seed & 0xFFFFFFFF, (seed >> 32) & 0xFFFFFFFF


def uniforms(shape, channels: int, seed: int, view: int, stream: int):
    """Two independent uniforms in (0, 1) per (channel, pixel): arrays of shape (channels, *shape)."""
    n = int(np.prod(shape))
    pixel = np.arange(n, dtype=np.uint64)[None, :]
    channel = np.arange(channels, dtype=np.uint64)[:, None]
    word2 = (np.uint64(stream) << np.uint64(16)) | channel
    x0, x1, x2, x3 = philox4x32((pixel, np.uint64(view), word2, np.uint64(0)), _key(seed))
    scale = 1.0 / 9007199254740992.0  # 2**-53
    u1 = (((x0 >> np.uint64(5)) * np.uint64(67108864) + (x1 >> np.uint64(6))).astype(np.float64) + 0.5) * scale
    u2 = (((x2 >> np.uint64(5)) * np.uint64(67108864) + (x3 >> np.uint64(6))).astype(np.float64) + 0.5) * scale
    return u1.reshape(channels, *shape), u2.reshape(channels, *shape)


def normal(shape, channels: int, seed: int, view: int, stream: int) -> np.ndarray:
    """Standard normal draws (Box-Muller), (channels, *shape)."""
    u1, u2 = uniforms(shape, channels, seed, view, stream)
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


def poisson_from_uniforms(lam, u1, u2, threshold: float = POISSON_INVERSION_MAX) -> np.ndarray:
    """Poisson draws of mean ``lam`` from two uniforms each.

    Below ``threshold``: inversion of the CDF with ``u1`` (exact). Above: a
    normal approximation with continuity correction and the Cornish-Fisher
    skewness term, ``floor(lam + sqrt(lam) z + (z^2 - 1)/6 + 1/2)``, z from
    Box-Muller of (u1, u2).
    """
    lam = np.asarray(lam, dtype=np.float64)
    out = np.zeros(lam.shape)
    small = (lam > 0) & (lam < threshold)
    if np.any(small):
        ls, us = lam[small], u1[small]
        p = np.exp(-ls)
        cdf = p.copy()
        k = np.zeros(ls.shape)
        active = np.nonzero(us > cdf)[0]
        while active.size:
            k[active] += 1.0
            p[active] *= ls[active] / k[active]
            cdf[active] += p[active]
            # stop where the CDF no longer grows (u within rounding of 1)
            keep = (us[active] > cdf[active]) & (p[active] > 1e-300) & (k[active] < ls[active] + 60.0)
            active = active[keep]
        out[small] = k
    large = lam >= threshold
    if np.any(large):
        ll = lam[large]
        z = np.sqrt(-2.0 * np.log(u1[large])) * np.cos(2.0 * np.pi * u2[large])
        out[large] = np.maximum(np.floor(ll + np.sqrt(ll) * z + (z * z - 1.0) / 6.0 + 0.5), 0.0)
    return out


def poisson(lam, seed: int, view: int, stream: int = STREAM_COUNTS) -> np.ndarray:
    """Reproducible Poisson draws for an array ``lam`` of shape (channels, H, W)."""
    lam = np.asarray(lam, dtype=np.float64)
    u1, u2 = uniforms(lam.shape[1:], lam.shape[0], seed, view, stream)
    return poisson_from_uniforms(lam, u1, u2)


def compound_poisson(mean, var, seed: int, view: int, stream: int) -> np.ndarray:
    """Noisy signal with the given mean and variance: ``s * Poisson(mean / s)``, ``s = var / mean``.

    Exact for photon counting (s = 1) and for one energy bin; for an
    energy-integrating detector it matches the first two moments of the
    compound Poisson sum over energy bins.
    """
    mean = np.asarray(mean, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(mean > 0, np.asarray(var, dtype=np.float64) / mean, 1.0)
    scale = np.where(scale > 0, scale, 1.0)
    return scale * poisson(mean / scale, seed, view, stream)
