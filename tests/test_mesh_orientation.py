"""Issue 13, item 2: every connected component of a mesh object is oriented on its own.

A component's nesting depth is the number of other components of the same object that
enclose it; even depth is solid (outward), odd depth a cavity (inward). A component wound
against its depth is flipped with a warning naming the object and the component. The
rendered path lengths are held to closed-form box chords (``analytic.box_chord``).
"""

import logging
from dataclasses import replace

import numpy as np
import pytest

from analytic import box_chord, matrices_geometry, pixel_rays, scene_dict
from xray_projector.compute import SceneError, load_scene, render
from xray_projector.compute.opencl.projector import Projector
from xray_projector.compute.reference import reference_view
from xray_projector.compute.shapes.mesh import orient_closed_mesh, signed_volume
from xray_projector.compute.shapes.primitives import box, uv_sphere

TOL_MM = 1e-3
SIZE = 48
# source at the origin looking down +z: pixel (i, j) sees x / z = (i - 24) / 50, y / z = (j - 24) / 50
MATRIX = np.array([[50.0, 0.0, 24.0, 0.0], [0.0, 50.0, 24.0, 0.0], [0.0, 0.0, 1.0, 0.0]])

SMALL = ((-30.0, -8.0, 110.0), (-12.0, 8.0, 130.0))  # seen at pixels i of about 10 to 19
LARGE = ((10.0, -20.0, 95.0), (40.0, 20.0, 150.0))  # seen at pixels i of about 27 to 45


def merged(*parts):
    """One mesh of boxes: parts are (min_corner, max_corner, inward)."""
    vertices, triangles = [], []
    for lo, hi, inward in parts:
        v, t = box(lo, hi)
        triangles.append((t[:, ::-1] if inward else t) + sum(len(x) for x in vertices))
        vertices.append(v)
    return np.concatenate(vertices), np.concatenate(triangles)


def path_length(vertices, triangles, name="parts"):
    scene = load_scene(scene_dict([(name, "water", 0, vertices, triangles)], {"water": 1.0},
                                  matrices_geometry([MATRIX], (SIZE, SIZE))))
    return render(scene, outputs=("path_length",))["path_length.water"][0]


def chord(lo, hi):
    o, d = pixel_rays(MATRIX, SIZE, SIZE)
    return box_chord(o, d, np.array(lo), np.array(hi))


def orientation_warnings(caplog):
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


@pytest.mark.parametrize("inward", ["small", "large"])
def test_disjoint_boxes_wound_oppositely_both_keep_their_chords(inward, caplog):
    """Two disjoint closed boxes in one object, one wound inward: both are solid."""
    vertices, triangles = merged((*SMALL, inward == "small"), (*LARGE, inward == "large"))
    small, large = chord(*SMALL), chord(*LARGE)
    assert np.count_nonzero(small > 1.0) > 50 and np.count_nonzero(large > 1.0) > 50
    assert not np.any((small > 0) & (large > 0))  # every ray crosses one box at most
    with caplog.at_level(logging.WARNING):
        out = path_length(vertices, triangles, name="merged_parts")
    np.testing.assert_allclose(out, small + large, rtol=0, atol=TOL_MM)
    messages = orientation_warnings(caplog)
    assert len(messages) == 1
    index = 0 if inward == "small" else 1
    assert "merged_parts" in messages[0]
    assert f"component {index}" in messages[0] and "12 triangles" in messages[0]


def test_orient_returns_each_component_outward():
    vertices, triangles = merged((*SMALL, False), (*LARGE, True))
    oriented = orient_closed_mesh(vertices, triangles, "parts")
    np.testing.assert_array_equal(oriented[:12], triangles[:12])
    np.testing.assert_array_equal(oriented[12:], triangles[12:, ::-1])
    assert signed_volume(vertices, oriented[12:]) > 0 and signed_volume(vertices, oriented[:12]) > 0


def test_equal_boxes_wound_oppositely_are_not_an_empty_mesh():
    """Total signed volume 0, but two solid boxes."""
    other = ((-30.0 + 42.0, -8.0, 110.0), (-12.0 + 42.0, 8.0, 130.0))
    vertices, triangles = merged((*SMALL, False), (*other, True))
    out = path_length(vertices, triangles)
    np.testing.assert_allclose(out, chord(*SMALL) + chord(*other), rtol=0, atol=TOL_MM)


OUTER = ((-30.0, -30.0, 100.0), (30.0, 30.0, 170.0))
MIDDLE = ((-18.0, -18.0, 112.0), (18.0, 18.0, 156.0))
INNER = ((-8.0, -8.0, 124.0), (8.0, 8.0, 140.0))


def test_reversed_box_inside_a_box_is_a_cavity(caplog):
    vertices, triangles = merged((*OUTER, False), (*MIDDLE, True))
    with caplog.at_level(logging.WARNING):
        out = path_length(vertices, triangles)
    assert orientation_warnings(caplog) == []
    expected = chord(*OUTER) - chord(*MIDDLE)
    assert np.count_nonzero(chord(*MIDDLE) > 1.0) > 50
    np.testing.assert_allclose(out, expected, rtol=0, atol=TOL_MM)


