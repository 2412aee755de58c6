"""Sweeps over many machines with Dask distributed (docs/sweeps.md).

``render_sweep_dask`` turns a sweep into Dask tasks: one per contiguous
chunk of views. The loaded scene goes to every worker once
(``Client.scatter(..., broadcast=True)``); each worker renders on its own
OpenCL device (``XRAY_PROJECTOR_DEVICE`` in the worker's environment, or a
spec per worker name) with one ``Projector`` per worker process, compiled on
its first chunk and kept for the next ones. Workers write the files
themselves, into an output folder on storage they all share, with the names
and metadata of ``write_results``:

* the client checks nothing itself: a first task checks (and creates) the
  folder, so the client may run on a machine that does not see it;
* each chunk task writes its views' EXR files atomically and replaces
  them if they exist, so a task retried after an error or a lost worker
  rewrites exactly its own views (no file missing, none twice, none half
  written);
* a last task removes temporary files a killed writer left behind, checks
  that every view's file is there, and writes the previews (one display
  window over all views, from the EXR files) and ``geometry.json``.

Dask is imported only here and only when called: ``pip install
"dask[distributed]"``.
"""

from __future__ import annotations

import os
import threading
import time
import uuid
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Callable

from ..errors import OutputError
from ..opencl.cache import ContextCache
from ..scene.model import Scene
from ..io.folder import plan_folder, remove_orphaned_temporaries
from ..io.output import exr_name, preview_channel
from .local import (
    DEFAULT_CHUNK_VIEWS,
    plan_chunks,
    render_views,
    sweep_views,
    write_previews,
    write_sidecar,
    write_view,
)

INSTALL_HINT = 'Dask distributed is not installed; pip install "dask[distributed]"'


@dataclass
class ChunkReport:
    """What one chunk task did: its views, where it ran, and how long it took (s).

    ``setup_s`` is the projector's construction (compiling), non-zero only for
    a worker process's first chunk on a device.
    """

    views: list[int]
    worker: str  # the worker's address
    device: str  # the OpenCL device's name
    pid: int  # the worker process
    setup_s: float
    render_s: float
    write_s: float


@dataclass
class DaskSweepSummary:
    out_dir: str
    views: list[int]  # every view written, in sweep order
    files: list[str]  # every file name written, as write_results' output_names
    channels: list[str]
    chunks: list[ChunkReport] = field(default_factory=list)  # in view order
    seconds: float = 0.0  # wall time of the whole sweep, seen from the client

    @property
    def views_written(self) -> int:
        return len(self.views)


def _distributed():
    try:
        import distributed
    except ImportError:
        raise ImportError(INSTALL_HINT) from None
    return distributed


# --------------------------------------------------------------------------- on the workers

_projectors = ContextCache("worker projectors")  # (projector, its queue's lock) by spec, strategy, options


def _worker_identity() -> tuple[str, str]:
    """(name, address) of the Dask worker running this task; ("", "") outside one."""
    try:
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):
        return "", ""
    return str(worker.name), str(worker.address)


def device_for_worker(device, name: str = "", address: str = ""):
    """The device spec a worker uses.

    ``device`` is ``None`` (the worker's ``XRAY_PROJECTOR_DEVICE`` or the
    default rule), one spec for every worker, or a dict from worker name or
    address to spec, with ``"*"`` for the others.
    """
    if isinstance(device, dict):
        for key in (name, address, "*"):
            if key and key in device:
                return device[key]
        return None
    return device


def _worker_projector(spec, strategy: str, options: dict):
    """This process's projector for ``spec``, built once, with a lock for its queue."""
    from ..opencl.projector import Projector

    return _projectors.get(spec, (strategy, tuple(sorted(options.items()))),
                           lambda: (Projector(device=spec, strategy=strategy, **options), threading.Lock()))


