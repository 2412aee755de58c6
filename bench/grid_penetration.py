"""Cost of an anti-scatter grid's septal penetration (issue 18; docs/physics.md, "Septal
penetration") per 640 x 480 view: renders with the scatter estimate behind opaque strips (the
geometric grid) and behind penetrable 30 um lead strips, first order alone and with multiple
scatter. Penetration adds two closed-form grid transmissions per (emitter, depth, energy group) to
the device sum and one evaluation of the multiple-scatter table's shares on the host.

The phantom of bench/scatter_cost.py: a 200 mm water cylinder, SID 1000 mm, SDD 1500 mm, 0.8 mm
pixels, the sample scenes' 120 kVp spectrum, a grid of ratio 10 and 60 lines per cm; default
cells (32 x 24). Medians of ``--repeats`` after one warm-up, the variants taking turns.

    python bench/grid_penetration.py [--device SPEC] [--repeats 3] [--out bench/results]

Writes bench/results/grid_penetration-<device>.json.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT / "tests"))

from machine import benchmark_arguments, machine_info, slug, write_result  # noqa: E402
from scatter_cost import SETUP, alternated_medians_ms  # noqa: E402
from test_scatter import SPECTRUM, cylinder_scene  # noqa: E402
from xray_projector.compute import load_scene, render  # noqa: E402

OPAQUE = {"ratio": 10.0, "lines_per_cm": 60.0}
LEAD = {**OPAQUE, "strip_um": 30.0}


def main(argv=None) -> int:
    args = benchmark_arguments(__doc__, "grid_penetration", argv, repeats=3)
    from xray_projector.compute.opencl.device import choose_device

    device = choose_device(args.device)
    scenes = {f"{kind}_{order}_ms": load_scene(cylinder_scene(SETUP, {"csv": SPECTRUM},
                                                              {"grid": grid, "multiple": order == "all_orders"}),
                                               base_dir=ROOT)
              for kind, grid in (("opaque", OPAQUE), ("lead", LEAD)) for order in ("first_order", "all_orders")}
    medians = alternated_medians_ms({name: (lambda s=scene: render(s, device=device, outputs=("intensity",)))
                         for name, scene in scenes.items()}, args.repeats)
    result = {
        "machine": machine_info(device),
        "method": f"medians of {args.repeats} after one warm-up, wall time of a render per view, the variants taking turns",
        "scene": "200 mm water cylinder, 640x480 pixels of 0.8 mm, 120 kVp, 32x24 scatter cells, grid ratio 10, "
                 "60 lines/cm; lead: 30 um strips in air",
        "load_average": os.getloadavg()[0],
        **medians,
        "penetration_first_order_ms": medians["lead_first_order_ms"] - medians["opaque_first_order_ms"],
        "penetration_all_orders_ms": medians["lead_all_orders_ms"] - medians["opaque_all_orders_ms"],
    }
    print(json.dumps(result, indent=1))
    print(f"wrote {write_result(args.out, f'grid_penetration-{slug(device.name)}', result)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
