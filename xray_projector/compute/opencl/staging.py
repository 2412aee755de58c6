"""Host <-> device copies through host-pinned staging (issue 17; ``device.uses_pinned_staging``).

NVIDIA's OpenCL copies pageable host memory synchronously, at about 2 GB/s, and a
"non-blocking" write from pageable memory on an in-order queue can make the host wait
for the queue. A copy between a device buffer and the mapped host memory of an
ALLOC_HOST_PTR buffer is a DMA the driver runs in the queue's own time. So:

* ``ReadBackRing``: a batch's images go device -> a slot of pinned memory without
  waiting, and the host copies the slot into the render's arrays once those copies are
  done (``land``: before the slot is reused, and at the end of a render);
* ``UploadStaging``: a host array is copied into pinned memory at once, then written to
  its device buffer from there without waiting.

Each pinned buffer is mapped once and kept (``PinnedBlock``); ``release`` waits for its
copies and unmaps it. The mapped memory is used only as host memory of read and write
commands, never as a buffer in a command while mapped (undefined in OpenCL).
"""

from __future__ import annotations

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
    """Read-backs of batches of images through ``slots`` pinned blocks used in turn."""

    def __init__(self, queue, slots: int = 2):
        self._queue = queue
        self._blocks: list[PinnedBlock | None] = [None] * slots
        self._pending: list[list] = [[] for _ in range(slots)]  # per slot (event, pinned view, destination)
        self._turn = -1

    def read(self, pieces) -> list:
        """Enqueue device -> pinned copies of ``pieces`` ((destination array, device buffer):
        the buffer's first ``destination.nbytes``) in the next slot, without waiting; their events."""
        self._turn = (self._turn + 1) % len(self._blocks)
        self._land_slot(self._turn)  # its previous batch lands before the slot is reused
        need = sum(_aligned(dest.nbytes) for dest, _ in pieces)
        block = self._blocks[self._turn]
        if block is None or block.nbytes < need:
            if block is not None:
                block.release()
            block = self._blocks[self._turn] = PinnedBlock(self._queue, need)
        events, offset = [], 0
        for dest, buffer in pieces:
            view = block.view(offset, dest)
            event = enqueue_copy(self._queue, view, buffer, is_blocking=False)
            self._pending[self._turn].append((event, view, dest))
            events.append(event)
            offset += _aligned(dest.nbytes)
        return events

    def _land_slot(self, slot: int) -> None:
        for event, view, dest in self._pending[slot]:
            event.wait()
            dest[...] = view
        self._pending[slot] = []

    def land(self) -> None:
        """Copy every enqueued read-back into its destination (waiting for those not done)."""
        for k in range(1, len(self._blocks) + 1):  # oldest first: the later ones are still running
            self._land_slot((self._turn + k) % len(self._blocks))

    def discard(self) -> None:
        """Forget the enqueued read-backs (a render that failed) once they are done."""
        for pending in self._pending:
            for event, _, _ in pending:
                event.wait()
            pending.clear()

    @property
    def nbytes(self) -> int:
        return sum(block.nbytes for block in self._blocks if block is not None)

    def release(self) -> None:
        self.discard()
        for block in self._blocks:
            if block is not None:
                block.release()
        self._blocks = [None] * len(self._blocks)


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
    """A projector's staging: image read-backs and uploads, kept for the projector's life."""

    def __init__(self, queue):
        self.reads = ReadBackRing(queue)
        self.uploads = UploadStaging(queue)

    @property
    def nbytes(self) -> int:
        """Host-pinned bytes held now: two batches' images and the upload blocks, whatever the view count."""
        return self.reads.nbytes + self.uploads.nbytes

    def release(self) -> None:
        self.reads.release()
        self.uploads.release()
