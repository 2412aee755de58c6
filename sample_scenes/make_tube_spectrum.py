"""Write tube_120kvp_2.5mmAl.csv: a 120 kVp tungsten spectrum with 2.5 mm Al, from SpekPy.

    python sample_scenes/make_tube_spectrum.py

The same numbers as ``{"spectrum": {"tube": {"kvp": 120, "anode_angle_deg": 12,
"filtration_mm": {"Al": 2.5}}}}`` (compute/physics/tube.py), as a CSV file that loads
without SpekPy (machines without it, such as the GPU benchmark host).
"""

from pathlib import Path

from xray_projector.compute.physics.tube import SAMPLE_KEV, tube_samples

OUT = Path(__file__).resolve().parent / "tube_120kvp_2.5mmAl.csv"


def main():
    import spekpy

    energies, photons, _ = tube_samples({"kvp": 120.0, "anode_angle_deg": 12.0, "filtration_mm": {"Al": 2.5}, "target": "W"})
    lines = [f"# SpekPy {spekpy.__version__}: W anode, 120 kVp, 12 deg, 2.5 mm Al; photons per {SAMPLE_KEV} keV sample",
             "keV, photons"]
    lines += [f"{e:.4f}, {p:.6e}" for e, p in zip(energies, photons)]
    tmp = OUT.with_suffix(".csv.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(OUT)
    print(f"wrote {OUT} ({len(lines) - 2} samples)")


if __name__ == "__main__":
    main()
