"""Closed, outward-oriented triangle meshes from sampled NURBS grids.

A U x V grid of surface samples becomes two triangles per cell (the paper's
T1 = (p[i,j], p[i+1,j], p[i+1,j+1]) and T2 = (p[i,j], p[i+1,j+1], p[i,j+1])).
Then, once per grid (``build_topology``), the mesh is made closed:

1. Cyclic directions wrap: the last column of cells joins the first column of
   samples, so the seam shares vertices and has no crack.
2. Samples that coincide (within ``merge_tolerance``) in every control net the
   surface can blend are merged: poles (a boundary row collapsed to a point)
   become one vertex, seams of clamped surfaces whose first and last rows of
   control points coincide are stitched.
3. Triangles that lost an edge in the merge (zero area at poles) are dropped,
   as are pairs of identical, oppositely oriented triangles (flat fins).
4. What is still open is capped: every connected loop of boundary edges gets
   a fan to the mean of its vertices (a vertex that moves with the surface).
5. The orientation is made outward (positive signed volume).

The topology is fixed for the grid, so every time step has the same vertex
count and triangles; only the vertex positions change (``MeshTopology.vertices``).
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass, field

import numpy as np

from ...errors import SceneError

log = logging.getLogger(__name__)

__all__ = ["grid_triangles", "merge_labels", "MeshTopology", "build_topology", "edge_mismatch"]


def grid_triangles(rows: int, cols: int, cyclic_rows: bool = False, cyclic_cols: bool = False) -> np.ndarray:
    """Two triangles per cell of a rows x cols grid (vertex index i * cols + j).

    ``rows`` runs along u (index i), ``cols`` along v (index j). A cyclic
    direction adds the cells that close it back to index 0.
    """
    ci = rows if cyclic_rows else rows - 1
    cj = cols if cyclic_cols else cols - 1
    i, j = np.meshgrid(np.arange(ci), np.arange(cj), indexing="ij")
    i1 = (i + 1) % rows
    j1 = (j + 1) % cols
    p00 = i * cols + j
    p10 = i1 * cols + j
    p11 = i1 * cols + j1
    p01 = i * cols + j1
    t1 = np.stack([p00, p10, p11], axis=-1).reshape(-1, 3)
    t2 = np.stack([p00, p11, p01], axis=-1).reshape(-1, 3)
    # interleave so the two triangles of a cell are neighbours in the array
    return np.stack([t1, t2], axis=1).reshape(-1, 3).astype(np.int64)


def _resolve(mapping: np.ndarray) -> np.ndarray:
    """Follow ``mapping`` (mapping[i] <= i) to its fixed points."""
    while True:
        nxt = mapping[mapping]
        if np.array_equal(nxt, mapping):
            return mapping
        mapping = nxt


def merge_labels(points: np.ndarray, tolerance: float) -> np.ndarray:
    """Label of every point: the smallest index of the cluster it belongs to.

    Points closer than ``tolerance`` in every coordinate always share a label;
    points more than ``2 * tolerance`` apart in some coordinate share one only
    through a chain of close neighbours. Exact, grid-hash based, O(N log N).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(points)
    labels = np.arange(n)
    if n == 0 or tolerance <= 0:
        return labels
    cell = 2.0 * tolerance
    origin = points.min(axis=0)
    scaled = (points - origin) / cell
    for shift in itertools.product((0.0, 0.5), repeat=3):
        keys = np.floor(scaled + np.array(shift)).astype(np.int64)
        _, group = np.unique(keys, axis=0, return_inverse=True)
        group = group.reshape(-1)
        smallest = np.full(group.max() + 1, n, dtype=np.int64)
        np.minimum.at(smallest, group, labels)
        mapping = np.arange(n)
        np.minimum.at(mapping, labels, smallest[group])
        labels = _resolve(mapping)[labels]
    return labels


