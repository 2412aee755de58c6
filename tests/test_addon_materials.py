"""X-ray materials on Blender materials (``material.xray``), per-face materials, presets from the physics.

bpy from PyPI with the add-on enabled (tests/blender_env.py). The truths: closed-form box chords
(tests/analytic.py), the engine's material model (compute/physics/materials.py: xraylib and the ICRU-44
tissue table) evaluated here by database name, and the sample scene files written beside the .blend files.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import blender_env  # noqa: E402  (sets BLENDER_USER_* before bpy)
from analytic import box_chord, pixel_rays  # noqa: E402

from xray_projector.compute.physics.materials import material_from_spec  # noqa: E402

bpy = blender_env.bpy

# Two boxes (metres) side by side along x, seen from -y: every ray crosses at most one of them.
BONE_BOX = ((-0.0337, -0.0151, -0.0213), (-0.0042, 0.0183, 0.0171))
SOFT_BOX = ((0.0061, -0.0222, -0.0192), (0.0314, 0.0119, 0.0236))
CUBE_FACES = ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3))


def mod(name):
    return blender_env.addon_module(name)


def box_corners(lo, hi) -> list:
    return [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]


def two_box_mesh(name="Boxes", open_face_of_bone=False):
    """One mesh object of two closed boxes, faces 0-5 in slot 0, 6-11 in slot 1 (face 5 moved to slot 1 when
    ``open_face_of_bone``: then neither material's faces are closed)."""
    vertices = box_corners(*BONE_BOX) + box_corners(*SOFT_BOX)
    faces = [f for f in CUBE_FACES] + [tuple(i + 8 for i in f) for f in CUBE_FACES]
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(vertices, [], faces)
    mesh.update()
    slots = [0] * 6 + [1] * 6
    if open_face_of_bone:
        slots[5] = 1
    mesh.polygons.foreach_set("material_index", slots)
    ob = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def bone_and_soft(ob):
    bone = bpy.data.materials.new("Bone")
    bone.xray.material = "BONE"
    soft = bpy.data.materials.new("Soft")
    soft.xray.material = "CUSTOM"
    soft.xray.custom_mu = 0.0211
    ob.data.materials.append(bone)
    ob.data.materials.append(soft)
    return bone, soft


def one_view(scene, energy_kev=None):
    props = blender_env.small_geometry(scene, width=40, height=30, pixel_mm=2.3, views=1)
    props.output_path_length = True
    if energy_kev is not None:
        props.energy_kev = energy_kev
    return props


def render(scene):
    result = mod("addon.api").render_scene(scene, write_files=False, update_images=False)
    return {name: array[0] for name, array in result.arrays.items()}, result.scene


def chords_mm(compute_scene, box) -> np.ndarray:
    geometry = compute_scene.geometry
    origins, directions = pixel_rays(geometry.matrices[0], geometry.width, geometry.height)
    lo, hi = (np.asarray(corner) * 1000.0 for corner in box)
    return box_chord(origins, directions, lo, hi)


def mu(database: str, energy_kev: float) -> float:
    return float(material_from_spec(database, {"database": database}).mu([energy_kev])[0])


def test_face_materials_split_a_mesh_into_one_part_per_material_with_its_box_chord(scene):
    ob = two_box_mesh()
    bone_and_soft(ob)
    one_view(scene)
    data = mod("addon.api").scene_dict(scene)
    assert [(o["name"], o["material"]) for o in data["objects"]] == [("Boxes[bone]", "bone"), ("Boxes[custom_Soft]", "custom_Soft")]
    assert data["materials"] == {"bone": {"database": "cortical_bone", "density": 1.92},
                                 "custom_Soft": {"mu": pytest.approx(0.0211)}}
    images, compute_scene = render(scene)
    bone_chord, soft_chord = chords_mm(compute_scene, BONE_BOX), chords_mm(compute_scene, SOFT_BOX)
    assert bone_chord.max() > 30 and soft_chord.max() > 30  # each box is seen
    np.testing.assert_allclose(images["path_length.bone"], bone_chord, atol=2e-3)
    np.testing.assert_allclose(images["path_length.custom_Soft"], soft_chord, atol=2e-3)
    # μ of the bone preset is the physics module's cortical bone at the scene's energy (70 keV by default)
    expected = bone_chord * mu("cortical_bone", 70.0) + soft_chord * 0.0211
    np.testing.assert_allclose(images["line_integral"], expected, rtol=1e-5, atol=1e-5)


def test_the_energy_changes_the_presets_attenuation_as_the_physics_predicts(scene):
    ob = two_box_mesh()
    bone_and_soft(ob)
    for energy in (40.0, 100.0):
        one_view(scene, energy_kev=energy)
        images, compute_scene = render(scene)
        bone_chord, soft_chord = chords_mm(compute_scene, BONE_BOX), chords_mm(compute_scene, SOFT_BOX)
        expected = bone_chord * mu("cortical_bone", energy) + soft_chord * 0.0211  # custom μ: the same at every energy
        np.testing.assert_allclose(images["line_integral"], expected, rtol=1e-5, atol=1e-5)
    assert mu("cortical_bone", 40.0) > 2 * mu("cortical_bone", 100.0)  # the two energies differ visibly


def test_a_material_named_bone_gives_bone_and_the_panel_shows_its_mu_at_the_energy(scene):
    presets = mod("addon.material_presets")
    bone = bpy.data.materials.new("Bone")
    bone.xray.material = "BONE"
    name, spec = presets.resolve("BONE", 0.0, False, 1.0, "Bone")
    assert presets.mu_at(spec, 55.0) == pytest.approx(mu("cortical_bone", 55.0), rel=1e-12)
    scene.xray.energy_kev = 55.0
    drawn = []
    panel = bpy.types.XRAY_PROJECTOR_PT_material
    from types import SimpleNamespace

    panel.draw(SimpleNamespace(layout=RecordingLayout(drawn)), SimpleNamespace(material=bone, scene=scene, object=None))
    assert f"μ = {mu('cortical_bone', 55.0):.5f} /mm at 55 keV  (bone)" in drawn


def test_the_object_material_overrides_its_blender_materials(scene):
    ob = two_box_mesh()
    bone_and_soft(ob)
    one_view(scene)
    ob.xray.material = "CUSTOM"  # editing the object's own material switches "Object Material" on
    ob.xray.custom_mu = 0.03
    ob.xray.custom_name = "whole"
    assert ob.xray.use_object_material
    data = mod("addon.api").scene_dict(scene)
    assert [(o["name"], o["material"]) for o in data["objects"]] == [("Boxes", "whole")]
    images, compute_scene = render(scene)
    both = chords_mm(compute_scene, BONE_BOX) + chords_mm(compute_scene, SOFT_BOX)
    np.testing.assert_allclose(images["path_length.whole"], both, atol=2e-3)
    ob.xray.use_object_material = False  # switched off: the Blender materials again
    assert set(mod("addon.api").scene_dict(scene)["materials"]) == {"bone", "custom_Soft"}


def test_an_object_without_materials_is_the_default_soft_tissue(scene):
    blender_env.nurbs_sphere()
    one_view(scene)
    data = mod("addon.api").scene_dict(scene)
    assert data["materials"] == {"soft_tissue": {"database": "soft_tissue", "density": 1.0}}
    # the preset keeps the 70 keV value the add-on had as a number (0.1916 cm²/g x 1.0 g/cm³)
    assert mu("soft_tissue", 70.0) / 1.06 * 1.0 == pytest.approx(0.01916, rel=5e-4)


def test_a_material_whose_faces_are_not_closed_is_named(scene):
    ob = two_box_mesh(open_face_of_bone=True)
    bone_and_soft(ob)
    one_view(scene)
    errors = mod("compute.errors")
    with pytest.raises(errors.XrayError, match=r"^object 'Boxes', material 'bone': the mesh is not closed .*"
                                               r"each X-ray material's faces must enclose a volume"):
        mod("addon.api").scene_dict(scene)


@pytest.mark.parametrize("blend", ["ellipsoid_phantom", "heart_phantom"])
def test_sample_blend_files_keep_their_materials(addon, blend):
    """Files saved before materials moved to Blender materials: the objects' own settings still win and give
    the μ of the scene files written beside them."""
    bpy.ops.wm.open_mainfile(filepath=str(blender_env.ROOT / "sample_scenes" / f"{blend}.blend"))
    data = mod("addon.api").scene_dict(bpy.context.scene, views=1)
    original = json.loads((blender_env.ROOT / "sample_scenes" / f"{blend}.json").read_text())
    assert data["materials"] == original["materials"]
    used = {o["name"].split("[")[0]: o["material"] for o in data["objects"]}
    assert used == {o["name"].split("[")[0]: o["material"] for o in original["objects"]}


class RecordingLayout:
    """Stands in for UILayout: records the labels and properties drawn."""

    def __init__(self, log):
        self.log = log
        self.active = True
        self.use_property_split = False
        self.use_property_decorate = False

    def _child(self, *args, **kwargs):
        return RecordingLayout(self.log)

    column = row = box = split = _child

    def prop(self, data, name, **kwargs):
        assert name in data.bl_rna.properties, name
        self.log.append(name)

    def label(self, text="", **kwargs):
        self.log.append(text)

    def operator(self, idname, **kwargs):
        self.log.append(idname)


def test_a_nurbs_spline_takes_the_material_of_its_slot(scene):
    ob = blender_env.nurbs_sphere()
    soft, bone = bpy.data.materials.new("Flesh"), bpy.data.materials.new("Bone")
    bone.xray.material = "BONE"
    ob.data.materials.append(soft)
    ob.data.materials.append(bone)
    one_view(scene)
    assert mod("addon.api").scene_dict(scene)["objects"][0]["material"] == "soft_tissue"  # slot 0
    ob.data.splines[0].material_index = 1
    data = mod("addon.api").scene_dict(scene)
    assert data["objects"][0]["material"] == "bone" and set(data["materials"]) == {"bone"}


def test_a_file_from_before_the_switch_keeps_its_object_material(scene):
    """Files saved before "Object Material" existed hold the object's material but no switch: the object's
    material wins there, over Blender materials the object may have."""
    ob = two_box_mesh()
    bone_and_soft(ob)
    one_view(scene)
    ob.xray.material = "WATER"
    ob.xray.property_unset("use_object_material")  # as such a file holds it
    assert not ob.xray.is_property_set("use_object_material") and not ob.xray.use_object_material
    data = mod("addon.api").scene_dict(scene)
    assert [(o["name"], o["material"]) for o in data["objects"]] == [("Boxes", "water")]
    ob.xray.property_unset("material")  # an object whose material was never set: its Blender materials
    assert set(mod("addon.api").scene_dict(scene)["materials"]) == {"bone", "custom_Soft"}


def test_the_render_engine_lists_the_path_length_passes_a_render_gives(scene):
    ob = two_box_mesh()
    bone_and_soft(ob)
    unused = bpy.data.materials.new("Paint")  # a slot no face uses: no pass
    unused.xray.material = "CUSTOM"
    ob.data.materials.append(unused)
    one_view(scene)
    images, _ = render(scene)
    listed = [name for name in mod("addon.engine").expected_channels(scene) if name.startswith("path_length.")]
    assert listed == [name for name in images if name.startswith("path_length.")] == [
        "path_length.bone", "path_length.custom_Soft"]
