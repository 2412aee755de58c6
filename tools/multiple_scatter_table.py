"""Build xray_projector/data/multiple_scatter.npz, the multiple-scatter kernels of
compute/physics/multiple_scatter.py (issue 18; docs/physics.md, "Multiple scatter").

A pencil beam of monoenergetic photons enters a water slab normally; the photon transport of
tests/scatter_reference.py (xraylib's cross sections, Klein-Nishina x S(q) and Thomson x F(q)^2
angles) follows each photon, counting its interactions. Photons leaving the far face after two
or more interactions are scored on detector planes at several air gaps behind that face, per
incident photon and mm^2, in rings about the pencil's axis, for slabs of several lateral radii:
a disc of water about the pencil is convex, so a history whose interaction points and exit all
lie within the radius is the same in the disc as in the infinite slab, and any other leaves through the disc's side where its
path first crosses the radius: scored where its straight line from there meets the detector
plane (if it has interacted twice by then and heads towards the far face). For the same photons also
the share passing an ideal focused grid, max(0, 1 - ratio |tan a - c x|) (a: the angle to the pencil
across the strips, x where the photon lands across them from the pencil, c = 1 / f the curvature of a grid
focused at f, the source's distance: the focal direction turns with x) for several ratios and curvatures,
and the energies as a fraction of the incident one.
Nothing here is fitted to the validation phantoms of tests/test_scatter.py.

    python tools/multiple_scatter_table.py [--photons 200000] [--workers 2]

The seeds (one per energy and thickness) and the photon count are stored in the file.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from multiprocessing import Pool
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from scatter_reference import Water, rotate, sample_compton, sample_rayleigh  # noqa: E402

OUT = ROOT / "xray_projector" / "data" / "multiple_scatter.npz"
ENERGIES_KEV = np.array([20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 100.0, 120.0, 150.0])
THICKNESSES_MM = np.array([0.0, 10.0, 25.0, 50.0, 100.0, 150.0, 200.0, 250.0, 300.0, 400.0])
GAPS_MM = np.array([0.0, 100.0, 200.0, 400.0, 800.0])
GRID_RATIOS = np.array([0.0, 4.0, 6.0, 8.0, 10.0, 12.0, 16.0])
# 1 / the grid's focal distance, 1/mm: infinite (a parallel grid), 4000, 2000, 1333, 1000, 800, 667, 500 mm
FOCAL_CURVATURES_PER_MM = np.array([0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0]) * 1e-3
LATERAL_RADII_MM = np.array([25.0, 50.0, 100.0, 150.0, 200.0, 300.0, 500.0, 1000.0])
RADIUS_EDGES_MM = np.concatenate([[0.0], np.geomspace(2.0, 1500.0, 32)])
ENERGY_FRACTION_EDGES = np.linspace(0.0, 1.0, 21)
SEED_BASE = 18_000


def side_exits(points, directions, ends, energies, reach, thickness: float):
    """For each of ``LATERAL_RADII_MM``: the photons, still inside its disc (``reach``), whose path
    from ``points`` to ``ends`` leaves it: where their lines meet the far face's plane (m, 2),
    directions and energies; those heading away from the far face are lost."""
    outside = np.hypot(ends[:, 0], ends[:, 2])
    ahead = directions[:, 1] > 0
    across = points[:, [0, 2]] + ((thickness - points[:, 1]) / np.where(ahead, directions[:, 1], 1.0))[:, None] \
        * directions[:, [0, 2]]
    return [(across[m], directions[m], energies[m]) for m in
            ((reach <= lateral) & (outside > lateral) & ahead for lateral in LATERAL_RADII_MM)]


def slab_exits(energy: float, thickness: float, count: int, seed: int, water: Water):
    """The photons that leave the slab's far face (y = thickness) after two or more interactions
    (the beam along +y): positions (n, 2) across the beam, directions (n, 3), energies (n,) and
    lateral reach (n,), the largest distance from the pencil's axis of their interaction points
    and exit; and per lateral radius the side exits of such photons (``side_exits``)."""
    rng = np.random.default_rng(seed)
    points = np.zeros((count, 3))
    directions = np.tile([0.0, 1.0, 0.0], (count, 1))
    energies = np.full(count, energy)
    orders = np.zeros(count, int)
    reach = np.zeros(count)
    exits, sides = [], []
    while len(energies):
        partial = [water.mu(kind, energies) for kind in ("photo", "compton", "rayleigh")]
        total = sum(p.sum(axis=0) for p in partial)
        flight = -np.log(rng.uniform(size=len(energies))) / total
        dy = directions[:, 1]
        with np.errstate(divide="ignore"):
            to_face = np.where(dy > 0, (thickness - points[:, 1]) / dy, np.where(dy < 0, -points[:, 1] / dy, np.inf))
        leaves = flight >= to_face
        twice = orders >= 2
        ends = points + np.minimum(flight, to_face)[:, None] * directions
        sides.append(side_exits(points[twice], directions[twice], ends[twice], energies[twice], reach[twice],
                                thickness))
        forward = leaves & (dy > 0) & twice
        moved = points[forward] + to_face[forward, None] * directions[forward]
        exits.append((moved[:, [0, 2]], directions[forward], energies[forward],
                      np.maximum(reach[forward], np.hypot(moved[:, 0], moved[:, 2]))))
        stay = ~leaves
        points = points[stay] + flight[stay, None] * directions[stay]
        directions, energies, orders = directions[stay], energies[stay], orders[stay]
        reach = np.maximum(reach[stay], np.hypot(points[:, 0], points[:, 2]))
        shares = np.concatenate([p[:, stay] for p in partial])
        cumulative = np.cumsum(shares, axis=0) / shares.sum(axis=0)
        pick = (rng.uniform(size=len(energies))[None, :] > cumulative).sum(axis=0)
        kind, element = pick // len(water.zs), pick % len(water.zs)
        compton, rayleigh = kind == 1, kind == 2
        cos = np.ones(len(energies))
        cos[compton], energies[compton] = sample_compton(energies[compton], element[compton], water, rng)
        cos[rayleigh] = sample_rayleigh(energies[rayleigh], element[rayleigh], water, rng)
        alive = kind > 0  # photoelectric absorption ends the photon
        points, energies, orders, reach = points[alive], energies[alive], orders[alive] + 1, reach[alive]
        directions = rotate(directions[alive], cos[alive], rng)
    per_radius = [tuple(np.concatenate(parts) for parts in zip(*(step[k] for step in sides)))
                  for k in range(len(LATERAL_RADII_MM))]
    return tuple(np.concatenate(parts) for parts in zip(*exits)), per_radius


def disc_photons(across, directions, reach, side, lateral: float, gap: float):
    """The photons of a disc of radius ``lateral``, those whose history stayed inside it and then its
    side exits ``side`` (``side_exits``): where they land on the plane ``gap`` behind the far face
    (m, 2) and their tan across the strips (m,)."""
    side_across, side_directions, _ = side
    inside = reach <= lateral
    leaving = np.concatenate([across[inside], side_across])
    heading = np.concatenate([directions[inside], side_directions])
    return leaving + gap * heading[:, [0, 2]] / heading[:, 1:2], heading[:, 0] / heading[:, 1]


def grid_shares(radius, landing_x, tan_across, counts) -> np.ndarray:
    """(grid ratios, focal curvatures, rings): the share of the photons landing at ``radius`` (in
    rings of ``counts`` photons) that an ideal grid passes. Where a photon lands, ``landing_x`` from
    the pencil across the strips, a grid focused at 1 / curvature points curvature * x (in tan) away
    from the pencil's direction."""
    shares = np.zeros((len(GRID_RATIOS), len(FOCAL_CURVATURES_PER_MM), len(counts)))
    for c, curvature in enumerate(FOCAL_CURVATURES_PER_MM):
        off_focus = np.abs(tan_across - curvature * landing_x)
        for k, ratio in enumerate(GRID_RATIOS):
            passed = np.histogram(radius, RADIUS_EDGES_MM, weights=np.maximum(0.0, 1.0 - ratio * off_focus))[0]
            shares[k, c] = passed / np.maximum(counts, 1)
    return shares


