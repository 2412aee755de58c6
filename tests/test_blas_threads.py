"""The host's OpenBLAS threads while a CPU device renders (compute/opencl/blas_threads.py).

The truth is OpenBLAS's own thread count (``openblas_get_num_threads``) read back through
the library numpy loaded, and the images of the same render with BLAS left threaded.
"""

from pathlib import Path

import pytest

from bit_identity import assert_bit_identical
from xray_projector.compute import load_scene
from xray_projector.compute.opencl.blas_threads import one_blas_thread, openblas_controls

SAMPLES = Path(__file__).resolve().parent.parent / "sample_scenes"


@pytest.fixture(scope="module")
def openblas_count():
    """OpenBLAS's thread-count getter; skips where numpy's BLAS is not a loaded OpenBLAS."""
    controls = openblas_controls()
    if not controls:
        pytest.skip("numpy's BLAS is not an OpenBLAS mapped into this process")
    return controls[0][0]


def test_the_block_runs_one_thread_and_puts_the_count_back(openblas_count):
    controls = openblas_controls()
    set_count = controls[0][1]
    set_count(2)  # a count the limit must restore, whatever this machine's core count
    try:
        with one_blas_thread():
            assert openblas_count() == 1
            with one_blas_thread():
                assert openblas_count() == 1
            assert openblas_count() == 1  # an inner block leaving does not end the outer's limit
        assert openblas_count() == 2
        with one_blas_thread(active=False):
            assert openblas_count() == 2
        with pytest.raises(RuntimeError), one_blas_thread():
            raise RuntimeError("a failing render")
        assert openblas_count() == 2
    finally:
        set_count(2)


def test_a_cpu_render_uses_one_blas_thread_and_draws_the_same_images(openblas_count, opencl_device):
    from xray_projector.compute.opencl.device import is_gpu
    from xray_projector.compute.opencl.projector import Projector

    scene = load_scene(SAMPLES / "heart_phantom.json")
    projector = Projector(opencl_device, batch_views=2)
    views = [0, 13, 40]
    counts = []
    limited = projector.render(scene, views=views, outputs=("line_integral", "path_length"),
                               progress=lambda done, total: counts.append(openblas_count()))
    assert counts == ([openblas_count()] * 2 if is_gpu(opencl_device) else [1, 1])
    openblas_controls()[0][1](2)  # the render without the limit, its products split over two threads
    threaded = Projector.render.__wrapped__(projector, scene, views=views, outputs=("line_integral", "path_length"))
    assert all(image.max() > 1.0 for image in threaded.values())
    assert_bit_identical(limited, threaded)
