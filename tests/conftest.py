"""Fixtures shared by several test modules."""

import sys
from pathlib import Path

import pytest

# bench/ is importable (appended, so tests/ and the package come first): the paper's evaluation
# variants and its Table 3 experiment are benchmark code, which tests/test_tessellation_variants.py
# and tests/test_reconstruction.py import by module name (tessellation_variants, reconstruction),
# as bench's own scripts import each other; no test loads a bench file by its path.
sys.path.append(str(Path(__file__).resolve().parent.parent / "bench"))


# -- OpenCL: the one rule for skipping ------------------------------------------
# A test that needs a device skips only when there is none: pyopencl is not
# installed, it finds no platform or no device, or none has double precision
# (what choose_device needs). Nothing else is caught: a kernel that does not
# build, a DeviceError or any error raised by the package's own code once a
# device is there fails the test. Use the fixtures below, never a try/except
# around the code under test.

def opencl_absent() -> str | None:
    """Why this machine has no OpenCL device for the tests, or None when it has one."""
    try:
        import pyopencl as cl
    except ImportError as exc:
        return f"pyopencl is not installed ({exc})"
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:
        return f"no OpenCL platform ({exc})"
    devices = []
    for platform in platforms:
        try:
            devices += platform.get_devices()
        except cl.Error:
            continue
    if not devices:
        return "no OpenCL device"
    from xray_projector.compute.opencl.device import has_fp64

    if not any(has_fp64(d.extensions) for d in devices):
        return "no OpenCL device with double precision (cl_khr_fp64)"
    return None


@pytest.fixture(scope="session")
def opencl_device():
    """``choose_device()``'s device; skips the test only where ``opencl_absent`` says why."""
    reason = opencl_absent()
    if reason:
        pytest.skip(reason)
    from xray_projector.compute.opencl.device import choose_device

    return choose_device()


@pytest.fixture(scope="session")
def opencl_queue(opencl_device):
    """``default_queue()`` (the queue FDK and the detector kernels use without one given)."""
    from xray_projector.compute.opencl.device import default_queue

    return default_queue()


@pytest.fixture(scope="module")
def backend():
    """"opencl" when an OpenCL device is there for the FDK backprojection, else "numpy"."""
    return "numpy" if opencl_absent() else "opencl"


@pytest.fixture(scope="module")
def addon():
    """The extension enabled in the bpy module (tests/blender_env.py)."""
    import blender_env

    return blender_env.enable()


@pytest.fixture()
def scene(addon):
    """An empty Blender scene, emptied again afterwards; modules with scenes of their own
    (not Blender's) define their own ``scene`` fixture, which wins."""
    import blender_env

    sc = blender_env.reset()
    yield sc
    blender_env.reset()


# -- strict OpenCL ---------------------------------------------------------------
# Spec-strict runtimes (Debian's PoCL 6.0) reject a zero-byte read, write or fill
# with INVALID_VALUE; PoCL 3.0 from pocl-binary-distribution lets them pass. So
# that the suite catches them on any runtime, pyopencl's enqueue functions are
# wrapped for the whole session: an empty transfer, fill, kernel range (unless
# launched with allow_empty_ndrange=True, which pyopencl turns into a marker) or
# buffer raises the error a strict runtime gives. Every such call is also
# recorded, and the test during which one happened fails even if the code under
# test caught the error.

STRICT_VIOLATIONS: list[str] = []


def _strict_error(cl, routine: str, code: int, what: str):
    import pyopencl._cl as _cl

    message = f"{what} (tests/conftest.py: strict OpenCL runtimes reject zero sizes)"
    STRICT_VIOLATIONS.append(f"{routine}: {message}")
    return cl.LogicError(_cl._ErrorRecord(routine, code, message))


def _nbytes(host) -> int:
    return memoryview(host).nbytes


def _copy_size(cl, dest, src, kwargs) -> tuple[str, int]:
    """The routine ``cl.enqueue_copy`` would call and the bytes (or region elements) it moves."""
    holder = cl.MemoryObjectHolder
    region = kwargs.get("region")
    dest_mem, src_mem = isinstance(dest, holder), isinstance(src, holder)
    if dest_mem and src_mem:
        routine = "clEnqueueCopyBuffer"
        if region is None:
            if kwargs.get("byte_count") is not None:
                return routine, int(kwargs["byte_count"])
            return routine, min(src.size - kwargs.get("src_offset", 0), dest.size - kwargs.get("dst_offset", 0))
    else:
        routine = "clEnqueueWriteBuffer" if dest_mem else "clEnqueueReadBuffer"
        if region is None:
            return routine, _nbytes(src if dest_mem else dest)
    size = 1
    for n in region:
        size *= int(n)
    return routine, size


