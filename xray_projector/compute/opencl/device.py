"""Choosing an OpenCL device and building the projector's programs.

A device is picked by ``--device`` / the ``device`` argument, else by the
environment variable ``XRAY_PROJECTOR_DEVICE``, else the first GPU with
double precision, else the first device with double precision. A spec is
``"P:D"`` (platform and device index, as ``python -m xray_projector devices``
lists them) or a case-insensitive part of the device or platform name.

``choose_device`` is the one rule: the projector, the command line, the
FDK backprojection and the detector kernels all use it (``default_queue``
for callers given no queue). ``install_hint`` is the one message for a
missing OpenCL platform (the command line, the Blender add-on's panel, log
and reports all use it).

Kernels are read by file name from kernels/ (``kernel_source``, headers
expanded) and built by ``program`` / ``kernel`` once per context
(``opencl/cache.py``; ``cache.release()`` lets the contexts go).
"""

from __future__ import annotations

import os
import platform as _platform
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from ..._version import __version__
from ..errors import DeviceError
from .cache import per_context

ENV_VAR = "XRAY_PROJECTOR_DEVICE"
KERNEL_DIR = Path(__file__).resolve().parents[2] / "kernels"

NO_PLATFORM = "no OpenCL platform found"
OPENCL_DRIVERS = (
    "a GPU driver with an OpenCL ICD (NVIDIA, AMD, Intel) or a CPU runtime "
    "(Linux: the pocl-opencl-icd or intel-opencl-icd package; Windows, macOS: Intel's CPU Runtime for OpenCL)"
)
# Platforms with an extension zip that bundles PoCL (tools/build_extension.py --with-cpu-runtime):
# pocl-binary-distribution has Linux x86_64 wheels only.
CPU_ZIP_PLATFORMS = ("linux-x64",)


def cpu_zip_name(platform: str = "linux-x64") -> str:
    """The file name of the extension zip that bundles the PoCL CPU runtime."""
    return f"xray_projector-{__version__}-{platform.replace('-', '_')}-cpu.zip"


def _this_platform() -> str | None:
    machine = _platform.machine().lower()
    if sys.platform.startswith("linux") and machine in ("x86_64", "amd64"):
        return "linux-x64"
    return None


LINKER_HINT = "install binutils (e.g. sudo apt install binutils): the bundled PoCL CPU runtime links kernels with its ld"


def install_hint(blender: bool = False, cpu_zip: str = "offer") -> str:
    """What to install when no OpenCL platform exists: the driver choices, then the
    CPU runtime that fits; in Python the PyPI wheel, in Blender per ``cpu_zip``:
    ``"offer"`` the extension's CPU zip where one exists for this platform,
    ``"needs-linker"`` binutils (the CPU zip is installed, the system has no linker),
    ``"installed"`` nothing more. One line, no final full stop."""
    if blender:
        text = f"No OpenCL platform found. Install an OpenCL driver: {OPENCL_DRIVERS}, then restart Blender"
        if cpu_zip == "needs-linker":
            text += f"; or {LINKER_HINT}"
        elif cpu_zip == "offer" and _this_platform() in CPU_ZIP_PLATFORMS:
            text += (f"; or install the extension's CPU variant {cpu_zip_name(_this_platform())} instead "
                     "of the plain zip: it bundles the PoCL CPU runtime")
        return text
    return (f"{NO_PLATFORM}. Install an OpenCL driver: {OPENCL_DRIVERS}; or the PoCL CPU runtime "
            "from PyPI (Linux x86_64): pip install pocl-binary-distribution (it needs binutils' ld)")


INSTALL_HINT = install_hint()


@dataclass(frozen=True)
class DeviceInfo:
    spec: str  # "P:D"
    platform: str
    name: str
    kind: str  # GPU, CPU, ...
    fp64: bool
    memory_mb: int


def _platforms():
    try:
        import pyopencl as cl
    except ImportError as exc:
        raise DeviceError(f"pyopencl is not installed ({exc}); pip install pyopencl") from None
    try:
        platforms = cl.get_platforms()
    except cl.Error:
        raise DeviceError(INSTALL_HINT) from None
    if not platforms:
        raise DeviceError(INSTALL_HINT)
    return platforms


def _devices() -> list[tuple]:
    """(spec "P:D", platform, device) of every device; a platform that cannot list its devices is skipped."""
    platforms = _platforms()  # first: it turns a missing pyopencl into a DeviceError
    import pyopencl as cl

    found = []
    for p, platform in enumerate(platforms):
        try:
            devices = platform.get_devices()
        except cl.Error:
            continue
        found += [(f"{p}:{d}", platform, device) for d, device in enumerate(devices)]
    return found


def has_fp64(extensions: str) -> bool:
    """Whether a device with this CL_DEVICE_EXTENSIONS string can run the projector
    (double precision); the automatic choice picks only such devices."""
    return "cl_khr_fp64" in extensions


def _has_fp64(device) -> bool:
    return has_fp64(device.extensions)


