"""XCAT-style .nrb files: exact round trip and line-numbered errors."""

import numpy as np
import pytest

from analytic import circular_geometry
from xray_projector.compute import SceneError, load_scene
from xray_projector.compute.scene.model import FORMAT_NAME, FORMAT_VERSION
from xray_projector.compute.shapes.nurbs.nrb import NrbSurface, parse_nrb, read_nrb, write_nrb
from xray_projector.compute.shapes.nurbs.library import ELLIPSOID_SPEC, ellipsoid_net, surface_from_spec

XCAT_LIKE = """\
lv_blood
5 :M Number of control points in U direction
4 :N Number of control points in V direction
U Knot Vector
0
0
0
0
0.5
1
1
1
1
V Knot Vector
0
0
0
0
1
1
1
1
Control Points
"""


def sample_text():
    rows = []
    for j in range(4):
        for i in range(5):
            rows.append(f"{i * 10.0} {j * 5.0} {((i - 2) ** 2 + j) * 0.5}")
    return XCAT_LIKE + "\n".join(rows) + "\n"


def test_reads_xcat_like_text():
    (s,) = parse_nrb(sample_text())
    assert s.name == "lv_blood" and s.shape == (5, 4) and s.order == (4, 4)
    # u varies fastest: line k is u = k % m, v = k // m
    np.testing.assert_array_equal(s.control_points[3, 2, :3], [30.0, 10.0, 1.5])
    assert np.all(s.control_points[..., 3] == 1.0)
    pts = s.patch().evaluate_grid([0.0, 1.0], [0.0, 1.0])
    np.testing.assert_allclose(pts[1, 1], s.control_points[-1, -1, :3])
    (t,) = parse_nrb(sample_text(), point_order="v_fastest")
    np.testing.assert_array_equal(t.control_points.reshape(-1, 4), s.control_points.transpose(1, 0, 2).reshape(-1, 4))


def test_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    net = rng.normal(size=(7, 5, 4)) * 37.123456789
    net[..., 3] = 1.0
    a = NrbSurface("heart one", np.array([0, 0, 0, 0, 1 / 3, 0.5, np.pi / 4, 1, 1, 1, 1.0]), np.array([0, 0, 0, 0, 0.1, 1, 1, 1, 1.0]), net)
    rat = rng.normal(size=(6, 4, 4))
    rat[..., 3] = rng.uniform(0.2, 2.0, (6, 4))
    b = NrbSurface("rational", np.array([0, 0, 0, 0.2, 0.6, 1, 1, 1.0]), np.array([0, 0, 1, 2, 3, 3.0]), rat)
    for order in ("u_fastest", "v_fastest"):
        path = tmp_path / f"x_{order}.nrb"
        write_nrb(path, [a, b], point_order=order)
        back = read_nrb(path, point_order=order)
        assert [s.name for s in back] == ["heart one", "rational"]
        for orig, got in zip((a, b), back):
            np.testing.assert_array_equal(got.knots_u, orig.knots_u)
            np.testing.assert_array_equal(got.knots_v, orig.knots_v)
            np.testing.assert_array_equal(got.control_points, orig.control_points)
        # write -> read -> write gives the same bytes
        again = tmp_path / "again.nrb"
        write_nrb(again, back, point_order=order)
        assert again.read_bytes() == path.read_bytes()
    assert "x y z" not in path.read_text()


def test_cyclic_surface_is_written_as_the_same_open_surface(tmp_path):
    s = surface_from_spec(ellipsoid_net((1, 2, 3), (30, 20, 10)), ELLIPSOID_SPEC)
    write_nrb(tmp_path / "e.nrb", [("sphere", s)])
    (back,) = read_nrb(tmp_path / "e.nrb")
    u = np.linspace(*s.u.domain, 41)
    v = np.linspace(*s.v.domain, 17)
    np.testing.assert_allclose(back.patch().evaluate_grid(u, v), s.evaluate_grid(u, v), atol=1e-12)


def broken(lines_changed):
    lines = sample_text().splitlines()
    for number, text in lines_changed.items():
        if text is None:
            lines[number - 1] = ""
        else:
            lines[number - 1] = text
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    "change,line,words",
    [
        ({2: "five :M"}, 2, "number of control points"),
        ({3: "4 :M"}, 3, "expected ':N'"),
        ({4: "W Knot Vector"}, 4, "expected 'U Knot Vector'"),
        ({7: "zero"}, 7, "expected a knot value or 'V Knot Vector'"),
        ({6: "0.7"}, 7, "must not decrease"),
        ({23: "Points"}, 23, "expected a knot value or 'Control Points'"),
        ({26: "1.0 2.0"}, 26, "expected 3 numbers"),
        ({30: "1.0 2.0 abc"}, 30, "expected 'x y z'"),
        ({14: "V vector"}, 14, "expected a knot value or 'V Knot Vector'"),
    ],
)
def test_malformed_files_name_the_line(tmp_path, change, line, words):
    path = tmp_path / "bad.nrb"
    path.write_text(broken(change))
    with pytest.raises(SceneError) as info:
        read_nrb(path)
    message = str(info.value)
    assert f"bad.nrb:{line}:" in message, message
    if words:
        assert words in message


def test_truncated_file(tmp_path):
    path = tmp_path / "short.nrb"
    path.write_text("\n".join(sample_text().splitlines()[:30]) + "\n")
    with pytest.raises(SceneError, match=r"short.nrb:30: unexpected end of file, expected control point 8 of 20"):
        read_nrb(path)
    path.write_text("")
    with pytest.raises(SceneError, match="no surface"):
        read_nrb(path)


def test_scene_object_loads_as_the_surface_it_was_read_from():
    """An .nrb ellipsoid through ``scene_object`` and ``load_scene``: every mesh vertex lies on
    the ellipsoid |(x - c) / radii| = 1 (the NURBS is exact, its samples are on the quadric)."""
    center, radii = np.array([5.0, -3.0, 2.0]), np.array([30.0, 20.0, 25.0])
    surface = NrbSurface.from_patch("ball", surface_from_spec(ellipsoid_net(center, radii), ELLIPSOID_SPEC))
    entry = surface.scene_object("water", priority=2)
    assert (entry["name"], entry["type"], entry["material"], entry["priority"]) == ("ball", "nurbs_surface", "water", 2)
    scene = load_scene({"format": FORMAT_NAME, "version": FORMAT_VERSION, "materials": {"water": {"mu": 0.02}},
                        "objects": [entry], "geometry": circular_geometry()})
    (ball,) = scene.objects
    vertices, triangles = ball.mesh_at(0.0)
    np.testing.assert_allclose(np.linalg.norm((vertices - center) / radii, axis=1), 1.0, atol=1e-9)
    assert len(triangles) > 100 and ball.priority == 2