def _global_items(global_size) -> int:
    items = 1
    for n in global_size:
        items *= int(n)
    return items


def install_strict_opencl():
    """Wrap pyopencl's enqueue functions; returns the undo callable (None without pyopencl)."""
    try:
        import pyopencl as cl
    except ImportError:
        return None
    saved = {name: getattr(cl, name) for name in ("enqueue_copy", "enqueue_fill_buffer", "enqueue_nd_range_kernel",
                                                   "Buffer")}
    saved_call = cl.Kernel.__call__
    status = cl.status_code

    def enqueue_copy(queue, dest, src, **kwargs):
        routine, size = _copy_size(cl, dest, src, kwargs)
        if size == 0:
            raise _strict_error(cl, routine, status.INVALID_VALUE, "zero-size transfer")
        return saved["enqueue_copy"](queue, dest, src, **kwargs)

    def enqueue_fill_buffer(queue, mem, pattern, offset, size, wait_for=None):
        if int(size) == 0:
            raise _strict_error(cl, "clEnqueueFillBuffer", status.INVALID_VALUE, "zero-size fill")
        return saved["enqueue_fill_buffer"](queue, mem, pattern, offset, size, wait_for)

    def check_range(global_size, allow_empty):
        if not allow_empty and _global_items(global_size) == 0:
            raise _strict_error(cl, "clEnqueueNDRangeKernel", status.INVALID_GLOBAL_WORK_SIZE,
                                f"empty global size {tuple(global_size)}")

    def enqueue_nd_range_kernel(queue, kernel, global_size, local_size, global_offset=None, wait_for=None,
                                g_times_l=False, allow_empty_ndrange=False):
        check_range(global_size, allow_empty_ndrange)
        return saved["enqueue_nd_range_kernel"](queue, kernel, global_size, local_size, global_offset, wait_for,
                                                g_times_l, allow_empty_ndrange)

    def kernel_call(self, queue, global_size, local_size, *args, **kwargs):
        check_range(global_size, kwargs.get("allow_empty_ndrange", False))
        return saved_call(self, queue, global_size, local_size, *args, **kwargs)

    class StrictBuffer(saved["Buffer"]):
        def __init__(self, context, flags, size=0, hostbuf=None):
            if (_nbytes(hostbuf) if hostbuf is not None and not size else int(size)) == 0:
                raise _strict_error(cl, "clCreateBuffer", status.INVALID_BUFFER_SIZE, "zero-size buffer")
            super().__init__(context, flags, size, hostbuf)

    cl.enqueue_copy, cl.enqueue_fill_buffer = enqueue_copy, enqueue_fill_buffer
    cl.enqueue_nd_range_kernel, cl.Buffer = enqueue_nd_range_kernel, StrictBuffer
    cl.Kernel.__call__ = kernel_call

    def undo():
        for name, value in saved.items():
            setattr(cl, name, value)
        cl.Kernel.__call__ = saved_call

    return undo


@pytest.fixture(scope="session", autouse=True)
def strict_opencl():
    """The whole session runs with install_strict_opencl's wrappers."""
    undo = install_strict_opencl()
    yield undo is not None
    if undo is not None:
        undo()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.when == "call":
        item.strict_opencl_call_failed = report.failed


@pytest.fixture(autouse=True)
def no_zero_size_enqueue(strict_opencl, request):
    """Fail a test during which a zero-size enqueue happened and was caught (one that
    was not has failed the test already)."""
    STRICT_VIOLATIONS.clear()
    yield
    found, STRICT_VIOLATIONS[:] = list(STRICT_VIOLATIONS), []
    if found and not getattr(request.node, "strict_opencl_call_failed", False):
        pytest.fail("zero-size OpenCL enqueue (rejected by strict runtimes such as PoCL 6.0):\n" + "\n".join(found),
                    pytrace=False)


@pytest.fixture()
def strict_violations():
    """The list of zero-size enqueues seen so far in this test (for tests of the wrappers themselves)."""
    return STRICT_VIOLATIONS