def list_devices() -> list[DeviceInfo]:
    devices = _devices()  # first: it turns a missing pyopencl into a DeviceError
    import pyopencl as cl

    infos = [
        DeviceInfo(
            spec=spec,
            platform=platform.name.strip(),
            name=device.name.strip(),
            kind=cl.device_type.to_string(device.type),
            fp64=_has_fp64(device),
            memory_mb=device.global_mem_size // 2**20,
        )
        for spec, platform, device in devices
    ]
    if not infos:
        raise DeviceError(INSTALL_HINT)
    return infos


def is_gpu(device) -> bool:
    """Whether a pyopencl device is a GPU (by its CL_DEVICE_TYPE): the automatic choice prefers
    GPUs, and interactive callers size their work by it."""
    import pyopencl as cl

    return bool(device.type & cl.device_type.GPU)


def rasterize_strategy(device) -> str:
    """The rasterizer's strategy for ``strategy="auto"`` on this device (both give the same
    images: the resolve sorts each pixel's list). ``local``, one reservation of the append
    buffer per work-group, spares a GPU thousands of contended atomics on the tail; on a CPU
    (PoCL) the tail's atomic is cheap, while ``local`` runs the inclusion test twice (count,
    then write) and its barriers make PoCL keep every work-item's triangle across the
    work-group loop: ``global`` rasterizes about a third faster there (docs/benchmarks.md)."""
    return "local" if is_gpu(device) else "global"


def draws_row_spans(device) -> bool:
    """Whether the rasterizer's work units are rows that find their covered span
    (kernels/rasterize.cl, ROW_SPANS) or single pixel centres. A CPU device (PoCL): spans,
    its work-items run one after another and the spans spare most inclusion tests (the heart
    phantom's rasterize stage about halved). A GPU: centres, the spans' uneven per-row loops
    cost an H100 a fifth (local strategy) to two thirds (global) more rasterize time
    (docs/benchmarks.md). Both draw the same fragments."""
    return not is_gpu(device)


def large_triangle_pixels(device) -> int:
    """The bounding-box area (pixels) above which the rasterizer draws a triangle with a
    work-group rather than one work-item (kernels/rasterize.cl, LARGE_TRIANGLE_PIXELS). A GPU: 32.
    On an NVIDIA H200 (bench/large_triangles.py, 32 views) the heart phantom's NURBS triangles,
    many long and thin, took 0.641 ms of rasterizing per view at 256 and 0.350 at 32 (16: 0.419;
    the lanes of a wave no longer wait for the one with the largest box); the mesh scene 0.102 ->
    0.088. A CPU device: 256, the value its row spans were tuned with. The images are the same
    whichever kernel draws a triangle."""
    return 32 if is_gpu(device) else 256


def draws_views_side_by_side(device) -> bool:
    """Whether a launch of the projector draws several views of a batch at once (the launch's last
    dimension, compute/opencl/projector.py) or one. A GPU: side by side, a batch then costs four
    launches and two fills instead of seven enqueues per view, which the host's Python spent
    most of a small view's time on. A CPU device (PoCL): one, its launches cost little and the
    views' separate buffers fall out of its caches: on the 2-core AMD EPYC (96 views, load below
    1.6, alternated) side by side took the mesh scene from 15.5 to 16.4-16.9 ms per view and the
    heart phantom from 18.6-19.8 to 19.7-19.9. The images are the same either way."""
    return is_gpu(device)


def uses_pinned_staging(device) -> bool:
    """Whether the projector copies its images, counters and uploads through host-pinned
    staging (opencl/staging.py) by default: on GPUs. On an NVIDIA H200 (360 views, batches of
    8, with the copier thread and the batch pipeline) staging took the heart sweep from 1.31 to
    0.81 ms per view of wall time and the 455k-triangle mesh scene from 0.82 to 0.61: the
    device's read-back into pageable memory (about 2 GB/s, 150 ms per sweep) falls to 8 ms, and
    uploads no longer make the host wait for the queue. On a CPU device (PoCL) the "device"
    memory is host memory already, so staging only adds a copy (docs/benchmarks.md, "Pinned
    staging"). ``Projector.pinned_staging`` or ``bench/profile_sweep.py --staging`` override it."""
    return is_gpu(device)


def choose_device(spec: str | None = None):
    """The pyopencl device named by ``spec``, the environment, or the default rule."""
    spec = spec if spec is not None else os.environ.get(ENV_VAR) or None
    candidates = _devices()
    if not candidates:
        raise DeviceError(INSTALL_HINT)
    if spec:
        if re.fullmatch(r"\d+:\d+", spec.strip()):
            chosen = [c for c in candidates if c[0] == spec.strip()]
        else:
            needle = spec.lower()
            chosen = [c for c in candidates if needle in c[2].name.lower() or needle in c[1].name.lower()]
        if not chosen:
            listing = "; ".join(f"{s} {dev.name.strip()}" for s, _, dev in candidates)
            raise DeviceError(f"no OpenCL device matches {spec!r} (available: {listing})")
        device = chosen[0][2]
    else:
        usable = [c for c in candidates if _has_fp64(c[2])]
        gpus = [c for c in usable if is_gpu(c[2])]
        if not (gpus or usable):
            raise DeviceError("no OpenCL device supports double precision (cl_khr_fp64), which the projector needs")
        device = (gpus or usable)[0][2]
    if not _has_fp64(device):
        raise DeviceError(f"device {device.name.strip()!r} lacks double precision (cl_khr_fp64), which the projector needs")
    return device


