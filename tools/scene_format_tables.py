"""Rewrite the field tables of docs/scene-format.md from the readers' field declarations, and its
table of materials at 70 keV from the material database.

Each field table sits between ``<!-- fields: NAME -->`` and ``<!-- end fields -->``; NAME picks the
``FieldSet`` of ``TABLES``, whose fields the reader reads through, so a field added, renamed or
given another default in code shows up in the docs the next time this runs. The material table
sits between ``<!-- materials at 70 keV -->`` and ``<!-- end materials -->``: mu of every
database entry (data/icru44_tissues.json through xraylib) and of iodinated blood, as
``material_from_spec`` evaluates them. The prose around the tables is left as it is.

    python tools/scene_format_tables.py            rewrite the tables in place
    python tools/scene_format_tables.py --check    exit 1 naming the tables that differ
                                                   (tests/test_scene_format_doc.py runs this)
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from xray_projector.compute.loading import (CIRCULAR_FIELDS, CONE_VEC_FIELDS, GEOMETRY_FIELDS, HELICAL_FIELDS,  # noqa: E402
                                            IMAGING_FIELDS, MATRICES_FIELDS, RTK_FIELDS, SCENE_FIELDS)
from xray_projector.compute.physics.absorption import DETECTOR_FIELDS  # noqa: E402
from xray_projector.compute.physics.focal_spot import FOCAL_SPOT_FIELDS  # noqa: E402
from xray_projector.compute.physics.materials import MATERIAL_FIELDS, database_names, material_from_spec  # noqa: E402
from xray_projector.compute.physics.scatter import GRID_FIELDS, SCATTER_FIELDS  # noqa: E402
from xray_projector.compute.physics.spectrum import SPECTRUM_FIELDS  # noqa: E402
from xray_projector.compute.physics.tube import TUBE_FIELDS  # noqa: E402
from xray_projector.compute.shapes.mesh import MESH_FIELDS  # noqa: E402
from xray_projector.compute.shapes.nurbs.surface import NURBS_FIELDS  # noqa: E402
from xray_projector.compute.shapes.volume import VOLUME_FIELDS  # noqa: E402

DOC = ROOT / "docs" / "scene-format.md"
COMMAND = "python tools/scene_format_tables.py"

# table name in the doc -> (the declaration, only the fields it adds to the one it extends)
TABLES = {
    "top level": (SCENE_FIELDS, False),
    "imaging": (IMAGING_FIELDS, False),
    "material": (MATERIAL_FIELDS, False),
    "spectrum": (SPECTRUM_FIELDS, False),
    "tube": (TUBE_FIELDS, False),
    "detector": (DETECTOR_FIELDS, False),
    "focal spot": (FOCAL_SPOT_FIELDS, False),
    "scatter": (SCATTER_FIELDS, False),
    "grid": (GRID_FIELDS, False),
    "object": (MESH_FIELDS, False),
    "nurbs_surface": (NURBS_FIELDS, True),
    "volume": (VOLUME_FIELDS, True),
    "geometry": (GEOMETRY_FIELDS, False),
    "circular": (CIRCULAR_FIELDS, True),
    "helical": (HELICAL_FIELDS, True),
    "matrices": (MATRICES_FIELDS, True),
    "cone_vec": (CONE_VEC_FIELDS, True),
    "rtk": (RTK_FIELDS, True),
}
BLOCK = re.compile(r"(<!-- fields: (?P<name>[^>]+?) -->\n)(?P<table>.*?)(<!-- end fields -->)", re.S)
MATERIALS_BLOCK = re.compile(r"(<!-- materials at 70 keV -->\n)(?P<table>.*?)(<!-- end materials -->)", re.S)
MATERIALS_TABLE = "materials at 70 keV"
TABLE_ENERGY_KEV = 70.0
# specs beyond the database's own entries, as a scene would write them
EXTRA_MATERIALS = {"10 mg/ml iodine in blood": {"iodine_mg_per_ml": 10, "base": "blood"}}


def table(name: str) -> str:
    """The markdown table of one declaration."""
    fieldset, own_only = TABLES[name]
    lines = ["| field | required | meaning |", "| --- | --- | --- |"]
    for field in fieldset:
        if own_only and field.name not in fieldset.own:
            continue
        meaning = field.meaning().replace("|", "\\|")
        lines.append(f"| `{field.name}` | {field.requirement()} | {meaning} |")
    return "\n".join(lines) + "\n"


def materials_table() -> str:
    """mu at 70 keV of every database material, and of the extra specs, as the loader evaluates them."""
    lines = ["| material | spec | density g/cm³ | mu at 70 keV, 1/mm |", "| --- | --- | --- | --- |"]
    specs = {name: {"database": name} for name in database_names()}
    specs.update(EXTRA_MATERIALS)
    for name, spec in specs.items():
        material = material_from_spec(name, spec)
        written = ", ".join(f'"{k}": {v!r}'.replace("'", '"') for k, v in spec.items())
        label = material.description.rsplit(",", 1)[0] if "database" in spec else name
        mu = float(material.mu([TABLE_ENERGY_KEV])[0])
        lines.append(f"| {label} | `{{{written}}}` | {material.density:g} | {mu:.5g} |")
    return "\n".join(lines) + "\n"


def regenerate(text: str) -> tuple[str, list[str]]:
    """``text`` with every marked table regenerated, and the names of those that changed."""
    changed = []

    def replace_materials(match: re.Match) -> str:
        new = materials_table()
        if new != match["table"]:
            changed.append(MATERIALS_TABLE)
        return match[1] + new + match[3]

    def replace(match: re.Match) -> str:
        name = match["name"]
        if name not in TABLES:
            raise SystemExit(f"{DOC}: unknown table {name!r} (known: {', '.join(TABLES)})")
        new = table(name)
        if new != match["table"]:
            changed.append(name)
        return match[1] + new + match[4]

    return MATERIALS_BLOCK.sub(replace_materials, BLOCK.sub(replace, text)), changed


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only report tables that differ; exit 1 if any")
    parser.add_argument("--doc", type=Path, default=DOC, help="the document (default docs/scene-format.md)")
    args = parser.parse_args(argv)
    text = args.doc.read_text(encoding="utf-8")
    new, changed = regenerate(text)
    found = {match["name"] for match in BLOCK.finditer(text)} | ({MATERIALS_TABLE} if MATERIALS_BLOCK.search(text) else set())
    missing = [name for name in (*TABLES, MATERIALS_TABLE) if name not in found]
    if args.check:
        if changed or missing:
            print(f"{args.doc}: field tables out of date: {', '.join(changed + missing)}; "
                  f"regenerate them with `{COMMAND}`", file=sys.stderr)
            return 1
        return 0
    if missing:
        print(f"{args.doc}: no markers for the tables {', '.join(missing)}", file=sys.stderr)
        return 1
    args.doc.write_text(new, encoding="utf-8")
    print(f"{args.doc}: {len(changed)} table(s) rewritten" + (f": {', '.join(changed)}" if changed else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
