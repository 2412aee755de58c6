"""Closed triangle meshes as scene objects: the reader of ``"type": "mesh"`` and the checks
that make every mesh closed and outward-oriented."""

from __future__ import annotations

import logging

import numpy as np

from ..checks import DataFolder, Field, Fields, FieldSet
from ..errors import SceneError
from ..scene.model import OBJECT_FIELDS, MeshObject, read_material_and_priority

log = logging.getLogger(__name__)


MESH_FIELDS = FieldSet(
    "mesh",
    Field("vertices", "`(n, 3)` vertex positions in mm: a list of `[x, y, z]` rows or the path of a `.npy` file",
          need="mesh: yes"),
    Field("triangles", "`(m, 3)` 0-based vertex indices: a list of `[i, j, k]` rows or the path of a `.npy` file",
          need="mesh: yes"),
    extends=OBJECT_FIELDS,
)


def read_mesh_object(obj: dict, label: str, folder: DataFolder, materials: dict) -> MeshObject:
    """A ``"type": "mesh"`` object of a scene file: material, priority, vertices and triangles."""
    fields = Fields(obj, label, MESH_FIELDS, folder)
    for key in ("material", "vertices", "triangles"):
        if not fields.has(key):
            raise SceneError(f"{label}: missing field {key!r}")
    material, priority = read_material_and_priority(fields, materials)
    vertices = fields.array("vertices", np.float64, 3)
    triangles = fields.array("triangles", np.int64, 3)
    fields.report_unused()
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        raise SceneError(
            f"{label}: field 'triangles' indexes vertex {int(triangles.max() if triangles.max() >= len(vertices) else triangles.min())}, "
            f"but there are {len(vertices)} vertices"
        )
    triangles = orient_closed_mesh(vertices, triangles, label)
    return MeshObject(obj.get("name"), material, priority, vertices, triangles)


def orient_closed_mesh(vertices: np.ndarray, triangles: np.ndarray, label: str) -> np.ndarray:
    """Check that the mesh is closed and return it with every part oriented.

    Closed means every directed edge a->b is matched by as many b->a: that is
    what makes every generic ray cross the surface an even number of times
    with alternating entry and exit. Each connected component (triangles
    joined through shared edges) is then oriented on its own by its nesting
    depth, the number of other components of the mesh that enclose it: even
    depth is solid (outward), odd depth a cavity (inward). A component wound
    the other way is flipped with a warning naming it; a one-component mesh
    wound inward is "inside out". A component enclosing no volume is left as
    it is; a mesh of nothing else is an error.
    """
    triangles = np.asarray(triangles)
    n = len(vertices) + 1
    tail = np.concatenate([triangles[:, 0], triangles[:, 1], triangles[:, 2]])
    head = np.concatenate([triangles[:, 1], triangles[:, 2], triangles[:, 0]])
    owner = np.tile(np.arange(len(triangles)), 3)
    proper = tail != head  # collapsed triangles add no boundary
    if not proper.all():
        tail, head, owner = tail[proper], head[proper], owner[proper]
    rising = tail < head
    undirected = np.where(rising, tail, head) * n + np.where(rising, head, tail)
    order = np.argsort(undirected)
    undirected, owner = undirected[order], owner[order]
    sense = np.where(rising[order], 1, -1)
    starts = np.flatnonzero(np.r_[True, undirected[1:] != undirected[:-1]]) if len(undirected) else np.zeros(0, int)
    if len(starts) and np.any(np.add.reduceat(sense, starts) != 0):
        forward = tail * n + head
        backward = head * n + tail
        keys, counts = np.unique(forward, return_counts=True)
        back_keys, back_counts = np.unique(backward, return_counts=True)
        unmatched = np.setxor1d(keys, back_keys).size + int(
            np.sum(counts[np.isin(keys, back_keys)] != back_counts[np.isin(back_keys, keys)])
        )
        raise SceneError(
            f"{label}: the mesh is not closed or not consistently oriented "
            f"({unmatched} edges without an opposite twin); x-ray path lengths need closed surfaces"
        )
    same = undirected[1:] == undirected[:-1]
    component = _components(len(triangles), owner[:-1][same], owner[1:][same])
    count = int(component.max()) + 1 if len(component) else 0
    if count <= 1:
        volumes = np.array([signed_volume(vertices, triangles)])
        if volumes[0] == 0:
            raise SceneError(f"{label}: the mesh encloses no volume")
        solid = np.ones(1, dtype=bool)
        depth = np.zeros(1, dtype=np.int64)
    else:
        grouped = triangles[np.argsort(component, kind="stable")]  # component by component
        sizes = np.bincount(component, minlength=count)
        starts = np.r_[0, np.cumsum(sizes)[:-1]]
        corners = [vertices[grouped[:, k]] for k in range(3)]
        lo = np.minimum.reduceat(np.minimum(np.minimum(corners[0], corners[1]), corners[2]), starts)
        hi = np.maximum.reduceat(np.maximum(np.maximum(corners[0], corners[1]), corners[2]), starts)
        ref = np.repeat(corners[0][starts], sizes, axis=0)  # volumes about a vertex of their own
        a, b, c = (corner - ref for corner in corners)
        volumes = np.add.reduceat(np.einsum("ij,ij->i", a, np.cross(b, c)), starts) / 6.0
        extent = np.max(hi - lo, axis=1)
        solid = np.abs(volumes) > 1e-12 * extent**3  # the others enclose nothing: orientation is moot
        if not solid.any():
            raise SceneError(f"{label}: the mesh encloses no volume")
        depth = _nesting_depths(vertices, grouped, starts, sizes, solid, lo, hi)
    wrong = solid & ((volumes < 0) != (depth % 2 == 1))
    if not wrong.any():
        return triangles
    if np.count_nonzero(solid) == 1:
        log.warning("%s: mesh is inside out (signed volume %.6g mm^3); flipping its triangles", label, volumes[wrong][0])
    else:
        for k in np.flatnonzero(wrong):
            log.warning(
                "%s: component %d of %d (%d triangles, from triangle %d) is wound %s but lies inside %d other "
                "component(s) of the mesh, so it is %s; flipping its triangles",
                label, k, count, sizes[k], int(np.argmax(component == k)), "inward" if volumes[k] < 0 else "outward",
                depth[k], "a cavity" if depth[k] % 2 else "solid",
            )
    triangles = triangles.copy()
    flip = wrong[component]
    triangles[flip] = triangles[flip][:, ::-1]
    return triangles


