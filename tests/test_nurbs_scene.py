"""Scene objects of type "nurbs_surface" and the sample scenes."""

import json
from pathlib import Path

import numpy as np
import pytest

from xray_projector.compute import SceneError, load_scene
from xray_projector.compute.shapes.nurbs.surface import NurbsObject, apply_default_tolerance
from xray_projector.compute.shapes.nurbs.library import ELLIPSOID_SPEC, blob_net, ellipsoid_net
from xray_projector.compute.shapes.mesh import orient_closed_mesh, signed_volume

SAMPLES = Path(__file__).resolve().parent.parent / "sample_scenes"


def scene_with(obj):
    return {
        "format": "xray-projector-scene",
        "version": 1,
        "materials": {"water": {"mu": 0.01929}, "blood": {"mu": 0.0204}},
        "objects": [obj],
        "geometry": {"type": "circular", "sid": 800, "sdd": 1200, "detector": [64, 48], "pixel_size": [0.75, 0.75], "views": 4},
    }


def sphere_obj(**extra):
    obj = {
        "name": "ball",
        "type": "nurbs_surface",
        "material": "water",
        "priority": 2,
        "control_points": [ellipsoid_net((0, 0, 0), (30, 30, 30)).tolist()],
        **ELLIPSOID_SPEC,
    }
    obj.update(extra)
    return obj


def test_inline_static_sphere():
    scene = load_scene(scene_with(sphere_obj()))
    (ball,) = scene.objects
    assert isinstance(ball, NurbsObject)
    assert (ball.name, ball.material, ball.priority, ball.is_static) == ("ball", "water", 2, True)
    tol = apply_default_tolerance(scene)
    assert tol == pytest.approx(0.05)
    v, t = ball.mesh_at(0.0)
    assert v.dtype == np.float64 and t.dtype == np.int64
    assert v.shape[1] == 3 and t.shape[1] == 3
    np.testing.assert_array_equal(orient_closed_mesh(v, t, "ball"), t)
    assert signed_volume(v, t) == pytest.approx(4 / 3 * np.pi * 30**3, rel=5e-3)
    assert ball.grid.error_mm <= 0.05
    # a coarser tolerance chooses a coarser grid
    before = ball.grid.shape
    ball.set_tolerance(0.5)
    assert ball.grid.shape[0] < before[0]
    assert ball.mesh_at(1.0)[0].shape[0] < v.shape[0]


def test_tolerance_in_the_scene_wins_over_the_default():
    scene = load_scene(scene_with(sphere_obj(tolerance_mm=0.3)))
    apply_default_tolerance(scene)
    assert scene.objects[0].tolerance_mm == 0.3


def test_given_grid_is_used_as_is():
    scene = load_scene(scene_with(sphere_obj(grid=[24, 12])))
    ball = scene.objects[0]
    assert ball.grid.shape == (24, 12) and ball.grid.method == "given"
    ball.set_tolerance(0.01)
    assert ball.grid.shape == (24, 12)


def test_keyed_npy_and_explicit_knots(tmp_path):
    keys = np.stack([blob_net((0, 0, k), (20 + k, 15, 25)) for k in range(3)])
    np.save(tmp_path / "blob.npy", keys)
    knots_v = [0, 0, 0, 0, 1, 2, 3, 4, 5, 5, 5, 5]  # endpoint, 8 points, order 4
    obj = {
        "name": "blob",
        "type": "nurbs_surface",
        "material": "blood",
        "control_points": "blob.npy",
        "order": [4, 4],
        "knot_mode": ["uniform", None],
        "knots_v": knots_v,
        "cyclic": [True, False],
        "times": [0.0, 0.5, 1.0],
        "time_mode": "cyclic",
        "grid": [20, 14],
    }
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(scene_with(obj)))
    blob = load_scene(path).objects[0]
    assert not blob.is_static
    assert blob.surface.time.period == pytest.approx(1.5)
    for t in (0.0, 0.2, 0.77, 1.4):
        v, tri = blob.mesh_at(t)
        np.testing.assert_array_equal(orient_closed_mesh(v, tri, "blob"), tri)
    # passes through the keys
    np.testing.assert_allclose(blob.surface.net_at(0.5), keys[1], atol=1e-12)


