"""Float64 numpy reference ray caster: the CPU gold standard.

``reference_view`` casts the pixel rays of one view through every object of
the scene (at the view's time) and returns the same quantities as
``compute.render`` in float64: ``line_integral`` (sum of mu * L) and
``path_length.<material>`` in mm. It is slow and simple on purpose; tests
compare the OpenCL engine against it.

Method, per view:

1. Every ray leaves the source ``S`` (null vector of ``P``) along
   ``d = M^-1 (i, j, 1)``; distances use ``d / |d|``. On a cylindrical detector each
   column is traced through its own one-column view (``geometry.column_matrices``).
2. Ray/triangle candidates are culled by the triangle's bounding box on the
   detector (triangles with a vertex at or behind the source plane are
   tested against every ray). Culling is conservative; the test below decides.
3. Hit test (watertight). With vertex offsets ``a = V - S`` rounded once per
   vertex, the line through ``S`` along ``d`` crosses triangle ``(a, b, c)``
   iff the three edge determinants ``det[d, a, b]``, ``det[d, b, c]``,
   ``det[d, c, a]`` have one sign. Each is evaluated in float64; one within
   ``_IN_PLANE`` of 0 relative to its terms (far above the rounding, far
   below what a generic ray keeps) counts as 0: the ray lies in the plane of
   the edge and the source, as the rays of a detector row do in the plane of
   a box face through the source. A 0 is broken by moving the ray an
   infinitesimal step along +u, then +v on the detector,
   ``d + e M^-1 (1, 0, 0) + e^2 M^-1 (0, 1, 0)``, the projector's tie rule
   (``_tie_signs``). The determinant of an edge seen from the other triangle
   is the exact negative, so a ray through an edge or a vertex of a closed
   mesh is counted once, consistently, and a ray in a face plane through the
   source gets the path length of a ray nudged to one side of that plane.
4. The common sign says entry (outward normal faces the source) or exit;
   the distance comes from the triangle's plane; hits at ``t <= 0`` are
   behind the source and dropped.
5. Per ray, hits are sorted by distance (entries before exits at equal
   distance) and walked with a per-object inside count; each segment goes to
   the inside object of highest ``priority`` (ties: the object listed first).

``unpaired`` counts the rays where some object's inside count did not return
to 0, or went negative over more than a rounding-sized gap (an exit and an
entry at one point, e.g. a ray through a silhouette edge, may be computed in
either order): an open mesh or a source inside an object. Such rays are
unreliable and tests assert the count is 0. A source inside an object is not
supported. Rays lying in the plane of a face that contains the source are
resolved by the same perturbation, so they belong to exactly one of two
solids sharing that face.

Cost: about 2 s for a 640x480 view of a 460,000-triangle mesh on one core.
"""

from __future__ import annotations

import operator
from dataclasses import replace

import numpy as np

from .errors import SceneError
from .geometry import column_matrices, source_position
from .shapes.volume import VolumeObject

__all__ = ["ray_crossings", "reference_fragments", "reference_render", "reference_view"]

# Rounding moves det[d, a, b] by a few 2**-53 |d| (|a| |b| + |S| |b - a|): in
# a = V - S and the ray d by |a| |b|, in the source found from P (common to
# a and b) by |S| |b - a|. An edge determinant below _IN_PLANE times that
# counts as 0 (the ray lies in the plane of the edge and the source).
_IN_PLANE = 2.0**-46
# as the rasterizer's FLAT_SLOPE: a step along u this small against the one
# along v counts as none (rounding tilts the edges of a face seen edge-on)
_FLAT_SLOPE = 2.0**-30
_PAIR_BUDGET = 1 << 19  # ray-triangle candidate pairs held at once
_WALK_BUDGET = 1 << 22  # hits x objects in the inside-count walk at once
_CULL_MARGIN = 1e-6  # pixels added around every projected bounding box
_COINCIDENT = 1e-9  # relative distance under which two hits count as one point


