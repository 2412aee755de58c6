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
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import SceneError
from ..io.files import PendingSync, atomic_write, bytes_writer, sync_folder
from ..io.folder import FolderPlan, plan_folder
from ..io.output import (  # noqa: F401  (exr_name, preview_name, preview_channel: part of the sweep API)
    PreviewWindow,
    exr_name,
    preview_channel,
    preview_name,
    read_exr,
    sidecar_bytes,
    view_header,
    write_exr,
    write_png_preview,
)

DEFAULT_CHUNK_VIEWS = 8  # the projector's default batch: a chunk holds one batch at least
# A render overlaps its batches (the device draws one while the host checks the last) only
# within one call, so one-batch chunks left the device waiting between every two: a sweep's
# chunks hold up to CHUNK_BATCHES batches, as long as their images stay within CHUNK_BYTES
# (large detectors keep one-batch chunks and the memory they need).
CHUNK_BATCHES = 4
CHUNK_BYTES = 64 << 20
# The writes release the GIL (OpenEXR's encoder, zlib, file I/O) and wait on the disk: about a
# thread per core, two at least so that one encodes while another waits.
WRITER_THREADS = max(2, min(8, os.cpu_count() or 2))
# A files-only sweep keeps each view's previewed image in memory up to this many bytes, so that its
# preview needs no read-back of the EXR file (the heart phantom's 360 views of 640x480: 442 MB); the
# views past it are read back, so that memory stays bounded whatever the number of views.
PREVIEW_MEMORY_BYTES = 1 << 30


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


