"""Host <-> device copies through pinned staging (compute/opencl/staging.py, issue 17).

The truth is the same render copied straight between device buffers and pageable numpy
arrays (``pinned_staging = False``, the path the projector's other tests pin against closed
forms): with staging the images must be bit-identical, across batches that reuse the
read-back slots, tiled views and every output.
"""

import gc
import weakref
from pathlib import Path

import numpy as np
import pytest

from analytic import circular_geometry, scene_dict
from bit_identity import OUTPUTS, assert_bit_identical
from xray_projector.compute import load_scene
from xray_projector.compute.opencl.projector import GradientProjector, Projector
from xray_projector.compute.opencl.staging import UPLOAD_BLOCK_BYTES, ReadBackRing, UploadStaging
from xray_projector.compute.shapes.primitives import box, uv_sphere

SAMPLES = Path(__file__).resolve().parent.parent / "sample_scenes"


def staged_and_plain(scene, views, **options):
    """The images of ``views`` with pinned staging on and off, each from a projector of its own."""
    images = {}
    for staged in (True, False):
        projector = Projector(**options)
        projector.pinned_staging = staged
        images[staged] = projector.render(scene, views=views, outputs=OUTPUTS)
        projector.release_staging()
    return images[True], images[False]


@pytest.fixture(scope="module")
def mesh_scene():
    sphere = uv_sphere((10.0, 0.0, 0.0), 30.0, 24, 48)
    slab = box((-20.0, -15.0, -25.0), (25.0, 15.0, 25.0))
    objects = [("ball", "bone", 1, *sphere), ("slab", "water", 0, *slab)]
    return load_scene(scene_dict(objects, {"water": 0.02, "bone": 0.05},
                                 circular_geometry(views=5, detector=(64, 48), pixel_size=(3.0, 3.0))))


def test_heart_phantom_images_are_the_same_through_pinned_staging(opencl_device):
    scene = load_scene(SAMPLES / "heart_phantom.json")  # moving NURBS: vertex blocks uploaded per batch
    staged, plain = staged_and_plain(scene, [0, 13, 40, 77, 100], device=opencl_device, batch_views=2)
    assert staged["line_integral"].max() > 1.0 and len(staged) > 3  # intensity and a path length per material
    assert_bit_identical(staged, plain)


def test_mesh_scene_images_are_the_same_through_pinned_staging(opencl_device, mesh_scene):
    staged, plain = staged_and_plain(mesh_scene, None, device=opencl_device, batch_views=2)
    assert staged["path_length.bone"].max() > 50.0 and staged["path_length.water"].max() > 30.0
    assert_bit_identical(staged, plain)


def test_cylindrical_views_are_the_same_through_pinned_staging(opencl_device):
    """A cylindrical detector uploads each batch's column blocks as well."""
    geometry = circular_geometry(views=4, detector=(64, 48), pixel_size=(3.0, 3.0), detector_shape="cylindrical")
    scene = load_scene(scene_dict([("ball", "bone", 1, *uv_sphere((10.0, 0.0, 0.0), 30.0, 24, 48))], {"bone": 0.05},
                                  geometry))
    assert scene.geometry.cylindrical
    staged, plain = staged_and_plain(scene, None, device=opencl_device, batch_views=2)
    assert staged["path_length.bone"].max() > 50.0
    assert_bit_identical(staged, plain)


def test_tiled_views_are_the_same_through_pinned_staging(opencl_device, mesh_scene):
    projector = Projector(opencl_device, max_fragments=800, min_fragments=16, batch_views=3)
    projector.pinned_staging = True
    staged = projector.render(mesh_scene, outputs=OUTPUTS)
    assert max(v.tiles for v in projector.stats.views) > 1  # the budget forced bands of rows
    plain = Projector(opencl_device, max_fragments=800, min_fragments=16, batch_views=3)
    plain.pinned_staging = False
    assert_bit_identical(staged, plain.render(mesh_scene, outputs=OUTPUTS))


def test_a_render_failing_mid_sweep_leaves_the_projector_usable(opencl_device, mesh_scene):
    projector = Projector(opencl_device, batch_views=1)
    projector.pinned_staging = True

    def fail_after_the_first_batch(done, total):
        raise KeyboardInterrupt("stop")  # read-backs of the first batch are still in the ring

    with pytest.raises(KeyboardInterrupt):
        projector.render(mesh_scene, outputs=OUTPUTS, progress=fail_after_the_first_batch)
    again = projector.render(mesh_scene, views=[3, 4], outputs=OUTPUTS)
    plain = Projector(opencl_device, batch_views=1)
    plain.pinned_staging = False
    assert_bit_identical(again, plain.render(mesh_scene, views=[3, 4], outputs=OUTPUTS))


