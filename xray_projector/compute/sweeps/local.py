"""Sweeps over several OpenCL devices of one host.

``render_sweep`` splits a sweep's views into contiguous chunks and renders
them on every listed device at once: one ``Projector`` (context, queue,
programs, buffers) per device entry, each driven by its own thread. pyopencl
releases the GIL while it enqueues and waits, so the devices work in
parallel while the main thread gathers the chunks in view order and writes
each view's EXR file as soon as its chunk arrives.

The projector is deterministic, so the arrays and files are bit-for-bit
those of one ``render`` + ``write_results`` on one device: same names
(``view_NNNN.exr`` per scene view index, ``preview_NNNN.png``,
``geometry.json``), same channels and header attributes. Only the write
order differs: ``write_results`` stages everything and then renames, a sweep
writes each view atomically as it comes (the targets are all checked once,
before the first device starts), so an interrupted sweep leaves complete
files for the views it finished and none half written. Previews share one
display window over all views and the sidecar lists every view, so both are
written last.

Listing the same device twice gives it two contexts; that is how the
splitting logic is tested on a host with a single (CPU) device.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import SceneError
from ..io.output import (  # noqa: F401  (exr_name, preview_name, preview_channel: part of the sweep API)
    check_output_targets,
    exr_name,
    output_names,
    preview_channel,
    preview_name,
    robust_window,
    sidecar_extra,
    view_header,
    write_exr,
    write_geometry_sidecar,
    write_png_preview,
)

DEFAULT_CHUNK_VIEWS = 8  # the projector's default batch: one chunk is one device batch
WRITER_THREADS = max(1, min(4, (os.cpu_count() or 2) - 1))


# --------------------------------------------------------------------------- planning


def split_views(views, parts: int) -> list[list[int]]:
    """Cut ``views`` into ``parts`` contiguous runs whose lengths differ by at most one.

    Never returns an empty run: with fewer views than parts, each view is a run.
    """
    views = [int(v) for v in views]
    parts = max(1, min(int(parts), len(views)))
    n = len(views)
    edges = [k * n // parts for k in range(parts + 1)]
    return [views[a:b] for a, b in zip(edges[:-1], edges[1:])]


def plan_chunks(views, devices: int, chunk_views: int | None = DEFAULT_CHUNK_VIEWS) -> list[list[int]]:
    """The chunks a sweep over ``devices`` devices renders, in view order.

    Chunks are contiguous, hold at most ``chunk_views`` views and differ in
    length by at most one; their count is a multiple of the device count
    (when there are enough views), so equal devices get equal work.
    ``chunk_views=None`` gives one chunk per device.
    """
    views = [int(v) for v in views]
    devices = max(1, int(devices))
    if chunk_views is None:
        return split_views(views, devices)
    chunk_views = int(chunk_views)
    if chunk_views < 1:
        raise ValueError(f"chunk_views must be a positive integer, not {chunk_views!r}")
    parts = -(-len(views) // chunk_views)
    parts = -(-parts // devices) * devices
    return split_views(views, parts)


def sweep_views(scene, views=None) -> list[int]:
    """The scene view indices of a sweep, checked: each exists and appears once."""
    count = scene.geometry.views
    views = list(range(count)) if views is None else [int(v) for v in views]
    if not views:
        raise ValueError("a sweep needs at least one view")
    for v in views:
        if not 0 <= v < count:
            raise SceneError(f"{scene.source}: view {v} does not exist (the scene has {count})")
    seen: set[int] = set()
    for v in views:
        if v in seen:
            raise ValueError(f"view {v} is listed twice; a sweep renders each view once")
        seen.add(v)
    return views


# --------------------------------------------------------------------------- rendering one chunk


def render_views(projector, scene, views, outputs=("line_integral",), prepared=None) -> dict[str, np.ndarray]:
    """What ``compute.render`` returns for ``views``, rendered on ``projector``
    (``prepared``: ``projector.prepare(scene)``, shared by a sweep's chunks).

    The same paths as ``render``: plain projection, or, for scenes with
    imaging settings or several rays per pixel, through the detector model.
    A photon-counting detector's (views, windows, H, W) arrays come as one
    array per window, ``<output>.<window>`` (``output.split_windows``).
    """
    from ..io.output import scene_windows, split_windows
    from ..rendering import render_on

    # A photon-counting detector's windows become arrays of their own, as files take them.
    return split_windows(render_on(projector, scene, [int(v) for v in views], outputs, prepared=prepared),
                         scene_windows(scene))


# --------------------------------------------------------------------------- files


def write_view(out_dir, scene, view: int, channels: dict, overwrite: bool = False) -> Path:
    """Write ``view_NNNN.exr`` of one view atomically, as ``write_results`` fills it."""
    return write_exr(Path(out_dir) / exr_name(view), channels, view_header(scene, view), overwrite=overwrite)


def write_previews(out_dir, views, images, overwrite: bool = False, threads: int = 1) -> list[Path]:
    """``preview_NNNN.png`` of every view, one display window for all (as ``write_results``),
    on ``threads`` threads (zlib releases the GIL).

    ``images`` is the (len(views), H, W) stack of the previewed output.
    """
    images = np.asarray(images)
    lo, hi = robust_window(images)

    def one(k: int) -> Path:
        return write_png_preview(Path(out_dir) / preview_name(views[k]), images[k], lo, hi, overwrite=overwrite)

    with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
        return list(pool.map(one, range(len(views))))


def write_sidecar(out_dir, scene, views, channels, overwrite: bool = False) -> Path:
    """``geometry.json`` with the entries ``write_results`` adds (files, channels, i0, scene)."""
    return write_geometry_sidecar(
        Path(out_dir) / "geometry.json", scene.geometry, views, overwrite=overwrite,
        files=[exr_name(v) for v in views], extra=sidecar_extra(scene, channels),
    )


# --------------------------------------------------------------------------- the sweep


@dataclass
class ChunkTiming:
    """One rendered chunk: its views, the device entry that rendered it, seconds."""

    views: list[int]
    device: int  # position in the ``devices`` list
    device_name: str
    seconds: float


def _device_name(projector) -> str:
    device = getattr(projector, "device", None)
    return str(getattr(device, "name", device)).strip()


def _make_projectors(devices, strategy: str, options: dict) -> list:
    from ..opencl.projector import Projector

    entries = [None] if devices is None else list(devices)
    if isinstance(devices, (str, bytes)):
        entries = [devices]
    if not entries:
        raise ValueError("devices is empty: list at least one OpenCL device")
    projectors = []
    for entry in entries:
        if isinstance(entry, Projector) or hasattr(entry, "render"):
            projectors.append(entry)  # a projector to reuse (anything with Projector's prepare, render and device)
        else:
            projectors.append(Projector(device=entry, strategy=strategy, **options))
    if len({id(p) for p in projectors}) != len(projectors):
        raise ValueError("the same Projector object is listed twice; give each entry its own")
    return projectors


def render_sweep(
    scene,
    devices=None,
    out_dir=None,
    outputs=("line_integral",),
    views=None,
    chunk_views: int | None = DEFAULT_CHUNK_VIEWS,
    strategy: str = "local",
    overwrite: bool = False,
    previews: bool = True,
    progress=None,
    timings: list | None = None,
    return_arrays: bool = True,
    **options,
) -> dict[str, np.ndarray]:
    """Render ``views`` of ``scene`` on several devices at once; the arrays of ``render``.

    ``devices`` lists device specs (``"P:D"`` or part of a name, as for
    ``compute.device.choose_device``), pyopencl devices, or ``Projector``
    objects to reuse; ``None`` is the one default device. An entry listed
    twice gets two contexts. ``views`` (default all) are cut into contiguous
    chunks of at most ``chunk_views`` (``plan_chunks``), which the devices
    take in view order as each becomes free.

    Returns ``{output: float32 array (len(views), H, W)}`` in view order,
    bit-for-bit what ``render(scene, outputs=outputs, views=views)`` returns.
    With ``out_dir`` the files of ``write_results`` are written too: every
    target is checked first (existing files are an error unless
    ``overwrite``), each view's EXR is written atomically as its chunk
    arrives, previews (unless ``previews=False``) and ``geometry.json`` last.

    ``progress(done_views, total_views, message)`` is called from the calling
    thread after each chunk. ``timings``, if a list, receives a
    ``ChunkTiming`` per chunk. ``return_arrays=False`` (with ``out_dir``) keeps
    only what the previews need and returns ``{}``: a long sweep's images are
    on disk, not in memory as well. Other keywords go to ``Projector``.
    """
    if not return_arrays and out_dir is None:
        raise ValueError("return_arrays=False needs out_dir: the images would go nowhere")
    views = sweep_views(scene, views)
    names = output_names(views, previews)
    if out_dir is not None:
        # Once, before any device starts: nothing is rendered for a sweep that cannot be written.
        check_output_targets(out_dir, names, overwrite=overwrite)
    projectors = _make_projectors(devices, strategy, options)
    chunks = plan_chunks(views, len(projectors), chunk_views)
    position = {v: k for k, v in enumerate(views)}

    # Device k starts with chunk k, so every device has work; the rest go to whichever is free.
    todo: queue.Queue = queue.Queue()
    for index in range(len(projectors), len(chunks)):
        todo.put((index, chunks[index]))
    done: queue.Queue = queue.Queue()
    stop = threading.Event()

    def work(slot: int, projector) -> None:
        try:
            first = slot < len(chunks)
            # Tables, meshes and tessellation state once per device, not once per chunk.
            prepared = projector.prepare(scene)
            while not stop.is_set():
                if first:
                    index, chunk, first = slot, chunks[slot], False
                else:
                    try:
                        index, chunk = todo.get_nowait()
                    except queue.Empty:
                        return
                started = time.perf_counter()
                result = render_views(projector, scene, chunk, outputs, prepared)
                done.put(("chunk", slot, index, chunk, result, time.perf_counter() - started))
        except BaseException as exc:  # reported to the calling thread, which re-raises it
            done.put(("error", slot, exc))
        finally:
            done.put(("exit", slot))

    threads = [
        threading.Thread(target=work, args=(slot, p), name=f"xray-sweep-device-{slot}", daemon=True)
        for slot, p in enumerate(projectors)
    ]
    arrays: dict[str, np.ndarray] = {}
    channels: list[str] = []
    # EXR compression and file writes release the GIL: a few writer threads keep up with the devices.
    writers = ThreadPoolExecutor(max_workers=WRITER_THREADS, thread_name_prefix="xray-sweep-writer")
    writes: list = []
    finished_views = 0
    running = len(threads)
    error: BaseException | None = None
    folder = None
    try:
        for thread in threads:
            thread.start()
        while running:
            try:
                message = done.get(timeout=0.5)
            except queue.Empty:
                if not any(t.is_alive() for t in threads):
                    break  # every thread has gone (its exit message is in the queue or lost)
                continue
            kind = message[0]
            if kind == "exit":
                running -= 1
                continue
            if kind == "error":
                if error is None:
                    error = message[2]
                stop.set()
                continue
            if error is not None:
                continue  # a device failed: no more writing, wait for the others to stop
            _, slot, index, chunk, result, seconds = message
            if not arrays:
                height, width = scene.geometry.height, scene.geometry.width
                channels = list(result)
                kept = channels if return_arrays else [preview_channel(result)] if previews else []
                arrays = {name: np.empty((len(views), height, width), dtype=np.float32) for name in kept}
            rows = [position[v] for v in chunk]
            for name, array in result.items():
                if name in arrays:
                    arrays[name][rows] = array
            if timings is not None:
                timings.append(ChunkTiming(list(chunk), slot, _device_name(projectors[slot]), seconds))
            if out_dir is not None:
                if folder is None:
                    folder = check_output_targets(out_dir, [], overwrite=overwrite, create=True)
                for k, v in enumerate(chunk):
                    writes.append(writers.submit(write_view, folder, scene, v,
                                                 {name: array[k] for name, array in result.items()}, overwrite))
                _raise_failed_write(writes)
            finished_views += len(chunk)
            if progress is not None:
                progress(finished_views, len(views), f"views {chunk[0]}-{chunk[-1]} on device {slot}")
    except BaseException as exc:
        stop.set()
        error = error or exc
    finally:
        stop.set()
        for thread in threads:
            thread.join()
        writers.shutdown(wait=True)
    if error is None:
        try:
            _raise_failed_write(writes)
        except BaseException as exc:
            error = exc
    if error is not None:
        raise error
    if finished_views != len(views):
        raise RuntimeError(f"the sweep rendered {finished_views} of {len(views)} views")  # pragma: no cover
    if out_dir is not None:
        folder = folder or check_output_targets(out_dir, [], overwrite=overwrite, create=True)
        if previews:
            write_previews(folder, views, arrays[preview_channel(arrays)], overwrite, threads=WRITER_THREADS)
        write_sidecar(folder, scene, views, channels, overwrite)
    return arrays if return_arrays else {}


def _raise_failed_write(writes: list) -> None:
    """Re-raise the first error of the EXR writes that have finished."""
    for future in writes:
        if future.done() and future.exception() is not None:
            raise future.exception()


def parse_devices(text: str) -> list[str]:
    """Device specs from a comma-separated list (``"0:0,0:1"``); for command lines."""
    specs = [part.strip() for part in str(text).split(",") if part.strip()]
    if not specs:
        raise ValueError("the device list is empty")
    return specs