def _components(count: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Connected components of ``count`` nodes joined by the pairs (a, b): labels 0, 1, ... in
    order of each component's first node (hooking onto the smaller root, then pointer jumping)."""
    parent = np.arange(count)
    while len(a):
        ra, rb = parent[a], parent[b]
        apart = ra != rb  # pairs inside one component stay there
        a, b, ra, rb = a[apart], b[apart], ra[apart], rb[apart]
        if not len(a):
            break
        np.minimum.at(parent, np.maximum(ra, rb), np.minimum(ra, rb))
        while True:
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand
    # every root is its component's smallest node, so counting roots labels by first appearance
    return (np.cumsum(parent == np.arange(count)) - 1)[parent]


# a generic ray direction (no mesh of round numbers holds an edge along it) and its plane
_RAY = np.array([0.5773502691896258, 0.6390096504226937, 0.5083900159934355])
_RAY /= np.linalg.norm(_RAY)
_E1 = np.cross(_RAY, [0.0, 0.0, 1.0])
_E1 /= np.linalg.norm(_E1)
_E2 = np.cross(_RAY, _E1)
_PROBES = np.array([d for d in np.ndindex(3, 3, 3) if np.count_nonzero(np.array(d) - 1) in (1, 3)], float) - 1.0


def _nesting_depths(vertices, grouped, starts, sizes, solid, lo, hi) -> np.ndarray:
    """How many other solid components enclose each component (``grouped``: the triangles
    sorted by component, ``starts`` and ``sizes`` of each component's run).

    Component i lies inside j when its bounding box lies in j's and every probe point of i (its
    vertices farthest along the 6 axis and 8 diagonal directions) has a nonzero winding number
    about j; probes partly inside mean the surfaces cross (overlapping parts), which is not
    nesting. Winding numbers count the crossings of one ray per probe with j's triangles, each
    edge's side decided once for both triangles that share it, so no ray slips between them.
    """
    count = len(lo)
    depth = np.zeros(count, dtype=np.int64)
    candidates = np.flatnonzero(solid)
    pairs = []  # (inner, outer): i's bounding box in j's, in row blocks of at most ~4M pairs
    block = max(1, 4_000_000 // len(candidates))
    for s0 in range(0, len(candidates), block):
        rows = candidates[s0:s0 + block]
        fits = (np.all(lo[rows, None] >= lo[None, candidates], axis=2)
                & np.all(hi[rows, None] <= hi[None, candidates], axis=2))
        fits &= rows[:, None] != candidates[None]
        r, c = np.nonzero(fits)
        pairs.append(np.stack([rows[r], candidates[c]], axis=1))
    pairs = np.concatenate(pairs)
    if not len(pairs):
        return depth
    inner = np.unique(pairs[:, 0])
    # probe points of the components that could be nested, from their runs of corners
    runs = np.concatenate([np.arange(starts[i], starts[i] + sizes[i]) for i in inner])
    corner_vertex = grouped[runs].reshape(-1)
    run_starts = 3 * np.r_[0, np.cumsum(sizes[inner])[:-1]]
    corner_run = np.repeat(np.arange(len(inner)), 3 * sizes[inner])
    points = vertices[corner_vertex]
    probes = np.empty((count, len(_PROBES)), dtype=np.int64)
    for k, direction in enumerate(_PROBES):
        s = points @ direction
        hit = np.flatnonzero(s == np.repeat(np.maximum.reduceat(s, run_starts), 3 * sizes[inner]))
        probes[inner[corner_run[hit]], k] = corner_vertex[hit]  # any of the farthest will do
    x, y, z = vertices @ _E1, vertices @ _E2, vertices @ _RAY
    pairs = pairs[np.argsort(pairs[:, 1], kind="stable")]
    outer, first = np.unique(pairs[:, 1], return_index=True)
    for j, inside_j in zip(outer, np.split(pairs[:, 0], first[1:])):
        p = probes[inside_j].reshape(-1)
        t = grouped[starts[j]:starts[j] + sizes[j]]
        tx, ty = x[t], y[t]
        x0, x1, y0, y1, z1 = tx.min(axis=1), tx.max(axis=1), ty.min(axis=1), ty.max(axis=1), z[t].max(axis=1)
        winding = np.zeros(len(p), dtype=np.int64)
        by_x = np.argsort(x[p], kind="stable")  # blocks of probes near in x meet a slab of triangles
        for s0 in range(0, len(p), 64):
            block = by_x[s0:s0 + 64]
            q = p[block]
            slab = np.flatnonzero((x0 <= x[q].max()) & (x1 >= x[q].min()))
            px, py, pz = x[q][:, None], y[q][:, None], z[q][:, None]
            box_hit = (x0[slab] <= px) & (px <= x1[slab]) & (y0[slab] <= py) & (py <= y1[slab]) & (z1[slab] > pz)
            rows, cols = np.nonzero(box_hit)
            cols = slab[cols]
            w = []
            for e in range(3):  # the side of the probe of edge (t[e], t[e+1]), computed from its lower vertex
                u, v = t[cols, e], t[cols, (e + 1) % 3]
                a, b = np.minimum(u, v), np.maximum(u, v)
                f = (x[b] - x[a]) * (y[q[rows]] - y[a]) - (y[b] - y[a]) * (x[q[rows]] - x[a])
                w.append(np.where(f >= 0, 1, -1) * np.where(u < v, 1, -1))
            positive = (w[0] > 0) & (w[1] > 0) & (w[2] > 0)
            negative = (w[0] < 0) & (w[1] < 0) & (w[2] < 0)
            crossed = positive | negative
            rows, cols = rows[crossed], cols[crossed]
            # in front of the probe: the plane of the triangle at the probe's (x, y)
            tv = t[cols]
            a3 = np.stack([x[tv[:, 0]], y[tv[:, 0]], z[tv[:, 0]]], axis=1)
            normal = np.cross(np.stack([x[tv[:, 1]], y[tv[:, 1]], z[tv[:, 1]]], axis=1) - a3,
                              np.stack([x[tv[:, 2]], y[tv[:, 2]], z[tv[:, 2]]], axis=1) - a3)
            qq = q[rows]
            with np.errstate(divide="ignore", invalid="ignore"):
                zhit = a3[:, 2] - (normal[:, 0] * (x[qq] - a3[:, 0]) + normal[:, 1] * (y[qq] - a3[:, 1])) / normal[:, 2]
            ahead = zhit > z[qq]
            np.add.at(winding, block[rows[ahead]], np.where(positive[crossed][ahead], 1, -1))
        inside = (winding != 0).reshape(len(inside_j), len(_PROBES))
        depth[inside_j[inside.all(axis=1)]] += 1
    return depth


def signed_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Volume enclosed by the mesh, positive for outward normals (mm^3)."""
    center = vertices.mean(axis=0)
    a, b, c = (vertices[triangles[:, k]] - center for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)
