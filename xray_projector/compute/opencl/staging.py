"""Host <-> device copies through host-pinned staging (issue 17; ``device.uses_pinned_staging``).

NVIDIA's OpenCL copies pageable host memory synchronously, at about 2 GB/s, and a
"non-blocking" write from pageable memory on an in-order queue can make the host wait
for the queue. A copy between a device buffer and the mapped host memory of an
ALLOC_HOST_PTR buffer is a DMA the driver runs in the queue's own time. So:

* ``ReadBackRing``: a batch's images go device -> a slot of pinned memory without
  waiting, and a copier thread moves the slot into the render's arrays as soon as those
  copies are done, while the main thread goes on enqueuing (``land``: waits for that, before
  the slot is reused and at the end of a render). The thread's waits and numpy copies
  release the GIL; copying on the main thread cost the H100 sweep more wall time than the
  pinned copies saved;
* ``UploadStaging``: a host array is copied into pinned memory at once, then written to
  its device buffer from there without waiting.

Each pinned buffer is mapped once and kept (``PinnedBlock``); ``release`` waits for its
copies and unmaps it. The mapped memory is used only as host memory of read and write
commands, never as a buffer in a command while mapped (undefined in OpenCL).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .device import MIN_BUFFER_BYTES, enqueue_copy

ALIGN = 64  # bytes: each piece of a block starts on a cache line (and DMA alignment)
UPLOAD_BLOCK_BYTES = 4 * 2**20  # an upload larger than this goes in pieces of it


def _aligned(nbytes: int) -> int:
    return (int(nbytes) + ALIGN - 1) // ALIGN * ALIGN


class PinnedBlock:
    """One ALLOC_HOST_PTR buffer of ``nbytes``, mapped once for its whole life (``host``: uint8)."""

    def __init__(self, queue, nbytes: int):
        import pyopencl as cl

        self.nbytes = max(_aligned(nbytes), MIN_BUFFER_BYTES)
        self._queue = queue
        self._buffer = cl.Buffer(queue.context, cl.mem_flags.READ_WRITE | cl.mem_flags.ALLOC_HOST_PTR, self.nbytes)
        self.host, _ = cl.enqueue_map_buffer(queue, self._buffer, cl.map_flags.READ | cl.map_flags.WRITE, 0,
                                             (self.nbytes,), np.uint8, is_blocking=True)

    def view(self, offset: int, like: np.ndarray) -> np.ndarray:
        """The block's bytes from ``offset`` as an array of ``like``'s shape and dtype."""
        return self.host[offset : offset + like.nbytes].view(like.dtype).reshape(like.shape)

    def release(self) -> None:
        """Unmap and free (the caller has waited for every copy that uses the block)."""
        if self.host is not None:
            self.host.base.release(self._queue)
            self.host = None
            self._buffer.release()


class ReadBackRing:
    """Read-backs of batches of images through ``slots`` pinned blocks used in turn; a
    slot's copies into the destination arrays run on one copier thread."""

    def __init__(self, queue, slots: int = 2):
        self._queue = queue
        self._blocks: list[PinnedBlock | None] = [None] * slots
        self._landing: list = [None] * slots  # per slot: the copier's future, or None
        self._copier = ThreadPoolExecutor(max_workers=1, thread_name_prefix="xray-projector read-back")
        self._turn = -1

    def read(self, pieces) -> list:
        """Enqueue device -> pinned copies of ``pieces`` ((destination array, device buffer, byte
        offset): ``destination.nbytes`` of the buffer from the offset) in the next slot, without
        waiting, and hand the slot to the copier; the copies' events."""
        self._turn = (self._turn + 1) % len(self._blocks)
        self._land_slot(self._turn)  # its previous batch lands before the slot is reused
        need = sum(_aligned(dest.nbytes) for dest, _, _ in pieces)
        block = self._blocks[self._turn]
        if block is None or block.nbytes < need:
            if block is not None:
                block.release()
            block = self._blocks[self._turn] = PinnedBlock(self._queue, need)
        copies, offset = [], 0
        for dest, buffer, src_offset in pieces:
            view = block.view(offset, dest)
            copies.append((enqueue_copy(self._queue, view, buffer, src_offset=src_offset, is_blocking=False), view,
                           dest))
            offset += _aligned(dest.nbytes)
        self._landing[self._turn] = self._copier.submit(_copy_out, copies)
        return [event for event, _, _ in copies]

    def _land_slot(self, slot: int) -> None:
        future, self._landing[slot] = self._landing[slot], None
        if future is not None:
            future.result()

    def land(self) -> None:
        """Wait until every enqueued read-back is in its destination."""
        for k in range(1, len(self._blocks) + 1):  # oldest first
            self._land_slot((self._turn + k) % len(self._blocks))

    def discard(self) -> None:
        """Wait for the enqueued read-backs of a render that failed, whatever became of them."""
        for k, future in enumerate(self._landing):
            if future is not None:
                future.exception()  # waits; the failed render has its own error to report
            self._landing[k] = None

    @property
    def nbytes(self) -> int:
        return sum(block.nbytes for block in self._blocks if block is not None)

    def release(self) -> None:
        self.discard()
        self._copier.shutdown(wait=True)
        for block in self._blocks:
            if block is not None:
                block.release()
        self._blocks = [None] * len(self._blocks)


