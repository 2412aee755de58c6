"""A photon-transport Monte Carlo in numpy, the scatter reference of issue 18 (a test reference:
not part of the package, nothing in the engine uses it).

Photons leave a point source towards uniformly chosen points of a flat detector (each weighted
by the solid angle it stands for, so the weights are an isotropic source's), cross a water
cylinder and reach the detector plane. Inside the water, interactions follow xraylib's cross
sections per element (mass fractions from xraylib's formula parser): photoelectric absorption
ends the photon; Compton scattering samples the Klein-Nishina distribution times the
incoherent scattering function S(q, Z) / Z by rejection, the scattered energy from the Compton
formula; Rayleigh scattering samples Thomson's (1 + cos^2) times the squared form factor
F(q, Z)^2 / Z^2, the energy unchanged. Binding effects beyond S and F (Doppler broadening),
fluorescence after photoelectric absorption (below 1 keV in water) and polarisation are left
out. Every photon that reaches the detector plane adds its energy times its weight to its
pixel, in a primary image (never interacted) and a scatter image.

Geometry (mm): source at (0, -sid, 0), the detector plane y = sdd - sid with u along +x and
v along -z (row 0 on top), the cylinder's axis along z through the origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import xraylib

ELECTRON_REST_KEV = 510.998950
HC_KEV_ANGSTROM = 12.398419843320026  # q = sin(theta / 2) / lambda in 1/Angstrom, xraylib's momentum transfer
ENERGY_GRID = np.geomspace(1.0, 200.0, 600)
Q_GRID = np.concatenate([[0.0], np.geomspace(1e-3, 20.0, 4000)])


@dataclass(frozen=True)
class Water:
    """Cross sections (1/mm) and per-element tables of water, or of another compound (``formula``,
    xraylib's parser), from xraylib."""

    density: float = 1.0
    formula: str = "H2O"

    def __post_init__(self):
        parsed = xraylib.CompoundParser(self.formula)
        zs, fractions = parsed["Elements"], parsed["massFractions"]
        tables = {}
        for kind, function in (("photo", xraylib.CS_Photo), ("compton", xraylib.CS_Compt), ("rayleigh", xraylib.CS_Rayl)):
            # (elements, energies): each element's share of mu in 1/mm
            tables[kind] = np.array([[self.density * w * function(z, float(e)) / 10.0 for e in ENERGY_GRID]
                                     for z, w in zip(zs, fractions)])
        object.__setattr__(self, "zs", tuple(zs))
        object.__setattr__(self, "tables", tables)
        # S(q) -> 0 as q -> 0; xraylib's table starts at q = 0.001 per Angstrom
        object.__setattr__(self, "incoherent", np.array([[xraylib.SF_Compt(z, q) / z if q >= 1e-3 else 0.0
                                                           for q in Q_GRID] for z in zs]))
        object.__setattr__(self, "form_factor_sq", np.array([[(xraylib.FF_Rayl(z, q) / z) ** 2 for q in Q_GRID] for z in zs]))

    def mu(self, kind: str, energies) -> np.ndarray:
        """(elements, n) partial linear attenuation of one interaction, log-log interpolated."""
        log_e = np.log(energies)
        return np.exp(np.stack([np.interp(log_e, np.log(ENERGY_GRID), np.log(np.maximum(row, 1e-300)))
                                for row in self.tables[kind]]))


def momentum_transfer(energies, cos_theta):
    return energies / HC_KEV_ANGSTROM * np.sqrt(np.clip((1.0 - cos_theta) / 2.0, 0.0, 1.0))


def _table(rows: np.ndarray, elements, q) -> np.ndarray:
    """Per-element table values at momentum transfers ``q``, linearly interpolated."""
    out = np.empty(len(q))
    for k, row in enumerate(rows):
        mine = elements == k
        out[mine] = np.interp(q[mine], Q_GRID, row)
    return out


def sample_compton(energies, elements, water: Water, rng) -> tuple[np.ndarray, np.ndarray]:
    """cos(theta) and scattered energy: Klein-Nishina times S(q, Z) / Z, by rejection (bound 2)."""
    cos = np.empty(len(energies))
    todo = np.arange(len(energies))
    while todo.size:
        c = rng.uniform(-1.0, 1.0, todo.size)
        ratio = 1.0 / (1.0 + energies[todo] / ELECTRON_REST_KEV * (1.0 - c))
        kn = ratio**2 * (ratio + 1.0 / ratio - (1.0 - c * c))
        s = _table(water.incoherent, elements[todo], momentum_transfer(energies[todo], c))
        accept = rng.uniform(0.0, 2.0, todo.size) < kn * s
        cos[todo[accept]] = c[accept]
        todo = todo[~accept]
    return cos, energies / (1.0 + energies / ELECTRON_REST_KEV * (1.0 - cos))


def sample_rayleigh(energies, elements, water: Water, rng) -> np.ndarray:
    """cos(theta): Thomson's (1 + cos^2) times F(q, Z)^2 / Z^2, by rejection (bound 2)."""
    cos = np.empty(len(energies))
    todo = np.arange(len(energies))
    while todo.size:
        c = rng.uniform(-1.0, 1.0, todo.size)
        f2 = _table(water.form_factor_sq, elements[todo], momentum_transfer(energies[todo], c))
        accept = rng.uniform(0.0, 2.0, todo.size) < (1.0 + c * c) * f2
        cos[todo[accept]] = c[accept]
        todo = todo[~accept]
    return cos


def rotate(directions, cos_theta, rng) -> np.ndarray:
    """Unit directions turned by theta about a uniformly random azimuth."""
    phi = rng.uniform(0.0, 2.0 * np.pi, len(cos_theta))
    sin_theta = np.sqrt(np.clip(1.0 - cos_theta**2, 0.0, 1.0))
    helper = np.where(np.abs(directions[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    a = np.cross(directions, helper)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(directions, a)
    turned = (cos_theta[:, None] * directions + sin_theta[:, None] * (np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b))
    return turned / np.linalg.norm(turned, axis=1, keepdims=True)


def cylinder_exit(points, directions, radius: float, half_height: float) -> np.ndarray:
    """Distance from points inside the cylinder to where each ray leaves it."""
    a = directions[:, 0] ** 2 + directions[:, 1] ** 2
    b = points[:, 0] * directions[:, 0] + points[:, 1] * directions[:, 1]
    c = points[:, 0] ** 2 + points[:, 1] ** 2 - radius**2
    with np.errstate(divide="ignore", invalid="ignore"):
        side = np.where(a > 0, (-b + np.sqrt(np.maximum(b * b - a * c, 0.0))) / a, np.inf)
        cap = np.where(directions[:, 2] != 0, (np.sign(directions[:, 2]) * half_height - points[:, 2]) / directions[:, 2], np.inf)
    return np.minimum(side, cap)


def cylinder_entry(points, directions, radius: float, half_height: float) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit distances along rays from outside (entry = inf where a ray misses)."""
    a = directions[:, 0] ** 2 + directions[:, 1] ** 2
    b = points[:, 0] * directions[:, 0] + points[:, 1] * directions[:, 1]
    c = points[:, 0] ** 2 + points[:, 1] ** 2 - radius**2
    disc = b * b - a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
        t1 = np.where(disc > 0, (-b + np.sqrt(np.maximum(disc, 0))) / a, -np.inf)
        z0 = (-half_height - points[:, 2]) / directions[:, 2]
        z1 = (half_height - points[:, 2]) / directions[:, 2]
    zlo, zhi = np.minimum(z0, z1), np.maximum(z0, z1)
    enter, leave = np.maximum(t0, zlo), np.minimum(t1, zhi)
    return np.where(enter < leave, enter, np.inf), leave


@dataclass(frozen=True)
class Setup:
    sid: float = 1000.0
    sdd: float = 1500.0
    radius: float = 100.0
    half_height: float = 100.0
    detector: tuple[int, int] = (64, 48)  # pixels (W, H)
    pixel_mm: float = 8.0
    # an ideal focused grid, strips along v (z): a photon passes with max(0, 1 - ratio |tan a - tan a_focal|),
    # a the angle of its direction across the strips (in x); 0: no grid
    grid_ratio: float = 0.0


def emit(setup: Setup, energies_keV, photons_weights, count: int, rng):
    """Source point, and directions, weights and energies of ``count`` photons aimed at uniformly
    drawn detector points."""
    width, height = setup.detector
    half_u, half_v = width * setup.pixel_mm / 2, height * setup.pixel_mm / 2
    plane = setup.sdd - setup.sid
    target = np.stack([rng.uniform(-half_u, half_u, count), np.full(count, plane), rng.uniform(-half_v, half_v, count)], 1)
    source = np.array([0.0, -setup.sid, 0.0])
    offset = target - source
    distance = np.linalg.norm(offset, axis=1)
    directions = offset / distance[:, None]
    # isotropic emission: a point uniform on the detector area stands for A cos / r^2 of solid angle
    weights = (4 * half_u * half_v) * (setup.sdd / distance) / distance**2 / (4 * np.pi)
    p = np.asarray(photons_weights, float)
    energies = rng.choice(np.asarray(energies_keV, float), size=count, p=p / p.sum())
    return source, directions, weights, energies


def pixel_rays(setup: Setup) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions (H * W, 3) from the source through every pixel centre, and each pixel's
    solid angle over 4 pi (H, W): what ``transport`` scores per emitted photon in expectation."""
    width, height = setup.detector
    j, i = np.mgrid[0:height, 0:width]
    x, z = (i + 0.5 - width / 2) * setup.pixel_mm, -(j + 0.5 - height / 2) * setup.pixel_mm
    r = np.sqrt(x**2 + z**2 + setup.sdd**2)
    directions = (np.stack([x, np.full(x.shape, setup.sdd), z], -1) / r[..., None]).reshape(-1, 3)
    return directions, setup.pixel_mm**2 * (setup.sdd / r) / r**2 / (4 * np.pi)


def transport(setup: Setup, energies_keV, photons_weights, count: int, seed: int = 0, water: Water | None = None,
              first_order: bool = False):
    """(primary, scatter): energy-weighted detector images (H, W) of ``count`` photons drawn from
    the spectrum (``energies_keV`` with relative ``photons_weights``), per photon emitted.
    ``first_order``: photons are dropped at their second interaction (single scatter only)."""
    water = water or Water()
    rng = np.random.default_rng(seed)
    width, height = setup.detector
    source, directions, weights, energies = emit(setup, energies_keV, photons_weights, count, rng)
    enter, _ = cylinder_entry(np.broadcast_to(source, (count, 3)), directions, setup.radius, setup.half_height)
    inside = np.isfinite(enter)
    points = np.broadcast_to(source, (count, 3)).copy()
    points[inside] += enter[inside, None] * directions[inside]
    primary = np.zeros((height, width))
    scatter = np.zeros((height, width))
    _score(primary, setup, points[~inside], directions[~inside], energies[~inside] * weights[~inside])
    state = (points[inside], directions[inside], energies[inside], weights[inside], np.zeros(inside.sum(), bool))
    while state[0].shape[0]:
        state = _step(state, setup, water, rng, primary, scatter, first_order)
    return primary, scatter


def _step(state, setup: Setup, water: Water, rng, primary, scatter, first_order: bool = False):
    """One flight inside the water: leave (scored) or interact; returns the photons still inside."""
    points, directions, energies, weights, scattered = state
    partial = {kind: water.mu(kind, energies) for kind in ("photo", "compton", "rayleigh")}
    total = sum(p.sum(axis=0) for p in partial.values())
    flight = -np.log(rng.uniform(size=len(energies))) / total
    exit_distance = cylinder_exit(points, directions, setup.radius, setup.half_height)
    stay, points = _leave_or_move(state, flight, exit_distance, setup, primary, scatter)
    directions, energies, weights = directions[stay], energies[stay], weights[stay]
    # which interaction and which element: by their shares of the total
    shares = np.concatenate([partial[k][:, stay] for k in ("photo", "compton", "rayleigh")])  # (3 * elements, n)
    cumulative = np.cumsum(shares, axis=0) / shares.sum(axis=0)
    pick = (rng.uniform(size=energies.size)[None, :] > cumulative).sum(axis=0)
    kind, element = pick // len(water.zs), pick % len(water.zs)
    compton, rayleigh = kind == 1, kind == 2
    cos = np.ones(energies.size)
    cos[compton], energies[compton] = sample_compton(energies[compton], element[compton], water, rng)
    cos[rayleigh] = sample_rayleigh(energies[rayleigh], element[rayleigh], water, rng)
    alive = (kind > 0) & ~(first_order & scattered[stay])
    directions = rotate(directions[alive], cos[alive], rng)
    return points[alive], directions, energies[alive], weights[alive], np.ones(alive.sum(), bool)


def _leave_or_move(state, flight, exit_distance, setup: Setup, primary, scatter):
    """Score the photons whose flight reaches the exit (unscattered ones as primary); returns the
    mask of the others and their points moved by their flights."""
    points, directions, energies, weights, scattered = state
    leaves = flight >= exit_distance
    for image, mask in ((primary, leaves & ~scattered), (scatter, leaves & scattered)):
        _score(image, setup, points[mask] + exit_distance[mask, None] * directions[mask], directions[mask],
               energies[mask] * weights[mask])
    stay = ~leaves
    return stay, points[stay] + flight[stay, None] * directions[stay]


def _score(image, setup: Setup, points, directions, signal) -> None:
    """Add ``signal`` where each ray meets the detector plane (rays going away from it are lost)."""
    plane = setup.sdd - setup.sid
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (plane - points[:, 1]) / directions[:, 1]
    ok = np.isfinite(t) & (t > 0)
    hit = points[ok] + t[ok, None] * directions[ok]
    height, width = image.shape
    i = np.floor(hit[:, 0] / setup.pixel_mm + width / 2).astype(int)
    j = np.floor(-hit[:, 2] / setup.pixel_mm + height / 2).astype(int)
    on = (i >= 0) & (i < width) & (j >= 0) & (j < height)
    passed = signal[ok][on]
    if setup.grid_ratio > 0:
        across = directions[ok][on, 0] / directions[ok][on, 1] - hit[on, 0] / setup.sdd
        passed = passed * np.maximum(0.0, 1.0 - setup.grid_ratio * np.abs(across))
    np.add.at(image, (j[on], i[on]), passed)


# --------------------------------------------------------------------------- a slab with an insert


@dataclass(frozen=True)
class Slab:
    """A water box, ``half`` (x, y, z) half sizes in mm about the origin (the beam along +y), with a
    cylinder of ``insert`` (a ``Water`` of another formula) along z at ``insert_x`` (x), radius
    ``insert_radius``, through the whole box."""

    half: tuple[float, float, float] = (150.0, 100.0, 150.0)
    insert_x: float = 0.0
    insert_radius: float = 20.0


def box_exit(points, directions, half) -> np.ndarray:
    """Distance from points inside an origin-centred box to where each ray leaves it."""
    with np.errstate(divide="ignore", invalid="ignore"):
        faces = (np.sign(directions) * np.asarray(half) - points) / directions
    return np.nanmin(np.where(directions != 0, faces, np.inf), axis=1)


def box_entry(points, directions, half) -> np.ndarray:
    """Entry distance along rays from outside an origin-centred box (inf where a ray misses)."""
    half = np.asarray(half)
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (-half - points) / directions, (half - points) / directions
    near = np.max(np.minimum(t0, t1), axis=1)
    far = np.min(np.maximum(t0, t1), axis=1)
    return np.where((near < far) & (far > 0), near, np.inf)


def transport_slab(setup: Setup, slab: Slab, insert: Water, energies_keV, photons_weights, count: int,
                   seed: int = 0, first_order: bool = False, water: Water | None = None):
    """``transport`` through ``slab`` by delta tracking: flights drawn with the larger of the two
    media's attenuation, a collision real with the local medium's share of it."""
    water = water or Water()
    media = (water, insert)
    rng = np.random.default_rng(seed)
    width, height = setup.detector
    source, directions, weights, energies = emit(setup, energies_keV, photons_weights, count, rng)
    enter = box_entry(np.broadcast_to(source, (count, 3)), directions, slab.half)
    inside = np.isfinite(enter)
    points = np.broadcast_to(source, (count, 3)).copy()
    points[inside] += enter[inside, None] * directions[inside]
    primary, scatter = np.zeros((height, width)), np.zeros((height, width))
    _score(primary, setup, points[~inside], directions[~inside], energies[~inside] * weights[~inside])
    state = (points[inside], directions[inside], energies[inside], weights[inside], np.zeros(inside.sum(), bool))
    while state[0].shape[0]:
        state = _slab_step(state, setup, slab, media, rng, primary, scatter, first_order)
    return primary, scatter


def _slab_step(state, setup, slab, media, rng, primary, scatter, first_order):
    points, directions, energies, weights, scattered = state
    totals = [sum(m.mu(k, energies).sum(axis=0) for k in ("photo", "compton", "rayleigh")) for m in media]
    majorant = np.maximum(*totals)
    flight = -np.log(rng.uniform(size=len(energies))) / majorant
    exit_distance = box_exit(points, directions, slab.half)
    stay, points = _leave_or_move(state, flight, exit_distance, setup, primary, scatter)
    directions, energies, weights, scattered = directions[stay], energies[stay], weights[stay], scattered[stay]
    in_insert = (points[:, 0] - slab.insert_x) ** 2 + points[:, 1] ** 2 < slab.insert_radius**2
    local = np.where(in_insert, totals[1][stay], totals[0][stay])
    real = rng.uniform(size=len(energies)) * majorant[stay] < local
    alive = ~real  # virtual collisions fly on unchanged
    new_dirs, new_energies = directions.copy(), energies.copy()
    for index, medium in enumerate(media):
        mine = real & (in_insert == bool(index))
        if not mine.any():
            continue
        shares = np.concatenate([medium.mu(k, energies[mine]) for k in ("photo", "compton", "rayleigh")])
        cumulative = np.cumsum(shares, axis=0) / shares.sum(axis=0)
        pick = (rng.uniform(size=mine.sum())[None, :] > cumulative).sum(axis=0)
        kind, element = pick // len(medium.zs), pick % len(medium.zs)
        cos, e = np.ones(mine.sum()), energies[mine].copy()
        compton, rayleigh = kind == 1, kind == 2
        cos[compton], e[compton] = sample_compton(e[compton], element[compton], medium, rng)
        cos[rayleigh] = sample_rayleigh(e[rayleigh], element[rayleigh], medium, rng)
        survives = (kind > 0) & ~(first_order & scattered[mine])
        idx = np.flatnonzero(mine)
        new_dirs[idx] = rotate(directions[idx], cos, rng)
        new_energies[idx] = e
        alive[idx] = survives
    scattered = scattered | real
    return points[alive], new_dirs[alive], new_energies[alive], weights[alive], scattered[alive]