def refuse_volumes(scene, what: str) -> None:
    """A one-line error naming the first voxel volume of ``scene``: ``what`` traces triangles only."""
    volume = next((obj for obj in scene.objects if isinstance(obj, VolumeObject)), None)
    if volume is not None:
        raise SceneError(f"{scene.source}: object {volume.name!r} is a voxel volume, which {what} does not "
                         "project (volumes are integrated on an OpenCL device only)")


def reference_view(scene, view_index: int, pixels=None) -> dict:
    """Reference projection of one view.

    ``pixels``: None for the whole detector, outputs of shape (H, W); or an
    (n, 2) integer array of (column i, row j), outputs of shape (n,) in that
    order. Returns float64 ``line_integral`` (sum of mu * L), ``intensity``
    (``i0 * exp(-line_integral)``) and ``path_length.<material>`` (mm) for
    every material used, plus ``unpaired`` (int: rays with an unbalanced
    inside count), ``unpaired_pixels`` ((k, 2) int64 (i, j) of those rays) and
    ``ties`` (int: ray-edge determinants within rounding of zero, decided by the
    +u, then +v nudge; how often a scene's rays graze its edges).
    """
    geometry = scene.geometry
    index = operator.index(view_index)
    if not -geometry.views <= index < geometry.views:
        raise IndexError(f"view {view_index} out of range: the scene has {geometry.views} views")
    index %= geometry.views
    width, height = geometry.width, geometry.height
    if pixels is None:
        jj, ii = np.mgrid[0:height, 0:width]
        requested = np.stack([ii.ravel(), jj.ravel()], axis=1).astype(np.int64)
        shape = (height, width)
    else:
        requested = _check_pixels(pixels, width, height)
        shape = (len(requested),)

    matrix = geometry.matrices[index]
    time = float(geometry.times[index])
    rays, inverse = np.unique(requested, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    if geometry.cylindrical:
        traced = _trace_columns(scene, index, time, rays)
    else:
        traced = _trace(scene, matrix, time, rays, width, height)

    line_integral = traced["line_integral"][inverse].reshape(shape)
    result = {"line_integral": line_integral, "intensity": scene.i0 * np.exp(-line_integral)}
    for name in scene.material_names():
        result[f"path_length.{name}"] = traced["path_length"][name][inverse].reshape(shape)
    bad = traced["unpaired"]
    result["unpaired"] = int(bad.sum())
    result["unpaired_pixels"] = rays[bad]
    result["ties"] = traced["ties"]
    return result


def reference_render(scene, views=None, pixels=None) -> dict:
    """``reference_view`` for several views (all when None), outputs stacked.

    Arrays have shape (views, H, W), or (views, n) with ``pixels``;
    ``unpaired`` and ``ties`` are int64 arrays with one count per view.
    """
    if views is None:
        views = range(scene.geometry.views)
    views = list(views)
    if not views:
        raise ValueError("reference_render needs at least one view")
    per_view = [reference_view(scene, k, pixels) for k in views]
    result = {}
    for key in per_view[0]:
        if key == "unpaired_pixels":
            continue
        if key in ("unpaired", "ties"):
            result[key] = np.array([r[key] for r in per_view], dtype=np.int64)
        else:
            result[key] = np.stack([r[key] for r in per_view])
    return result


def reference_fragments(scene, view_index: int, pixels) -> dict:
    """Every crossing of the rays of ``pixels`` ((n, 2) integer (i, j)) in one view, for
    derivatives of the line integral by the crossings' depths (compute/gradients.py).

    Returns ``pixels`` (the distinct requested pixels, sorted: ray k is ``pixels[k]``),
    ``direction`` ((rays, 3) unit vectors), ``source`` (3,), ``line_integral`` (rays,),
    ``path_length`` ({material: (rays,)}), ``unpaired`` ((rays,) bool), ``time`` (the
    view's) and ``hits``: arrays over the crossings sorted by ray, then depth (entries
    first at ties): ``ray``, ``object`` (index in ``scene.objects``), ``triangle`` (of the
    object's ``mesh_at(time)``), ``depth`` (mm from the source along the unit ray) and
    ``owner`` (the object owning the segment after the crossing, after priorities; -1 for
    none).
    """
    geometry = scene.geometry
    if geometry.cylindrical:  # its callers (gradients) take one matrix per view
        raise SceneError(f"{scene.source}: reference_fragments: flat detectors only")
    index = operator.index(view_index) % geometry.views
    rays = np.unique(_check_pixels(pixels, geometry.width, geometry.height), axis=0)
    time = float(geometry.times[index])
    traced = _trace(scene, geometry.matrices[index], time, rays, geometry.width, geometry.height)
    traced["pixels"] = rays
    traced["time"] = time
    return traced


def ray_crossings(scene, view_index: int, cell: int, positions) -> np.ndarray:
    """(cells, 2): the first and last crossing (mm from the source) of the triangle meshes along one
    ray in each ``cell`` x ``cell`` pixel cell of one view (the scatter estimate's emitting rays,
    physics/scatter.py's ``emitting_rays``; a cylindrical detector's on its tangent plane), through
    ``positions`` ((cells, 2) pixel coordinates (u, v), cells in row order, each inside its cell);
    NaN where a ray crosses none. Voxel volumes are not traced. The rays are traced on the cells'
    grid, each moved from its cell's centre (``k cell + (cell - 1) / 2``) to its position."""
    geometry = scene.geometry
    index = operator.index(view_index)
    columns, lines = -(-geometry.width // cell), -(-geometry.height // cell)
    meshes = [obj for obj in scene.objects if not isinstance(obj, VolumeObject)]
    crossings = np.full((lines * columns, 2), np.nan)
    if not meshes:
        return crossings
    to_pixels = np.array([[cell, 0.0, 0.5 * (cell - 1)], [0.0, cell, 0.5 * (cell - 1)], [0.0, 0.0, 1.0]])
    matrix = np.linalg.inv(to_pixels) @ geometry.matrices[index]
    j, i = np.mgrid[0:lines, 0:columns]
    rays = np.stack([i.ravel(), j.ravel()], axis=1)
    offsets = (np.asarray(positions, np.float64) - 0.5 * (cell - 1)) / cell - rays
    coarse = replace(scene, objects=meshes, geometry=replace(geometry, matrices=matrix[None], detector=(columns, lines),
                                                             times=geometry.times[[index]], angles=None,
                                                             detector_shape="flat", detector_radius=None))
    traced = _trace(coarse, matrix, float(coarse.geometry.times[0]), rays, columns, lines, offsets)
    ray, depth, owner = traced["hits"]["ray"], traced["hits"]["depth"], traced["hits"]["owner"]
    opens = np.flatnonzero(owner[:-1] >= 0)  # a segment from crossing k to k + 1 of the same ray
    opens = opens[ray[opens + 1] == ray[opens]]
    np.fmin.at(crossings[:, 0], ray[opens], depth[opens])  # _trace's rays are ours, in order
    np.fmax.at(crossings[:, 1], ray[opens], depth[opens + 1])
    return crossings


def _check_pixels(pixels, width: int, height: int) -> np.ndarray:
    array = np.asarray(pixels)
    if array.ndim != 2 or array.shape[1] != 2:
        raise ValueError(f"pixels must be an (n, 2) array of (i, j), found shape {array.shape}")
    if array.size and not np.issubdtype(array.dtype, np.integer):
        if not np.all(array == np.round(array)):
            raise ValueError("pixels must hold integer (i, j) indices")
    array = array.astype(np.int64)
    if array.size and (
        array[:, 0].min() < 0 or array[:, 0].max() >= width or array[:, 1].min() < 0 or array[:, 1].max() >= height
    ):
        raise ValueError(f"pixels must lie on the {width}x{height} detector")
    return array


# --------------------------------------------------------------------------- tracing


def _trace(scene, matrix, time, rays, width, height, offsets=None) -> dict:
    """Hits of every object along the rays (unique (i, j) pixels, each moved by ``offsets``
    (n, 2), under half a pixel, where given), then the walk.

    Besides the per-ray results, ``hits`` holds every crossing sorted by ray, then
    distance: ``ray``, ``object``, ``triangle`` (of the object's ``mesh_at(time)``),
    ``depth`` (mm from the source) and ``owner`` (the object owning the segment after
    the crossing, -1 for none); ``direction`` the rays' unit vectors, ``source``."""
    refuse_volumes(scene, "the float64 reference")
    n_rays = len(rays)
    names = scene.material_names()
    if n_rays == 0:
        empty = np.zeros(0)
        none = np.zeros(0, np.int64)
        return {"line_integral": empty, "path_length": {n: empty for n in names}, "unpaired": np.zeros(0, bool),
                "ties": 0, "hits": {"ray": none, "object": none, "triangle": none, "depth": empty, "owner": none},
                "direction": np.zeros((0, 3)), "source": source_position(matrix)}
    source = source_position(matrix)
    m_inv = np.linalg.inv(matrix[:, :3])
    shifted = rays.astype(np.float64) if offsets is None else rays + np.asarray(offsets, np.float64)
    homogeneous = np.column_stack([shifted, np.ones(n_rays)])
    d_raw = homogeneous @ m_inv.T  # predicates use these: one rounding per ray
    d_unit = d_raw / np.linalg.norm(d_raw, axis=1, keepdims=True)
    # ray index of every requested pixel, over the requested pixels' bounding rectangle
    i0, j0 = rays.min(axis=0)
    i1, j1 = rays.max(axis=0)
    ray_map = np.full((j1 - j0 + 1, i1 - i0 + 1), -1, dtype=np.int64)
    ray_map[rays[:, 1] - j0, rays[:, 0] - i0] = np.arange(n_rays)
    grid = _RayGrid(d_raw, d_unit, ray_map, i0, j0, i1, j1, m_inv[:, 0], m_inv[:, 1], 0.0 if offsets is None else 0.5)

    hit_ray, hit_tri, hit_t, hit_obj, hit_delta = [], [], [], [], []
    ties = 0
    for k, obj in enumerate(scene.objects):
        vertices, triangles = obj.mesh_at(time)
        vertices = np.asarray(vertices, dtype=np.float64)
        triangles = np.asarray(triangles, dtype=np.int64)
        ray, tri, t, delta, mesh_ties = _mesh_hits(vertices, triangles, source, matrix, grid)
        ties += mesh_ties
        hit_ray.append(ray)
        hit_tri.append(tri)
        hit_t.append(t)
        hit_delta.append(delta)
        hit_obj.append(np.full(len(ray), k, dtype=np.int64))

    material_index = {name: m for m, name in enumerate(names)}
    obj_material = np.array([material_index[o.material] for o in scene.objects], dtype=np.int64)
    mu = np.array([scene.materials[name].mu for name in names], dtype=np.float64)
    priority = [int(o.priority) for o in scene.objects]
    hits = {"ray": np.concatenate(hit_ray), "depth": np.concatenate(hit_t), "object": np.concatenate(hit_obj),
            "triangle": np.concatenate(hit_tri)}
    line, paths, unpaired, order, owner = _walk(
        n_rays, hits["ray"], hits["depth"], hits["object"], np.concatenate(hit_delta), priority, obj_material, mu,
    )
    hits = {key: value[order] for key, value in hits.items()}
    hits["owner"] = owner
    return {
        "line_integral": line,
        "path_length": {name: paths[m] for m, name in enumerate(names)},
        "unpaired": unpaired,
        "ties": ties,
        "hits": hits,
        "direction": d_unit,
        "source": source,
    }


def _trace_columns(scene, view: int, time: float, rays) -> dict:
    """``_trace``'s per-ray results on a cylindrical detector: each column's rays traced through
    its own one-column flat view (``geometry.column_matrices``), whose rays are the exact ones."""
    geometry = scene.geometry
    columns = column_matrices(geometry.matrices[view], geometry.width, geometry.pixel_size, geometry.detector_radius)
    names = scene.material_names()
    out = {"line_integral": np.zeros(len(rays)), "path_length": {name: np.zeros(len(rays)) for name in names},
           "unpaired": np.zeros(len(rays), bool), "ties": 0}
    for column in np.unique(rays[:, 0]):
        pick = rays[:, 0] == column
        own = rays[pick] * [0, 1]  # the column's pixels sit at u = 0 of its view
        traced = _trace(scene, columns[column], time, own, 1, geometry.height)
        out["line_integral"][pick] = traced["line_integral"]
        out["unpaired"][pick] = traced["unpaired"]
        out["ties"] += traced["ties"]
        for name in names:
            out["path_length"][name][pick] = traced["path_length"][name]
    return out


class _RayGrid:
    def __init__(self, d_raw, d_unit, ray_map, i0, j0, i1, j1, step_u, step_v, slack=0.0):
        self.d_raw = d_raw
        self.slack = slack  # how far (pixels) a ray may lie from its pixel: culling widens by it
        self.step_u, self.step_v = step_u, step_v  # ray direction per pixel step along u and v
        self.d_unit = d_unit
        self.ray_map = ray_map
        self.i0, self.j0, self.i1, self.j1 = int(i0), int(j0), int(i1), int(j1)
        self.count = len(d_raw)


def _mesh_hits(vertices, triangles, source, matrix, grid: _RayGrid):
    """(ray index, triangle index, distance, +1 entry / -1 exit) of every ray crossing of one
    mesh, and the number of ray-edge determinants the tie rule decided."""
    offsets = vertices - source  # rounded once per vertex: shared by all its triangles
    corners = [offsets[triangles[:, k]] for k in range(3)]
    edge_normals = np.stack([np.cross(corners[k], corners[(k + 1) % 3]) for k in range(3)], axis=1)  # (M,3,3)
    lengths = [np.linalg.norm(c, axis=1) for c in corners]
    source_size = np.linalg.norm(source)
    edge_scales = np.stack(
        [lengths[k] * lengths[(k + 1) % 3] + source_size * np.linalg.norm(corners[(k + 1) % 3] - corners[k], axis=1)
         for k in range(3)],
        axis=1,
    )  # |a| |b| + |S| |b - a|
    normal = np.cross(corners[1] - corners[0], corners[2] - corners[0])
    plane = np.einsum("ij,ij->i", corners[0], normal)  # t * (d . normal) at the hit
    reach = np.sqrt(np.max([np.einsum("ij,ij->i", c, c) for c in corners], axis=0))

    # candidate rays per triangle: projected bounding box, or every ray
    h = offsets @ matrix[:, :3].T  # = P (V, 1)
    w = h[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = h[:, 0] / w
        v = h[:, 1] / w
    tri_w = w[triangles]
    front = np.all(tri_w > 0, axis=1)
    tri_u, tri_v = u[triangles], v[triangles]
    front &= np.all(np.isfinite(tri_u), axis=1) & np.all(np.isfinite(tri_v), axis=1)
    rows = grid.j1 - grid.j0 + 1
    cols = grid.i1 - grid.i0 + 1
    lo_i = np.zeros(len(triangles), np.int64)
    lo_j = np.zeros(len(triangles), np.int64)
    n_i = np.full(len(triangles), cols, np.int64)
    n_j = np.full(len(triangles), rows, np.int64)
    if front.any():
        fu, fv = tri_u[front], tri_v[front]
        umin, umax = fu.min(axis=1), fu.max(axis=1)
        vmin, vmax = fv.min(axis=1), fv.max(axis=1)
        mu_ = _CULL_MARGIN * (1.0 + np.maximum(np.abs(umin), np.abs(umax)) * 1e-3) + grid.slack
        mv_ = _CULL_MARGIN * (1.0 + np.maximum(np.abs(vmin), np.abs(vmax)) * 1e-3) + grid.slack
        a_i = np.ceil(np.clip(umin - mu_, grid.i0 - 1, grid.i1 + 1)).astype(np.int64)
        b_i = np.floor(np.clip(umax + mu_, grid.i0 - 1, grid.i1 + 1)).astype(np.int64)
        a_j = np.ceil(np.clip(vmin - mv_, grid.j0 - 1, grid.j1 + 1)).astype(np.int64)
        b_j = np.floor(np.clip(vmax + mv_, grid.j0 - 1, grid.j1 + 1)).astype(np.int64)
        a_i, b_i = np.maximum(a_i, grid.i0), np.minimum(b_i, grid.i1)
        a_j, b_j = np.maximum(a_j, grid.j0), np.minimum(b_j, grid.j1)
        lo_i[front] = a_i - grid.i0
        lo_j[front] = a_j - grid.j0
        n_i[front] = np.maximum(b_i - a_i + 1, 0)
        n_j[front] = np.maximum(b_j - a_j + 1, 0)
    # every point of a pixel ray at t > 0 has w > 0: a triangle with no corner there is never hit
    behind = np.all(tri_w <= 0, axis=1)
    n_i[behind] = 0
    n_j[n_i == 0] = 0
    counts = n_i * n_j
    active = np.flatnonzero(counts)
    out_ray, out_tri, out_t, out_delta = [], [], [], []
    ties = 0
    if active.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64), ties
    cumulative = np.cumsum(counts[active])
    start = 0
    done = 0
    while start < active.size:
        stop = int(np.searchsorted(cumulative, done + _PAIR_BUDGET, side="right"))
        stop = max(stop, start + 1)
        group = active[start:stop]
        c = counts[group]
        total = int(c.sum())
        tri = np.repeat(group, c)
        local = np.arange(total) - np.repeat(np.cumsum(c) - c, c)
        ni = n_i[tri]
        cell_i = lo_i[tri] + local % ni
        cell_j = lo_j[tri] + local // ni
        ray = grid.ray_map[cell_j, cell_i]
        keep = ray >= 0
        tri, ray = tri[keep], ray[keep]
        if tri.size:
            r, hit_tri, t, dl, group_ties = _test_pairs(
                tri, ray, grid, triangles, offsets, edge_normals, edge_scales, normal, plane, reach
            )
            ties += group_ties
            out_ray.append(r)
            out_tri.append(hit_tri)
            out_t.append(t)
            out_delta.append(dl)
        done = int(cumulative[stop - 1])
        start = stop
    if not out_ray:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64), ties
    return np.concatenate(out_ray), np.concatenate(out_tri), np.concatenate(out_t), np.concatenate(out_delta), ties


def _test_pairs(tri, ray, grid, triangles, offsets, edge_normals, edge_scales, normal, plane, reach):
    d = grid.d_raw[ray]
    d_length = np.linalg.norm(d, axis=1)
    signs = np.empty((len(tri), 3), dtype=np.int8)
    ties = 0
    for k in range(3):
        normals = edge_normals[tri, k]
        value = np.einsum("ij,ij->i", d, normals)
        in_plane = np.abs(value) <= _IN_PLANE * d_length * edge_scales[tri, k]
        signs[:, k] = np.sign(value)
        if in_plane.any():
            signs[in_plane, k] = _tie_signs(normals[in_plane], grid.step_u, grid.step_v)
            ties += int(np.count_nonzero(in_plane))
    hit = (signs[:, 0] != 0) & (signs[:, 0] == signs[:, 1]) & (signs[:, 1] == signs[:, 2])
    tri, ray, sigma = tri[hit], ray[hit], signs[hit, 0].astype(np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = plane[tri] / np.einsum("ij,ij->i", grid.d_unit[ray], normal[tri])
    front = np.isfinite(t) & (t > 0)
    t = np.minimum(t[front], reach[tri[front]])  # a hit lies on the triangle: no farther than its farthest corner
    # all signs positive: d . normal > 0, the ray leaves through the triangle
    return ray[front], tri[front], t, -sigma[front], ties


def _tie_signs(edge_normals, step_u, step_v) -> np.ndarray:
    """Signs of edge determinants that count as 0: the ray moved by an infinitesimal
    step along +u, then +v on the detector, so ``det[step, a, b] = step . (a x b)``."""
    along_u = edge_normals @ step_u
    along_v = edge_normals @ step_v
    flat = np.abs(along_u) <= _FLAT_SLOPE * np.abs(along_v)
    # an edge pointing at the source (a x b = 0) gets 0: its triangle is seen edge-on
    return np.where(flat, np.sign(along_v), np.sign(along_u)).astype(np.int8)


# --------------------------------------------------------------------------- walk


def _walk(n_rays, ray, t, obj, delta, priority, obj_material, mu):
    """Segment lengths per material and mu*L per ray from the sorted hits; the order that
    sorts the hits and, in that order, the object owning the segment after each hit (-1:
    none)."""
    n_obj = len(priority)
    n_mat = len(mu)
    line = np.zeros(n_rays)
    paths = np.zeros((n_mat, n_rays))
    unpaired = np.zeros(n_rays, dtype=bool)
    owner = np.full(len(ray), -1, dtype=np.int64)
    if ray.size == 0:
        return line, paths, unpaired, np.zeros(0, np.int64), owner
    by_rank = sorted(range(n_obj), key=lambda k: (-priority[k], k))
    rank = np.empty(n_obj, dtype=np.int64)
    rank[by_rank] = np.arange(n_obj)
    by_rank = np.array(by_rank, dtype=np.int64)

    order = np.lexsort((-delta, t, ray))  # by ray, then distance; entries first at ties
    ray, t, obj, delta = ray[order], t[order], obj[order], delta[order]
    per_chunk = max(1, _WALK_BUDGET // max(n_obj, 1))
    start = 0
    total = len(ray)
    while start < total:
        stop = min(start + per_chunk, total)
        if stop < total:
            cut = int(np.searchsorted(ray, ray[stop], side="left"))  # do not split a ray
            stop = cut if cut > start else int(np.searchsorted(ray, ray[start], side="right"))
        owner[start:stop] = _walk_chunk(
            ray[start:stop], t[start:stop], obj[start:stop], delta[start:stop],
            n_obj, rank, by_rank, obj_material, mu, line, paths, unpaired,
        )
        start = stop
    return line, paths, unpaired, order, owner


def _walk_chunk(ray, t, obj, delta, n_obj, rank, by_rank, obj_material, mu, line, paths, unpaired):
    m = len(ray)
    steps = np.zeros((m, n_obj), dtype=np.int64)
    steps[np.arange(m), obj] = delta
    inside = np.cumsum(steps, axis=0)
    first = np.flatnonzero(np.r_[True, ray[1:] != ray[:-1]])
    group = np.cumsum(np.r_[True, ray[1:] != ray[:-1]]) - 1
    base = np.zeros((len(first), n_obj), dtype=np.int64)
    base[1:] = inside[first[1:] - 1]
    inside -= base[group]  # inside counts after each hit, restarted per ray
    last = np.r_[first[1:] - 1, m - 1]
    # A negative count is an error unless it lasts no longer than rounding can
    # reorder an exit and an entry at one point (a ray through a silhouette edge).
    same_ray = np.r_[ray[1:] == ray[:-1], False]
    gap = np.where(same_ray, np.r_[t[1:] - t[:-1], 0.0], np.inf)
    lasting = (inside.min(axis=1) < 0) & (gap > _COINCIDENT * (1.0 + np.abs(t)))
    negative = np.logical_or.reduceat(lasting, first)
    unbalanced = (inside[last] != 0).any(axis=1)
    unpaired[ray[first[negative | unbalanced]]] = True

    owner_rank = np.where(inside > 0, rank[None, :], n_obj).min(axis=1)
    # the last hit of a ray opens no segment: whatever is still open there is unpaired
    owner = np.where(same_ray & (owner_rank < n_obj), by_rank[np.minimum(owner_rank, n_obj - 1)], -1)
    seg = np.flatnonzero(same_ray[:-1] & (owner_rank[:-1] < n_obj))
    if seg.size == 0:
        return owner
    length = t[seg + 1] - t[seg]
    material = obj_material[by_rank[owner_rank[seg]]]
    seg_ray = ray[seg]
    n_rays = len(line)
    line += np.bincount(seg_ray, weights=mu[material] * length, minlength=n_rays)
    flat = np.bincount(material * n_rays + seg_ray, weights=length, minlength=len(mu) * n_rays)
    paths += flat.reshape(len(mu), n_rays)
    return owner