def _copy_out(copies) -> None:
    """The copier's job: each (event, pinned view, destination) once its device copy is done."""
    for event, view, dest in copies:
        event.wait()
        dest[...] = view


class UploadStaging:
    """Writes of host arrays to device buffers through ``blocks`` pinned blocks of
    ``block_bytes``: each write is packed after the last in the current block; a full block
    gives way to the next, refilled once its earlier writes are done."""

    def __init__(self, queue, block_bytes: int = UPLOAD_BLOCK_BYTES, blocks: int = 2):
        self._queue = queue
        self._block_bytes = _aligned(block_bytes)
        self._blocks: list[PinnedBlock | None] = [None] * blocks
        self._events: list[list] = [[] for _ in range(blocks)]
        self._turn = 0
        self._filled = 0  # bytes used in the current block

    def write(self, buffer, array: np.ndarray, dst_offset: int = 0) -> None:
        """Copy ``array`` into pinned memory now and enqueue its write to ``buffer`` at
        ``dst_offset`` bytes without waiting (in pieces of at most ``block_bytes``)."""
        data = np.ascontiguousarray(array).reshape(-1).view(np.uint8)
        for start in range(0, len(data), self._block_bytes):
            piece = data[start : start + self._block_bytes]
            block, at = self._room(len(piece))
            staged = block.host[at : at + len(piece)]
            staged[...] = piece
            event = enqueue_copy(self._queue, buffer, staged, dst_offset=dst_offset + start, is_blocking=False)
            self._events[self._turn].append(event)

    def _room(self, nbytes: int) -> tuple[PinnedBlock, int]:
        """The block and offset of the next ``nbytes``, moving to the next block when the current is full."""
        if self._blocks[self._turn] is None or self._filled + nbytes > self._block_bytes:
            if self._blocks[self._turn] is not None:
                self._turn = (self._turn + 1) % len(self._blocks)
            self._wait(self._turn)
            if self._blocks[self._turn] is None:
                self._blocks[self._turn] = PinnedBlock(self._queue, self._block_bytes)
            self._filled = 0
        at = self._filled
        self._filled += _aligned(nbytes)
        return self._blocks[self._turn], at

    def _wait(self, slot: int) -> None:
        for event in self._events[slot]:
            event.wait()
        self._events[slot] = []

    @property
    def nbytes(self) -> int:
        return sum(block.nbytes for block in self._blocks if block is not None)

    def release(self) -> None:
        for k, block in enumerate(self._blocks):
            self._wait(k)
            if block is not None:
                block.release()
        self._blocks = [None] * len(self._blocks)
        self._filled = 0


class PinnedStaging:
    """A projector's staging: image read-backs, uploads and the counters of the two batches in
    flight (one drawn, one being checked), kept for the projector's life."""

    def __init__(self, queue):
        self.reads = ReadBackRing(queue)
        self.uploads = UploadStaging(queue)
        self._queue = queue
        self._counters: list[PinnedBlock | None] = [None, None]
        self._counter_turn = 0

    def counters(self, views: int, per_view: int) -> np.ndarray:
        """Pinned uint32 (views, per_view) for a batch's counters, the two blocks in turn (the
        batch before last has been checked by the time its block comes round again)."""
        self._counter_turn ^= 1
        like = np.empty((views, per_view), dtype=np.uint32)
        block = self._counters[self._counter_turn]
        if block is None or block.nbytes < like.nbytes:
            if block is not None:
                block.release()
            block = self._counters[self._counter_turn] = PinnedBlock(self._queue, like.nbytes)
        return block.view(0, like)

    @property
    def nbytes(self) -> int:
        """Host-pinned bytes held now: two batches' images and counters and the upload blocks,
        whatever the view count."""
        return self.reads.nbytes + self.uploads.nbytes + sum(b.nbytes for b in self._counters if b is not None)

    def release(self) -> None:
        self._queue.finish()  # a failed render may leave a batch's counter read unchecked
        self.reads.release()
        self.uploads.release()
        for block in self._counters:
            if block is not None:
                block.release()
        self._counters = [None, None]
