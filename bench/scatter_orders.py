"""The Monte Carlo's scatter split into its first order and the rest (issue 18; docs/physics.md,
"Multiple scatter", "Behind the grid"): tests/test_scatter.py's cylinder (200 mm water, SID 1000,
SDD 1500 mm, 64 x 48 pixels of 8 mm) at 60 keV and 120 kVp, without a grid and behind the ideal
focused grid of ratio 8, first-order tally (photons dropped at their second interaction) and all
orders, each in 40 runs of 10^6 photons (the seeds below, as docs/physics.md quotes them). SPR in the
central 64 x 64 mm and along the central band's 64 mm segments against the Lambert-Beer primary, as
the tests score it, ± the standard error over the runs. Numbers only (no timing).

    python bench/scatter_orders.py [--runs 40] [--workers 2]

Writes bench/results/scatter_orders-numpy.json.
"""

from __future__ import annotations

import argparse
import datetime
import sys
from multiprocessing import Pool
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT / "tests"))

from machine import write_result  # noqa: E402
from scatter_reference import Setup, transport  # noqa: E402  (tests/scatter_reference.py)
from test_scatter import lambert_beer_primary, spectrum_rows, spr_centre_and_profile  # noqa: E402

PHOTONS = 1_000_000
# (spectrum, grid ratio, first order only) -> the first run's seed
FIRST_SEEDS = {("60 keV", 0.0, True): 3500, ("60 keV", 0.0, False): 3300,
               ("120 kVp", 0.0, True): 3500, ("120 kVp", 0.0, False): 3300,
               ("60 keV", 8.0, True): 3580, ("60 keV", 8.0, False): 3380,
               ("120 kVp", 8.0, True): 1000, ("120 kVp", 8.0, False): 2000}


def spectrum(label: str):
    return ([60.0], [1.0]) if label == "60 keV" else spectrum_rows()


def scatter_run(job) -> np.ndarray:
    label, ratio, first_order, seed = job
    energies, photons = spectrum(label)
    return transport(Setup(grid_ratio=ratio), energies, photons, PHOTONS, seed=seed, first_order=first_order)[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=40)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    results = []
    with Pool(args.workers) as pool:
        for (label, ratio, first_order), seed in FIRST_SEEDS.items():
            runs = pool.map(scatter_run, [(label, ratio, first_order, seed + k) for k in range(args.runs)], chunksize=1)
            energies, photons = spectrum(label)
            primary = lambert_beer_primary(Setup(grid_ratio=ratio), energies, photons, PHOTONS)
            scored = [spr_centre_and_profile(run, primary) for run in runs]
            centres = np.array([centre for centre, _ in scored])
            results.append({"spectrum": label, "grid_ratio": ratio, "first_order": first_order,
                            "seeds": [seed, seed + args.runs - 1], "spr_centre": float(centres.mean()),
                            "spr_centre_std_of_mean": float(centres.std(ddof=1) / np.sqrt(args.runs)),
                            "spr_profile": np.mean([profile for _, profile in scored], axis=0).tolist()})
            print(f"{label}, grid {ratio:g}, {'first order' if first_order else 'all orders'}: SPR at the centre "
                  f"{results[-1]['spr_centre']:.4f} +- {results[-1]['spr_centre_std_of_mean']:.4f}", flush=True)
    record = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "photons_per_run": PHOTONS, "runs": args.runs, "results": results}
    print(f"wrote {write_result(ROOT / 'bench' / 'results', 'scatter_orders-numpy', record)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
