"""Issue 12's materials, curves, presets and menus in the real Blender 4.3.2 (tests/real_blender/
materials_in_blender.py builds and renders the scene there).

The truths: closed-form chords of the two boxes (one per Blender material) and of the bevelled
curve's cylinder, and μ(E) of cortical bone from this machine's compute/physics (xraylib).
"""

from __future__ import annotations

import json

import numpy as np

from xray_projector.compute.geometry import ray_directions, source_position
from xray_projector.compute.physics.materials import material_from_spec

from real_blender_env import output  # tests/real_blender, on sys.path by conftest.py

SCRIPT = "/repo/tests/real_blender/materials_in_blender.py"


def box_chord(origin, directions, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = (np.asarray(lo) - origin) / directions, (np.asarray(hi) - origin) / directions
    return np.clip(np.nanmin(np.maximum(a, b), axis=-1) - np.nanmax(np.minimum(a, b), axis=-1), 0.0, None)


def cylinder_chord(origin, directions, half_length, radius, z):
    """Rays through the solid cylinder (y² + (z - z0)² <= r², |x| <= half length)."""
    o = origin - np.array([0.0, 0.0, z])
    d = directions
    a = d[..., 1] ** 2 + d[..., 2] ** 2
    b = 2 * (o[1] * d[..., 1] + o[2] * d[..., 2])
    c = o[1] ** 2 + o[2] ** 2 - radius ** 2
    disc = b * b - 4 * a * c
    root = np.sqrt(np.maximum(disc, 0.0))
    s0, s1 = (-half_length - o[0]) / d[..., 0], (half_length - o[0]) / d[..., 0]
    near = np.maximum((-b - root) / (2 * a), np.minimum(s0, s1))
    far = np.minimum((-b + root) / (2 * a), np.maximum(s0, s1))
    return np.where(disc > 0, np.clip(far - near, 0.0, None), 0.0)


def test_blender_materials_curves_presets_and_menus(blender, work):
    out = work / "materials"
    result = blender.python(SCRIPT, [out.inside], timeout=600)
    assert result.returncode == 0, output(result)
    report = json.loads((out.host / "result.json").read_text())
    images = np.load(out.host / "images.npz")
    assert report["blender"].startswith("4.3")
    assert "/extensions/" in report["xraylib"]  # the zip's wheel, not a system package
    matrix = np.asarray(report["matrix"])
    directions = ray_directions(matrix, *report["detector"])
    directions = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    origin = source_position(matrix)
    (bone_lo, bone_hi), (soft_lo, soft_hi) = report["boxes_mm"]
    bone, soft = box_chord(origin, directions, bone_lo, bone_hi), box_chord(origin, directions, soft_lo, soft_hi)
    vessel = report["vessel_mm"]
    tube = cylinder_chord(origin, directions, vessel["half_length"], vessel["radius"], vessel["z"])
    assert bone.max() > 25 and soft.max() > 25 and tube.max() > 12
    np.testing.assert_allclose(images["path_length.bone@70"], bone, atol=2e-3)
    np.testing.assert_allclose(images["path_length.custom_Soft@70"], soft, atol=2e-3)
    # the bevel is a polygon inscribed in the circle, its sides up to r (1 - cos(pi / n)) inside it: on rays
    # through the middle 80% of the tube (chord > 0.6 of the widest) the chord is off by at most 2 such
    # sagittas over 0.6
    sagitta = vessel["radius"] * (1 - np.cos(np.pi / report["bevel_sides"]))
    inner = tube > 0.6 * tube.max()
    error = np.abs(images["path_length.vessel@70"] - tube)[inner]
    assert report["bevel_sides"] >= 20 and inner.sum() > 40 and 0 < error.max() <= 2 * sagitta / 0.6 + 1e-3
    for energy in (70.0, 40.0):
        mu_bone = material_from_spec("b", {"database": "cortical_bone"}).mu([energy])[0]
        line = images["path_length.bone@70"] * mu_bone + soft * 0.0211 + images["path_length.vessel@70"] * 0.05
        np.testing.assert_allclose(images[f"line_integral@{energy:g}"], line, rtol=1e-5, atol=1e-5)
    assert {"C-arm.py", "Micro-CT.py", "Chest_Radiograph.py"} <= set(report["geometry_presets"])
    assert report["c_arm_sid_sdd"] == [785.0, 1200.0]
    assert report["menus"] == {"TOPBAR_MT_render": True, "TOPBAR_MT_file_import": True, "TOPBAR_MT_file_export": True}
