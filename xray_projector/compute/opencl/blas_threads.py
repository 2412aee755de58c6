"""The host's BLAS threads while a CPU OpenCL device renders (issue 17).

numpy's OpenBLAS starts a thread per core for its matrix products (the host NURBS
evaluation, the view matrices' inverses). On a CPU device those threads spin on the
same cores as the OpenCL runtime's (PoCL) and take turns with them: on the 2-core
PoCL the heart phantom's host NURBS loop took 21 ms a view, 5 ms with one BLAS thread.
``OPENBLAS_NUM_THREADS`` is read only when numpy is imported, too early for a library,
so ``one_blas_thread`` calls OpenBLAS's own ``openblas_set_num_threads`` for the length
of a render and puts the count back after. The products are the same (OpenBLAS splits
the output among threads, each element's sum is the same), so the images are too.

Where no OpenBLAS is loaded (another BLAS, or one that cannot be found) it does nothing.
On a GPU the host shares its cores with no device threads: its BLAS is left as it is.
"""

from __future__ import annotations

import ctypes
import functools
import threading
from contextlib import contextmanager
from pathlib import Path

from .device import is_gpu

# numpy 1.x wheels: openblas_*64_; numpy 2.x wheels (scipy-openblas): scipy_openblas_*64_;
# a system OpenBLAS (conda, distributions): no prefix or suffix.
_PREFIXES = ("", "scipy_")
_SUFFIXES = ("64_", "", "_64")


def _loaded_libraries() -> list[str]:
    """Paths of the shared libraries mapped into this process whose name holds "openblas" (Linux)."""
    try:
        lines = Path("/proc/self/maps").read_text().splitlines()
    except OSError:
        return []
    paths = (line.split(None, 5)[-1] for line in lines if "openblas" in line.lower())
    return list(dict.fromkeys(p for p in paths if p.startswith("/")))


def _functions(library: ctypes.CDLL):
    """(get, set) of ``library``'s OpenBLAS thread count, or None."""
    for prefix in _PREFIXES:
        for suffix in _SUFFIXES:
            get = getattr(library, f"{prefix}openblas_get_num_threads{suffix}", None)
            set_ = getattr(library, f"{prefix}openblas_set_num_threads{suffix}", None)
            if get is not None and set_ is not None:
                get.restype, get.argtypes = ctypes.c_int, []
                set_.restype, set_.argtypes = None, [ctypes.c_int]
                return get, set_
    return None


@functools.lru_cache(maxsize=1)
def openblas_controls() -> tuple:
    """(get, set) pairs of every OpenBLAS numpy has loaded (imported first, so it is mapped)."""
    import numpy  # noqa: F401  (loads numpy's BLAS)

    controls = []
    for path in _loaded_libraries():
        try:
            found = _functions(ctypes.CDLL(path))
        except OSError:
            continue
        if found is not None:
            controls.append(found)
    return tuple(controls)


class _Limit:
    """Renders may overlap (threads, or a render inside a render): the first one in keeps
    the counts OpenBLAS had, the last one out puts them back."""

    def __init__(self):
        self.lock = threading.Lock()
        self.depth = 0
        self.saved: list[int] = []

    def enter(self, controls) -> None:
        with self.lock:
            if self.depth == 0:
                self.saved = [get() for get, _ in controls]
                for _, set_ in controls:
                    set_(1)
            self.depth += 1

    def leave(self, controls) -> None:
        with self.lock:
            self.depth -= 1
            if self.depth == 0:
                for (_, set_), count in zip(controls, self.saved):
                    set_(count)


_limit = _Limit()


@contextmanager
def one_blas_thread(active: bool = True):
    """OpenBLAS runs its products on the calling thread inside the block (when ``active``)."""
    controls = openblas_controls() if active else ()
    if not controls:
        yield
        return
    _limit.enter(controls)
    try:
        yield
    finally:
        _limit.leave(controls)


def one_blas_thread_on_cpu(method):
    """A projector method that runs with ``one_blas_thread`` when the projector's device is a CPU."""

    @functools.wraps(method)
    def limited(projector, *args, **kwargs):
        with one_blas_thread(not is_gpu(projector.device)):
            return method(projector, *args, **kwargs)

    return limited
