"""The OpenCL projector against closed-form chords and the float64 reference.

Every test runs on the default OpenCL device (PoCL's CPU device in CI).
"""

import logging

import numpy as np
import pytest

from analytic import (
    box_chord,
    circular_geometry,
    ellipsoid_chord,
    matrices_geometry,
    pixel_rays,
    scene_dict,
    sphere_chord,
    torus_chord,
    torus_tube_distance,
)
from xray_projector.compute import load_scene, render
from xray_projector.compute.shapes.primitives import box, ellipsoid, rotation_about, torus, uv_sphere
from xray_projector.compute.opencl.projector import Projector
from xray_projector.compute.reference import reference_view

TOL_MM = 1e-3  # path-length error allowed against float64 on every pixel


def inner_radius(vertices, triangles, center):
    """Distance from ``center`` to the nearest face plane: the mesh contains that ball."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return float(np.min(np.abs(np.einsum("ij,ij->i", a - center, n))))


def project(scene, **options):
    return render(scene, outputs=("line_integral", "intensity", "path_length"), **options)


@pytest.mark.parametrize("center", [(0.0, 0.0, 0.0), (-118.0, 0.0, 84.0)], ids=["center", "corner"])
def test_sphere_between_inscribed_and_circumscribed_chords(center):
    """A UV sphere lies inside its circumsphere and contains its insphere, so
    every chord is sandwiched between the two closed-form chords."""
    radius = 30.0
    vertices, triangles = uv_sphere(center, radius, 48, 96)
    r_in = inner_radius(vertices, triangles, np.array(center))
    geometry = circular_geometry(detector=(96, 72), pixel_size=(4.0, 4.0))
    scene = load_scene(scene_dict([("ball", "water", 0, vertices, triangles)], {"water": 1.0}, geometry))
    out = project(scene)["line_integral"][0]
    o, d = pixel_rays(scene.geometry.matrices[0], 96, 72)
    hi = sphere_chord(o, d, np.array(center), radius)
    lo = sphere_chord(o, d, np.array(center), r_in)
    assert np.all(out <= hi + TOL_MM)
    assert np.all(out >= lo - TOL_MM)
    assert np.count_nonzero(lo > 1.0) > 100  # the sphere is really in view
    if center[0] != 0.0:
        # its image covers the detector's top-left corner pixel
        assert out[0, 0] > 0.0 and out[-1, -1] == 0.0


def test_rotated_ellipsoid_between_scaled_analytic_ellipsoids():
    radii = np.array([40.0, 22.0, 15.0])
    rotation = rotation_about((1.0, 2.0, 0.5), 37.0)
    center = np.array([10.0, -5.0, 8.0])
    vertices, triangles = ellipsoid(center, radii, rotation, 40, 80)
    unit_v, unit_t = uv_sphere((0, 0, 0), 1.0, 40, 80)
    shrink = inner_radius(unit_v, unit_t, np.zeros(3))
    geometry = circular_geometry(detector=(80, 60), pixel_size=(3.0, 3.0), views=2, start_angle=20.0)
    scene = load_scene(scene_dict([("egg", "water", 0, vertices, triangles)], {"water": 1.0}, geometry))
    out = project(scene)["line_integral"]
    for k in range(2):
        o, d = pixel_rays(scene.geometry.matrices[k], 80, 60)
        hi = ellipsoid_chord(o, d, center, radii, rotation)
        lo = ellipsoid_chord(o, d, center, radii * shrink, rotation)
        assert np.all(out[k] <= hi + TOL_MM)
        assert np.all(out[k] >= lo - TOL_MM)


def test_torus_enters_and_leaves_twice():
    major, minor = 30.0, 10.0
    rotation = rotation_about((1.0, 0.0, 0.0), 90.0)  # ring faces the source at angle 0
    vertices, triangles = torus((0, 0, 0), major, minor, 128, 48, rotation)
    # Every surface point of the mesh lies within delta of the analytic tube.
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    w = np.random.default_rng(0).dirichlet((1, 1, 1), size=64)
    samples = np.einsum("sk,tkj->tsj", w, np.stack([a, b, c], axis=1)).reshape(-1, 3)
    dist = torus_tube_distance(np.concatenate([samples, vertices]), np.zeros(3), major, rotation)
    delta = float(np.max(np.abs(dist - minor))) * 1.05
    geometry = circular_geometry(detector=(64, 64), pixel_size=(2.0, 2.0))
    scene = load_scene(scene_dict([("ring", "water", 0, vertices, triangles)], {"water": 1.0}, geometry))
    out = project(scene)["line_integral"][0]
    o, d = pixel_rays(scene.geometry.matrices[0], 64, 64)
    hi = torus_chord(o, d, np.zeros(3), major, minor + delta, rotation)
    lo = torus_chord(o, d, np.zeros(3), major, minor - delta, rotation)
    assert np.all(out <= hi + TOL_MM) and np.all(out >= lo - TOL_MM)
    # Rays through both sides of the ring cross four surfaces.
    mid = out[32]
    assert mid[32] == 0.0  # the hole
    assert mid.max() > 1.9 * minor * 0.9


def test_nested_spheres_priorities():
    mu_outer, mu_inner = 0.02, 0.5
    outer = uv_sphere((0, 0, 0), 40.0, 48, 96)
    inner = uv_sphere((6.0, 0.0, 4.0), 15.0, 48, 96)
    geometry = circular_geometry(detector=(64, 48), pixel_size=(3.0, 3.0))
    scene = load_scene(
        scene_dict(
            [("water_ball", "water", 0, *outer), ("dense_core", "dense", 1, *inner)],
            {"water": mu_outer, "dense": mu_inner},
            geometry,
        )
    )
    out = project(scene)
    ref = reference_view(scene, 0)
    assert ref["unpaired"] == 0
    l_inner = ref["path_length.dense"]
    l_outer = ref["path_length.water"] + l_inner  # the whole outer chord
    expected = mu_outer * (l_outer - l_inner) + mu_inner * l_inner
    assert np.max(np.abs(out["line_integral"][0] - expected)) <= mu_inner * TOL_MM
    assert np.max(np.abs(out["path_length.dense"][0] - l_inner)) <= TOL_MM
    assert np.max(np.abs(out["path_length.water"][0] - (l_outer - l_inner))) <= TOL_MM
    # and the reference itself agrees with the closed form within the tessellation
    o, d = pixel_rays(scene.geometry.matrices[0], 64, 48)
    analytic_inner = sphere_chord(o, d, np.array([6.0, 0.0, 4.0]), 15.0)
    assert np.max(np.abs(l_inner - analytic_inner)) < 1.0


@pytest.mark.parametrize("strategy", ["local", "global"])
def test_partially_overlapping_objects_follow_priority(strategy):
    a = uv_sphere((-10.0, 0.0, 0.0), 25.0, 32, 64)
    b = box((0.0, -15.0, -15.0), (30.0, 15.0, 15.0))
    geometry = circular_geometry(detector=(64, 48), pixel_size=(3.0, 3.0), views=2, start_angle=30.0)
    for high in ("ball", "block"):
        objs = [("ball", "soft", 1 if high == "ball" else 0, *a), ("block", "bone", 1 if high == "block" else 0, *b)]
        scene = load_scene(scene_dict(objs, {"soft": 0.02, "bone": 0.05}, geometry))
        out = project(scene, strategy=strategy)
        for k in range(2):
            ref = reference_view(scene, k)
            assert ref["unpaired"] == 0
            for name in ("path_length.soft", "path_length.bone"):
                assert np.max(np.abs(out[name][k] - ref[name])) <= TOL_MM
            assert np.max(np.abs(out["line_integral"][k] - ref["line_integral"])) <= 0.05 * TOL_MM


def test_tessellated_sphere_matches_float64_reference_everywhere():
    vertices, triangles = uv_sphere((3.0, -2.0, 1.5), 45.0, 24, 48)
    geometry = circular_geometry(detector=(96, 72), pixel_size=(2.0, 2.0), views=3, start_angle=11.0)
    scene = load_scene(scene_dict([("ball", "water", 0, vertices, triangles)], {"water": 0.02}, geometry))
    projector = Projector(strategy="local")
    out = projector.render(scene, outputs=("line_integral", "path_length"))
    assert projector.stats.unpaired_pixels == 0
    for k in range(3):
        ref = reference_view(scene, k)
        assert ref["unpaired"] == 0
        error = np.abs(out["path_length.water"][k] - ref["path_length.water"])
        logging.getLogger(__name__).info("view %d: max path-length error %.3g mm", k, error.max())
        assert error.max() <= TOL_MM
        # no missing or doubled segment: hit/miss masks agree exactly
        assert np.array_equal(out["path_length.water"][k] > 0, ref["path_length.water"] > 0)


def lattice_box_scene():
    """A box whose corners and edges project exactly onto pixel centres.

    Source at the origin looking along +z, f = 100 px, principal point
    (20, 20): front face (z = 100) corners land on u, v in {12, 28}, back
    face (z = 200) corners on {16, 24}; face diagonals run through pixel
    centres too.
    """
    vertices, triangles = box((-8.0, -8.0, 100.0), (8.0, 8.0, 200.0))
    p = np.array([[100.0, 0.0, 20.0, 0.0], [0.0, 100.0, 20.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    return scene_dict([("cube", "water", 0, vertices, triangles)], {"water": 1.0}, matrices_geometry([p], (41, 41)))


def test_vertices_and_edges_on_pixel_centers():
    scene = load_scene(lattice_box_scene())
    screen = scene.objects[0].vertices @ scene.geometry.matrices[0][:, :3].T
    uv = screen[:, :2] / screen[:, 2:]
    assert np.array_equal(uv, np.round(uv))  # the premise: exact lattice points
    for strategy in ("local", "global"):
        projector = Projector(strategy=strategy)
        out = projector.render(scene)["line_integral"][0]
        assert projector.stats.unpaired_pixels == 0
        # The rule counts a centre on an edge as the ray nudged towards +u, then +v.
        jj, ii = np.mgrid[0:41, 0:41].astype(np.float64)
        d = np.stack([(ii + 1e-7 - 20.0) / 100.0, (jj + 1e-11 - 20.0) / 100.0, np.ones_like(ii)], axis=-1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        expected = box_chord(np.zeros_like(d), d, np.array([-8.0, -8.0, 100.0]), np.array([8.0, 8.0, 200.0]))
        assert np.max(np.abs(out - expected)) <= TOL_MM
        assert np.count_nonzero(out) == np.count_nonzero(expected > 1e-6) or np.allclose(out, expected, atol=TOL_MM)


def test_first_fragment_is_not_lost():
    """A box that covers exactly one pixel centre makes exactly two fragments,
    stored at nodes 0 and 1; both must reach the resolve."""
    vertices, triangles = box((-0.3, -0.3, 100.0), (0.3, 0.3, 105.0))
    p = np.array([[100.0, 0.0, 5.0, 0.0], [0.0, 100.0, 5.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    scene = load_scene(scene_dict([("speck", "water", 0, vertices, triangles)], {"water": 1.0},
                                  matrices_geometry([p], (11, 11))))
    for strategy in ("local", "global"):
        projector = Projector(strategy=strategy)
        out = projector.render(scene)["line_integral"][0]
        assert projector.stats.views[0].fragments == 2
        assert out[5, 5] == pytest.approx(5.0, abs=1e-5)
        assert np.count_nonzero(out) == 1


def organ_like_scene(views=2, detector=(80, 60)):
    body = ellipsoid((0, 0, 0), (70, 45, 60), None, 24, 48)
    heart = ellipsoid((10, 5, 8), (28, 22, 25), rotation_about((1, 1, 0), 30), 24, 48)
    blood = ellipsoid((12, 6, 8), (16, 12, 14), rotation_about((1, 1, 0), 30), 20, 40)
    spine = box((-8, 25, -55), (8, 40, 55))
    vessel = torus((0, 0, 20), 22, 4, 64, 16)
    objs = [
        ("body", "soft", 0, *body), ("heart", "muscle", 1, *heart), ("blood", "blood", 2, *blood),
        ("spine", "bone", 3, *spine), ("vessel", "contrast", 4, *vessel),
    ]
    mats = {"soft": 0.019, "muscle": 0.0203, "blood": 0.0205, "bone": 0.049, "contrast": 0.077}
    return load_scene(scene_dict(objs, mats, circular_geometry(detector=detector, pixel_size=(4.0, 4.0), views=views)))


def test_tiny_append_buffer_gives_the_same_image():
    scene = organ_like_scene()
    big = Projector(strategy="local").render(scene, outputs=("line_integral", "path_length"))
    small_projector = Projector(strategy="local", initial_fragments_per_pixel=0.01, min_fragments=16)
    small = small_projector.render(scene, outputs=("line_integral", "path_length"))
    assert all(v.reruns >= 1 for v in small_projector.stats.views)
    tiled_projector = Projector(strategy="global", max_fragments=3000, min_fragments=16)
    tiled = tiled_projector.render(scene, outputs=("line_integral", "path_length"))
    assert all(v.tiles > 1 for v in tiled_projector.stats.views)
    for key in big:
        np.testing.assert_array_equal(small[key], big[key])
        np.testing.assert_allclose(tiled[key], big[key], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("pinned", [False, True], ids=["pageable", "pinned"])
def test_a_batch_redrawn_after_the_next_one_was_enqueued_gives_the_same_images(pinned):
    """render checks a batch's counters only once the next batch is enqueued: a view that
    overflowed is redrawn after the next batch's moving vertices, runs and view parameters
    replaced its own (the beating heart: every view at its own time)."""
    from pathlib import Path

    scene = load_scene(Path(__file__).resolve().parent.parent / "sample_scenes" / "heart_phantom.json")
    views = [0, 45, 90, 135, 180, 225]
    outputs = ("line_integral", "path_length")
    truth = Projector().render(scene, views=views, outputs=outputs)
    small = Projector(batch_views=2, initial_fragments_per_pixel=0.01, min_fragments=16)
    small.pinned_staging = pinned
    images = small.render(scene, views=views, outputs=outputs)
    assert small.stats.views[0].reruns >= 1 and small.stats.views[2].reruns >= 1
    assert len(set(scene.geometry.times[views])) == len(views)
    for key in truth:
        np.testing.assert_array_equal(images[key], truth[key])
    small.release_staging()


def test_the_large_triangle_threshold_changes_no_pixel(monkeypatch):
    """device.large_triangle_pixels picks which kernel draws a triangle, not what it draws:
    the default threshold and 16 (most of this scene's triangles then go to rasterize_large)
    give the same images."""
    from xray_projector.compute.opencl import projector as projector_module

    scene = organ_like_scene()
    outputs = ("line_integral", "path_length")
    default = Projector(strategy="local").render(scene, outputs=outputs)
    monkeypatch.setattr(projector_module, "large_triangle_pixels", lambda _device: 16)
    small = Projector(strategy="local").render(scene, outputs=outputs)
    for key in default:
        np.testing.assert_array_equal(small[key], default[key])


def test_long_pixel_lists_use_scratch_and_match_private_sort():
    scene = organ_like_scene(views=1)
    short = Projector(strategy="local", private_capacity=2)  # forces the scratch path almost everywhere
    out_short = short.render(scene, outputs=("line_integral", "path_length"))
    assert short.stats.views[0].scratch_words > 0
    out_long = Projector(strategy="local").render(scene, outputs=("line_integral", "path_length"))
    for key in out_long:
        np.testing.assert_array_equal(out_short[key], out_long[key])


def test_global_and_local_strategies_agree_and_are_deterministic():
    scene = organ_like_scene()
    a = render(scene, strategy="local", outputs=("line_integral", "path_length"))
    b = render(scene, strategy="global", outputs=("line_integral", "path_length"))
    c = render(scene, strategy="global", outputs=("line_integral", "path_length"))
    for key in a:
        np.testing.assert_allclose(a[key], b[key], rtol=1e-5, atol=1e-7)
        np.testing.assert_array_equal(b[key], c[key])  # bit-identical across runs


def test_auto_strategy_is_the_devices_own_and_draws_the_same_images():
    """strategy="auto" (the default) is local on a GPU, global on a CPU (device.rasterize_strategy,
    by CL_DEVICE_TYPE), and every strategy gives bit-identical images: the resolve sorts each
    pixel's list, so the order the rasterizer appended in does not matter."""
    import pyopencl as cl

    auto = Projector()
    kind_is_gpu = bool(auto.device.type & cl.device_type.GPU)
    assert auto.strategy == ("local" if kind_is_gpu else "global")
    scene = organ_like_scene()
    outputs = ("line_integral", "path_length")
    images = {s: Projector(auto.device, strategy=s).render(scene, outputs=outputs) for s in ("local", "global")}
    drawn = auto.render(scene, outputs=outputs)
    assert drawn["line_integral"].max() > 1.0  # the organs are drawn, not a blank image
    for strategy, other in images.items():
        for key in drawn:
            np.testing.assert_array_equal(drawn[key], other[key], err_msg=f"{strategy}: {key}")


def test_organ_scene_matches_reference():
    scene = organ_like_scene(views=1)
    out = render(scene, outputs=("line_integral", "intensity", "path_length"))
    ref = reference_view(scene, 0)
    assert ref["unpaired"] == 0
    for name in scene.material_names():
        assert np.max(np.abs(out[f"path_length.{name}"][0] - ref[f"path_length.{name}"])) <= TOL_MM
    np.testing.assert_allclose(out["intensity"][0], np.exp(-ref["line_integral"]), rtol=1e-5)


def test_inside_out_mesh_is_flipped_with_a_notice(caplog):
    vertices, triangles = uv_sphere((0, 0, 0), 20.0, 16, 32)
    geometry = circular_geometry(detector=(32, 24), pixel_size=(4.0, 4.0))
    right = load_scene(scene_dict([("ball", "water", 0, vertices, triangles)], {"water": 1.0}, geometry))
    with caplog.at_level(logging.WARNING):
        flipped = load_scene(scene_dict([("ball", "water", 0, vertices, triangles[:, ::-1])], {"water": 1.0}, geometry))
    assert "inside out" in caplog.text and "ball" in caplog.text
    np.testing.assert_array_equal(render(flipped)["line_integral"], render(right)["line_integral"])


def test_zero_area_and_edge_on_triangles_keep_pairing():
    """A frustum whose side faces lie in planes through the source, so they
    project to zero-area lines (along pixel columns 15 and 17 and rows 15
    and 17), plus collapsed triangles added to the mesh."""
    vertices, triangles = box((-10.0, -10.0, 100.0), (10.0, 10.0, 130.0))
    vertices[:, :2] *= vertices[:, 2:3] / 100.0
    # collapsed triangles: repeated corner indices and a sliver along an edge
    extra = np.array([[0, 0, 1], [1, 1, 1]])
    triangles = np.concatenate([triangles, extra])
    p = np.array([[10.0, 0.0, 16.0, 0.0], [0.0, 10.0, 16.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    scene = load_scene(scene_dict([("slab", "water", 0, vertices, triangles)], {"water": 1.0},
                                  matrices_geometry([p], (33, 33))))
    for strategy in ("local", "global"):
        projector = Projector(strategy=strategy)
        out = projector.render(scene)["line_integral"][0]
        assert projector.stats.unpaired_pixels == 0
        # Rays in the side planes count as nudged towards +u, then +v: the
        # frustum covers the half-open pixel square [15, 17) x [15, 17).
        jj, ii = np.mgrid[0:33, 0:33].astype(np.float64)
        tan_u, tan_v = (ii + 1e-7 - 16.0) / 10.0, (jj + 1e-11 - 16.0) / 10.0
        inside = (np.abs(tan_u) < 0.1) & (np.abs(tan_v) < 0.1)
        expected = np.where(inside, 30.0 * np.sqrt(1.0 + tan_u**2 + tan_v**2), 0.0)
        assert np.count_nonzero(inside) == 4
        assert np.max(np.abs(out - expected)) <= TOL_MM


def test_object_culling_draws_the_same_image_with_fewer_triangles():
    """Whole objects beyond the detector's edges or behind the source are not drawn:
    the image equals the float64 reference, and alternating culled and kept objects
    (several triangle runs per view) map every work-item to the right triangle."""
    geometry = circular_geometry(detector=(64, 48), pixel_size=(2.0, 2.0), views=4)
    # Detector half-width at the isocentre: 64 px * 2 mm * 800/1200 / 2 = 42.7 mm.
    centers = [(0.0, 0.0, 0.0), (300.0, 0.0, 0.0), (-20.0, 0.0, 10.0), (0.0, 0.0, -400.0), (25.0, 5.0, -15.0),
               (0.0, -1000.0, 0.0), (-41.0, 0.0, 0.0)]  # the last: partly in view at angle 0
    objects = [(f"ball{k}", "water", 0, *uv_sphere(c, 6.0, 8, 16)) for k, c in enumerate(centers)]
    scene = load_scene(scene_dict(objects, {"water": 0.02}, geometry))
    culling, drawing = Projector(), Projector(cull_objects=False)
    culled = culling.render(scene, outputs=("line_integral",))["line_integral"]
    drawn_triangles = [v.drawn_triangles for v in culling.stats.views]
    everything = drawing.render(scene, outputs=("line_integral",))["line_integral"]
    np.testing.assert_array_equal(culled, everything)
    per_ball = len(objects[0][4])
    assert drawn_triangles[0] == 4 * per_ball  # balls 1, 3 and 5 (beside, below, behind the source) culled
    assert all(v.drawn_triangles == 7 * per_ball for v in drawing.stats.views)
    for view in range(4):
        reference = reference_view(scene, view)["line_integral"]
        assert np.max(np.abs(culled[view] - reference)) < 1e-5
    assert culled[0, :, 0].max() > 0.0  # the ball at the edge is drawn where it shows


def test_prepared_scene_renders_chunks_like_one_call_and_refuses_another_scene():
    geometry = circular_geometry(detector=(40, 30), pixel_size=(3.0, 3.0), views=6)
    scene = load_scene(scene_dict([("ball", "water", 0, *uv_sphere((5.0, 0.0, 0.0), 20.0, 12, 24))],
                                  {"water": 0.02}, geometry))
    projector = Projector(batch_views=2)
    whole = projector.render(scene)["line_integral"]
    prepared = projector.prepare(scene)
    chunks = [projector.render(scene, views=[v, v + 1], prepared=prepared)["line_integral"] for v in (0, 2, 4)]
    np.testing.assert_array_equal(np.concatenate(chunks), whole)
    other = load_scene(scene_dict([("ball", "water", 0, *uv_sphere((5.0, 0.0, 0.0), 20.0, 12, 24))],
                                  {"water": 0.02}, geometry))
    with pytest.raises(ValueError, match="another scene"):
        projector.render(other, views=[0], prepared=prepared)


def test_batched_inverses_and_sources_equal_one_solve_per_view():
    """The projector inverts a batch's matrices in one call (issue 17): the values must be
    those of one call per view bit for bit, or the images would change with the batch size."""
    from xray_projector.compute.geometry import source_position
    from xray_projector.compute.opencl.projector import inverses_and_sources

    rng = np.random.default_rng(7)
    circular = organ_like_scene(views=16).geometry.matrices
    scaled = rng.normal(size=(16, 3, 4)) * 10.0 ** rng.uniform(-3, 3, (16, 1, 1))
    for matrices in (circular, scaled):
        inverses, sources = inverses_and_sources(matrices)
        for k, matrix in enumerate(matrices):
            assert np.array_equal(inverses[k], np.linalg.inv(matrix[:, :3]))
            assert np.array_equal(sources[k], source_position(matrix))
    inverses, sources = inverses_and_sources(circular)
    np.testing.assert_allclose(np.einsum("nij,njk->nik", inverses, circular[:, :, :3]),
                               np.broadcast_to(np.eye(3), (16, 3, 3)), atol=1e-12)
    # the circular orbit's sources: SID 800 mm from the isocenter (tests/analytic.py's default)
    np.testing.assert_allclose(np.linalg.norm(sources, axis=1), 800.0, rtol=1e-9)


@pytest.mark.parametrize("strategy", ["global", "local"])
def test_long_thin_triangles_draw_the_rows_they_cross(strategy):
    """A thin rod at a slant: its twelve triangles are 180 mm long and 3 mm wide, so their
    bounding boxes hold many centres outside them, in wide rows (row spans) and over the
    large-triangle limit. Path lengths follow the rod's closed-form chords, and the hit
    mask is the float64 reference's, pixel for pixel."""
    rotation = rotation_about((0.2, 1.0, 0.3), 31.0)  # tilted out of the orbit plane: across rows and columns
    lo, hi = np.array([-90.0, -1.5, -1.5]), np.array([90.0, 1.5, 1.5])
    vertices, triangles = box(lo, hi)
    geometry = circular_geometry(detector=(96, 72), pixel_size=(2.0, 2.0), views=2, start_angle=7.0)
    scene = load_scene(scene_dict([("rod", "water", 0, vertices @ rotation.T, triangles)], {"water": 0.02}, geometry))
    projector = Projector(strategy=strategy)
    out = projector.render(scene, outputs=("path_length",))["path_length.water"]
    assert projector.stats.unpaired_pixels == 0
    for k in range(2):
        origins, directions = pixel_rays(scene.geometry.matrices[k], 96, 72)
        expected = box_chord(origins @ rotation, directions @ rotation, lo, hi)  # in the rod's own frame
        assert np.count_nonzero((expected > 0).any(axis=1)) > 20  # the premise: the rod crosses many rows
        assert np.max(np.abs(out[k] - expected)) <= TOL_MM
        assert np.array_equal(out[k] > 0, reference_view(scene, k)["path_length.water"] > 0)
