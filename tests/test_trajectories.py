"""Helical and ASTRA ``cone_vec`` geometries (docs/scene-format.md) against constructions by hand:
sources on the helix in closed form, detector pixels placed by the vectors' definition, and a
rendered sphere against its closed-form chords along rays built from those constructions (not
from the matrices under test).
"""

from __future__ import annotations

import numpy as np
import pytest

from analytic import scene_dict, sphere_chord
from xray_projector.compute import SceneError, load_scene, render, toolkit_geometry
from xray_projector.compute.geometry import Geometry, circular_angles, circular_matrices, source_position
from xray_projector.compute.loading import read_geometry
from xray_projector.compute.reconstruction.fdk import astra_cone_vec
from xray_projector.compute.shapes.primitives import uv_sphere

SID, SDD = 800.0, 1200.0
DETECTOR = (40, 30)
PIXEL = (1.5, 1.25)


def helical(**extra) -> dict:
    geometry = {"type": "helical", "sid": SID, "sdd": SDD, "detector": list(DETECTOR), "pixel_size": list(PIXEL)}
    geometry.update(extra)
    return geometry


def helix_source(angle_deg: float, z: float) -> np.ndarray:
    """At angle 0 the source is at (0, -sid) and turns counter-clockwise about +z."""
    a = np.radians(angle_deg)
    return np.array([SID * np.sin(a), -SID * np.cos(a), z])


def pixel_of(matrix, point) -> np.ndarray:
    h = matrix @ np.append(point, 1.0)
    assert h[2] > 0  # in front of the source
    return h[:2] / h[2]


def test_helical_sources_lie_on_the_helix_and_the_central_ray_stays_horizontal():
    # three turns of 7 views each, backwards, 30 mm per turn from z = -40
    geometry = read_geometry(helical(views=21, start_angle=10.0, arc=-1080.0, table_feed=30.0, start_z=-40.0), "t")
    assert geometry.views == 21
    for k, matrix in enumerate(geometry.matrices):
        angle = 10.0 - 1080.0 / 21 * k
        z = -40.0 + 30.0 * (1080.0 / 21 * k) / 360.0
        source = helix_source(angle, z)
        np.testing.assert_allclose(source_position(matrix), source, atol=1e-9)
        assert geometry.angles[k] == pytest.approx(angle)
        # the axis point at the source's height is on the principal point; a point h mm above
        # it is h * sdd / sid mm up the detector (rows run down)
        np.testing.assert_allclose(pixel_of(matrix, [0.0, 0.0, z]), [(DETECTOR[0] - 1) / 2, (DETECTOR[1] - 1) / 2],
                                   atol=1e-9)
        np.testing.assert_allclose(pixel_of(matrix, [0.0, 0.0, z + 10.0]),
                                   [(DETECTOR[0] - 1) / 2, (DETECTOR[1] - 1) / 2 - 10.0 * SDD / SID / PIXEL[1]],
                                   atol=1e-9)


def test_a_pitch_is_the_feed_in_detector_heights_at_the_isocentre():
    pitch = 1.5
    geometry = read_geometry(helical(views=8, arc=720.0, pitch=pitch), "t")
    feed = pitch * DETECTOR[1] * PIXEL[1] * SID / SDD  # 37.5 mm of the 30 rows of 1.25 mm, magnified 1.5
    heights = [source_position(m)[2] for m in geometry.matrices]
    np.testing.assert_allclose(heights, feed * np.arange(8) * 90.0 / 360.0, atol=1e-9)


@pytest.mark.parametrize("given, message", [({}, "neither"), ({"pitch": 1.0, "table_feed": 2.0}, "exactly one")])
def test_a_helix_needs_exactly_one_of_feed_and_pitch(given, message):
    with pytest.raises(SceneError, match=message):
        read_geometry(helical(views=4, **given), "scene.json: geometry")