def default_chunk_views(scene, outputs) -> int:
    """Views per chunk when the caller names none (``chunk_views="auto"``): ``CHUNK_BATCHES``
    batches of small views, whole batches down to one (``DEFAULT_CHUNK_VIEWS``) where their
    images outgrow ``CHUNK_BYTES``."""
    from ..rendering import channels_per_pixel

    view_bytes = 4 * channels_per_pixel(scene, outputs) * scene.geometry.width * scene.geometry.height
    batches = min(CHUNK_BATCHES, CHUNK_BYTES // (view_bytes * DEFAULT_CHUNK_VIEWS))
    return max(1, batches) * DEFAULT_CHUNK_VIEWS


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


def write_view(out_dir, scene, view: int, channels: dict, overwrite: bool = False,
               pending: PendingSync | None = None) -> Path:
    """Write ``view_NNNN.exr`` of one view atomically, as ``write_results`` fills it; with
    ``pending`` its fsync is left to ``pending.flush`` (``io.files``, "Durability")."""
    path = write_exr(Path(out_dir) / exr_name(view), channels, view_header(scene, view), overwrite=overwrite,
                     sync=pending is None)
    return path if pending is None else pending.add(path)


def write_previews(out_dir, views, images, overwrite: bool = False, threads: int = 1,
                   window: tuple[float, float] | None = None, pending: PendingSync | None = None) -> list[Path]:
    """``preview_NNNN.png`` of every view, one display window for all (as ``write_results``),
    on ``threads`` threads (zlib releases the GIL).

    ``images`` is the (len(views), H, W) stack of the previewed output, or a function from a
    position in ``views`` to that view's image (read when its preview is written, so that
    memory holds a few views, not all). ``window`` (lo, hi): default, ``PreviewWindow``'s
    over ``images``. With ``pending`` the fsyncs are left to ``pending.flush``.
    """
    image_of = images if callable(images) else np.asarray(images).__getitem__
    if window is None:
        sample = PreviewWindow()
        for k, view in enumerate(views):
            sample.add(view, image_of(k))
        window = sample.window()
    lo, hi = window

    def one(k: int) -> Path:
        path = write_png_preview(Path(out_dir) / preview_name(views[k]), image_of(k), lo, hi, overwrite=overwrite,
                                 sync=pending is None)
        return path if pending is None else pending.add(path)

    with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
        return list(pool.map(one, range(len(views))))


def write_sidecar(out_dir, scene, views, channels, overwrite: bool = False, data: bytes | None = None) -> Path:
    """``geometry.json`` with the entries ``write_results`` adds (files, channels, i0, scene);
    ``data``: its bytes made before (``sidecar_bytes`` of the same views and channels)."""
    data = sidecar_bytes(scene, views, channels) if data is None else data
    return atomic_write(Path(out_dir) / "geometry.json", bytes_writer(data), overwrite)


def finish_folder(plan: FolderPlan, scene, channels, window: PreviewWindow | None, arrays=None,
                  threads: int = 1, pending: PendingSync | None = None, held: dict | None = None,
                  sidecar: tuple[list, bytes] | None = None) -> list[Path]:
    """The last files of the sweep ``plan`` holds, once every view's EXR file is there: the
    previews (``window``: the sample of the views rendered by this run; None: no previews)
    over every view of the sweep, views an earlier run wrote included, then geometry.json.
    Returns their paths. ``pending``: the files written without their fsync, previews then
    included, flushed (with the folder) before geometry.json, which marks the folder complete.

    ``arrays`` (optional, ``{output: (len(plan.views), H, W)}``) are the views in memory; without
    them, or when an earlier run wrote some views, each previewed image comes from ``held``
    (optional, view -> image: those ``_HeldPreviews`` kept) or is read back from its EXR file as its
    preview is written, so memory holds a few views more than ``held``, whatever their number.
    ``channels`` are the rendered outputs ([]: a resumed sweep's, or those of its first file).
    ``sidecar`` (optional): (channels, geometry.json's bytes) made before, used if the channels
    are these.
    """
    folder = plan.open()
    overwrite = plan.mode != "new"  # a new sweep's folder held no render: an existing file is another writer's
    channels = list(channels) or plan.channels or list(read_exr(folder / exr_name(plan.views[0]))[0])
    written = []
    with ThreadPoolExecutor(max_workers=max(1, threads)) as syncs:  # fsyncs wait on the disk, not the CPU
        # The view files' fsyncs run while the previews keep the cores busy.
        started = pending.start(syncs) if pending is not None else []
        if window is not None:
            shown = preview_channel(channels)

            def from_file(k: int) -> np.ndarray:
                return read_exr(folder / exr_name(plan.views[k]))[0][shown]

            position = {v: k for k, v in enumerate(plan.views)}
            for view in plan.kept:
                window.add(view, from_file(position[view]))

            def held_or_from_file(k: int) -> np.ndarray:
                image = held.get(plan.views[k]) if held else None
                return from_file(k) if image is None else image

            image_of = arrays[shown].__getitem__ if arrays and not plan.kept else held_or_from_file
            written += write_previews(folder, plan.views, image_of, overwrite, threads, window.window(), pending)
        if pending is not None:
            for view in plan.kept:  # an earlier run's views too: it may have stopped before its own flush
                pending.add(folder / exr_name(view))
            pending.flush(folder, syncs.map, started)
    data = sidecar[1] if sidecar is not None and sidecar[0] == channels else None
    written.append(write_sidecar(folder, scene, plan.views, channels, overwrite, data))
    sync_folder(folder)  # geometry.json's name on the disk too: the folder is complete
    return written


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


@runtime_checkable
class ProjectorLike(Protocol):
    """What a sweep needs of a device entry it reuses as it is: ``Projector``'s
    ``prepare``, ``render`` and ``device``."""

    device: object

    def prepare(self, scene): ...

    def render(self, scene, views=None, outputs=("line_integral",), progress=None, prepared=None): ...


def _make_projectors(devices, strategy: str, options: dict) -> list:
    from ..opencl.projector import Projector

    entries = [None] if devices is None else list(devices)
    if isinstance(devices, (str, bytes)):
        entries = [devices]
    if not entries:
        raise ValueError("devices is empty: list at least one OpenCL device")
    projectors = []
    for entry in entries:
        if isinstance(entry, (Projector, ProjectorLike)):
            projectors.append(entry)  # a projector to reuse
        else:
            projectors.append(Projector(device=entry, strategy=strategy, **options))
    if len({id(p) for p in projectors}) != len(projectors):
        raise ValueError("the same Projector object is listed twice; give each entry its own")
    return projectors


class _DeviceWorkers:
    """One thread per projector, rendering chunks until none is left or ``stop`` is set.

    Device k starts with chunk k, so every device has work; the rest go to
    whichever is free. The threads report to the calling thread through
    ``done``: ``("chunk", slot, index, chunk, result, seconds)``,
    ``("error", slot, exc)`` and, last, ``("exit", slot)``.
    """

    def __init__(self, projectors: list, scene, chunks: list[list[int]], outputs):
        self.projectors = projectors
        self.scene = scene
        self.chunks = chunks
        self.outputs = outputs
        self.todo: queue.Queue = queue.Queue()
        for index in range(len(projectors), len(chunks)):
            self.todo.put((index, chunks[index]))
        # Bounded: a device that renders faster than the files are written waits, so the chunks
        # held in memory are a few, whatever the number of views.
        self.done: queue.Queue = queue.Queue(maxsize=len(projectors))
        self.stop = threading.Event()
        self.threads = [
            threading.Thread(target=self._work, args=(slot, p), name=f"xray-sweep-device-{slot}", daemon=True)
            for slot, p in enumerate(projectors)
        ]

    def _work(self, slot: int, projector) -> None:
        scene, chunks, todo, done = self.scene, self.chunks, self.todo, self.done
        try:
            first = slot < len(chunks)
            # Tables, meshes and tessellation state once per device, not once per chunk.
            prepared = projector.prepare(scene)
            while not self.stop.is_set():
                if first:
                    index, chunk, first = slot, chunks[slot], False
                else:
                    try:
                        index, chunk = todo.get_nowait()
                    except queue.Empty:
                        return
                started = time.perf_counter()
                result = render_views(projector, scene, chunk, self.outputs, prepared)
                done.put(("chunk", slot, index, chunk, result, time.perf_counter() - started))
        except BaseException as exc:  # reported to the calling thread, which re-raises it
            done.put(("error", slot, exc))
        finally:
            done.put(("exit", slot))

    def start(self) -> None:
        for thread in self.threads:
            thread.start()

    def messages(self):
        """The threads' chunk and error messages, until every thread has exited."""
        running = len(self.threads)
        while running:
            try:
                message = self.done.get(timeout=0.5)
            except queue.Empty:
                if not any(t.is_alive() for t in self.threads):
                    break  # every thread has gone (its exit message is in the queue or lost)
                continue
            if message[0] == "exit":
                running -= 1
                continue
            yield message

    def join(self) -> None:
        """Stop and join the threads, emptying the queue so that none waits to put a message."""
        self.stop.set()
        for thread in self.threads:
            while thread.is_alive():
                self._drain()
                thread.join(timeout=0.05)
        self._drain()

    def _drain(self) -> None:
        try:
            while True:
                self.done.get_nowait()
        except queue.Empty:
            pass


class _Gathered:
    """What the sweep keeps of its chunks as they arrive: the channel names and, with
    ``keep_all``, every array in view order."""

    def __init__(self, scene, views: list[int], keep_all: bool):
        self.shape = (len(views), scene.geometry.height, scene.geometry.width)
        self.position = {v: k for k, v in enumerate(views)}
        self.keep_all = keep_all
        self.arrays: dict[str, np.ndarray] = {}
        self.channels: list[str] = []

    def add(self, chunk: list[int], result: dict[str, np.ndarray]) -> None:
        if not self.channels:
            self.channels = list(result)
            if self.keep_all:
                self.arrays = {name: np.empty(self.shape, dtype=np.float32) for name in self.channels}
        rows = [self.position[v] for v in chunk]
        for name, array in self.arrays.items():
            array[rows] = result[name]


class _HeldPreviews:
    """The previewed image of each view a sweep wrote, in memory up to ``budget`` bytes, for its
    preview (``finish_folder``); the views past the budget are read back from their files.

    An image is kept once its EXR file has been written from it, checked and renamed, as the
    float32 array the file's channel was made of: the file holds that array exactly (a float32
    channel, lossless compression; tests/test_output.py reads files back bit for bit), so the
    preview made from it is the one a read-back gives (tests/test_sweep_writing.py compares them),
    without decoding the file again. It is kept without a copy (a copy into fresh memory cost
    more than a millisecond a view on the 2-core host): the budget counts the whole array it is
    part of, the chunk's array of the previewed output, once."""

    def __init__(self, budget: int):
        self.budget = int(budget)
        self.images: dict[int, np.ndarray] = {}
        self._owners: dict[int, np.ndarray] = {}  # id -> the arrays whose memory the images hold
        self._used = 0
        self._lock = threading.Lock()  # the writer threads keep images at once

    def keep(self, view: int, image) -> None:
        image = np.asarray(image, dtype=np.float32)
        owner = image
        while isinstance(owner.base, np.ndarray):
            owner = owner.base
        with self._lock:
            if id(owner) not in self._owners:
                if self._used + owner.nbytes > self.budget:
                    return
                self._used += owner.nbytes
                self._owners[id(owner)] = owner
            self.images[int(view)] = image


class _ViewWriter:
    """Each view's EXR file as its chunk arrives, on a few writer threads, which also sample
    the previews' display window (``PreviewWindow``, whose size does not grow with the views)
    and keep the previewed images up to ``PREVIEW_MEMORY_BYTES`` (``_HeldPreviews``);
    previews and ``geometry.json`` once every view is written. The files are renamed into place
    once checked and flushed to the disk together at the end (``io.files``, "Durability")."""

    def __init__(self, plan: FolderPlan, scene, previews: bool, keep_images: bool = True):
        self.plan = plan
        self.scene = scene
        # A new sweep's folder held no render: an existing file then is another writer's, never replaced.
        self.overwrite = plan.mode != "new"
        self.window = PreviewWindow() if previews else None
        self.held = _HeldPreviews(PREVIEW_MEMORY_BYTES) if previews and keep_images else None
        self.pending = PendingSync()
        self.pool = ThreadPoolExecutor(max_workers=WRITER_THREADS, thread_name_prefix="xray-sweep-writer")
        self.writes: list = []
        self.failed = False
        self.sidecar = None  # (channels, future of geometry.json's bytes), made while the devices render

    def write_chunk(self, chunk: list[int], result: dict[str, np.ndarray]) -> None:
        """Queue the chunk's files; wait while more than a few views wait to be written."""
        folder = self.plan.open()
        if self.sidecar is None:  # the first chunk tells the channels: the rest of geometry.json is known
            channels = list(result)
            self.sidecar = (channels, self.pool.submit(sidecar_bytes, self.scene, self.plan.views, channels))
        for k, v in enumerate(chunk):
            self.writes.append(self.pool.submit(self._write_one, folder, v,
                                                {name: array[k] for name, array in result.items()}))
        while len(self.writes) > 2 * WRITER_THREADS + len(chunk):
            wait(self.writes, return_when=FIRST_COMPLETED)
            self.raise_failed()
        self.raise_failed()

    def _write_one(self, folder: Path, view: int, channels: dict) -> Path:
        path = write_view(folder, self.scene, view, channels, self.overwrite, self.pending)
        if self.window is not None:
            image = channels[preview_channel(channels)]
            self.window.add(view, image)
            if self.held is not None:
                self.held.keep(view, image)
        return path

    def close(self) -> None:
        """Wait for the queued writes (an interrupted sweep keeps the views it finished); after a
        failed write, those not begun are dropped: the first error stops the writing."""
        self.pool.shutdown(wait=True, cancel_futures=self.failed)

    def raise_failed(self) -> None:
        """Re-raise the first error of the writes that have ended; forget those that succeeded."""
        try:
            _raise_failed_write(self.writes)
        except BaseException:
            self.failed = True
            raise
        self.writes = [future for future in self.writes if not future.done()]

    def finish(self, gathered: _Gathered) -> None:
        """Previews over the whole sweep (views an earlier run wrote included), then geometry.json."""
        sidecar = None if self.sidecar is None else (self.sidecar[0], self.sidecar[1].result())
        finish_folder(self.plan, self.scene, gathered.channels, self.window, gathered.arrays, WRITER_THREADS,
                      self.pending, self.held.images if self.held is not None else None, sidecar)


def _gather(workers: _DeviceWorkers, gathered: _Gathered, writer: _ViewWriter | None, total: int,
            progress=None, timings: list | None = None) -> tuple[int, BaseException | None]:
    """Run the device threads; gather and write their chunks on the calling thread.

    Returns the views finished and the first error (of a device, a write or
    this thread), once every device thread has been joined and every write
    has ended.
    """
    finished_views = 0
    error: BaseException | None = None
    try:
        workers.start()
        for message in workers.messages():
            if message[0] == "error":
                if error is None:
                    error = message[2]
                workers.stop.set()
                continue
            if error is not None:
                continue  # a device failed: no more writing, wait for the others to stop
            _, slot, index, chunk, result, seconds = message
            gathered.add(chunk, result)
            if timings is not None:
                timings.append(ChunkTiming(list(chunk), slot, _device_name(workers.projectors[slot]), seconds))
            if writer is not None:
                writer.write_chunk(chunk, result)
            finished_views += len(chunk)
            if progress is not None:
                progress(finished_views, total, f"views {chunk[0]}-{chunk[-1]} on device {slot}")
    except BaseException as exc:
        workers.stop.set()
        error = error or exc
    finally:
        workers.join()
        if writer is not None:
            writer.close()
    if error is None and writer is not None:
        try:
            writer.raise_failed()
        except BaseException as exc:
            error = exc
    return finished_views, error


def render_sweep(
    scene,
    devices=None,
    out_dir=None,
    outputs=("line_integral",),
    views=None,
    chunk_views: int | str | None = "auto",
    strategy: str = "auto",
    overwrite: bool = False,
    previews: bool = True,
    progress=None,
    timings: list | None = None,
    return_arrays: bool = True,
    **options,
) -> dict[str, np.ndarray]:
    """Render ``views`` of ``scene`` on several devices at once; the arrays of ``render``.

    ``devices`` lists device specs (``"P:D"`` or part of a name, as for
    ``compute.opencl.device.choose_device``), pyopencl devices, or ``Projector``
    objects to reuse; ``None`` is the one default device. An entry listed
    twice gets two contexts. ``views`` (default all) are cut into contiguous
    chunks of at most ``chunk_views`` (``plan_chunks``; ``"auto"``: ``default_chunk_views``,
    32 views of 640 x 480, 8 of a large detector), which the devices take in view order as
    each becomes free.

    Returns ``{output: float32 array (len(views), H, W)}`` in view order,
    bit-for-bit what ``render(scene, outputs=outputs, views=views)`` returns.
    With ``out_dir`` the files of ``write_results`` are written too: the
    folder is checked first (``io.folder.plan_folder``: a folder holding
    another render is an error unless ``overwrite``, which removes that
    render's files before the first new one), each view's EXR is written
    atomically as its chunk arrives, previews (unless ``previews=False``)
    and ``geometry.json`` last; the files reach the disk together, before
    ``geometry.json`` (``io.files``, "Durability"). ``resume=True`` (a keyword; needs
    ``return_arrays=False``) completes the sweep a folder holds: the
    recorded views and ``views``, rendering only those without a whole file.
    ``out_dir`` may also be the ``FolderPlan`` of such a check, made by the
    caller (the command line, to report it before rendering).

    ``progress(done_views, total_views, message)`` is called from the calling
    thread after each chunk. ``timings``, if a list, receives a
    ``ChunkTiming`` per chunk. ``return_arrays=False`` (with ``out_dir``) keeps
    only the previews' display window and their images up to
    ``PREVIEW_MEMORY_BYTES`` and returns ``{}``: a long sweep's images are on
    disk, not in memory as well, and its memory does not grow with the views
    past that bound. Other keywords go to ``Projector``.
    """
    resume = bool(options.pop("resume", False))
    if not return_arrays and out_dir is None:
        raise ValueError("return_arrays=False needs out_dir: the images would go nowhere")
    if resume and return_arrays:
        raise ValueError("resume=True needs return_arrays=False: the views of the earlier run are on disk only")
    views = sweep_views(scene, views)
    plan = out_dir if isinstance(out_dir, FolderPlan) else None
    if out_dir is not None and plan is None:
        # Once, before any device starts: nothing is rendered for a sweep that cannot be written.
        plan = plan_folder(out_dir, scene, views, outputs, previews,
                           "resume" if resume else "overwrite" if overwrite else "new")
    if plan is not None:
        views = plan.todo
    projectors = _make_projectors(devices, strategy, options) if views else []
    if chunk_views == "auto":
        chunk_views = default_chunk_views(scene, outputs)
    chunks = plan_chunks(views, len(projectors), chunk_views) if views else []
    # Without the arrays returned, the writers keep the previewed images for the previews instead.
    kept_images = previews and not return_arrays
    _check_sweep_memory(scene, outputs, projectors, chunks, len(views) if return_arrays else 0,
                        _kept_planes(scene, len(views)) if kept_images else 0)
    gathered = _Gathered(scene, views, return_arrays)
    writer = None if plan is None else _ViewWriter(plan, scene, previews, kept_images)
    if views:
        finished_views, error = _gather(_DeviceWorkers(projectors, scene, chunks, outputs), gathered, writer,
                                        len(views), progress, timings)
        if error is not None:
            raise error
        if finished_views != len(views):
            raise RuntimeError(f"the sweep rendered {finished_views} of {len(views)} views")  # pragma: no cover
    if writer is not None:
        writer.finish(gathered)
    return gathered.arrays if return_arrays else {}


def _kept_planes(scene, views: int) -> int:
    """How many previewed images a files-only sweep of ``views`` views keeps at most
    (``_HeldPreviews``: whole chunk arrays within ``PREVIEW_MEMORY_BYTES``)."""
    return min(views, PREVIEW_MEMORY_BYTES // (4 * scene.geometry.width * scene.geometry.height))


def _check_sweep_memory(scene, outputs, projectors: list, chunks: list[list[int]], returned_views: int,
                        kept_planes: int = 0) -> None:
    """``rendering.check_render_memory`` for a sweep: on the host the returned arrays plus the
    chunks in flight (one rendering and one queued per device, the views the writer threads
    hold: ``_ViewWriter.write_chunk``) and the ``kept_planes`` previewed images (one channel
    each), a chunk's batch on each device."""
    from ..opencl.projector import Projector
    from ..rendering import channels_per_pixel, check_render_memory

    largest = max((len(chunk) for chunk in chunks), default=0)
    held = (returned_views + largest * (2 * len(projectors) + 1) + 2 * WRITER_THREADS
            + -(-kept_planes // channels_per_pixel(scene, outputs)))  # as views of every channel
    for projector in projectors:
        if isinstance(projector, Projector):
            check_render_memory(scene, outputs, held, min(largest, projector.batch_views), projector.device)
        else:  # another projector-like: only the host's share is known
            check_render_memory(scene, outputs, held, largest)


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
