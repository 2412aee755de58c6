"""A fuzz run of ``load_scene`` (issue 13): thousands of mutated scenes, as dicts and as JSON
text, must each either load or raise ``SceneError`` with a one-line message; any other
exception (a TypeError, an OverflowError, a RecursionError, a MemoryError) is a bug in a reader.

The base scenes cover every reader: meshes, a NURBS surface, materials by mu, composition,
database, iodine and table, both geometry types, the imaging fields and a focal spot. The
mutations drop fields, put random JSON values (wrong types, NaN, huge and negative numbers,
10**400, deep nesting) in any place, and add unknown keys. No OpenCL is needed: nothing renders.
Derandomized, so the suite sees the same cases every run.
"""

from __future__ import annotations

import copy
import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from xray_projector.compute import SceneError, load_scene
from xray_projector.compute.shapes.nurbs.library import ELLIPSOID_SPEC, ellipsoid_net

from analytic import circular_geometry, cube_scene_dict, matrices_geometry

FUZZ = settings(max_examples=1500, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _imaging_scene() -> dict:
    data = cube_scene_dict(circular_geometry(detector=(8, 6), pixel_size=(8.0, 8.0), views=2))
    data["materials"] = {
        "water": {"composition": "H2O", "density": 1.0},
        "blood": {"database": "blood"},
        "contrast": {"iodine_mg_per_ml": 10, "base": "blood"},
        "tabled": {"table": [[20.0, 0.05], [120.0, 0.02]]},
    }
    data.update(spectrum={"energies_keV": [40.0, 60.0, 80.0], "photons": [1.0, 2.0, 1.0], "bin_width_keV": 1.0},
                detector={"kind": "photon_counting", "thresholds_keV": [20.0, 50.0], "psf_sigma_px": 0.5,
                          "electronic_noise": 1.0, "efficiency": [[20.0, 0.8], [120.0, 0.9]]},
                n0=1000.0, seed=3, rays_per_pixel=2, focal_spot={"size_mm": [0.5, 0.8], "shape": "gaussian"},
                energy_keV=60.0)
    return data


def _nurbs_scene() -> dict:
    data = cube_scene_dict(matrices_geometry(circular_matrices_of_two_views(), (8, 6)))
    data["objects"].append({"name": "ball", "type": "nurbs_surface", "material": "water", "priority": 1,
                            "control_points": [ellipsoid_net((0, 0, 0), (10, 10, 10)).tolist()],
                            "grid": [8, 6], **ELLIPSOID_SPEC})
    return data


def circular_matrices_of_two_views():
    return load_scene(cube_scene_dict(circular_geometry(detector=(8, 6), pixel_size=(8.0, 8.0), views=2))
                      ).geometry.matrices.tolist()


BASES = [_imaging_scene(), _nurbs_scene()]
for base in BASES:  # each base loads as it is, so a mutation is what makes a case fail
    load_scene(copy.deepcopy(base))

SPECIAL = st.sampled_from([None, True, 0, -1, 1, 2, 0.5, -0.0, 1e-320, 1e308, -1e308, math.nan, math.inf, -math.inf,
                           10**400, -(10**400), 2**63, 10**12, "", "mesh", "circular", "matrices", "x" * 300])
LEAVES = st.one_of(SPECIAL, st.integers(), st.floats(), st.text(max_size=6), st.booleans(), st.none())
JSON = st.recursive(LEAVES, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                                         max_size=4), max_leaves=12)


def places(value, path=()):
    """Every (path) to a value inside ``value``, the root included, down to 8 levels."""
    yield path
    if len(path) >= 8:
        return
    if isinstance(value, dict):
        for key, item in value.items():
            yield from places(item, path + (key,))
    elif isinstance(value, list):
        for index, item in enumerate(value[:4]):  # a few rows of each list are enough
            yield from places(item, path + (index,))


def nested(depth: int):
    value = 0
    for _ in range(depth):
        value = [value]
    return value


@st.composite
def mutated_scene(draw):
    scene = copy.deepcopy(draw(st.sampled_from(BASES)))
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in places(scene) if p]
        path = draw(st.sampled_from(paths))
        parent = scene
        for key in path[:-1]:
            parent = parent[key]
        action = draw(st.sampled_from(["drop", "replace", "unknown", "deep"]))
        if action == "drop":
            del parent[path[-1]]
        elif action == "replace":
            parent[path[-1]] = draw(JSON)
        elif action == "unknown" and isinstance(parent, dict):
            parent[draw(st.text(min_size=1, max_size=12))] = draw(JSON)
        elif action == "deep":
            parent[path[-1]] = nested(draw(st.sampled_from([2, 50, 900, 5000])))
    return scene


def assert_loads_or_explains(source, **options):
    try:
        loaded = load_scene(source, **options)
    except SceneError as exc:
        message = str(exc)
        assert message and "\n" not in message and len(message) < 2000, message
    else:
        assert loaded.objects and loaded.geometry.views >= 1
        assert all(math.isfinite(m.mu) and m.mu >= 0 for m in loaded.materials.values())


@FUZZ
@given(scene=mutated_scene())
def test_mutated_scene_dicts_load_or_raise_scene_error(scene, tmp_path_factory):
    assert_loads_or_explains(scene, base_dir=tmp_path_factory.getbasetemp())


EDITS = st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 8),
                           st.text(alphabet='{}[],:"0123456789.-eE \\nultrfasé\xff', max_size=6)), min_size=1, max_size=4)


@settings(FUZZ, max_examples=1000)
@given(base=st.sampled_from(range(len(BASES))), edits=EDITS, encoding=st.sampled_from(["utf-8", "latin-1"]))
def test_mutated_scene_files_load_or_raise_scene_error(base, edits, encoding, tmp_path_factory):
    text = json.dumps(BASES[base])
    for position, cut, insert in edits:
        position %= len(text) + 1
        text = text[:position] + insert + text[position + cut:]
    path = tmp_path_factory.getbasetemp() / "fuzzed.json"
    path.write_bytes(text.encode(encoding, errors="replace"))
    assert_loads_or_explains(path)


@pytest.mark.parametrize("base", range(len(BASES)))
def test_the_fuzz_bases_exercise_every_reader(base):
    loaded = load_scene(copy.deepcopy(BASES[base]))
    if base == 0:
        assert loaded.imaging is not None and loaded.focal_spot is not None and loaded.rays_per_pixel == 2
        assert set(loaded.materials) == {"water", "blood", "contrast", "tabled"}
    else:
        assert loaded.geometry.angles is None and [type(o).__name__ for o in loaded.objects] == ["MeshObject",
                                                                                                 "NurbsObject"]