def kernels(job) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For one (energy, thickness, count, seed): (gaps, lateral radii, rings) photons per incident
    photon per mm^2 on each plane; (gaps, lateral radii, grid ratios, focal curvatures, rings) the
    share of them a grid passes; (fractions,) the energy fractions' histogram per incident photon."""
    energy, thickness, count, seed = job
    rings = len(RADIUS_EDGES_MM) - 1
    radial = np.zeros((len(GAPS_MM), len(LATERAL_RADII_MM), rings))
    passing = np.zeros((len(GAPS_MM), len(LATERAL_RADII_MM), len(GRID_RATIOS), len(FOCAL_CURVATURES_PER_MM), rings))
    spectrum = np.zeros(len(ENERGY_FRACTION_EDGES) - 1)
    if thickness == 0:
        return radial, passing, spectrum
    (across, directions, energies, reach), sides = slab_exits(energy, thickness, count, seed, Water())
    ring_areas = np.pi * np.diff(RADIUS_EDGES_MM**2)
    for g, gap in enumerate(GAPS_MM):
        for k, lateral in enumerate(LATERAL_RADII_MM):
            # the strips run along z (the detector's v): x across them
            landing, tan_across = disc_photons(across, directions, reach, sides[k], lateral, gap)
            radius = np.hypot(landing[:, 0], landing[:, 1])
            counts = np.histogram(radius, RADIUS_EDGES_MM)[0]
            radial[g, k] = counts / ring_areas / count
            passing[g, k] = grid_shares(radius, landing[:, 0], tan_across, counts)
    spectrum = np.histogram(energies / energy, ENERGY_FRACTION_EDGES)[0] / count
    print(f"{energy:5.0f} keV {thickness:5.0f} mm: {len(energies) / count:.4f} multiply scattered per photon",
          flush=True)
    return radial, passing, spectrum


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photons", type=int, default=500_000, help="photons per energy and thickness")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    seeds = SEED_BASE + np.arange(len(ENERGIES_KEV) * len(THICKNESSES_MM)).reshape(len(ENERGIES_KEV), -1)
    jobs = [(float(e), float(t), args.photons, int(seeds[i, j]))
            for i, e in enumerate(ENERGIES_KEV) for j, t in enumerate(THICKNESSES_MM)]
    with Pool(args.workers) as pool:
        results = pool.map(kernels, jobs, chunksize=1)
    shape = (len(ENERGIES_KEV), len(THICKNESSES_MM))
    radial, passing, spectra = (np.stack([r[k] for r in results]).reshape(shape + results[0][k].shape)
                                for k in range(3))
    handle, temporary = tempfile.mkstemp(dir=args.out.parent, suffix=".npz")
    os.close(handle)
    np.savez_compressed(temporary, energies_keV=ENERGIES_KEV, thicknesses_mm=THICKNESSES_MM, gaps_mm=GAPS_MM,
                        grid_ratios=GRID_RATIOS, focal_curvatures_per_mm=FOCAL_CURVATURES_PER_MM,
                        lateral_radii_mm=LATERAL_RADII_MM, radius_edges_mm=RADIUS_EDGES_MM,
                        energy_fraction_edges=ENERGY_FRACTION_EDGES, radial=radial.astype(np.float32),
                        grid_passing=passing.astype(np.float16),  # shares in [0, 1]: 1e-3 of them is below the noise
                        energy_fractions=spectra.astype(np.float32), photons=np.int64(args.photons), seeds=seeds)
    os.chmod(temporary, 0o644)  # mkstemp's file is private; package data is read by everyone
    os.replace(temporary, args.out)  # atomically: a reader never sees half a table
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
