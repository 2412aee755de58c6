"""The detector model's OpenCL half (kernels/absorption.cl): the energy loop and the
noise draws of ``physics.absorption`` on a device, the same numbers as its numpy code.

``DetectorKernels(queue)`` is what ``physics.absorption``'s ``absorb``, ``detect``
and ``signal_per_photon`` take as ``kernels=`` to compute on ``queue``'s device
(``compute.rendering`` passes the projector's queue). The functions take a queue
or, without one, use ``device.default_queue()`` (``choose_device``'s device).
"""

from __future__ import annotations

import numpy as np

from ..errors import DeviceError
from ..physics.absorption import POISSON_INVERSION_MAX, STREAM_COUNTS, Detector, _check_inputs, _key
from .cache import per_context
from .device import default_queue, enqueue_copy, new_buffer
from .device import kernel as program_kernel

KERNEL_FILE = "absorption.cl"
KERNEL_NAMES = ("compound_poisson", "normal", "expected_signal")


@per_context("detector kernels")
def _kernels(context) -> dict:
    """kernels/absorption.cl's kernels for a context, by name (built once, opencl/cache.py)."""
    if not all("cl_khr_fp64" in d.extensions for d in context.devices):
        raise DeviceError("the OpenCL absorption kernels need double precision (cl_khr_fp64)")
    return {name: program_kernel(context, (KERNEL_FILE,), name) for name in KERNEL_NAMES}


class DetectorKernels:
    """kernels/absorption.cl on ``queue``, with the signatures of ``physics.absorption``'s
    ``expected_signal`` (``n0 = 1``), ``compound_poisson`` and ``normal``."""

    def __init__(self, queue):
        self.queue = queue

    def expected_signal(self, path_lengths, attenuation, spectrum, detector=None):
        return expected_signal_opencl(path_lengths, attenuation, spectrum, detector, self.queue)

    def compound_poisson(self, mean, var, seed: int, view: int, stream: int) -> np.ndarray:
        return compound_poisson_opencl(mean, var, seed, view, stream, self.queue)

    def normal(self, shape, channels: int, seed: int, view: int, stream: int) -> np.ndarray:
        return normal_opencl(shape, channels, seed, view, stream, self.queue)


def expected_signal_opencl(path_lengths, attenuation, spectrum, detector=None, queue=None):
    """``expected_signal`` (with ``n0 = 1``) on an OpenCL device (kernels/absorption.cl):
    the same sums in double precision, differing from numpy by the last bits of ``exp``."""
    import pyopencl as cl

    detector = detector or Detector()
    queue = queue or default_queue()
    lengths, mu = _check_inputs(path_lengths, attenuation, spectrum)
    r, q = detector.response(spectrum)
    materials, shape = lengths.shape[0], lengths.shape[1:]
    pixels, channels = int(np.prod(shape)), detector.channels
    mf = cl.mem_flags

    def upload(array, dtype):
        return new_buffer(queue.context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                          hostbuf=np.ascontiguousarray(array, dtype=dtype).reshape(-1))

    mean = np.empty((channels, pixels))
    var = np.empty_like(mean)
    mean_buf = new_buffer(queue.context, mf.WRITE_ONLY, mean.nbytes)
    var_buf = new_buffer(queue.context, mf.WRITE_ONLY, var.nbytes)
    kernel = _kernels(queue.context)["expected_signal"]
    kernel(queue, (pixels,), None, mean_buf, var_buf, upload(lengths.reshape(materials, pixels), np.float32),
           upload(mu, np.float64), upload(spectrum.fractions, np.float64), upload(r, np.float64), upload(q, np.float64),
           np.uint32(pixels), np.uint32(materials), np.uint32(spectrum.bins), np.uint32(channels),
           allow_empty_ndrange=True)
    enqueue_copy(queue, mean, mean_buf)
    enqueue_copy(queue, var, var_buf)
    return mean.reshape(channels, *shape), var.reshape(channels, *shape)


def compound_poisson_opencl(mean, var, seed: int, view: int, stream: int = STREAM_COUNTS, queue=None) -> np.ndarray:
    """``compound_poisson`` on an OpenCL device: the same draws (float64, (channels, H, W))."""
    import pyopencl as cl

    queue = queue or default_queue()
    mean = np.ascontiguousarray(mean, dtype=np.float64)
    var = np.ascontiguousarray(np.broadcast_to(var, mean.shape), dtype=np.float64)
    channels, pixels = mean.shape[0], int(np.prod(mean.shape[1:]))
    kernel = _kernels(queue.context)["compound_poisson"]
    lo, hi = _key(seed)
    mf = cl.mem_flags
    m_buf = new_buffer(queue.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=mean)
    v_buf = new_buffer(queue.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=var)
    out = np.empty_like(mean)
    o_buf = new_buffer(queue.context, mf.WRITE_ONLY, out.nbytes)
    kernel(queue, (pixels, channels), None, o_buf, m_buf, v_buf, np.uint32(pixels), np.uint32(channels),
           np.uint32(lo), np.uint32(hi), np.uint32(view), np.uint32(stream), np.float64(POISSON_INVERSION_MAX),
           allow_empty_ndrange=True)
    enqueue_copy(queue, out, o_buf)
    queue.finish()
    return out


def normal_opencl(shape, channels: int, seed: int, view: int, stream: int, queue=None) -> np.ndarray:
    """``normal`` on an OpenCL device: the same draws, (channels, *shape)."""
    import pyopencl as cl

    queue = queue or default_queue()
    pixels = int(np.prod(shape))
    kernel = _kernels(queue.context)["normal"]
    lo, hi = _key(seed)
    out = np.empty((channels, pixels), dtype=np.float64)
    o_buf = new_buffer(queue.context, cl.mem_flags.WRITE_ONLY, out.nbytes)
    kernel(queue, (pixels, channels), None, o_buf, np.uint32(pixels), np.uint32(channels),
           np.uint32(lo), np.uint32(hi), np.uint32(view), np.uint32(stream), allow_empty_ndrange=True)
    enqueue_copy(queue, out, o_buf)
    queue.finish()
    return out.reshape(channels, *shape)
