"""Label layers (``render(outputs=("object_path_length", "label"))``) against the closed-form chords
of two overlapping spheres of one material: the higher-priority ball keeps its whole chord, the
other the part of its chord outside the first; the label names the longer. Bounds come from
each tessellation's inscribed ball and the sphere itself.
"""

from __future__ import annotations

import numpy as np

from analytic import circular_geometry, pixel_rays, scene_dict, sphere_interval
from xray_projector.compute import load_scene, render
from xray_projector.compute.shapes.primitives import uv_sphere

WINNER = ("front", np.array([-8.0, 0.0, 4.0]), 14.0)  # priority 1
OTHER = ("back", np.array([10.0, 5.0, -2.0]), 22.0)  # priority 0, overlapping the front ball
SEGMENTS = (48, 96)
TOL = 1e-3  # mm


def inner_radius(radius: float) -> float:
    vertices, triangles = uv_sphere((0.0, 0.0, 0.0), radius, *SEGMENTS)
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    normals = np.cross(b - a, c - a)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return float(np.min(np.abs(np.einsum("ij,ij->i", a, normals))))


def length(interval) -> np.ndarray:
    low, high = interval
    return np.nan_to_num(np.maximum(high - low, 0.0))


def overlap(first, second) -> np.ndarray:
    return np.nan_to_num(np.maximum(np.minimum(first[1], second[1]) - np.maximum(first[0], second[0]), 0.0))


def test_per_object_path_lengths_and_labels_of_two_overlapping_balls():
    objects = [(name, "water", priority, *uv_sphere(tuple(centre), radius, *SEGMENTS))
               for (name, centre, radius), priority in ((OTHER, 0), (WINNER, 1))]
    geometry = circular_geometry(detector=(72, 56), pixel_size=(1.5, 1.5), views=2, start_angle=25.0)
    scene = load_scene(scene_dict(objects, {"water": 0.02}, geometry))
    out = render(scene, outputs=("line_integral", "path_length", "object_path_length", "label"))
    assert set(out) == {"line_integral", "path_length.water", "object_path_length.back", "object_path_length.front",
                        "label"}
    for view in range(2):
        o, d = pixel_rays(scene.geometry.matrices[view], 72, 56)
        front = [sphere_interval(o, d, WINNER[1], r) for r in (inner_radius(WINNER[2]), WINNER[2])]
        back = [sphere_interval(o, d, OTHER[1], r) for r in (inner_radius(OTHER[2]), OTHER[2])]
        front_low, front_high = length(front[0]), length(front[1])
        back_low = length(back[0]) - overlap(back[0], front[1])  # the least of the back ball outside the front
        back_high = length(back[1]) - overlap(back[1], front[0])
        got_front, got_back = out["object_path_length.front"][view], out["object_path_length.back"][view]
        assert np.all((got_front >= front_low - TOL) & (got_front <= front_high + TOL))
        assert np.all((got_back >= back_low - TOL) & (got_back <= back_high + TOL))
        assert np.count_nonzero(front_low > 5.0) > 100 and np.count_nonzero(back_low > 5.0) > 100
        # one material: its path length is the two objects' sum
        np.testing.assert_allclose(out["path_length.water"][view], got_front + got_back, atol=TOL)
        label = out["label"][view]
        sure_front = front_low > back_high + TOL
        sure_back = back_low > front_high + TOL
        assert sure_front.sum() > 50 and sure_back.sum() > 50
        assert np.all(label[sure_front] == 2) and np.all(label[sure_back] == 1)
        assert np.all(label[(front_high == 0) & (back_high <= 0)] == 0)
        assert set(np.unique(label)) == {0.0, 1.0, 2.0}


def test_label_layers_of_sub_pixel_rays_and_in_the_exr_files(tmp_path):
    import json

    from xray_projector.compute import cli
    from xray_projector.compute.io.output import read_exr

    objects = [(name, "water", priority, *uv_sphere(tuple(centre), radius, *SEGMENTS))
               for (name, centre, radius), priority in ((OTHER, 0), (WINNER, 1))]
    data = scene_dict(objects, {"water": 0.02}, circular_geometry(detector=(24, 20), pixel_size=(4.0, 4.0)))
    data["rays_per_pixel"] = 2
    out = render(load_scene(data), outputs=("path_length", "object_path_length", "label"))
    np.testing.assert_allclose(out["path_length.water"], out["object_path_length.front"] + out["object_path_length.back"],
                               atol=TOL)
    (tmp_path / "scene.json").write_text(json.dumps(data))
    assert cli.main(["render", str(tmp_path / "scene.json"), "--out", str(tmp_path / "out"), "--no-preview",
                     "--outputs", "object_path_length,label"]) == 0
    channels, _ = read_exr(tmp_path / "out" / "view_0000.exr")
    assert {"object_path_length.front", "object_path_length.back", "label"} <= set(channels)
    np.testing.assert_array_equal(channels["label"], out["label"][0])
