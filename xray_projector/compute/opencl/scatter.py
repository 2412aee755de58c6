"""The scatter estimate of a view on an OpenCL device (kernels/scatter.cl); the model and its
tables are compute/physics/scatter.py's."""

from __future__ import annotations

import numpy as np

from ..geometry import detector_frame
from ..physics.scatter import (COS_SAMPLES, DEPTH_SAMPLES, ScatterSettings, ScatterTables, cell_spans, coarse_cells,
                               emitting_rays, gauss_depths, grid_arguments, upsample)
from .device import enqueue_copy, new_buffer
from .device import kernel as program_kernel

KERNEL_FILES = ("grid.cl", "scatter.cl")
MARCH_STEPS = 8  # at most this many steps along a scattered photon's way out of the body
STEP_MM = 50.0  # and none longer (the faces the cells' rays cross are placed within a step)


def program_options(groups: int) -> tuple[str, ...]:
    """The scatter program's build options for ``groups`` energy groups."""
    return (f"-DCOS={COS_SAMPLES}", f"-DDEPTHS={DEPTH_SAMPLES}", f"-DENERGY={groups}", f"-DMARCH={MARCH_STEPS}",
            f"-DSTEP_MM={STEP_MM}f")


def _kernel(context, groups: int):
    return program_kernel(context, KERNEL_FILES, "scatter_sum", program_options(groups))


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


def scatter_view(queue, paths: np.ndarray, tables: ScatterTables, settings: ScatterSettings, matrix: np.ndarray,
                 pixel_size, box: np.ndarray, trace) -> tuple[np.ndarray, np.ndarray]:
    """(mean, variance) (H, W) of the scatter signal per incident photon per pixel, behind the
    grid, for path lengths ``paths`` (M, H, W) mm of one view inside the objects' ``box`` ((2, 3)
    corners). Each cell receives at its centre and emits along its ``emitting_rays`` ray, whose
    first and last crossings of the objects ``trace`` gives ((n, 2) pixel coordinates -> (n, 2) mm
    from the source, NaN where a ray crosses none: ``reference.ray_crossings``)."""
    import pyopencl as cl

    materials, height, width = paths.shape
    cell = settings.cell_for(width, height)
    lengths, counts, centres = coarse_cells(paths, cell)
    grid_shape = counts.shape
    lengths, counts, flat_centres = lengths.reshape(materials, -1).T, counts.ravel(), centres.reshape(2, -1)
    thickness = lengths.sum(axis=1)
    fractions = lengths / np.where(thickness > 0, thickness, 1.0)[:, None]
    box = np.asarray(box, np.float64)
    matrix = np.asarray(matrix, np.float64)
    _, on_detector, _, frame = cell_rays(matrix, pixel_size, flat_centres, box.mean(axis=0))
    positions, seen, photons = emitting_rays(paths, cell)
    d, _, middle, _ = cell_rays(matrix, pixel_size, positions.T, box.mean(axis=0))
    spans = cell_spans(seen, trace(positions), middle)
    depths, weights = gauss_depths(np.ones(1))
    mf = cl.mem_flags

    def upload(array):
        return new_buffer(queue.context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                          hostbuf=np.ascontiguousarray(array, dtype=np.float32).reshape(-1))

    receivers, emitters = len(counts), len(counts)
    mean, var = np.empty(receivers, np.float32), np.empty(receivers, np.float32)
    mean_buf, var_buf = (new_buffer(queue.context, mf.WRITE_ONLY, mean.nbytes) for _ in range(2))
    vector = lambda v: np.array([*v, 0.0], dtype=np.float32)  # noqa: E731 - a float4 argument
    groups = tables.mu.shape[1]
    grid, grid_mu = grid_arguments(settings.grid, tables.energies)
    _kernel(queue.context, groups)(
        queue, (receivers,), None, mean_buf, var_buf,
        upload(_float4(on_detector, np.zeros(receivers))), upload(np.c_[spans, np.zeros(emitters)]),
        upload(_float4(d, photons)), upload(fractions), upload(fractions @ tables.mu),
        upload(tables.incoherent), upload(tables.coherent), upload(tables.mu_compton), upload(tables.response),
        upload(tables.response_coherent), upload(tables.photons), upload(np.concatenate([depths[0], weights[0]])),
        upload(grid_mu),
        vector(frame["source"]), vector(frame["e_u"]), vector(frame["normal"]), vector(box[0]), vector(box[1]),
        *(np.asarray(row, np.float32) for row in matrix),
        np.int32(cell), np.int32(grid_shape[1]), np.int32(grid_shape[0]),
        np.float32(pixel_size[0] * pixel_size[1]), grid.astype(np.float32),
        np.uint32(receivers), np.uint32(emitters), np.uint32(materials))
    enqueue_copy(queue, mean, mean_buf)
    enqueue_copy(queue, var, var_buf)
    if settings.multiple:  # second and higher orders on the host (physics/multiple_scatter.py)
        gaps = frame["sdd"] - spans[:, 1] * (d @ frame["normal"])  # from where each cell's body ends
        more = tables.multiple.cell_sum(fractions @ tables.mu, seen, photons, on_detector, gaps, frame["sdd"],
                                        pixel_size[0] * pixel_size[1], settings.grid.ratio if settings.grid else 0.0,
                                        settings.penetrable_grid)
        mean, var = mean + more[0], var + more[1]
    return tuple(settings.interspace_share * upsample(a.reshape(grid_shape).astype(np.float64), centres, width, height)
                 for a in (mean, var))