def render_chunk_task(scene, views, out_dir, outputs, device, strategy, options, hook=None):
    """One Dask task: render ``views`` on this worker's device, write their EXR files.

    Returns (``ChunkReport``, the output names in ``render``'s order).
    """
    name, address = _worker_identity()
    views = [int(v) for v in views]
    if hook is not None:
        hook("start", views)
    begun = time.perf_counter()
    projector, lock = _worker_projector(device_for_worker(device, name, address), strategy, dict(options))
    started = time.perf_counter()
    with lock:  # one queue per projector: tasks of a multi-threaded worker take turns
        result = render_views(projector, scene, views, outputs)
    rendered = time.perf_counter()
    for k, view in enumerate(views):
        # Replace, never refuse: the targets were checked before the first task, and a
        # retried task must rewrite what its killed attempt left.
        write_view(out_dir, scene, view, {key: array[k] for key, array in result.items()}, overwrite=True)
        if hook is not None:
            hook("written", view)
    report = ChunkReport(views, address, projector.device.name.strip(), os.getpid(), started - begun,
                         rendered - started, time.perf_counter() - rendered)
    return report, list(result)


def finish_task(scene, views, out_dir, channels, previews: bool, names) -> tuple[list[str], list[str]]:
    """The last task: clean up, check every view's file, write previews and geometry.json;
    the file names and the channels."""
    from ..io.output import read_exr

    folder = Path(out_dir)
    remove_orphaned_temporaries(folder)  # a retried task's killed attempt may have left some
    missing = [v for v in views if not (folder / exr_name(v)).is_file()]
    if missing:
        raise OutputError(f"{folder}: {len(missing)} view file(s) missing after the sweep, first {exr_name(missing[0])}")
    channels = channels or list(read_exr(folder / exr_name(views[0]))[0])  # a resumed sweep that rendered none
    if previews:
        shown = preview_channel(channels)

        def image_of(k: int):
            return read_exr(folder / exr_name(views[k]))[0][shown]

        # Read twice (once for the window, once per preview) rather than stack every view: the
        # task's memory stays that of a few views, whatever their number.
        write_previews(folder, views, image_of, overwrite=True)
    write_sidecar(folder, scene, views, channels, overwrite=True)
    return sorted(p.name for p in folder.iterdir() if p.name in set(names)), channels


def _check_task(out_dir, scene, views, outputs, previews: bool, mode: str) -> tuple[list[int], list[int], list[str]]:
    """Check the folder and make it (io/folder.py: ``mode`` "new", "overwrite" or "resume");
    the sweep's views, those to render, and a resumed sweep's channels."""
    plan = plan_folder(out_dir, scene, views, outputs, previews, mode)
    plan.open()
    return plan.views, plan.todo, plan.channels


# --------------------------------------------------------------------------- on the client


@dataclass
class DaskSweepRun:
    """How ``render_sweep_dask`` runs its tasks: its keywords ``retries``,
    ``timeout``, ``progress`` and ``hook``, bundled."""

    retries: int = 2
    timeout: float | None = None
    progress: Callable | None = None
    hook: Callable | None = None

    @classmethod
    def pop_from(cls, options: dict) -> "DaskSweepRun":
        """Take this dataclass's keywords out of ``options`` (the rest go to ``Projector``)."""
        return cls(**{f.name: options.pop(f.name) for f in fields(cls) if f.name in options})


class _Deadline:
    """The sweep's bound on every wait: ``timeout`` seconds from now, or none."""

    def __init__(self, timeout: float | None):
        self.timeout = timeout
        self.started = time.monotonic()
        self.at = None if timeout is None else self.started + float(timeout)

    def expired(self) -> TimeoutError:
        return TimeoutError(f"the sweep did not finish within {self.timeout} s")

    def remaining(self) -> float | None:
        if self.at is None:
            return None
        left = self.at - time.monotonic()
        if left <= 0:
            raise self.expired()
        return left


def _plan_sweep(scene, views):
    """The loaded scene and its checked views."""
    from ..loading import load_scene

    if not isinstance(scene, Scene):
        scene = load_scene(scene)
    return scene, sweep_views(scene, views)


def _chunks(client, views, chunk_views: int) -> list[list[int]]:
    """The chunks (one task each), balanced over the cluster's worker threads."""
    slots = max(1, sum(client.nthreads().values()))  # tasks the cluster runs at once
    return plan_chunks(views, slots, chunk_views) if views else []