BAD = [
    ({"order": None}, "'order'"),
    ({"order": [4]}, "'order' must be a pair"),
    ({"order": [3, 6]}, "at least 6 control points"),
    ({"knot_mode": ["bezier", "fancy"]}, "knot_mode\\[1\\] must be one of"),
    ({"knot_mode": ["bezier", "endpoint+bezier"], "cyclic": [True]}, "'cyclic' must be a pair"),
    ({"knot_mode": ["endpoint", "endpoint+bezier"], "order": [9, 3]}, "order 9 needs at least"),
    ({"knot_mode": ["bezier", "bezier"], "order": [3, 5], "cyclic": [True, False]}, "Bezier without endpoint"),
    ({"knots_u": [0, 1, 2]}, "knots_u"),
    ({"knots_u": [0, 1, 2], "knot_mode": [None, "endpoint+bezier"]}, "knot vector needs 13 values"),
    ({"material": "steel"}, "unknown material 'steel'"),
    ({"priority": 1.5}, "'priority' must be an integer"),
    ({"control_points": [[[[0, 0, 0, 1]]]]}, "at least"),
    ({"control_points": [[[1, 2]]]}, "shape \\(keys, nu, nv, 4\\)"),
    ({"control_points": "missing.npy"}, "cannot read"),
    ({"times": [0.0, 1.0]}, "'times' has 2 values but 'control_points' has 1 keys"),
    ({"time_mode": "pingpong"}, "time mode must be one of"),
    ({"grid": [2, 10]}, "'grid': U = 2 is too small"),
    ({"tolerance_mm": -1}, "'tolerance_mm' must be positive"),
]


@pytest.mark.parametrize("change,words", BAD)
def test_errors_name_the_object_and_field(change, words):
    obj = sphere_obj()
    for k, v in change.items():
        if v is None:
            obj.pop(k)
        else:
            obj[k] = v
    with pytest.raises(SceneError, match=words) as info:
        load_scene(scene_with(obj), base_dir=Path(__file__).parent)
    assert "object 'ball'" in str(info.value)


def test_bad_weight_and_nan_are_reported():
    obj = sphere_obj()
    cp = np.array(obj["control_points"])
    cp[0, 2, 1, 3] = 0.0
    obj["control_points"] = cp.tolist()
    with pytest.raises(SceneError, match=r"weight of key 0, point \[2, 1\]"):
        load_scene(scene_with(obj))
    cp[0, 2, 1, 3] = np.nan
    obj["control_points"] = cp.tolist()
    with pytest.raises(SceneError, match="not finite"):
        load_scene(scene_with(obj))


def test_ellipsoid_sample_scene():
    scene = load_scene(SAMPLES / "ellipsoid_phantom.json")
    analytic = json.loads((SAMPLES / "ellipsoid_phantom_analytic.json").read_text())["objects"]
    assert [o.name for o in scene.objects] == [a["name"] for a in analytic]
    assert all(o.is_static for o in scene.objects)
    apply_default_tolerance(scene)
    for o, a in zip(scene.objects, analytic):
        rot = np.array(a["rotation"])
        pts = o.samples_at(0.0).reshape(-1, 3)
        q = ((pts - a["center"]) @ rot) / a["radii"]
        assert np.abs((q**2).sum(axis=1) - 1).max() < 1e-12
        assert scene.materials[o.material].mu == pytest.approx(a["mu"])


def test_heart_sample_scene():
    scene = load_scene(SAMPLES / "heart_phantom.json")
    assert len(scene.objects) == 23
    assert scene.geometry.views == 360
    assert scene.geometry.times[-1] < 1.0
    mats = {o.material for o in scene.objects}
    assert mats == {"blood", "heart", "contrast"}
    assert scene.materials["contrast"].mu == pytest.approx(0.01929 * 4.0)
    prio = {o.name: o.priority for o in scene.objects}
    assert prio["lad_coronary"] > prio["aorta"] > prio["lv_blood"] > prio["lv_myocardium"]
    total = sum(p.stat().st_size for p in (SAMPLES / "heart_phantom").glob("*.npy"))
    assert total < 2 * 1024 * 1024
    lo = np.min([o.surface.control_bounds()[0] for o in scene.objects], axis=0)
    hi = np.max([o.surface.control_bounds()[1] for o in scene.objects], axis=0)
    assert 100 < (hi - lo)[:2].max() < 260  # about 15 cm across (vessels stick out)
    # moving, periodic: the LV blood pool contracts and comes back
    lv = next(o for o in scene.objects if o.name == "lv_blood")
    lv.set_grid((24, 16))
    vols = [signed_volume(*lv.mesh_at(t)) for t in (0.0, 0.35, 1.0)]
    assert vols[1] < 0.9 * vols[0]
    assert vols[2] == pytest.approx(vols[0], rel=1e-9)
    for name in ("aorta", "lad_coronary"):
        o = next(o for o in scene.objects if o.name == name)
        o.set_grid((16, 12))
        v, t = o.mesh_at(0.4)
        np.testing.assert_array_equal(orient_closed_mesh(v, t, name), t)