def test_cavity_listed_before_its_container(caplog):
    vertices, triangles = merged((*MIDDLE, True), (*OUTER, False))
    with caplog.at_level(logging.WARNING):
        out = path_length(vertices, triangles)
    assert orientation_warnings(caplog) == []
    np.testing.assert_allclose(out, chord(*OUTER) - chord(*MIDDLE), rtol=0, atol=TOL_MM)


def test_box_inside_a_cavity_is_solid_again(caplog):
    """Three nested boxes, outward / inward / outward: depth 0 and 2 solid, depth 1 a cavity."""
    vertices, triangles = merged((*OUTER, False), (*MIDDLE, True), (*INNER, False))
    with caplog.at_level(logging.WARNING):
        out = path_length(vertices, triangles)
    assert orientation_warnings(caplog) == []
    expected = chord(*OUTER) - chord(*MIDDLE) + chord(*INNER)
    assert np.count_nonzero(chord(*INNER) > 1.0) > 10
    np.testing.assert_allclose(out, expected, rtol=0, atol=TOL_MM)


def test_nested_boxes_wound_against_their_depth_are_flipped(caplog):
    """Three nested boxes, inward / outward / inward: every one is flipped, with a warning each."""
    vertices, triangles = merged((*OUTER, True), (*MIDDLE, False), (*INNER, True))
    with caplog.at_level(logging.WARNING):
        out = path_length(vertices, triangles, name="shells")
    messages = orientation_warnings(caplog)
    assert len(messages) == 3
    for index, message in enumerate(messages):
        assert "shells" in message and f"component {index}" in message
    expected = chord(*OUTER) - chord(*MIDDLE) + chord(*INNER)
    np.testing.assert_allclose(out, expected, rtol=0, atol=TOL_MM)


def test_overlapping_outward_parts_are_not_nested(caplog):
    """Two outward boxes that overlap (merged parts): neither encloses the other, both stay solid."""
    a = ((-20.0, -10.0, 110.0), (5.0, 10.0, 140.0))
    b = ((-5.0, -12.0, 100.0), (20.0, 12.0, 150.0))
    vertices, triangles = merged((*a, False), (*b, False))
    with caplog.at_level(logging.WARNING):
        oriented = orient_closed_mesh(vertices, triangles, "overlap")
    assert orientation_warnings(caplog) == []
    np.testing.assert_array_equal(oriented, triangles)


def test_sphere_inside_sphere_nesting_and_one_component_message(caplog):
    outer_v, outer_t = uv_sphere((0.0, 0.0, 130.0), 30.0, 24, 48)
    inner_v, inner_t = uv_sphere((3.0, -2.0, 128.0), 12.0, 16, 32)
    vertices = np.concatenate([outer_v, inner_v])
    triangles = np.concatenate([outer_t, inner_t + len(outer_v)])  # both outward: the inner one is flipped
    with caplog.at_level(logging.WARNING):
        oriented = orient_closed_mesh(vertices, triangles, "ball")
    messages = orientation_warnings(caplog)
    assert len(messages) == 1 and "ball" in messages[0] and "component 1" in messages[0]
    assert f"{len(inner_t)} triangles" in messages[0]
    assert signed_volume(vertices, oriented[len(outer_t):]) < 0
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        orient_closed_mesh(outer_v, outer_t[:, ::-1], "ball")
    assert "inside out" in caplog.text and "ball" in caplog.text  # a one-component mesh keeps its message


def test_closed_and_volume_checks_keep_their_messages():
    vertices, triangles = box()
    with pytest.raises(SceneError, match="not closed or not consistently oriented"):
        orient_closed_mesh(vertices, triangles[:-1], "open")
    flat = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    with pytest.raises(SceneError, match="encloses no volume"):
        orient_closed_mesh(flat, np.array([[0, 1, 2], [0, 2, 1]]), "flat")


def test_an_inside_out_part_reaching_the_projector_is_reported_as_unpaired(caplog):
    """A count that goes below zero and comes back (exit, then entry) balances at the end of
    the ray, yet its segment has no owner: the projector and the float64 reference must both
    report those rays, and only those (the box's outward twin reports none)."""
    outward = load_scene(scene_dict([("part", "water", 0, *merged((*LARGE, False)))], {"water": 1.0},
                                    matrices_geometry([MATRIX], (SIZE, SIZE))))
    part = outward.objects[0]
    inside_out = replace(outward, objects=[replace(part, triangles=part.triangles[:, ::-1].copy())])
    chords = box_chord(*pixel_rays(MATRIX, SIZE, SIZE), *LARGE)

    for scene, expected in ((outward, 0), (inside_out, int(np.count_nonzero(chords > TOL_MM)))):
        projector = Projector()
        with caplog.at_level(logging.WARNING):
            projector.render(scene, outputs=("line_integral",))
        reference = reference_view(scene, 0)
        assert reference["unpaired"] == expected
        assert projector.stats.unpaired_pixels == expected
    assert "unpaired" in caplog.text