def _collect_chunks(distributed, client, futures: list, deadline: _Deadline, total: int, progress=None):
    """Wait for the chunk tasks: their ``ChunkReport`` by chunk index, and the output
    names (those of the first chunk)."""
    reports: dict[int, ChunkReport] = {}
    channels = None
    order = {f.key: index for index, f in enumerate(futures)}
    pending = set(futures)
    finished = 0
    while pending:
        try:
            done, pending = distributed.wait(pending, timeout=deadline.remaining(), return_when="FIRST_COMPLETED")
        except TimeoutError:
            raise deadline.expired() from None
        for future in sorted(done, key=lambda f: order[f.key]):
            report, keys = future.result(timeout=deadline.remaining())  # re-raises a task's error
            client.cancel([future])
            index = order[future.key]
            reports[index] = report
            if channels is None or index == 0:
                channels = keys
            finished += len(report.views)
            if progress is not None:
                progress(finished, total, f"views {report.views[0]}-{report.views[-1]} on {report.worker}")
    return reports, channels


def render_sweep_dask(
    scene,
    client,
    out_dir,
    views=None,
    chunk_views: int = DEFAULT_CHUNK_VIEWS,
    outputs=("line_integral",),
    device=None,
    strategy: str = "auto",
    overwrite: bool = False,
    previews: bool = True,
    resume: bool = False,
    **options,
) -> DaskSweepSummary:
    """Render a sweep on the workers of ``client``; they write the files into ``out_dir``.

    ``scene`` is a scene file path, a scene dict or a loaded ``Scene`` (it is
    loaded here, then sent to every worker once). ``out_dir`` must name the
    same folder on every worker (shared storage). ``views`` (default all) go
    in contiguous chunks of at most ``chunk_views`` (``plan_chunks``, balanced
    over the cluster's worker threads), one task each, retried
    up to ``retries`` times on an error (a lost worker's tasks are rescheduled
    by Dask itself). ``device``: see ``device_for_worker``. A folder holding
    another render is an error unless ``overwrite`` (which removes it first) or
    ``resume`` (which completes it: only views without a whole file are
    rendered; docs/sweeps.md, "Output folders"). ``timeout`` (s) bounds every wait;
    ``progress(done_views, total_views, message)`` is called after each
    chunk; ``hook(stage, views_or_view)``, if given, runs in the chunk tasks
    ("start" with the chunk's views, "written" after each view's file), for
    instrumentation and tests. (``retries=2``, ``timeout=None``,
    ``progress=None`` and ``hook=None`` are keywords: ``DaskSweepRun``.)
    Other keywords go to ``Projector``.

    The files are those ``render`` + ``write_results`` write on one device,
    bit-for-bit. Returns a ``DaskSweepSummary``.
    """
    distributed = _distributed()
    run = DaskSweepRun.pop_from(options)
    deadline = _Deadline(run.timeout)
    from ..io.output import output_names

    scene, views = _plan_sweep(scene, views)
    mode = "resume" if resume else "overwrite" if overwrite else "new"
    out_dir = os.fspath(out_dir)
    outputs = tuple(outputs)
    options = dict(options)
    token = uuid.uuid4().hex[:12]

    check = client.submit(_check_task, out_dir, scene, views, outputs, previews, mode, key=f"xray-check-{token}",
                          pure=False)
    futures = []
    scene_future = finish = None
    try:
        views, todo, channels = check.result(timeout=deadline.remaining())
        # Release every result once read: a lost worker must not make Dask recompute a finished task.
        client.cancel([check])
        names = output_names(views, previews)
        scene_future = client.scatter(scene, broadcast=True, hash=False, timeout=deadline.remaining())
        futures = [
            client.submit(render_chunk_task, scene_future, chunk, out_dir, outputs, device, strategy, options,
                          run.hook, key=f"xray-chunk-{token}-{index:05d}", retries=run.retries, pure=False)
            for index, chunk in enumerate(_chunks(client, todo, chunk_views))
        ]
        reports, rendered = _collect_chunks(distributed, client, futures, deadline, len(todo), run.progress)
        channels = rendered or channels
        finish = client.submit(finish_task, scene_future, views, out_dir, channels, previews, names,
                               key=f"xray-finish-{token}", retries=run.retries, pure=False)
        files, channels = finish.result(timeout=deadline.remaining())
    finally:
        client.cancel([f for f in [check, scene_future, *futures, finish] if f is not None])
    return DaskSweepSummary(
        out_dir=out_dir,
        views=views,
        files=files,
        channels=list(channels),
        chunks=[reports[k] for k in sorted(reports)],
        seconds=time.monotonic() - deadline.started,
    )