def _cancel_fins(triangles: np.ndarray) -> np.ndarray:
    """Drop pairs of triangles on the same three vertices with opposite orientation."""
    if len(triangles) == 0:
        return triangles
    ordered = np.sort(triangles, axis=1)
    rot = np.argmin(triangles, axis=1)
    a = triangles[np.arange(len(triangles)), (rot + 1) % 3]
    b = triangles[np.arange(len(triangles)), (rot + 2) % 3]
    parity = np.where(a < b, 1, -1)
    _, group, counts = np.unique(ordered, axis=0, return_inverse=True, return_counts=True)
    group = group.reshape(-1)
    if counts.max() == 1:
        return triangles
    keep = np.ones(len(triangles), dtype=bool)
    for g in np.nonzero(counts > 1)[0]:
        members = np.nonzero(group == g)[0]
        balance = int(parity[members].sum())
        keep[members] = False
        if balance:
            majority = members[parity[members] == np.sign(balance)]
            keep[majority[: abs(balance)]] = True
    return triangles[keep]


def edge_mismatch(triangles: np.ndarray, vertex_count: int) -> tuple[np.ndarray, np.ndarray]:
    """Directed edges (a, b) used more often than (b, a), with the surplus count."""
    t = np.asarray(triangles, dtype=np.int64)
    edges = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    m = vertex_count + 1
    forward = edges[:, 0] * m + edges[:, 1]
    keys, counts = np.unique(forward, return_counts=True)
    reverse = (keys % m) * m + keys // m
    pos = np.searchsorted(keys, reverse)
    pos = np.clip(pos, 0, len(keys) - 1)
    back = np.where(keys[pos] == reverse, counts[pos], 0)
    surplus = counts - back
    open_keys = keys[surplus > 0]
    return np.stack([open_keys // m, open_keys % m], axis=1), surplus[surplus > 0]


def _components(edges: np.ndarray, vertex_count: int) -> np.ndarray:
    """Connected component label (smallest vertex index) of every vertex."""
    labels = np.arange(vertex_count)
    if len(edges) == 0:
        return labels
    a, b = edges[:, 0], edges[:, 1]
    while True:
        la, lb = labels[a], labels[b]
        low = np.minimum(la, lb)
        mapping = np.arange(vertex_count)
        np.minimum.at(mapping, la, low)
        np.minimum.at(mapping, lb, low)
        new = _resolve(mapping)[labels]
        if np.array_equal(new, labels):
            return labels
        labels = new


def signed_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    center = vertices.mean(axis=0)
    a, b, c = (vertices[triangles[:, k]] - center for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


@dataclass
class MeshTopology:
    """Fixed connectivity of a tessellated surface.

    ``source[k]`` is the flat grid index (i * V + j) whose sample gives output
    vertex k (k < len(source)); each entry of ``caps`` lists output vertex
    indices whose mean gives one more vertex (the cap centres, appended in
    order). ``triangles`` index that vertex list and are outward oriented.
    """

    shape: tuple[int, int]
    cyclic: tuple[bool, bool]
    source: np.ndarray
    caps: list
    triangles: np.ndarray
    merged: int = 0  # grid samples merged away
    dropped: int = 0  # triangles dropped as degenerate or fins
    cap_triangles: int = 0
    flipped: bool = False
    notes: list = field(default_factory=list)

    @property
    def vertex_count(self) -> int:
        return len(self.source) + len(self.caps)

    def vertices(self, grid_points: np.ndarray) -> np.ndarray:
        """Output vertices (N, 3) from grid samples (U, V, 3)."""
        flat = np.asarray(grid_points, dtype=np.float64).reshape(-1, 3)
        base = flat[self.source]
        if not self.caps:
            return base
        centers = np.array([base[c].mean(axis=0) for c in self.caps])
        return np.concatenate([base, centers])

    def vertices_vjp(self, grad_vertices: np.ndarray) -> np.ndarray:
        """Gradient (U, V, 3) by the grid samples from one (N, 3) by the output vertices
        (``vertices`` transposed: a cap centre hands its share to every vertex it averages)."""
        grad = np.asarray(grad_vertices, dtype=np.float64)
        base = grad[: len(self.source)].copy()
        for k, cap in enumerate(self.caps):
            np.add.at(base, np.asarray(cap), grad[len(self.source) + k] / len(cap))
        flat = np.zeros((self.shape[0] * self.shape[1], 3))
        np.add.at(flat, self.source, base)
        return flat.reshape(self.shape[0], self.shape[1], 3)


def build_topology(
    grids, cyclic=(False, False), merge_tolerance: float | None = None, label: str = "surface"
) -> MeshTopology:
    """Closed, outward connectivity for samples ``grids`` (list of (U, V, 3)).

    ``grids`` are the same parameter grid evaluated on every control net the
    surface blends (all keys); samples merge only if they coincide in all of
    them. The first one decides the orientation.
    """
    grids = [np.asarray(g, dtype=np.float64) for g in grids]
    rows, cols = grids[0].shape[:2]
    cu, cv = bool(cyclic[0]), bool(cyclic[1])
    if rows < (3 if cu else 2) or cols < (3 if cv else 2):
        raise SceneError(f"{label}: grid {rows} x {cols} is too small (need >= 2 samples, >= 3 along a cyclic direction)")
    flat0 = grids[0].reshape(-1, 3)
    extent = float(np.max(flat0.max(axis=0) - flat0.min(axis=0)))
    if merge_tolerance is None:
        merge_tolerance = max(1e-7 * extent, 1e-12)
    labels = merge_labels(flat0, merge_tolerance)
    n = len(flat0)
    for g in grids[1:]:
        flat = g.reshape(-1, 3)
        far = np.max(np.abs(flat - flat[labels]), axis=1) > 2.0 * merge_tolerance
        labels = np.where(far, np.arange(n), labels)
    merged = int(np.sum(labels != np.arange(n)))

    base = grid_triangles(rows, cols, cu, cv)
    tri = labels[base]
    good = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    tri = tri[good]
    before = len(tri)
    tri = _cancel_fins(tri)
    dropped = int(np.sum(~good)) + before - len(tri)
    if len(tri) == 0:
        raise SceneError(f"{label}: the surface collapses to nothing (every triangle is degenerate)")

    used = np.unique(tri)
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    tri = remap[tri]
    source = used
    count = len(used)

    open_edges, surplus = edge_mismatch(tri, count)
    caps = []
    cap_tris = []
    notes = []
    if len(open_edges):
        open_edges = np.repeat(open_edges, surplus, axis=0)
        comp = _components(open_edges, count)
        roots = np.unique(comp[open_edges[:, 0]])
        verts0 = flat0[source]
        for ci, root in enumerate(roots):
            mine = open_edges[comp[open_edges[:, 0]] == root]
            loop = np.unique(mine)
            center_index = count + ci
            caps.append(loop)
            cap_tris.append(np.stack([np.full(len(mine), center_index), mine[:, 1], mine[:, 0]], axis=1))
            # a nearly flat, thin loop is a seam that did not close
            center = verts0[loop].mean(axis=0)
            area = 0.5 * np.linalg.norm(np.cross(verts0[mine[:, 0]] - center, verts0[mine[:, 1]] - center).sum(axis=0))
            perimeter = float(np.linalg.norm(verts0[mine[:, 1]] - verts0[mine[:, 0]], axis=1).sum())
            if perimeter > 0 and area < 1e-3 * perimeter**2 / (4 * np.pi):
                note = (
                    f"{label}: an open boundary of {len(mine)} edges (length {perimeter:.3g} mm) encloses almost no area; "
                    "it looks like a seam that does not close (check 'cyclic' or the first/last rows of control points)"
                )
                notes.append(note)
                log.warning(note)
        tri = np.concatenate([tri] + cap_tris)
    open_left, _ = edge_mismatch(tri, count + len(caps))
    if len(open_left):
        raise SceneError(f"{label}: could not close the tessellated surface ({len(open_left)} unmatched edges)")

    topo = MeshTopology(
        shape=(rows, cols),
        cyclic=(cu, cv),
        source=source,
        caps=caps,
        triangles=tri.astype(np.int64),
        merged=merged,
        dropped=dropped,
        cap_triangles=int(sum(len(c) for c in cap_tris)),
        notes=notes,
    )
    verts = topo.vertices(grids[0])
    volume = signed_volume(verts, topo.triangles)
    if volume < 0:
        topo.triangles = topo.triangles[:, ::-1].copy()
        topo.flipped = True
    elif volume == 0:
        raise SceneError(f"{label}: the tessellated surface encloses no volume")
    return topo