def kernel_source(*names: str) -> str:
    """Concatenate kernel files, expanding ``#include "x.h"`` from kernels/.

    A name is a file of kernels/, or an absolute path to a source elsewhere
    (bench/kernels/: benchmark variants that include the package's files).
    Expanding here (not with -I) keeps the compiled-program cache honest: its
    key is the full source text, headers included.
    """
    out = []
    for name in names:
        for line in (KERNEL_DIR / name).read_text().splitlines():
            match = re.match(r'\s*#include\s+"([^"]+)"', line)
            out.append(kernel_source(match.group(1)) if match else line)
    return "\n".join(out)


def build_program(context, names: tuple[str, ...], options: tuple[str, ...] = ()):
    """A new program of kernel files ``names`` (opencl/programs.py keeps its binary on disk)."""
    return build_source(context, kernel_source(*names), options, ", ".join(names))


@per_context("programs")
def program(context, names: tuple[str, ...], options: tuple[str, ...] = ()):
    """``build_program``, once per context, file names and options (kept until ``cache.release``)."""
    return build_program(context, tuple(names), tuple(options))


@per_context("kernels")
def kernel(context, names: tuple[str, ...], name: str, options: tuple[str, ...] = ()):
    """Kernel ``name`` of ``program(context, names, options)``, one object per context
    (pyopencl warns when a program's kernel is fetched again and again)."""
    return new_kernel(program(context, names, options), name)


def new_kernel(program, name: str):
    """A new kernel object ``name`` of a program built here, its scalar argument types set
    from the source (opencl/programs.py, ``scalar_arg_dtypes``: fast launches)."""
    import pyopencl as cl

    made = cl.Kernel(program, name)
    dtypes = program.scalar_arg_dtypes.get(name)
    if dtypes is not None:
        made.set_scalar_arg_dtypes(dtypes)
    return made


@per_context("queues")
def _queue_on(device):
    import pyopencl as cl

    return cl.CommandQueue(cl.Context([device]))


def default_queue(spec: str | None = None):
    """A command queue, with a context of its own, on ``choose_device(spec)``'s device: one per
    device, made at the first call (for callers given no queue: FDK, the detector kernels)."""
    return _queue_on(choose_device(spec))


def build_source(context, source: str, options: tuple[str, ...] = (), label: str = "kernels"):
    import pyopencl as cl

    from .programs import build

    try:
        return build(context, source, tuple(options))
    except cl.Error as exc:
        raise DeviceError(f"OpenCL build of {label} failed:\n{exc}") from None


# -- buffers and transfers that are never empty ------------------------------
# OpenCL has no empty buffers (INVALID_BUFFER_SIZE), and spec-strict runtimes
# (Debian's PoCL 6.0, for one) reject a zero-byte read or write with
# INVALID_VALUE where PoCL 3.0 lets it pass. Buffers and host <-> device copies
# of compute/ go through these two; kernels whose range may be empty are
# launched with pyopencl's ``allow_empty_ndrange=True`` (a marker instead).

MIN_BUFFER_BYTES = 16


def new_buffer(context, flags, nbytes: int = 0, hostbuf=None):
    """``cl.Buffer(context, flags, nbytes, hostbuf)`` of at least MIN_BUFFER_BYTES:
    an empty ``hostbuf`` is not copied (nothing to copy), the buffer stays uninitialised."""
    import pyopencl as cl

    if hostbuf is not None:
        if memoryview(hostbuf).nbytes:
            return cl.Buffer(context, flags, hostbuf=hostbuf)
        flags &= ~(cl.mem_flags.COPY_HOST_PTR | cl.mem_flags.USE_HOST_PTR)
    return cl.Buffer(context, flags, max(int(nbytes), MIN_BUFFER_BYTES))


def enqueue_copy(queue, dest, src, **kwargs):
    """``cl.enqueue_copy`` that enqueues no empty transfer: a zero-byte copy (an
    empty host array, or ``byte_count=0``) is a marker waiting for ``wait_for``,
    so callers get an event either way."""
    import pyopencl as cl

    host = src if isinstance(dest, cl.MemoryObjectHolder) else dest
    empty = (kwargs.get("byte_count") == 0 if isinstance(host, cl.MemoryObjectHolder)
             else memoryview(host).nbytes == 0)
    if empty:
        return cl.enqueue_marker(queue, wait_for=kwargs.get("wait_for"))
    return cl.enqueue_copy(queue, dest, src, **kwargs)
