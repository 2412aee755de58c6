"""A render's files, written atomically, and their names: what ``io.output`` (which writes
them) and ``io.folder`` (which keeps a folder consistent across runs) share.

Every file is first written to a temporary file beside its target
(``.NAME.XXXXXXXX.tmp``) and then renamed, so a reader never sees half a file.

Durability: a file written alone (``atomic_write``) reaches the disk (fsync) before it takes
its final name. A sweep's files skip that per-file fsync, which on the 2-core test host cost
more than encoding the view (docs/benchmarks.md, "Writing while rendering": 7.9 ms a view for
its EXR and PNG files, OpenEXR's encoding 3.6): they are renamed once their bytes check out,
and ``PendingSync`` makes them all durable at the end, before ``geometry.json``, the file that
marks a folder complete (``io.folder``). A crash before that leaves a folder without
``geometry.json`` whose view files ``--resume`` checks one by one (``io.folder``: a view without
a whole file is rendered again).
"""

from __future__ import annotations

import json
import os
import secrets
import threading
from contextlib import contextmanager
from pathlib import Path

from ..errors import OutputError


def _temp_path(path: Path) -> Path:
    """A fresh temporary file beside ``path``, created empty with the usual permissions."""
    for _ in range(100):
        candidate = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            # 0o666 filtered by the umask: the final file gets normal permissions.
            fd = os.open(candidate, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        except OSError as exc:
            raise OutputError(f"cannot write in folder {path.parent}: {exc.strerror or exc}") from None
        os.close(fd)
        return candidate
    raise OutputError(f"cannot create a temporary file in {path.parent}")


def remove_quietly(path: Path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


@contextmanager
def _removed_on_failure(temp: Path, path: Path):
    """Remove the temporary file ``temp`` if the block fails; an ``OSError`` becomes an
    ``OutputError`` naming ``path``, the file being written."""
    try:
        yield
    except OSError as exc:
        remove_quietly(temp)
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None
    except BaseException:
        remove_quietly(temp)
        raise


def sync_file(path: Path) -> None:
    """Flush a file to the disk (fsync); a full disk or an I/O error may only show here."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def sync_folder(folder: Path) -> None:
    """Flush a folder's entries (the renames into it) to the disk, where folders can be opened
    for that (POSIX; Windows cannot open one, and its renames need no such step)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except (PermissionError, IsADirectoryError):
        return
    try:
        os.fsync(fd)
    except OSError as exc:
        raise OutputError(f"cannot write in folder {folder}: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def stage_file(path: Path, writer, sync: bool = True) -> Path:
    """Run ``writer(temp_path)`` on a temporary file beside ``path`` and, with ``sync``, flush
    it to the disk; return the temporary path."""
    temp = _temp_path(path)
    with _removed_on_failure(temp, path):
        try:
            writer(temp)
        except RuntimeError as exc:  # how the OpenEXR binding reports I/O and attribute problems
            raise OutputError(f"cannot write {path}: {exc}") from None
        if sync:
            sync_file(temp)
    return temp


def commit_file(temp: Path, path: Path, overwrite: bool) -> None:
    """Move a staged file into place; without ``overwrite`` an existing file is an error."""
    with _removed_on_failure(temp, path):
        if overwrite:
            if path.is_dir():
                raise OutputError(f"cannot write {path}: a folder of that name exists")
            os.replace(temp, path)
            return
        try:
            # A hard link fails if the target exists: no window in which it could be clobbered.
            os.link(temp, path)
        except FileExistsError:
            raise OutputError(f"{path} already exists (use overwrite / --overwrite to replace it)") from None
        except OSError:
            # Filesystems without hard links: check, then rename.
            if path.exists():
                raise OutputError(f"{path} already exists (use overwrite / --overwrite to replace it)") from None
            os.replace(temp, path)
            return
        os.unlink(temp)


def atomic_write(path, writer, overwrite: bool, sync: bool = True) -> Path:
    """``writer`` fills a temporary file, which then takes the name ``path``; with ``sync`` it
    reaches the disk first, without it the caller makes it durable (``PendingSync``)."""
    path = Path(path)
    if not overwrite and path.exists():
        raise OutputError(f"{path} already exists (use overwrite / --overwrite to replace it)")
    commit_file(stage_file(path, writer, sync), path, overwrite)
    return path


class PendingSync:
    """Files put in place by ``atomic_write(..., sync=False)``, made durable together: ``start``
    begins the fsyncs of those added so far on a thread pool (they wait on the disk while other
    work goes on), ``flush`` does the rest, waits for all, then fsyncs the folder."""

    def __init__(self):
        self._paths: list[Path] = []
        self._lock = threading.Lock()  # the sweep's writer threads add files at once

    def add(self, path: Path) -> Path:
        with self._lock:
            self._paths.append(Path(path))
        return path

    def _take(self) -> list[Path]:
        with self._lock:
            paths, self._paths = self._paths, []
        return paths

    def start(self, pool) -> list:
        """Begin the fsyncs of the files added so far on ``pool`` (a ``ThreadPoolExecutor``);
        their futures, for ``flush(..., started=)`` to wait for."""
        return [pool.submit(_sync_named, path) for path in self._take()]

    def flush(self, folder: Path, mapper=map, started=()) -> None:
        """fsync the files added since ``start``, wait for the ``started`` ones (raising the
        first error), then fsync ``folder``."""
        for _ in mapper(_sync_named, self._take()):
            pass
        for future in started:
            future.result()
        sync_folder(folder)


def _sync_named(path: Path) -> None:
    try:
        sync_file(path)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None


def bytes_writer(data: bytes):
    def write(temp: Path) -> None:
        with open(temp, "wb") as handle:
            handle.write(data)

    return write


def json_bytes(document: dict) -> bytes:
    return (json.dumps(document, indent=1, allow_nan=False) + "\n").encode("utf-8")


def exr_name(view: int) -> str:
    """The EXR file of a scene view."""
    return f"view_{int(view):04d}.exr"


def preview_name(view: int) -> str:
    """The PNG preview of a scene view."""
    return f"preview_{int(view):04d}.png"


def output_names(views, previews: bool = True) -> list[str]:
    """File names ``write_results`` writes for these view indices, in writing order."""
    names = [exr_name(v) for v in views]
    if previews:
        names += [preview_name(v) for v in views]
    names.append("geometry.json")
    return names


def check_output_targets(out_dir, names, overwrite: bool = False, create: bool = False) -> Path:
    """Check, before anything is written, that the files ``names`` can be written in ``out_dir``.

    Raises ``OutputError`` if a target exists (unless ``overwrite``), if a
    target is a folder, or if the folder (or, when it does not exist yet, the
    nearest existing folder above it) is not writable. With ``create`` the
    folder is made. Returns the folder as a ``Path``.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"output folder {out_dir} exists and is not a folder")
    if out_dir.is_dir():
        existing = [name for name in names if (out_dir / name).exists() or (out_dir / name).is_symlink()]
        folders = [name for name in existing if (out_dir / name).is_dir()]
        if folders:
            raise OutputError(f"cannot write {out_dir / folders[0]}: a folder of that name exists")
        if existing and not overwrite:
            more = f" and {len(existing) - 1} more" if len(existing) > 1 else ""
            raise OutputError(
                f"{out_dir / existing[0]} already exists{more}; nothing was written "
                f"(use --overwrite to replace the files)"
            )
        _probe_writable(out_dir, out_dir)
        return out_dir
    # The folder does not exist: the nearest existing ancestor must be a writable folder.
    ancestor = out_dir.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OutputError(f"cannot create output folder {out_dir}: {ancestor} is not a folder")
    _probe_writable(ancestor, out_dir)
    if create:
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"cannot create output folder {out_dir}: {exc.strerror or exc}") from None
        _probe_writable(out_dir, out_dir)
    return out_dir


def _probe_writable(folder: Path, out_dir: Path) -> None:
    """Create and remove a file in ``folder``: the only reliable writability test (root, ACLs, read-only mounts)."""
    probe = folder / f".xray_projector_probe_{secrets.token_hex(4)}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        what = f"output folder {out_dir}" if folder == out_dir else f"folder {folder} (to create output folder {out_dir})"
        raise OutputError(f"cannot write in {what}: {exc.strerror or exc}; nothing was written") from None
    os.close(fd)
    remove_quietly(probe)
