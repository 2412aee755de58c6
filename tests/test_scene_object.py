"""The scene-object contract (compute.scene.model.SceneObject): every object a registered reader
returns satisfies it, with bounds that hold its mesh, and an object lacking a member does not."""

import json
from pathlib import Path

import numpy as np
import pytest

from xray_projector.compute import load_scene
from xray_projector.compute.loading import OBJECT_READERS
from xray_projector.compute.scene.model import FORMAT_NAME, MeshObject, SceneObject

# The sample scenes (the folder also holds analytic truth tables, which are not scenes).
SAMPLES = sorted(
    path
    for path in (Path(__file__).resolve().parents[1] / "sample_scenes").glob("*.json")
    if json.loads(path.read_text()).get("format") == FORMAT_NAME
)


def _scenes():
    return [load_scene(path) for path in SAMPLES]


def test_every_reader_is_exercised_by_a_sample_scene():
    assert len(SAMPLES) >= 3
    kinds = {type(obj).__name__ for scene in _scenes() for obj in scene.objects}
    assert kinds == {"MeshObject", "NurbsObject", "VolumeObject"}
    assert set(OBJECT_READERS) == {"mesh", "nurbs_surface", "volume"}


@pytest.mark.parametrize("path", SAMPLES, ids=lambda p: p.name)
def test_sample_objects_satisfy_the_contract_and_their_bounds_hold_them(path):
    scene = load_scene(path)
    for obj in scene.objects:
        assert isinstance(obj, SceneObject), obj.name
        lo, hi = obj.bounds()
        vertices, triangles = obj.mesh_at(0.0)
        assert np.all(vertices >= lo - 1e-9) and np.all(vertices <= hi + 1e-9), obj.name
        assert triangles.shape[1] == 3 and triangles.max() < len(vertices)
        assert obj.material in scene.materials


def test_an_object_without_bounds_is_not_a_scene_object():
    class Partial:
        name, material, priority, is_static = "p", "water", 0, True

        def mesh_at(self, time):
            return np.zeros((3, 3)), np.zeros((1, 3), int)

    assert not isinstance(Partial(), SceneObject)
    box = MeshObject("b", "water", 0, np.eye(3), np.array([[0, 1, 2]]))
    assert isinstance(box, SceneObject)
