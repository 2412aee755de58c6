"""Triangulation: closed, outward meshes for every topology of a tensor grid."""

import logging

import numpy as np
import pytest

from xray_projector.compute.shapes.nurbs.basis import Direction, NurbsSurface, TimeModel
from xray_projector.compute.shapes.nurbs.grid import uniform_grid
from xray_projector.compute.shapes.nurbs.mesh import build_topology, edge_mismatch, grid_triangles, merge_labels
from xray_projector.compute.shapes.nurbs.surface import NurbsObject
from xray_projector.compute.shapes.nurbs.library import (
    BLOB_SPEC,
    ELLIPSOID_SEAM_SPEC,
    TUBE_SPEC,
    blob_net,
    ellipsoid_net,
    surface_from_spec,
    tube_net,
)
from xray_projector.compute.shapes.mesh import orient_closed_mesh, signed_volume


def closed_and_outward(vertices, triangles, caplog=None):
    assert len(edge_mismatch(triangles, len(vertices))[0]) == 0
    oriented = orient_closed_mesh(vertices, triangles, "test")
    np.testing.assert_array_equal(oriented, triangles)  # no flip needed: already outward
    assert signed_volume(vertices, triangles) > 0
    area = 0.5 * np.linalg.norm(np.cross(vertices[triangles[:, 1]] - vertices[triangles[:, 0]], vertices[triangles[:, 2]] - vertices[triangles[:, 0]]), axis=1)
    assert area.min() > 0  # no degenerate triangle left
    assert len(np.unique(triangles)) == len(vertices)  # every vertex used


def obj(surface, grid):
    return NurbsObject("s", "m", 0, surface, grid=grid)


def test_grid_triangles_cell_order():
    t = grid_triangles(3, 3)
    assert t[:2].tolist() == [[0, 3, 4], [0, 4, 1]]  # the paper's T1, T2
    assert len(grid_triangles(4, 3, True, False)) == 2 * 4 * 2
    assert len(grid_triangles(4, 3, True, True)) == 2 * 4 * 3


def test_cyclic_capped_tube_is_closed(caplog):
    line = np.stack([np.linspace(0, 60, 6), 5 * np.sin(np.linspace(0, 2, 6)), np.zeros(6)], axis=1)
    s = surface_from_spec(tube_net(line, 8.0), TUBE_SPEC)
    o = obj(s, (24, 12))
    with caplog.at_level(logging.WARNING):
        v, t = o.mesh_at(0.0)
    assert not caplog.records  # proper caps, no "seam does not close" warning
    assert len(o.topology.caps) == 2
    closed_and_outward(v, t)
    # the caps' centres are the mean of their rim
    rim = o.topology.caps[0]
    np.testing.assert_allclose(v[len(o.topology.source)], v[rim].mean(axis=0))


def test_poles_merge_into_one_vertex():
    s = surface_from_spec(blob_net((0, 0, 0), (20, 15, 30)), BLOB_SPEC)
    o = obj(s, (20, 15))
    v, t = o.mesh_at(0.0)
    topo = o.topology
    assert topo.caps == []
    assert topo.merged == 2 * (20 - 1)  # each pole row of 20 samples becomes one vertex
    assert len(v) == 20 * 13 + 2
    closed_and_outward(v, t)


def test_clamped_seam_is_stitched():
    s = surface_from_spec(ellipsoid_net((1, 2, 3), (30, 20, 10), cyclic=False), ELLIPSOID_SEAM_SPEC)
    o = obj(s, (17, 9))
    v, t = o.mesh_at(0.0)
    assert o.topology.caps == []
    closed_and_outward(v, t)


def test_torus_both_cyclic():
    u = Direction.from_blender(8, 4, cyclic=True)
    v = Direction.from_blender(6, 4, cyclic=True)
    a = 2 * np.pi * np.arange(8) / 8
    b = 2 * np.pi * np.arange(6) / 6
    net = np.zeros((8, 6, 4))
    r = 40 + 12 * np.cos(b)[None, :]
    net[..., 0] = r * np.cos(a)[:, None]
    net[..., 1] = r * np.sin(a)[:, None]
    net[..., 2] = 12 * np.sin(b)[None, :]
    net[..., 3] = 1
    o = obj(NurbsSurface(net, u, v), (32, 16))
    vtx, tri = o.mesh_at(0)
    assert o.topology.caps == [] and o.topology.merged == 0
    assert len(tri) == 2 * 32 * 16
    closed_and_outward(vtx, tri)


def test_open_sheet_is_capped():
    u = Direction.from_blender(5, 3, endpoint=True)
    v = Direction.from_blender(4, 3, endpoint=True)
    x, y = np.meshgrid(np.linspace(-20, 20, 5), np.linspace(-10, 10, 4), indexing="ij")
    net = np.stack([x, y, 10 - 0.02 * (x**2 + y**2), np.ones_like(x)], axis=-1)
    o = obj(NurbsSurface(net, u, v), (12, 10))
    vtx, tri = o.mesh_at(0)
    assert len(o.topology.caps) == 1
    closed_and_outward(vtx, tri)


def test_inside_out_parametrisation_is_flipped():
    net = blob_net((0, 0, 0), (20, 15, 30))[::-1]  # reversed u: normals point inward
    s = surface_from_spec(net, BLOB_SPEC)
    o = obj(s, (16, 12))
    vtx, tri = o.mesh_at(0)
    assert o.topology.flipped
    closed_and_outward(vtx, tri)


def test_topology_is_fixed_over_time():
    keys = np.stack([blob_net((k, 0, 0), (20 + 3 * k, 15, 30 - 2 * k)) for k in range(4)])
    u = Direction.from_blender(10, 4, cyclic=True)  # BLOB_SPEC
    v = Direction.from_blender(8, 4, endpoint=True)
    s = NurbsSurface(keys, u, v, TimeModel([0, 1, 2, 3], "cyclic"))
    o = obj(s, (24, 18))
    assert not o.is_static
    tri0 = o.mesh_at(0.0)[1]
    for t in np.linspace(-1, 5, 13):
        vtx, tri = o.mesh_at(t)
        assert tri is tri0
        closed_and_outward(vtx, tri)


def test_merge_labels():
    pts = np.array([[0, 0, 0], [1e-9, 0, 0], [5, 5, 5], [5, 5, 5 + 4e-10], [1, 0, 0]], dtype=float)
    labels = merge_labels(pts, 1e-8)
    assert labels.tolist() == [0, 0, 2, 2, 4]
    # points straddling a hash cell boundary still merge
    pts = np.array([[0.999999999e-6, 0, 0], [1.000000001e-6, 0, 0]])
    assert merge_labels(pts, 5e-7)[1] == 0


def test_too_small_grid_is_refused():
    s = surface_from_spec(blob_net(), BLOB_SPEC)
    with pytest.raises(ValueError):
        uniform_grid(s, 2, 5)
    with pytest.raises(Exception, match="too small"):
        build_topology([np.zeros((2, 5, 3))], (True, False))
