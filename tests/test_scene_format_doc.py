"""The field tables of docs/scene-format.md are generated from the readers' declarations
(tools/scene_format_tables.py): these tests fail when the doc and the code differ."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TOOL = ROOT / "tools" / "scene_format_tables.py"
DOC = ROOT / "docs" / "scene-format.md"


def check(doc: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(TOOL), "--check", "--doc", str(doc)], capture_output=True, text=True)


def test_the_field_tables_match_the_readers():
    result = check(DOC)
    assert result.returncode == 0, result.stderr


def test_a_table_edited_by_hand_is_reported_with_the_command_that_regenerates_it(tmp_path):
    doc = tmp_path / "scene-format.md"
    text = DOC.read_text(encoding="utf-8")
    assert "| `sid` | yes |" in text
    doc.write_text(text.replace("| `sid` | yes |", "| `sid` | no |"), encoding="utf-8")
    result = check(doc)
    assert result.returncode == 1
    assert "circular" in result.stderr and "python tools/scene_format_tables.py" in result.stderr
    # and regenerating restores the declared text
    subprocess.run([sys.executable, str(TOOL), "--doc", str(doc)], check=True, capture_output=True)
    assert doc.read_text(encoding="utf-8") == text


def test_a_table_whose_markers_are_gone_is_reported(tmp_path):
    doc = tmp_path / "scene-format.md"
    doc.write_text(DOC.read_text(encoding="utf-8").replace("<!-- fields: tube -->\n", ""), encoding="utf-8")
    result = check(doc)
    assert result.returncode == 1 and "tube" in result.stderr


def test_the_70_kev_material_table_holds_xraylib_values_of_the_database_entries():
    """Each database row against mu computed here from data/icru44_tissues.json and xraylib alone
    (mass fractions normalised, or a formula through xraylib's parser), to the table's 5 digits."""
    import json
    import re

    import xraylib

    entries = json.loads((ROOT / "xray_projector" / "data" / "icru44_tissues.json").read_text())["materials"]
    rows = re.findall(r'^\| [^|]+ \| `\{"database": "(\w+)"\}` \| ([\d.e+-]+) \| ([\d.e+-]+) \|$',
                      DOC.read_text(encoding="utf-8"), re.M)
    assert {name for name, _, _ in rows} == set(entries)
    for name, density, mu in rows:
        entry = entries[name]
        if "formula" in entry:
            compound = xraylib.CompoundParser(entry["formula"])
            fractions = dict(zip(compound["Elements"], compound["massFractions"]))
        else:
            total = sum(entry["mass_fractions"].values())
            fractions = {xraylib.SymbolToAtomicNumber(s): w / total for s, w in entry["mass_fractions"].items()}
        expected = entry["density"] * sum(w * xraylib.CS_Total(z, 70.0) for z, w in fractions.items()) / 10.0
        assert float(density) == entry["density"]
        assert abs(float(mu) / expected - 1) < 1e-4, name


def test_a_material_table_edited_by_hand_is_reported(tmp_path):
    doc = tmp_path / "scene-format.md"
    text = DOC.read_text(encoding="utf-8")
    row = next(line for line in text.splitlines() if '`{"database": "lung_inflated"}`' in line)
    doc.write_text(text.replace(row, row.replace("0.26 |", "0.3 |")), encoding="utf-8")
    result = check(doc)
    assert result.returncode == 1 and "materials at 70 keV" in result.stderr
