"""Kernel argument types read from the source (opencl/programs.py, ``kernel_arg_dtypes``)
against the OpenCL compiler's own account of them (clGetKernelArgInfo, built with
-cl-kernel-arg-info): a wrong dtype would pack a launch's scalars wrongly."""

import numpy as np
import pytest

cl = pytest.importorskip("pyopencl", reason="pyopencl is not installed")

from xray_projector.compute.opencl.device import kernel_source, new_kernel  # noqa: E402
from xray_projector.compute.opencl.programs import build, kernel_arg_dtypes  # noqa: E402
from xray_projector.compute.opencl import scatter  # noqa: E402
from xray_projector.compute.opencl.projector import GRADIENT_FILES  # noqa: E402

# Every program the package builds, with the options that shape its kernels' signatures
# (the scatter program's from its own module, which adds to them now and then).
PROGRAMS = (
    (GRADIENT_FILES, ("-DFRAGMENT_TRIANGLE",)),
    (("absorption.cl",), ()),
    (("backproject.cl",), ()),
    (scatter.KERNEL_FILES, scatter.program_options(2)),
    (("tessellate.cl",), ("-DKU=4", "-DKV=4")),
)


def _type_name(dtype) -> str:
    """The OpenCL C spelling of a numpy / cltypes dtype."""
    if dtype.names:  # a cltypes vector: (x, y, z, w) of one scalar
        return _type_name(dtype[0]) + str(len(dtype.names))
    return {"int8": "char", "uint8": "uchar", "int16": "short", "uint16": "ushort", "int32": "int",
            "uint32": "uint", "int64": "long", "uint64": "ulong", "float32": "float",
            "float64": "double"}[dtype.name]


@pytest.mark.parametrize("files, options", PROGRAMS, ids=[files[-1] for files, _ in PROGRAMS])
def test_parsed_types_match_the_compilers(opencl_queue, files, options):
    source = kernel_source(*files)
    program = cl.Program(opencl_queue.context, source).build(options=[*options, "-cl-kernel-arg-info"])
    parsed = kernel_arg_dtypes(source)
    names = program.get_info(cl.program_info.KERNEL_NAMES).split(";")
    assert sorted(parsed) == sorted(names)
    for name in names:
        kernel = cl.Kernel(program, name)
        assert parsed[name] is not None, f"{name} left untyped"
        assert len(parsed[name]) == kernel.num_args, name
        for index, dtype in enumerate(parsed[name]):
            declared = kernel.get_arg_info(index, cl.kernel_arg_info.TYPE_NAME).strip()
            if dtype is None:
                assert declared.endswith("*") or declared.startswith(("image", "sampler")), (name, index, declared)
            else:
                assert declared == _type_name(np.dtype(dtype)), (name, index, declared)


def test_unknown_argument_types_leave_the_kernel_untyped():
    parsed = kernel_arg_dtypes("__kernel void f(__global float *a, my_struct s) {}\n"
                               "/* __kernel void g(int x) */ __kernel void h(uint n, float4 v) {}")
    assert parsed["f"] is None and "g" not in parsed
    assert parsed["h"][0] == np.uint32 and parsed["h"][1].fields is not None


def test_typed_launch_packs_every_scalar(opencl_queue):
    """Values of each scalar width arrive intact through new_kernel's typed launch."""
    source = ("__kernel void echo(__global double *out, uint a, int b, float c, double d, ulong e) {"
              " out[0] = a; out[1] = b; out[2] = c; out[3] = d; out[4] = (double)e; }")
    program = build(opencl_queue.context, source)
    kernel = new_kernel(program, "echo")
    out = cl.Buffer(opencl_queue.context, cl.mem_flags.WRITE_ONLY, 5 * 8)
    kernel(opencl_queue, (1,), None, out, np.uint32(4000000000), np.int32(-7), np.float32(0.25), 1e300,
           np.uint64(2**40))
    host = np.empty(5)
    cl.enqueue_copy(opencl_queue, host, out)
    np.testing.assert_array_equal(host, [4000000000, -7, 0.25, 1e300, 2.0**40])
