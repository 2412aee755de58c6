"""Values built once per OpenCL context (compute/opencl/cache.py): programs, kernels,
projectors, the default queue; released on request so the contexts can go."""

import gc
import threading
import time
import weakref

import pytest

from xray_projector.compute.opencl import cache
from xray_projector.compute.opencl.cache import ContextCache, per_context


class Owner:
    """Stands in for a context: hashable, weakly referable."""


def test_threads_asking_for_one_key_build_it_once():
    calls = []
    values = ContextCache("test")
    owner = Owner()
    start = threading.Barrier(8)

    def build():
        calls.append(1)
        time.sleep(0.05)  # the other threads ask while this one builds
        return object()

    got = []

    def ask():
        start.wait()
        got.append(values.get(owner, ("a",), build))

    threads = [threading.Thread(target=ask) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and len(got) == 8 and all(g is got[0] for g in got)
    assert values.get(owner, ("b",), object) is not got[0] and len(values) == 2


def test_keys_build_concurrently_and_a_failed_build_is_not_kept():
    values = ContextCache("test")
    owner = Owner()
    inside = threading.Event()
    proceed = threading.Event()

    def slow():
        inside.set()
        proceed.wait(5)
        return "slow"

    worker = threading.Thread(target=lambda: values.get(owner, ("slow",), slow))
    worker.start()
    assert inside.wait(5)
    assert values.get(owner, ("fast",), lambda: "fast") == "fast"  # not blocked by the slow build
    proceed.set()
    worker.join()
    with pytest.raises(ZeroDivisionError):
        values.get(owner, ("bad",), lambda: 1 / 0)
    assert values.get(owner, ("bad",), lambda: "retried") == "retried"


def test_release_drops_the_values_and_lets_the_owner_go():
    @per_context("test")
    def table(owner, size):
        return [owner] * size  # a value that holds its owner, as a program holds its context

    first, second = Owner(), Owner()
    assert table(first, 3) is table(first, 3)
    table(second, 2)
    ref = weakref.ref(first)
    del first
    gc.collect()
    assert ref() is not None and len(table.cache) == 2  # kept by the cache
    cache.release(ref())
    gc.collect()
    assert ref() is None and len(table.cache) == 1
    table.cache.release()
    assert len(table.cache) == 0


def test_two_threads_build_one_program_once_and_release_frees_the_context(opencl_device):
    import pyopencl as cl

    from xray_projector.compute.opencl import detector, programs
    from xray_projector.compute.opencl.device import kernel, program
    from xray_projector.compute.reconstruction import fdk

    context = cl.Context([opencl_device])  # not a fixture: pytest would hold it
    before = sum(programs.counts.values())
    start = threading.Barrier(2)
    built = []

    def ask():
        start.wait()
        built.append(program(context, (detector.KERNEL_FILE,)))

    threads = [threading.Thread(target=ask) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(built) == 2 and built[0] is built[1]
    assert sum(programs.counts.values()) - before == 1  # one build (from source or the disk cache)
    # the detector model's kernels come from that program: two runs, the same draws, no new build
    queue = cl.CommandQueue(context)
    draws = detector.normal_opencl((4, 6), 1, 3, 0, 2, queue)
    assert (detector.normal_opencl((4, 6), 1, 3, 0, 2, queue) == draws).all() and draws.std() > 0
    assert sum(programs.counts.values()) - before == 1
    assert kernel(context, (fdk.KERNEL_FILE,), "backproject") is kernel(context, (fdk.KERNEL_FILE,), "backproject")
    ref = weakref.ref(context)
    del context, built, queue
    gc.collect()
    assert ref() is not None  # the caches hold it
    cache.release(ref())
    gc.collect()
    assert ref() is None


def test_the_default_queue_is_choose_devices_and_made_once(opencl_device):
    from xray_projector.compute.opencl.device import choose_device, default_queue

    queue = default_queue()
    assert queue.device == choose_device() and default_queue() is queue