def test_releasing_the_staging_unmaps_it_and_lets_the_context_go(opencl_device, mesh_scene):
    projector = Projector(opencl_device)
    projector.pinned_staging = True
    first = projector.render(mesh_scene, views=[0])
    projector.release_staging()
    assert projector._pinned is None
    assert_bit_identical(projector.render(mesh_scene, views=[0]), first)  # made again on demand
    context = weakref.ref(projector.context)
    del projector
    gc.collect()
    assert context() is None  # no mapping or pending copy keeps the context alive


def test_upload_pieces_and_read_back_slots_move_the_exact_bytes(opencl_queue):
    import pyopencl as cl

    values = np.random.default_rng(7).random(1000)  # 8000 bytes: pieces of 1 KiB, two blocks in turn
    device = cl.Buffer(opencl_queue.context, cl.mem_flags.READ_WRITE, values.nbytes + 64)
    uploads = UploadStaging(opencl_queue, block_bytes=1024)
    uploads.write(device, values[:10], dst_offset=0)
    uploads.write(device, values[10:], dst_offset=80)
    reads = ReadBackRing(opencl_queue, slots=2)
    got = [np.empty(1000), np.empty(1000), np.empty(1000), np.empty(600)]
    for dest in got[:3]:  # the third read reuses the first slot: its bytes land first
        reads.read([(dest, device, 0)])
    reads.read([(got[3], device, 400 * 8)])  # from an offset
    reads.land()
    for dest in got[:3]:
        np.testing.assert_array_equal(dest, values)
    np.testing.assert_array_equal(got[3], values[400:])
    uploads.release()
    reads.release()


def test_profiled_read_back_is_the_device_to_pinned_copies(opencl_device, mesh_scene):
    """bench/profile_sweep.py's "read back" stage: one profiled copy per output and batch."""
    projector = Projector(opencl_device, batch_views=2, profile=True)
    projector.pinned_staging = True
    projector.render(mesh_scene, outputs=OUTPUTS)  # 5 views: 3 batches; line, intensity, path lengths each
    read_back = projector.stats.stage_ms["read back"]
    assert len(read_back) == 3 * 3 and all(ms >= 0.0 for ms in read_back)
    assert len(projector.stats.spans) == sum(len(ms) for ms in projector.stats.stage_ms.values())


def test_the_default_is_the_device_rule_and_plain_copies_make_no_pinned_buffers(opencl_device, mesh_scene):
    """device.uses_pinned_staging: GPUs stage by default, CPU devices do not (its docstring gives
    the H200's wall times); a projector not staging maps nothing."""
    import pyopencl as cl

    projector = Projector(opencl_device)
    assert projector.pinned_staging is bool(opencl_device.type & cl.device_type.GPU)
    projector.pinned_staging = False
    projector.render(mesh_scene, views=[0])
    assert projector._pinned is None


def test_the_device_gradient_is_the_same_through_pinned_staging(opencl_device, mesh_scene):
    """GradientProjector.backward_view uploads its sensitivities and reads its records back too."""
    results = {}
    for staged in (True, False):
        projector = GradientProjector(opencl_device)
        projector.pinned_staging = staged
        prepared = projector.prepare(mesh_scene)
        results[staged] = projector.backward_view(
            mesh_scene, 1, lambda result: np.stack([result["path_length.water"], 2.0 * result["path_length.bone"]]),
            prepared)
    (image, gradient), (plain_image, plain_gradient) = results[True], results[False]
    assert np.abs(gradient).max() > 0.0
    assert_bit_identical(image, plain_image)
    np.testing.assert_array_equal(gradient, plain_gradient)


def test_pinned_memory_is_two_batches_of_images_and_the_upload_blocks(opencl_device, mesh_scene):
    projector = Projector(opencl_device, batch_views=2)
    projector.pinned_staging = True
    projector.render(mesh_scene, views=[0], outputs=OUTPUTS)
    one_view = projector.pinned_bytes
    projector.render(mesh_scene, outputs=OUTPUTS)  # 5 views: 3 batches of at most 2
    geometry = mesh_scene.geometry
    batch_images = 2 * geometry.width * geometry.height * 4 * (2 + len(mesh_scene.materials))  # line, intensity, paths
    assert batch_images < projector.pinned_bytes - one_view  # the slots grew to a batch of two views ...
    assert projector.pinned_bytes <= 2 * (batch_images + 3 * 64) + 2 * UPLOAD_BLOCK_BYTES  # ... and no further
    projector.render(mesh_scene, views=[4, 3, 2, 1, 0, 1, 2], outputs=OUTPUTS)
    assert projector.pinned_bytes <= 2 * (batch_images + 3 * 64) + 2 * UPLOAD_BLOCK_BYTES
