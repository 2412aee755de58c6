"""The scatter estimate of a view on an OpenCL device (kernels/scatter.cl); the model and its
tables are compute/physics/scatter.py's."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import detector_frame
from ..physics.scatter import (COS_SAMPLES, DEPTH_SAMPLES, ScatterSettings, ScatterTables, cell_grid, cell_spans,
                               emitting_rays, gauss_depths, grid_arguments)
from .blas_threads import one_blas_thread
from .device import enqueue_copy, is_gpu, new_buffer
from .device import kernel as program_kernel

KERNEL_FILES = ("grid.cl", "scatter.cl")
GPU_LANES = 64  # a GPU's work items per receiving cell of the first order's sum, each summing every 64th emitter
MARCH_STEPS = 8  # at most this many steps along a scattered photon's way out of the body
STEP_MM = 50.0  # and none longer (the faces the cells' rays cross are placed within a step)


def program_options(groups: int, lanes: int = 1) -> tuple[str, ...]:
    """The scatter program's build options for ``groups`` energy groups and ``lanes`` work items
    per receiving cell (a power of two)."""
    return (f"-DCOS={COS_SAMPLES}", f"-DDEPTHS={DEPTH_SAMPLES}", f"-DENERGY={groups}", f"-DMARCH={MARCH_STEPS}",
            f"-DSTEP_MM={STEP_MM}f", f"-DLANES={lanes}")


def lanes_for(device) -> int:
    """Work items per receiving cell: on a CPU one (its cores are filled by the cells), on a GPU
    ``GPU_LANES`` (768 cells alone would occupy a few of its thousands of cores)."""
    return GPU_LANES if is_gpu(device) else 1


def _float4(xyz: np.ndarray, w: np.ndarray) -> np.ndarray:
    return np.concatenate([xyz, w[:, None]], axis=1).astype(np.float32)


def cell_rays(matrix: np.ndarray, pixel_size, centres: np.ndarray, centre_point: np.ndarray):
    """Directions (P, 3) of the rays through cell centres (pixel coordinates (2, P)), their
    points on the detector (P, 3), where they cross the plane through ``centre_point`` normal to
    the principal axis (P,), and the detector frame."""
    frame = detector_frame(matrix, pixel_size)
    pixels = np.stack([centres[0], centres[1], np.ones(centres.shape[1])], axis=1)
    d = pixels @ np.linalg.inv(matrix[:, :3]).T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d *= np.sign(d @ frame["normal"])[:, None]
    along = d @ frame["normal"]
    on_detector = frame["source"] + (frame["sdd"] / along)[:, None] * d
    middle = ((centre_point - frame["source"]) @ frame["normal"]) / along
    return d, on_detector, middle, frame


@dataclass(frozen=True)
class ViewCells:
    """One view's coarse cells as the device sums read them (P cells, row order): ``fractions``
    (P, M) of their materials, ``mu_mix`` (P, B) the mixture's attenuation, ``points`` (P, 3) their
    centre rays on the detector, ``directions`` (P, 3) their emitting rays carrying ``photons`` (P,)
    through ``thickness`` (P,) mm, ``spans`` (P, 3) where along them (``cell_spans``), ``frame`` the
    detector frame."""

    fractions: np.ndarray
    mu_mix: np.ndarray
    points: np.ndarray
    directions: np.ndarray
    photons: np.ndarray
    thickness: np.ndarray
    spans: np.ndarray
    frame: dict


class ScatterEstimate:
    """The scatter estimate of a render's views of a ``width`` x ``height`` detector inside the
    objects' ``box`` ((2, 3) corners) on ``queue``: what every view shares is made once (the tables
    on the device, the coarse cells, the multiple-scatter kernels behind the grid focused at the
    source's distance), ``view`` sums one."""

    def __init__(self, queue, tables: ScatterTables, settings: ScatterSettings, width: int, height: int, pixel_size,
                 box: np.ndarray, lanes: int | None = None):
        self.queue, self.tables, self.settings = queue, tables, settings
        self.lanes = lanes_for(queue.device) if lanes is None else lanes
        self.grid = cell_grid(width, height, settings.cell_for(width, height))
        self.pixel_size, self.box = pixel_size, np.asarray(box, np.float64)
        groups = tables.mu.shape[1]
        depths, weights = gauss_depths(np.ones(1))
        grid, grid_mu = grid_arguments(settings.grid, tables.energies)
        self.strips = grid.astype(np.float32)
        self.shared = [self._upload(a) for a in (
            tables.incoherent, tables.coherent, tables.mu_compton, tables.response, tables.response_coherent,
            tables.photons, np.concatenate([depths[0], weights[0]]), grid_mu)]
        options = program_options(groups, self.lanes)
        self.first_order = program_kernel(queue.context, KERNEL_FILES, "scatter_sum", options)
        cells = self.grid.counts.size
        self.sums = [new_buffer(queue.context, _flags().READ_WRITE, 4 * cells) for _ in range(2)]
        if settings.multiple:  # second and higher orders (physics/multiple_scatter.py)
            self.multiple = program_kernel(queue.context, KERNEL_FILES, "multiple_sum", options)
            self.profile_sum = program_kernel(queue.context, KERNEL_FILES, "multiple_profiles", options)
            self.kernels = (None, None)  # (sdd, the grid kernels focused there): made at the first view
            self.radii = self._upload(tables.multiple.radii)

    def _upload(self, array, dtype=np.float32):
        return new_buffer(self.queue.context, _flags().READ_ONLY | _flags().COPY_HOST_PTR,
                          hostbuf=np.ascontiguousarray(array, dtype=dtype).reshape(-1))

    def view(self, paths: np.ndarray, matrix: np.ndarray, trace) -> tuple[np.ndarray, np.ndarray]:
        """(mean, variance) (H, W) of the scatter signal per incident photon per pixel, behind the
        grid, for path lengths ``paths`` (M, H, W) mm of one view of ``matrix``. Each cell receives
        at its centre and emits along its ``emitting_rays`` ray, whose first and last crossings of
        the objects ``trace`` gives ((n, 2) pixel coordinates -> (n, 2) mm from the source, NaN where a
        ray crosses none: ``reference.ray_crossings``). The device sums the first order while the
        host finds where the multiple scatter's emitters read its kernels (with one BLAS thread beside
        a CPU device's, as the projector's host work: ``blas_threads``)."""
        with one_blas_thread(not is_gpu(self.queue.device)):
            cells = self.cells(paths, matrix, trace)
            self.sum_first_order(cells, matrix)
            if self.settings.multiple:
                self.sum_multiple(cells, self.multiple_brackets(cells))
            return self.upsampled(*self.read())

    def cells(self, paths: np.ndarray, matrix: np.ndarray, trace) -> ViewCells:
        """The host's part of a view before the device sums (``view``)."""
        materials = paths.shape[0]
        lengths = self.grid.means(paths).reshape(materials, -1).T
        total = lengths.sum(axis=1)
        fractions = lengths / np.where(total > 0, total, 1.0)[:, None]
        matrix = np.asarray(matrix, np.float64)
        middle_of_box = self.box.mean(axis=0)
        _, points, _, frame = cell_rays(matrix, self.pixel_size, self.grid.centres.reshape(2, -1), middle_of_box)
        positions, thickness, photons = emitting_rays(paths, self.grid.cell)
        directions, _, middle, _ = cell_rays(matrix, self.pixel_size, positions.T, middle_of_box)
        spans = cell_spans(thickness, trace(positions), middle)
        return ViewCells(fractions, fractions @ self.tables.mu, points, directions, photons, thickness, spans, frame)

    def multiple_brackets(self, cells: ViewCells) -> dict:
        """The host's part of the multiple scatter: the emitting cells and where they read the kernels
        (``MultipleScatterTables.emitter_brackets``)."""
        frame = cells.frame
        gaps = frame["sdd"] - cells.spans[:, 1] * (cells.directions @ frame["normal"])  # from where each body ends
        return self.tables.multiple.emitter_brackets(cells.mu_mix, cells.thickness, cells.photons, cells.points, gaps,
                                                     frame["sdd"])

    def _grid_kernels(self, sdd: float):
        """The multiple-scatter kernels behind the grid, which is focused at the view's source, on the
        device: made again only for a view whose source distance differs from the last one's (by more
        than the rounding of matrices that mean the same distance)."""
        last = self.kernels[0]
        if last is None or abs(last - sdd) > 1e-6 * sdd:
            ratio = self.settings.grid.ratio if self.settings.grid else 0.0
            kernels = self.tables.multiple.grid_kernels(ratio, self.settings.penetrable_grid, 1.0 / sdd)
            self.kernels = (sdd, self._upload(kernels))
        return self.kernels[1]

    def sum_first_order(self, cells: ViewCells, matrix: np.ndarray) -> None:
        """Enqueues the first order's sum of every emitting cell into each receiving cell's pixel."""
        receivers = emitters = len(cells.photons)
        frame, box = cells.frame, self.box
        vector = lambda v: np.array([*v, 0.0], dtype=np.float32)  # noqa: E731 - a float4 argument
        self.first_order(
            self.queue, (receivers * self.lanes,), (self.lanes,), *self.sums,
            self._upload(_float4(cells.points, np.zeros(receivers))),
            self._upload(np.c_[cells.spans, np.zeros(emitters)]),
            self._upload(_float4(cells.directions, cells.photons)), self._upload(cells.fractions),
            self._upload(cells.mu_mix), *self.shared,
            vector(frame["source"]), vector(frame["e_u"]), vector(frame["normal"]), vector(box[0]), vector(box[1]),
            *(np.asarray(row, np.float32) for row in matrix),
            np.int32(self.grid.cell), np.int32(self.grid.shape[1]), np.int32(self.grid.shape[0]),
            np.float32(self.pixel_size[0] * self.pixel_size[1]), self.strips,
            np.uint32(emitters), np.uint32(cells.fractions.shape[1]))

    def sum_multiple(self, cells: ViewCells, brackets: dict) -> None:
        """Enqueues the emitters' profiles (from ``multiple_brackets``) and their sum at each receiving
        cell's distances onto the first order's sums."""
        emitting = brackets["emitting"]
        if not len(emitting):
            return
        profiles = self._profiles(cells, brackets)
        centre = cells.points.mean(axis=0)  # points about their middle: float32 keeps 1e-4 mm of their distances
        points = cells.points - centre
        self.multiple(self.queue, (len(points),), None, *self.sums,
                      self._upload(_float4(points, np.zeros(len(points)))),
                      self._upload(_float4(points[emitting], np.zeros(len(emitting)))), profiles,
                      self.radii, np.uint32(len(points)), np.uint32(len(emitting)),
                      np.int32(len(self.tables.multiple.radii)), np.float32(self.pixel_size[0] * self.pixel_size[1]))

    def _profiles(self, cells: ViewCells, brackets: dict):
        """A device buffer of the emitting cells' (2, P', rings) profiles (kernels/scatter.cl's
        ``multiple_profiles``)."""
        table, emitters = self.tables.multiple, len(brackets["emitting"])
        rings = len(table.radii)
        profiles = new_buffer(self.queue.context, _flags().READ_WRITE, 4 * 2 * emitters * rings)
        read_at = []
        for name in ("thickness", "gap", "lateral"):
            lower, weight = brackets[name]
            read_at += [self._upload(lower, np.int32), self._upload(weight)]
        self.profile_sum(self.queue, (2 * rings, emitters), None, profiles, self._grid_kernels(cells.frame["sdd"]),
                         *read_at, self._upload(brackets["weight"]), np.int32(len(table.gaps)),
                         np.int32(len(table.lateral_radii)), np.int32(len(table.thicknesses)), np.int32(rings))
        return profiles

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """The cells' (mean, variance) sums, once the device has them."""
        sums = np.empty((2, self.grid.counts.size), np.float32)
        for row, buffer in zip(sums, self.sums):
            enqueue_copy(self.queue, row, buffer)
        return sums[0], sums[1]

    def upsampled(self, mean: np.ndarray, var: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The cells' (mean, variance) behind the grid, upsampled to the pixels."""
        coarse = np.stack([mean, var]).reshape((2,) + self.grid.shape).astype(np.float64)
        both = self.grid.upsample(self.settings.interspace_share * coarse)
        return both[0], both[1]


def _flags():
    import pyopencl as cl

    return cl.mem_flags