def tilted_vectors() -> np.ndarray:
    """Two views of a detector tilted and turned against the central ray, built by hand."""
    rows = []
    for source, centre, tilt in (((0.0, -700.0, 30.0), (8.0, 450.0, 25.0), 0.3),
                                 ((650.0, 100.0, -20.0), (-500.0, -90.0, 60.0), -0.2)):
        source, centre = np.array(source), np.array(centre)
        normal = (centre - source) / np.linalg.norm(centre - source)
        side = np.cross(normal, [0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        down = np.cross(normal, side)
        u = PIXEL[0] * (np.cos(tilt) * side + np.sin(tilt) * normal)  # tilted out of the plane
        v = PIXEL[1] * (np.cos(tilt) * down - np.sin(tilt) * side)
        v -= (v @ u) / (u @ u) * u  # not needed by the format; keeps the pixels rectangular
        v *= PIXEL[1] / np.linalg.norm(v)
        rows.append(np.concatenate([source, centre, u, v]))
    return np.array(rows)


def vector_pixel_centre(row, i, j) -> np.ndarray:
    centre, u, v = row[3:6], row[6:9], row[9:12]
    return centre + (i - (DETECTOR[0] - 1) / 2) * u + (j - (DETECTOR[1] - 1) / 2) * v


def cone_vec(vectors, **extra) -> dict:
    """A cone_vec geometry dict; ``vectors`` rows, or a file name."""
    geometry = {"type": "cone_vec", "detector": list(DETECTOR), "pixel_size": list(PIXEL),
                "vectors": vectors if isinstance(vectors, str) else np.asarray(vectors).tolist()}
    geometry.update(extra)
    return geometry


def test_cone_vec_points_on_a_pixel_ray_land_on_that_pixel():
    vectors = tilted_vectors()
    geometry = read_geometry(cone_vec(vectors), "t")
    for row, matrix in zip(vectors, geometry.matrices):
        np.testing.assert_allclose(source_position(matrix), row[:3], atol=1e-9)
        for i, j in ((0, 0), (39, 0), (12, 21), (39, 29)):
            for fraction in (0.3, 0.8, 1.4):  # between source and detector, and beyond it
                point = row[:3] + fraction * (vector_pixel_centre(row, i, j) - row[:3])
                np.testing.assert_allclose(pixel_of(matrix, point), [i, j], atol=1e-7)


def test_cone_vec_of_a_circular_sweep_reads_back_to_its_matrices(tmp_path):
    angles = circular_angles(6, 15.0, 360.0)
    matrices = circular_matrices(SID, SDD, DETECTOR, PIXEL, angles, (0.5, -0.25))
    vectors = astra_cone_vec(Geometry(matrices, DETECTOR, PIXEL, None, angles), voxel_size=0.5)
    np.save(tmp_path / "vectors.npy", vectors)
    np.savetxt(tmp_path / "vectors.txt", vectors, header="ASTRA cone_vec, units of 0.5 mm")
    for given in (vectors.tolist(), "vectors.npy", "vectors.txt"):
        geometry = read_geometry(cone_vec(given, unit_mm=0.5), "t", tmp_path)
        for ours, theirs in zip(matrices, geometry.matrices):
            scale = np.linalg.norm(theirs[2, :3]) / np.linalg.norm(ours[2, :3])
            np.testing.assert_allclose(theirs / scale, ours, rtol=0, atol=1e-9 * np.abs(ours).max())


def test_cone_vec_refuses_a_pixel_size_other_than_its_vectors_and_a_degenerate_view(tmp_path):
    vectors = tilted_vectors()
    with pytest.raises(SceneError, match=r"view 0: \|u\| and \|v\| are 1.5 and 1.25 mm, but pixel_size is"):
        read_geometry(cone_vec(vectors, pixel_size=[1.0, 1.0]), "scene.json: geometry")
    flat = vectors.copy()
    flat[1, 9:12] = flat[1, 6:9] * PIXEL[1] / PIXEL[0]  # v parallel to u
    with pytest.raises(SceneError, match="scene.json: geometry: view 1: u and v are parallel"):
        read_geometry(cone_vec(flat), "scene.json: geometry")
    (tmp_path / "bad.txt").write_text("1 2 3\n4 five 6\n")
    with pytest.raises(SceneError, match="field 'vectors': bad.txt line 2 holds something other than numbers"):
        read_geometry(cone_vec("bad.txt"), "scene.json: geometry", tmp_path)
    (tmp_path / "empty.txt").write_text("# nothing but a comment\n")
    with pytest.raises(SceneError, match="empty.txt holds no rows of numbers"):
        read_geometry(cone_vec("empty.txt"), "scene.json: geometry", tmp_path)
    (tmp_path / "short.txt").write_text("1 2 3 4 5 6 7 8 9 10 11 12\n1 2 3\n")
    with pytest.raises(SceneError, match="rows of different lengths"):
        read_geometry(cone_vec("short.txt"), "scene.json: geometry", tmp_path)


CENTRE, RADIUS = np.array([3.0, -4.0, 28.0]), 10.0  # in view of every view below


def sphere_scene(geometry: dict) -> dict:
    vertices, triangles = uv_sphere(tuple(CENTRE), RADIUS, 48, 96)
    return scene_dict([("ball", "water", 0, vertices, triangles)], {"water": 1.0}, geometry)


def assert_sphere_chords(line_integral, source, pixel_centres):
    """Between the chords of the tessellation's inscribed ball and of the sphere, along the rays
    from ``source`` through ``pixel_centres`` (H, W, 3)."""
    directions = pixel_centres - source
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    origins = np.broadcast_to(source, directions.shape)
    vertices, triangles = uv_sphere(tuple(CENTRE), RADIUS, 48, 96)
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    normals = np.cross(b - a, c - a)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    inner = float(np.min(np.abs(np.einsum("ij,ij->i", a - CENTRE, normals))))
    high = sphere_chord(origins, directions, CENTRE, RADIUS)
    low = sphere_chord(origins, directions, CENTRE, inner)
    assert np.count_nonzero(low > 5.0) > 50  # the sphere is well in view
    assert np.all(line_integral <= high + 1e-3)
    assert np.all(line_integral >= low - 1e-3)


def test_a_sphere_in_a_helical_view_has_its_closed_form_chords():
    angle, z = 50.0, 20.0 + 45.0 * 130.0 / 360.0  # the second view: 130 degrees on from -80
    scene = load_scene(sphere_scene(helical(views=3, start_angle=-80.0, arc=260.0, table_feed=45.0, start_z=20.0)))
    out = render(scene, outputs=("line_integral",))["line_integral"][1]
    source = helix_source(angle, z)
    a = np.radians(angle)
    e_u, e_v, e_w = np.array([np.cos(a), np.sin(a), 0.0]), np.array([0.0, 0.0, -1.0]), -source * [1, 1, 0] / SID
    j, i = np.mgrid[0:DETECTOR[1], 0:DETECTOR[0]]
    centres = (source + SDD * e_w + ((i - (DETECTOR[0] - 1) / 2) * PIXEL[0])[..., None] * e_u
               + ((j - (DETECTOR[1] - 1) / 2) * PIXEL[1])[..., None] * e_v)
    assert_sphere_chords(out, source, centres)


def test_a_sphere_in_a_tilted_cone_vec_view_has_its_closed_form_chords():
    vectors = tilted_vectors()
    out = render(load_scene(sphere_scene(cone_vec(vectors))), outputs=("line_integral",))["line_integral"]
    j, i = np.mgrid[0:DETECTOR[1], 0:DETECTOR[0]]
    for k, row in enumerate(vectors):
        assert_sphere_chords(out[k], row[:3], vector_pixel_centre(row, i[..., None], j[..., None]))


def rtk_geometry(tmp_path, xml: str) -> Geometry:
    (tmp_path / "g.xml").write_text(xml)
    return read_geometry({"type": "rtk", "file": "g.xml", "detector": list(DETECTOR), "pixel_size": list(PIXEL)},
                         "scene.json: geometry", tmp_path)


def test_a_hand_written_rtk_file_of_shared_values_is_the_circular_sweep(tmp_path):
    # no <Matrix>: top-level values for every projection, one projection overriding the sid
    geometry = rtk_geometry(tmp_path, "<RTKThreeDCircularGeometry version='3'><SourceToIsocenterDistance>800"
                            "</SourceToIsocenterDistance><SourceToDetectorDistance>1200</SourceToDetectorDistance>"
                            "<Projection><GantryAngle>0</GantryAngle></Projection><Projection><GantryAngle>90"
                            "</GantryAngle><SourceToIsocenterDistance>700</SourceToIsocenterDistance></Projection>"
                            "</RTKThreeDCircularGeometry>")
    np.testing.assert_allclose(source_position(geometry.matrices[0]), [0.0, -800.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(source_position(geometry.matrices[1]), [700.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(pixel_of(geometry.matrices[0], [10.0, 0.0, 20.0]),
                               [(DETECTOR[0] - 1) / 2 + 15.0 / PIXEL[0], (DETECTOR[1] - 1) / 2 - 30.0 / PIXEL[1]])


@pytest.mark.parametrize("xml, message", [
    ("<geometry/>", "is not an RTK geometry"),
    ("<RTKThreeDCircularGeometry/>", "holds no <Projection>"),
    ("<RTKThreeDCircularGeometry><Projection><GantryAngle>0</GantryAngle></Projection></RTKThreeDCircularGeometry>",
     "projection 0: missing <SourceToIsocenterDistance>"),
    ("<RTKThreeDCircularGeometry><RadiusCylindricalDetector>1200</RadiusCylindricalDetector>"
     "</RTKThreeDCircularGeometry>", "cylindrical detector"),
    ("<RTKThreeDCircularGeometry><SourceToIsocenterDistance>800</SourceToIsocenterDistance><SourceToDetectorDistance>"
     "0</SourceToDetectorDistance><Projection><GantryAngle>0</GantryAngle></Projection></RTKThreeDCircularGeometry>",
     "parallel beam"),
    ("<RTKThreeDCircularGeometry><Projection><GantryAngle>x</GantryAngle>", "not an XML file"),
])
def test_rtk_files_it_cannot_read_are_refused_in_one_line_naming_the_file(tmp_path, xml, message):
    with pytest.raises(SceneError, match=f"scene.json: geometry: field 'file': .*{message}"):
        rtk_geometry(tmp_path, xml)


def test_geometry_files_are_found_beside_the_scene_and_only_there(tmp_path):
    import json

    (tmp_path / "scans").mkdir()
    np.save(tmp_path / "scans" / "vectors.npy", tilted_vectors())
    np.save(tmp_path / "outside.npy", tilted_vectors())
    for name, error in (("vectors.npy", None), ("../outside.npy", "lies outside the scene's folder")):
        scene = tmp_path / "scans" / "scene.json"
        scene.write_text(json.dumps(sphere_scene(cone_vec(name))))
        if error is None:
            assert load_scene(scene).geometry.views == 2
        else:
            with pytest.raises(SceneError, match=f"scene.json: geometry: field 'vectors': .*{error}"):
                load_scene(scene)


RTK_TWO_VIEWS = ("<RTKThreeDCircularGeometry version='3'><SourceToIsocenterDistance>{sid}</SourceToIsocenterDistance>"
                 "<SourceToDetectorDistance>1200</SourceToDetectorDistance><Projection><GantryAngle>0</GantryAngle>"
                 "</Projection><Projection><GantryAngle>90</GantryAngle></Projection></RTKThreeDCircularGeometry>")


def counted_parses(monkeypatch, parser: str) -> list:
    """The files ``toolkit_geometry``'s ``parser`` really reads from now on."""
    parsed, real = [], getattr(toolkit_geometry, parser)
    monkeypatch.setattr(toolkit_geometry, parser, lambda path, label: parsed.append(path.name) or real(path, label))
    return parsed


def test_a_cone_vec_file_is_parsed_once_while_unchanged_and_anew_once_edited(tmp_path, monkeypatch):
    parsed = counted_parses(monkeypatch, "_vector_table_from_file")
    vectors = tilted_vectors()
    np.savetxt(tmp_path / "vectors.txt", vectors, fmt="%.17g")
    inline = read_geometry(cone_vec(vectors), "t")  # the truth: the same rows given in the scene
    toolkit_geometry.read_vector_table(tmp_path / "vectors.txt", "t")[:] = 0.0  # a caller changing its copy
    for _ in range(3):
        np.testing.assert_array_equal(read_geometry(cone_vec("vectors.txt"), "t", tmp_path).matrices, inline.matrices)
    assert parsed == ["vectors.txt"]
    np.savetxt(tmp_path / "vectors.txt", vectors[:1], fmt="%.17g")
    assert read_geometry(cone_vec("vectors.txt"), "t", tmp_path).views == 1
    assert parsed == ["vectors.txt"] * 2


def test_an_rtk_file_is_parsed_once_while_unchanged_and_anew_once_edited(tmp_path, monkeypatch):
    parsed = counted_parses(monkeypatch, "_rtk_projections_from_file")
    given = {"type": "rtk", "file": "g.xml", "detector": list(DETECTOR), "pixel_size": list(PIXEL)}
    for sid in ("800", "650.5"):  # the edit changes the size: timestamps may not tell writes a few ms apart
        (tmp_path / "g.xml").write_text(RTK_TWO_VIEWS.format(sid=sid))
        for _ in range(2):
            geometry = read_geometry(given, "t", tmp_path)
            np.testing.assert_allclose(source_position(geometry.matrices[1]), [float(sid), 0.0, 0.0], atol=1e-9)
    assert parsed == ["g.xml"] * 2


def test_a_bad_geometry_file_is_refused_every_time(tmp_path, monkeypatch):
    parsed = counted_parses(monkeypatch, "_rtk_projections_from_file")
    for _ in range(2):
        with pytest.raises(SceneError, match="holds no <Projection>"):
            rtk_geometry(tmp_path, "<RTKThreeDCircularGeometry/>")
    assert len(parsed) == 2
