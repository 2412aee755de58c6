"""Values built once per OpenCL context (or device), in this process, until released.

Compiled programs, kernel objects, projectors and the default command queue
are costly to make and are asked for again and again with the same context:
``ContextCache`` keeps them, keyed by a first part (the context, device or
device spec the value belongs to) and the rest of the key (file names, build
options, ...). A cached value holds its context, so nothing here lets a
context go by itself: ``release(context)`` drops one context's values,
``release()`` every value of every cache (after pyopencl's
``first_arg_dependent_memoize`` and ``clear_first_arg_caches``).

Sweeps run one thread per device, so the caches are shared between threads:
a value is built once however many threads ask for it at the same time (the
others wait for it), and values of different keys are built concurrently.

``opencl/programs.py`` is another cache: the compiled device binaries on disk,
for the next process.
"""

from __future__ import annotations

import functools
import inspect
import threading
import weakref

_CACHES: "weakref.WeakSet[ContextCache]" = weakref.WeakSet()
_MISSING = object()


class ContextCache:
    """Values by ``(first, rest)``: ``get(first, rest, build)`` calls ``build()`` once per key."""

    def __init__(self, name: str):
        self.name = name
        self._lock = threading.Lock()
        self._values: dict = {}  # first -> {rest: value}
        self._building: dict = {}  # (first, rest) -> the lock its builder holds
        self._generation = 0  # bumped by release: a build that outlives it is not kept
        _CACHES.add(self)

    def __repr__(self) -> str:
        return f"<ContextCache {self.name}: {len(self)} values>"

    def __len__(self) -> int:
        with self._lock:
            return sum(len(values) for values in self._values.values())

    def _lookup(self, first, rest):
        return self._values.get(first, {}).get(rest, _MISSING)

    def get(self, first, rest, build):
        """The value of ``(first, rest)``, from ``build()`` the first time (both parts hashable)."""
        with self._lock:
            value = self._lookup(first, rest)
            if value is not _MISSING:
                return value
            building = self._building.setdefault((first, rest), threading.Lock())
        with building:
            with self._lock:
                value = self._lookup(first, rest)
                generation = self._generation
            if value is not _MISSING:
                return value
            try:
                value = build()
            finally:
                with self._lock:
                    if self._building.get((first, rest)) is building:
                        del self._building[(first, rest)]
            with self._lock:
                if generation == self._generation:
                    self._values.setdefault(first, {})[rest] = value
            return value

    def release(self, first=_MISSING) -> None:
        """Drop the values of ``first`` (a context, a device, ...), or all values."""
        with self._lock:
            self._generation += 1
            if first is _MISSING:
                self._values.clear()
            else:
                self._values.pop(first, None)


def per_context(name: str):
    """Decorator: ``func(first, ...)`` computed once per set of arguments (defaults filled
    in, so ``f(c, x)`` and ``f(c, x, default)`` are one value), in a ``ContextCache``
    named ``name`` (the wrapper's ``cache``). Arguments must be hashable."""

    def decorate(func):
        cache = ContextCache(name)
        signature = inspect.signature(func)

        @functools.wraps(func)
        def wrapper(*args, **kwargs):
            bound = signature.bind(*args, **kwargs)
            bound.apply_defaults()
            first, *rest = bound.arguments.values()
            return cache.get(first, tuple(rest), lambda: func(*bound.args, **bound.kwargs))

        wrapper.cache = cache
        return wrapper

    return decorate


def release(context=_MISSING) -> None:
    """Drop what every cache holds for ``context`` (its programs, kernels, ...), or,
    without an argument, everything every cache holds, so the contexts can be freed."""
    for cache in list(_CACHES):
        if context is _MISSING:
            cache.release()
        else:
            cache.release(context)
