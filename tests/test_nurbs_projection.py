"""NURBS scenes through the float64 reference ray caster (compute.reference).

The exact-quadric phantom has closed-form projections: with the default
chord tolerance (0.05 mm) the line integrals agree except on rays grazing a
surface, where any tessellation moves the chord a lot. The heart phantom's
23 moving, overlapping surfaces must give no unpaired entry/exit anywhere.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from xray_projector.compute import load_scene, reference  # the package's own: an import error fails
from xray_projector.compute.geometry import ray_directions, source_position
from xray_projector.compute.shapes.nurbs.surface import apply_default_tolerance
from xray_projector.compute.shapes.nurbs.library import ellipsoid_chord

SAMPLES = Path(__file__).resolve().parent.parent / "sample_scenes"


def pixel_subset(geometry, step):
    jj, ii = np.mgrid[0 : geometry.height : step, 0 : geometry.width : step]
    return np.stack([ii.ravel(), jj.ravel()], axis=1)


@pytest.mark.parametrize("view", [0, 37])
def test_ellipsoid_phantom_matches_closed_form(view):
    scene = load_scene(SAMPLES / "ellipsoid_phantom.json")
    assert apply_default_tolerance(scene) == pytest.approx(0.05)
    analytic = json.loads((SAMPLES / "ellipsoid_phantom_analytic.json").read_text())["objects"]
    pixels = pixel_subset(scene.geometry, 8)
    got = reference.reference_view(scene, view, pixels)
    assert got["unpaired"] == 0
    m = scene.geometry.matrices[view]
    source = source_position(m)
    d = ray_directions(m, scene.geometry.width, scene.geometry.height)[pixels[:, 1], pixels[:, 0]]
    body = analytic[0]
    lengths = {}
    grazing = np.zeros(len(d), dtype=bool)
    for a in analytic:
        rot = np.array(a["rotation"])
        lengths[a["name"]] = ellipsoid_chord(np.broadcast_to(source, d.shape), d, a["center"], a["radii"], rot)
        lo = ((source - a["center"]) @ rot) / a["radii"]
        ld = (d @ rot) / a["radii"]
        closest = lo - ((ld @ lo) / (ld**2).sum(axis=1))[:, None] * ld
        grazing |= np.abs(np.linalg.norm(closest, axis=1) - 1.0) * min(a["radii"]) < 2.0
    # nested, disjoint inner objects of higher priority inside the body
    expected = body["mu"] * lengths["body"] + sum((a["mu"] - body["mu"]) * lengths[a["name"]] for a in analytic[1:])
    err = np.abs(got["line_integral"] - expected)
    assert grazing.mean() < 0.1
    assert err[~grazing].max() < 0.01
    assert err.mean() < 0.002
    # per material path lengths, e.g. the bone sphere
    bone = lengths["bone_sphere"]
    far = ~grazing
    assert np.abs(got["path_length.bone"] - bone)[far].max() < 0.5


def test_heart_phantom_rays_pair_up():
    scene = load_scene(SAMPLES / "heart_phantom.json")
    apply_default_tolerance(scene)
    pixels = pixel_subset(scene.geometry, 10)
    for view in (0, 200):
        got = reference.reference_view(scene, view, pixels)
        assert got["unpaired"] == 0
        assert got["line_integral"].max() > 1.0
        assert got["path_length.contrast"].max() > 2.0  # the coronaries show


def test_device_tessellation_feeds_the_projector_like_the_host_path():
    """Moving surfaces tessellated in float32 on the device, placed straight
    into the projector's vertex buffer, against the float64 host tessellation."""
    from xray_projector.compute.opencl.projector import Projector

    scene = load_scene(SAMPLES / "heart_phantom.json")
    views = [0, 90, 200]
    device = Projector(device_tessellation=True, batch_views=2)
    host = Projector(device_tessellation=False)
    a = device.render(scene, views=views, outputs=("line_integral", "path_length"))
    b = host.render(scene, views=views, outputs=("line_integral", "path_length"))
    assert device.stats.unpaired_pixels == 0 and host.stats.unpaired_pixels == 0
    np.testing.assert_allclose(a["line_integral"], b["line_integral"], atol=1e-3)
    for name in scene.material_names():
        # float32 vertices (about 2e-5 mm off) move grazing chords by up to a few microns
        assert np.max(np.abs(a[f"path_length.{name}"] - b[f"path_length.{name}"])) < 1e-2
        assert np.mean(np.abs(a[f"path_length.{name}"] - b[f"path_length.{name}"])) < 1e-5


def test_moving_surfaces_in_overlapped_batches_render_as_one_view_at_a_time():
    """The projector works out the next batch's moving meshes while the device draws the
    current one (issue 17): batches of two, the last one short, give the images of one view
    per batch bit for bit, report progress per batch, and match the float64 reference."""
    from xray_projector.compute.opencl.projector import Projector

    scene = load_scene(SAMPLES / "heart_phantom.json")
    views = [0, 45, 90, 135, 180]
    progress = []
    batched = Projector(batch_views=2).render(scene, views=views, outputs=("line_integral", "path_length"),
                                              progress=lambda done, total: progress.append((done, total)))
    single = Projector(batch_views=1).render(scene, views=views, outputs=("line_integral", "path_length"))
    assert progress == [(2, 5), (4, 5), (5, 5)]
    for key in single:
        np.testing.assert_array_equal(batched[key], single[key], err_msg=key)
    pixels = pixel_subset(scene.geometry, 10)
    expected = reference.reference_view(scene, 90, pixels)["line_integral"]
    got = batched["line_integral"][2][pixels[:, 1], pixels[:, 0]]
    assert expected.max() > 1.0
    np.testing.assert_allclose(got, expected, atol=1e-3)
