"""Writing results: one OpenEXR file per view, PNG previews, a geometry sidecar.

Layout written by ``write_results`` into the output folder::

    view_0000.exr      every rendered array of view 0 as a float32 channel
    preview_0000.png   an 8-bit grayscale preview of view 0's line integral
    geometry.json      every view's matrix, detector and source, for reconstruction

File numbers are the scene's view indices, so rendering views 4:8 writes
``view_0004.exr`` ... ``view_0007.exr``.

Every file is written atomically: it is first written to a temporary file in
the same folder and then renamed, so a reader never sees half a file and an
interrupted run leaves no partial output. ``write_results`` checks every
target before it writes anything and stages every file before it renames
the first one into place.

EXR header attributes (besides OpenEXR's own) written for each view:

``projection_matrix``
    The 3x4 matrix, row-major, as a string of 12 numbers that round-trip
    exactly as float64. (OpenEXR 3.5's Python binding stores a list of floats
    as a float32 ``floatvector`` and a Python float as a float32 ``float``,
    which would round matrix entries of ~1e6 to a few digits, so the string is
    the exact form; ``read_exr`` turns it back into a (3, 4) array.)
``view`` (int), ``angle`` (float, degrees, circular trajectories only), ``time`` (float),
``pixel_size`` (v2f, mm), ``i0`` (float), ``units``, ``conventions``, ``software``, ``scene``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import struct
import threading
import zlib
from pathlib import Path

import numpy as np

from ..._version import __version__
from . import exr_codec
from .files import (  # noqa: F401  (check_output_targets: part of this module's API)
    atomic_write,
    bytes_writer,
    check_output_targets,
    commit_file,
    exr_name,
    json_bytes,
    output_names,
    preview_name,
    remove_quietly,
    stage_file,
)
from ..errors import OutputError
from ..geometry import principal_axis
from ..toolkit_geometry import cone_vec_rows
from .folder import FolderPlan, plan_folder

UNITS = ("line_integral: dimensionless (sum mu*L); cosine_weighted: line_integral times cos(ray, principal ray); "
         "intensity: same units as i0; path_length: mm; counts: detected photons (energy-integrating: photon "
         "equivalents of the flat field's mean detected energy) after noise and blur")
CONVENTIONS = (
    "P maps world (x, y, z, 1) in mm to (u*w, v*w, w), w > 0 in front of the source; "
    "pixel column i, row j has its centre at u = i, v = j; row 0 is the first scanline"
)
GEOMETRY_FORMAT = "xray-projector-geometry"
GEOMETRY_VERSION = 1
PREVIEW_ORDER = ("line_integral", "intensity")  # which array a preview shows, first found wins


def _software() -> str:
    return f"xray_projector {__version__}"


# --------------------------------------------------------------------------- EXR


def _exr_value(key: str, value):
    """A header value in a form OpenEXR 3.5's Python binding stores (and reads back)."""
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, str):
        return value
    array = np.asarray(value)
    if array.shape == (3, 4):
        return matrix_to_string(array)
    if array.shape == (4, 4):
        return np.ascontiguousarray(array, dtype=np.float64)  # stored as M44d
    if array.ndim == 1 and array.dtype.kind in "iuf" and len(array) in (2, 3):
        if array.dtype.kind in "iu":
            return np.ascontiguousarray(array, dtype=np.int32)  # v2i / v3i
        return np.ascontiguousarray(array, dtype=np.float64)  # v2d / v3d
    if array.ndim == 1 and array.dtype.kind in "iuf":
        return [float(x) for x in array]  # floatvector (float32)
    if array.ndim == 1 and all(isinstance(x, str) for x in value):
        return list(value)
    raise OutputError(f"EXR header attribute {key!r}: cannot store a value of type {type(value).__name__}")


def matrix_to_string(matrix) -> str:
    """A 3x4 matrix as 12 row-major numbers that parse back to the same float64 values."""
    values = np.asarray(matrix, dtype=np.float64).reshape(12)
    return " ".join(repr(float(x)) for x in values)


def matrix_from_string(text: str) -> np.ndarray:
    return np.array([float(x) for x in text.split()], dtype=np.float64).reshape(3, 4)


# Heart phantom views, five channels, fsync included (bench/exr_codec.py, docs/benchmarks.md): RLE
# wrote in 45 ms a view against 66 uncompressed and 69-76 for ZIPS/ZIP with OpenEXR on the Intel
# 2-core host, at a quarter of the uncompressed bytes. On the AMD EPYC 2-core host uncompressed
# writes faster (8.9 ms against 13.2; ZIP 21.5, ZIPS 25.5), but at 4.2 times the bytes a 360-view
# sweep would put 2.2 GB instead of 0.5 on the disk, which its fsyncs and the disk then pay: RLE
# stays the default.
EXR_COMPRESSION = "RLE"
EXR_BACKEND_VARIABLE = "XRAY_PROJECTOR_EXR"  # "builtin" or "openexr" overrides exr_backend()


def _openexr_in_global_scope() -> bool:
    """Whether OpenEXR's C functions are visible in the process's global symbol scope (the
    executable, its libraries, RTLD_GLOBAL ones): on ELF systems the OpenEXR wheel's own calls
    to them, through PLT slots, then bind there. A Blender executable links OpenEXR so; the
    PyPI bpy module loads its copy RTLD_LOCAL, which does not clash."""
    import ctypes

    try:
        return hasattr(ctypes.CDLL(None), "exr_finish")
    except (OSError, TypeError):  # no dlopen(NULL) (Windows): symbols bind per library there
        return False


def exr_backend() -> str:
    """Which code writes and reads EXR files: ``"openexr"`` (the OpenEXR package) or
    ``"builtin"`` (``exr_codec``, no native code).

    The built-in codec where another OpenEXR library's C functions are in the global symbol
    scope (inside a Blender executable, which crashes in them otherwise) or the package is
    missing; the OpenEXR package elsewhere. Both write the same channels, compression and
    header attributes (tests/test_exr_codec.py). ``XRAY_PROJECTOR_EXR`` = ``builtin`` or
    ``openexr`` overrides the choice.
    """
    forced = os.environ.get(EXR_BACKEND_VARIABLE, "").strip().lower()
    if forced in ("builtin", "openexr"):
        return forced
    return _exr_backend_of_process()


def _exr_channels(channels: dict) -> dict:
    if not channels:
        raise OutputError("an EXR file needs at least one channel")
    arrays = {}
    shape = None
    for name, array in channels.items():
        array = np.ascontiguousarray(array, dtype=np.float32)  # non-contiguous arrays crash OpenEXR
        if array.ndim != 2:
            raise OutputError(f"EXR channel {name!r} must be 2-D (H, W), found shape {array.shape}")
        if shape is not None and array.shape != shape:
            raise OutputError(f"EXR channel {name!r} has shape {array.shape}, others {shape}")
        shape = array.shape
        arrays[str(name)] = array
    return arrays


def _exr_writer(channels: dict, header: dict):
    arrays = _exr_channels(channels)
    attributes = {key: _exr_value(key, value) for key, value in header.items() if value is not None}
    attributes["type"] = "scanlineimage"

    def write_builtin(temp: Path) -> None:
        try:
            data = exr_codec.encode(arrays, attributes, EXR_COMPRESSION)
        except exr_codec.ExrFormatError as exc:
            raise OutputError(str(exc)) from None
        bytes_writer(data)(temp)
        if Path(temp).read_bytes() != data:  # what the file holds, byte for byte, is what was encoded
            raise OutputError(f"the EXR file written to {temp} does not read back as written")

    def write_openexr(temp: Path) -> None:
        import OpenEXR

        values = dict(attributes, compression=getattr(OpenEXR, f"{EXR_COMPRESSION}_COMPRESSION"),
                      type=OpenEXR.scanlineimage)
        OpenEXR.File(values, dict(arrays)).write(str(temp))  # the binding replaces the dict's arrays by Channels
        _verify_exr(temp)

    def write(temp: Path) -> None:
        (write_builtin if exr_backend() == "builtin" else write_openexr)(temp)

    return write


@functools.lru_cache(maxsize=None)
def _exr_backend_of_process() -> str:
    """``exr_backend`` without the variable: what the process has loaded does not change while it
    writes (checked once, not per file)."""
    if _openexr_in_global_scope():
        return "builtin"
    try:
        import OpenEXR  # noqa: F401
    except ImportError:
        return "builtin"
    return "openexr"


def _verify_exr(path: Path) -> None:
    """A staged EXR file that other code wrote must be whole (header, offset table, every
    chunk inside the file) before it takes its final name."""
    try:
        exr_codec.check_chunks(Path(path).read_bytes())
    except exr_codec.ExrFormatError as exc:
        raise OutputError(f"the EXR file written to {path} is incomplete or corrupt: {exc}") from None


def write_exr(path, channels: dict, header: dict, overwrite: bool = False, sync: bool = True) -> Path:
    """Write one single-part, float32, RLE-compressed EXR file atomically.

    ``channels`` maps channel names to (H, W) arrays; ``header`` maps attribute
    names to int, float, str, 3x4 matrices (stored as exact strings), 4x4
    matrices, 2-/3-vectors or lists of numbers; ``None`` values are left out.
    The file is checked before it is renamed into place: the built-in codec's
    byte for byte against what it encoded, the OpenEXR package's for a whole
    chunk table (``exr_backend`` says which code writes it). ``sync=False``
    leaves the fsync to the caller (``files.PendingSync``).
    """
    return atomic_write(path, _exr_writer(channels, header), overwrite, sync)


def read_exr(path) -> tuple[dict, dict]:
    """Read an EXR file: ({channel: (H, W) float32 array}, header dict).

    ``projection_matrix`` is returned as a (3, 4) float64 array. Unreadable or
    incomplete files raise ``OutputError`` naming the file.
    """
    if exr_backend() == "builtin":
        try:
            channels, header = exr_codec.decode(Path(path).read_bytes())
        except (OSError, exr_codec.ExrFormatError) as exc:
            raise OutputError(f"cannot read EXR file {path}: {getattr(exc, 'strerror', None) or exc}") from None
    else:
        channels, header = _read_openexr(path)
    if isinstance(header.get("projection_matrix"), str):
        header["projection_matrix"] = matrix_from_string(header["projection_matrix"])
    return channels, _plain_format_attributes(header)


def _plain_format_attributes(header: dict) -> dict:
    """OpenEXR's own attributes in one form whichever backend read them: compression and
    line order by name ("RLE", "INCREASING_Y"), the storage type "scanlineimage"; the
    channel list is left out (the channels come as arrays)."""
    header.pop("channels", None)
    names = {value: name for name, value in exr_codec.COMPRESSIONS.items()}
    compression = header.get("compression")
    if compression is not None:
        header["compression"] = names.get(int(getattr(compression, "value", compression)), str(compression))
    if "lineOrder" in header:
        header["lineOrder"] = exr_codec.LINE_ORDERS.get(
            int(getattr(header["lineOrder"], "value", header["lineOrder"])), str(header["lineOrder"]))
    if "type" in header:
        header["type"] = getattr(header["type"], "name", header["type"])
    return header


def _read_openexr(path) -> tuple[dict, dict]:
    import OpenEXR

    try:
        exr = OpenEXR.File(str(path), separate_channels=True)
        header = dict(exr.header())
        channels = {name: np.array(channel.pixels) for name, channel in exr.channels().items()}
    except Exception as exc:
        raise OutputError(f"cannot read EXR file {path}: {exc}") from None
    return channels, header


# --------------------------------------------------------------------------- PNG


def _png_chunk(kind: bytes, data) -> bytes:
    crc = zlib.crc32(data, zlib.crc32(kind)) & 0xFFFFFFFF  # of kind + data, without joining them
    return b"".join((struct.pack(">I", len(data)), kind, data, struct.pack(">I", crc)))


WINDOW_SAMPLES = 1 << 18  # a preview window comes from at most this many values (4 MB of sample)
WINDOW_BLOCK = 1 << 20  # values keyed at a time: the window's working memory stays a few blocks
KEY_RANGE = 1 << 64  # keys are uint64, their sums taken modulo this
VIEW_BIT = 1 << 63  # set in the view indices hashed, never in a pixel index


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser: distinct uint64 inputs to well-mixed pseudo-random keys."""
    x = x.astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def _view_offset(view: int) -> int:
    """A view's part of its keys: the hash of its index with the top bit set, which no pixel
    index has (a sum of two hashes of one kind would give view 3's pixel 5 the key of view 5's
    pixel 3)."""
    return int(_splitmix64(np.array([view | VIEW_BIT], dtype=np.uint64))[0])


def _first_at_least(hashes: np.ndarray, value: int) -> int:
    """Position of the first of the sorted ``hashes`` at least ``value`` (0 <= value <= 2^64)."""
    return hashes.size if value >= KEY_RANGE else int(hashes.searchsorted(np.uint64(value)))


class PreviewWindow:
    """The display window of many views in memory bounded by ``capacity``, not by the views.

    Each finite value gets a pseudo-random key from its view and pixel: the pixel's splitmix64
    hash plus the view's (``_view_offset``), modulo 2^64 (distinct for the pixels of a view; two
    views' keys meet with a chance of about n^2 / 2^65 for n values offered). The window keeps
    the ``capacity`` values of smallest key (a bottom-k sample: each view's sampled pixels are
    those whose hash lies in an interval at a pseudo-random place, so the views do not share
    one set of pixels; the sample is the same whatever order the views are added in) and the
    exact minimum and maximum. With at most ``capacity`` finite values the window is exact: the percentiles of
    all of them. With more, the rank of each window edge among all values is off its
    percentile by a standard deviation of about sqrt(p (1 - p) / capacity) (p = 0.005: 1.4e-4
    of the values at the default capacity); tests/test_preview_window.py holds it to six of them.

    A view costs its extremes and the values that enter, not a key per pixel: the pixels'
    hashes are sorted once, and once the sample is full (its largest key the threshold) a
    view's keys below the threshold are those of the pixels whose hash lies in one interval of
    the sorted hashes (two where it wraps round 2^64), found by two binary searches.

    Threads may add views at once (a sweep's writer threads do): the keys and the candidates
    are made outside the lock, the sample changes under it, and as the sample does not depend
    on the order the views come in, neither does the window.
    """

    def __init__(self, capacity: int | None = None):
        self.capacity = int(WINDOW_SAMPLES if capacity is None else capacity)
        self.keys = np.empty(0, dtype=np.uint64)
        self.values = np.empty(0, dtype=np.float64)
        self.lowest, self.highest = math.inf, -math.inf
        self.threshold = None  # once the sample is full: its largest key, which no larger key can displace
        self.pending: list[tuple[np.ndarray, np.ndarray]] = []  # candidates not merged yet
        self.pending_count = 0
        # The pixels' hashes in increasing order and the pixel of each, for the largest view so far
        # (a smaller view's pixels are a prefix: same hashes, the others left out).
        self.sorted_hashes = np.empty(0, dtype=np.uint64)
        self.sorted_pixels = np.empty(0, dtype=np.int64)
        self._lock = threading.Lock()

    def add(self, view: int, image) -> None:
        flat = np.asarray(image).reshape(-1)
        if flat.size == 0:
            return
        self._add_extremes(flat)
        hashes, pixels = self._sorted_pixel_hashes(flat.size)
        offset = _view_offset(view)
        for first, stop in self._entering(hashes, offset):
            for start in range(first, stop, WINDOW_BLOCK):
                end = min(start + WINDOW_BLOCK, stop)
                keys, chosen = hashes[start:end] + np.uint64(offset), pixels[start:end]  # the sum wraps modulo 2^64
                if hashes.size > flat.size:
                    inside = chosen < flat.size
                    keys, chosen = keys[inside], chosen[inside]
                values = flat[chosen]
                finite = np.isfinite(values)
                if not finite.all():
                    keys, values = keys[finite], values[finite]
                if values.size:
                    self._offer(keys, values)

    def _add_extremes(self, flat: np.ndarray) -> None:
        """The exact extremes of a view's finite values into ``lowest`` and ``highest``."""
        lowest, highest = float(np.fmin.reduce(flat)), float(np.fmax.reduce(flat))  # NaN only if all are
        if not (math.isfinite(lowest) and math.isfinite(highest)):
            finite = flat[np.isfinite(flat)]  # infinities or only NaN (rare): look at the finite ones
            if finite.size == 0:
                return
            lowest, highest = float(finite.min()), float(finite.max())
        with self._lock:
            self.lowest, self.highest = min(self.lowest, lowest), max(self.highest, highest)

    def _sorted_pixel_hashes(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            if self.sorted_hashes.size < count:
                hashes = _splitmix64(np.arange(count, dtype=np.uint64))
                self.sorted_pixels = np.argsort(hashes)
                self.sorted_hashes = hashes[self.sorted_pixels]
            return self.sorted_hashes, self.sorted_pixels

    def _entering(self, hashes: np.ndarray, offset: int) -> list[tuple[int, int]]:
        """Ranges of the sorted ``hashes`` whose keys (hash + ``offset`` modulo 2^64) lie below
        the threshold: hash in [-offset, threshold - offset) modulo 2^64. All of them until
        the sample is full; one that is stale (larger) lets more candidates in, none out."""
        threshold = self.threshold
        if threshold is None:
            return [(0, hashes.size)]
        low = -offset % KEY_RANGE
        high = low + int(threshold)
        if high <= KEY_RANGE:
            return [(_first_at_least(hashes, low), _first_at_least(hashes, high))]
        return [(_first_at_least(hashes, low), hashes.size), (0, _first_at_least(hashes, high - KEY_RANGE))]

    def _offer(self, keys: np.ndarray, values: np.ndarray) -> None:
        threshold = self.threshold  # it may have fallen since the candidates were chosen
        if threshold is not None:
            entering = keys < threshold
            keys, values = keys[entering], values[entering]
        values = values.astype(np.float64)
        with self._lock:
            self.pending.append((keys, values))
            self.pending_count += keys.size
            # Merging costs the whole sample: once it is full, only after half of it has come in.
            if self.threshold is None or self.pending_count > self.capacity // 2:
                self._merge()

    def _merge(self) -> None:
        keys = np.concatenate([self.keys, *(k for k, _ in self.pending)])
        values = np.concatenate([self.values, *(v for _, v in self.pending)])
        self.pending, self.pending_count = [], 0
        if keys.size > self.capacity:
            kept = np.argpartition(keys, self.capacity - 1)[: self.capacity]
            keys, values = keys[kept], values[kept]
        if keys.size == self.capacity:
            self.threshold = keys.max()
        self.keys, self.values = keys, values

    def window(self, low_percentile: float = 0.5, high_percentile: float = 99.5) -> tuple[float, float]:
        """(lo, hi) from the percentiles of the sample; the exact extremes where those coincide; never empty."""
        with self._lock:
            if self.pending:
                self._merge()
        if self.values.size == 0:
            return 0.0, 1.0
        lo, hi = (float(x) for x in np.percentile(self.values, [low_percentile, high_percentile]))
        if not hi > lo:
            lo, hi = self.lowest, self.highest
        if not hi > lo:
            hi = lo + 1.0
        return lo, hi


def robust_window(image, low_percentile: float = 0.5, high_percentile: float = 99.5) -> tuple[float, float]:
    """Display window from percentiles of the finite values of an (H, W) image or a
    (views, H, W) stack; never empty. ``PreviewWindow`` says how exact it is."""
    image = np.asarray(image)
    window = PreviewWindow()
    for view, plane in enumerate(image.reshape(-1, *image.shape[-2:]) if image.ndim >= 2 else [image]):
        window.add(view, plane)
    return window.window(low_percentile, high_percentile)


def _levels(image: np.ndarray, lo: float, hi: float, top: int) -> np.ndarray:
    """rint(clip((image - lo) / (hi - lo), 0, 1) * top) in float64, NaN as 0: in place in one
    float64 array (a preview is written per view, and temporaries cost more than the math).

    The clip comes after the multiply and the rounding, where it is one pass with NaN's
    replacement: rounding is monotonic and 0 and ``top`` are exact, so ``s * top`` lies in
    [0, top] exactly when ``s`` lies in [0, 1] and rounds to the same integer either way, and
    ``fmax`` takes the number where the other is NaN."""
    scaled = np.subtract(image, lo, dtype=np.float64)
    np.divide(scaled, hi - lo, out=scaled)
    np.multiply(scaled, top, out=scaled)
    np.rint(scaled, out=scaled)
    np.fmax(scaled, 0.0, out=scaled)  # below the window and NaN: 0
    return np.minimum(scaled, top, out=scaled)


def _eight_bit_levels(image: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """``_levels(image, lo, hi, 255)`` as uint8, the same values; for a float32 image mostly in
    float32, half the bytes a pass.

    ``a = (x - float32(lo)) * float32(255 / (hi - lo))`` in float32 is off the float64 value
    ``S`` of ``_levels`` by at most 3 float32 roundings of ``|S| <= 257`` plus the rounding of
    ``lo`` times the scale: below ``margin / 2``, ``margin = 2^-21 (257 + |lo| scale)``. So where
    ``a`` lies in [-1, 256] at least ``margin`` from a half-integer, ``rint(a) = rint(S)``; where
    it lies outside, both clip alike (0 or 255; NaN: 0); the pixels within ``margin`` of a
    half-integer (a few in 10^4) take ``_levels`` itself. Windows far from 0 for their width
    (``margin`` 0.01 or more) and other images take ``_levels`` throughout."""
    top = 255
    scale = top / (hi - lo) if hi > lo else 0.0
    margin = 2.0**-21 * (top + 2 + abs(lo) * scale)
    if image.dtype != np.float32 or not (abs(lo) < 1e30 and 1e-30 < scale < 1e30 and margin < 0.01):
        return _levels(image, lo, hi, top).astype(np.uint8)
    with np.errstate(over="ignore", invalid="ignore"):  # infinities clip like the values they stand for
        scaled = np.subtract(image, np.float32(lo))
        np.multiply(scaled, np.float32(scale), out=scaled)
        rounded = np.rint(scaled)
        np.subtract(scaled, rounded, out=scaled)  # an infinity less itself: NaN, which is no half-integer
    np.abs(scaled, out=scaled)
    near_half = np.flatnonzero(scaled > 0.5 - margin)  # NaN and infinities compare false
    np.fmax(rounded, 0.0, out=rounded)  # below the window and NaN: 0
    levels = np.minimum(rounded, top, out=rounded).astype(np.uint8)
    if near_half.size:
        levels.reshape(-1)[near_half] = _levels(image.reshape(-1)[near_half], lo, hi, top)
    return levels


def _up_filtered(levels: np.ndarray) -> np.ndarray:
    """PNG's scanlines of (H, W) levels (uint8 or big-endian uint16) in one buffer, each row
    led by its filter type 2 ("Up": each byte minus the byte above it, which compresses smooth
    images well)."""
    rows = levels.view(np.uint8).reshape(levels.shape[0], -1)
    scanlines = np.empty((rows.shape[0], rows.shape[1] + 1), dtype=np.uint8)
    scanlines[:, 0] = 2
    scanlines[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=scanlines[1:, 1:])  # uint8 arithmetic wraps modulo 256, as PNG wants
    return scanlines


def png_bytes(image, lo=None, hi=None, bits: int = 8) -> bytes:
    """Encode ``image`` (H, W) as a grayscale PNG, windowed linearly to [lo, hi].

    Values at or below ``lo`` are black, at or above ``hi`` white, NaN black.
    Row 0 of ``image`` is the top row of the picture.
    """
    if bits not in (8, 16):
        raise ValueError("bits must be 8 or 16")
    image = np.asarray(image)
    if image.ndim != 2 or image.size == 0:
        raise OutputError(f"a PNG preview needs a non-empty 2-D image, found shape {image.shape}")
    auto_lo, auto_hi = robust_window(image) if lo is None or hi is None else (lo, hi)
    lo = auto_lo if lo is None else float(lo)
    hi = auto_hi if hi is None else float(hi)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise OutputError(f"PNG window must be finite, found [{lo}, {hi}]")
    if hi == lo:
        hi = lo + 1.0
    top = (1 << bits) - 1
    levels = _eight_bit_levels(image, lo, hi) if bits == 8 else _levels(image, lo, hi, top).astype(">u2")
    scanlines = _up_filtered(levels)
    height, width = image.shape
    header = struct.pack(">IIBBBBB", width, height, bits, 0, 0, 0, 0)  # grayscale, no interlace
    return b"".join((
        b"\x89PNG\r\n\x1a\n",
        _png_chunk(b"IHDR", header),
        _png_chunk(b"IDAT", zlib.compress(scanlines, 1)),  # level 1: previews favour speed (half the time of 6, 25 % larger)
        _png_chunk(b"IEND", b""),
    ))


def write_png_preview(path, image, lo=None, hi=None, bits: int = 8, overwrite: bool = False,
                      sync: bool = True) -> Path:
    """Write a grayscale PNG of ``image`` windowed to [lo, hi] (default: robust min/max);
    ``sync=False`` leaves the fsync to the caller (``files.PendingSync``)."""
    return atomic_write(path, bytes_writer(png_bytes(image, lo, hi, bits)), overwrite, sync)


# --------------------------------------------------------------------------- geometry sidecar

GEOMETRY_CONVENTIONS = {
    "units": "millimetres for positions and lengths, degrees for angles, scene time units for times",
    "matrix": (
        "3x4 projection matrix P, row-major: P @ (x, y, z, 1) = (u*w, v*w, w) with world "
        "coordinates in mm; w > 0 in front of the source"
    ),
    "pixels": (
        "pixel column i, row j of a W x H detector has its centre at u = i, v = j (0-based); "
        "row 0 is the first row of every output array and the top row of the PNG previews"
    ),
    "source": "the null vector of P (source_position), in mm",
    "rays": "the ray of pixel (u, v) leaves the source along inverse(P[:, :3]) @ (u, v, 1)",
    "detector_vectors": (
        "detector_center is the centre of the detector, ((W-1)/2, (H-1)/2) in pixels, "
        "u_step and v_step the world vectors from one pixel centre to the next along a row "
        "(column index i + 1) and along a column (row index j + 1); the detector plane is "
        "placed so that |u_step| equals pixel_size[0] (the same form as ASTRA's cone_vec)"
    ),
    "circular": (
        "rotation about the world z axis; at angle 0 the source is at (0, -sid, 0) looking "
        "along +y, detector u axis +x, v axis -z; positive angles turn counter-clockwise about +z"
    ),
}


def detector_vectors(row: np.ndarray, matrix, pixel_size) -> dict:
    """Source, detector centre and pixel step vectors of one view, from its matrix's
    ``toolkit_geometry.cone_vec_rows`` row (the detector plane where ``|u_step|`` is ``du``)."""
    source, center, u_step, v_step = row[0:3], row[3:6], row[6:9], row[9:12]
    distance = float((center - source) @ principal_axis(matrix))  # source-to-detector-plane distance
    dv = pixel_size[1]
    return {
        "source_position": source,
        "detector_center": center,
        "u_step": u_step,
        "v_step": v_step,
        "source_detector_distance": float(distance),
        # np.isclose's test (rtol 1e-6, atol 1e-8) without its per-call cost, once per view
        "v_step_matches_pixel_size": bool(abs(np.linalg.norm(v_step) - dv) <= 1e-8 + 1e-6 * abs(dv)),
    }


def geometry_document(geometry, views=None, files=None, extra: dict | None = None) -> dict:
    """The geometry sidecar as a JSON-ready dict."""
    views = list(range(geometry.views)) if views is None else [int(v) for v in views]
    detector = [geometry.width, geometry.height]
    pixel_size = [float(geometry.pixel_size[0]), float(geometry.pixel_size[1])]
    listed = []
    rows = cone_vec_rows(geometry.matrices[views], detector, pixel_size)  # every view at once
    for position, index in enumerate(views):
        matrix = geometry.matrices[index]
        vectors = detector_vectors(rows[position], matrix, pixel_size)
        entry = {
            "index": index,
            "matrix": [[float(x) for x in row] for row in matrix],
            "angle": None if geometry.angles is None else float(geometry.angles[index]),
            "time": float(geometry.times[index]),
        }
        for key, value in vectors.items():
            entry[key] = [float(x) for x in value] if isinstance(value, np.ndarray) else value
        if files is not None:
            entry["file"] = files[position]
        listed.append(entry)
    trajectory = {k: v for k, v in geometry.description.items() if k not in ("matrices", "vectors", "times")}
    document = {
        "format": GEOMETRY_FORMAT,
        "version": GEOMETRY_VERSION,
        "software": _software(),
        "conventions": GEOMETRY_CONVENTIONS,
        "detector": detector,
        "pixel_size": pixel_size,
        # on a cylindrical detector the matrices are the flat detector tangent at its centre
        # (compute/geometry.py): the rays need the shape and radius too
        "detector_shape": geometry.detector_shape,
        **({"detector_radius": float(geometry.detector_radius)} if geometry.cylindrical else {}),
        "trajectory": _jsonable(trajectory),
        "views": listed,
    }
    if extra:
        document.update(_jsonable(extra))
    return document


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def write_geometry_sidecar(path, scene_geometry, views=None, overwrite: bool = False, files=None, extra=None) -> Path:
    """Write ``geometry.json``: every listed view's matrix, detector, angle, time and source.

    ``views`` lists scene view indices (default: all). The conventions are
    written into the file itself under ``conventions``.
    """
    document = geometry_document(scene_geometry, views, files, extra)
    return atomic_write(path, bytes_writer(json_bytes(document)), overwrite)


# --------------------------------------------------------------------------- a whole render


def preview_channel(channels) -> str:
    """The output a preview shows: the first of PREVIEW_ORDER present, else the first."""
    channels = list(channels)
    return next((name for name in PREVIEW_ORDER if name in channels), channels[0])


def window_labels(thresholds) -> list[str]:
    """Names of the photon-counting windows: ``20-50keV``, ..., the last open above: ``50keV+``."""
    edges = [f"{t:g}" for t in thresholds]
    return [f"{lo}-{hi}keV" for lo, hi in zip(edges, edges[1:])] + [f"{edges[-1]}keV+"]


def scene_windows(scene) -> list[str]:
    """The energy windows of a scene's photon-counting detector (empty for any other)."""
    imaging = getattr(scene, "imaging", None)
    if imaging is None or not getattr(imaging.detector, "thresholds_keV", ()):
        return []
    return window_labels(imaging.detector.thresholds_keV)


def split_windows(out: dict, windows: list[str]) -> dict:
    """(views, windows, H, W) photon-counting arrays as one (views, H, W) array per window.

    EXR files, previews and Blender images take (views, H, W) only; each window
    becomes ``<output>.<window>`` (``line_integral.20-50keV``), and a single
    window keeps the plain name, as an energy-integrating detector's would.
    """
    result = {}
    for name, array in out.items():
        if array.ndim != 4:
            result[name] = array
        elif array.shape[1] == 1:
            result[name] = array[:, 0]
        else:
            labels = windows if len(windows) == array.shape[1] else [f"window{k}" for k in range(array.shape[1])]
            for k, label in enumerate(labels):
                result[f"{name}.{label}"] = array[:, k]
    return result


def sidecar_extra(scene, channels) -> dict:
    """What ``geometry.json`` adds to the geometry: channels, i0, the scene's source and
    how many rays each pixel integrates (sub-pixel rays, focal spot samples)."""
    spot = getattr(scene, "focal_spot", None)
    return {
        "channels": list(channels),
        "i0": float(getattr(scene, "i0", 1.0)),
        "scene": str(getattr(scene, "source", "")),
        "rays_per_pixel": int(getattr(scene, "rays_per_pixel", 1)),
        "focal_spot": None if spot is None else dataclasses.asdict(spot),
    }


def sidecar_bytes(scene, views, channels) -> bytes:
    """``geometry.json`` of a render of ``views`` with outputs ``channels``: their geometry, files
    and ``sidecar_extra``."""
    extra = sidecar_extra(scene, channels)
    return json_bytes(geometry_document(scene.geometry, views, [exr_name(v) for v in views], extra))


def _results_per_view(results: dict, count: int) -> dict[str, np.ndarray]:
    if not results:
        raise OutputError("there are no results to write")
    arrays = {}
    shape = None
    for name, array in results.items():
        array = np.asarray(array)
        if array.ndim == 2 and count == 1:
            array = array[None]
        if array.ndim != 3 or array.shape[0] != count:
            raise OutputError(f"result {name!r} has shape {array.shape}; expected ({count}, H, W)")
        if shape is not None and array.shape != shape:
            raise OutputError(f"result {name!r} has shape {array.shape}, others {shape}")
        shape = array.shape
        arrays[name] = array
    return arrays


def view_header(scene, index: int) -> dict:
    """The EXR header attributes of view ``index`` of ``scene``."""
    geometry = scene.geometry
    return {
        "projection_matrix": geometry.matrices[index],
        "view": int(index),
        "angle": None if geometry.angles is None else float(geometry.angles[index]),
        "time": float(geometry.times[index]),
        "pixel_size": np.array(geometry.pixel_size, dtype=np.float64),
        "i0": float(getattr(scene, "i0", 1.0)),
        "units": UNITS,
        "conventions": CONVENTIONS,
        "software": _software(),
        "scene": str(getattr(scene, "source", "")),
    }


def write_results(out_dir, scene, results: dict, views=None, overwrite: bool = False, previews: bool = True, progress=None) -> list[Path]:
    """Write one EXR per view, PNG previews and ``geometry.json`` into ``out_dir``.

    ``results`` maps output names to (len(views), H, W) arrays as returned by
    ``render``; ``views`` lists the scene view index of each (default: all
    views). The folder follows the command line's rules (``io.folder``): a
    folder holding another render is an error, nothing written, unless
    ``overwrite``, which removes that render's files (stale views included)
    before the first new one; ``out_dir`` may also be the ``FolderPlan`` of
    that check (``io.folder.plan_folder``), made by the caller before it
    rendered. ``progress(done, total, message)`` is called after each file.
    Returns the written paths (not the sweep record).
    """
    views = list(range(scene.geometry.views)) if views is None else [int(v) for v in views]
    for v in views:
        if not 0 <= v < scene.geometry.views:
            raise OutputError(f"view {v} is not in the scene (it has {scene.geometry.views} views)")
    arrays = _results_per_view(split_windows(results, scene_windows(scene)), len(views))
    names = output_names(views, previews)
    plan = out_dir if isinstance(out_dir, FolderPlan) else plan_folder(
        out_dir, scene, views, list(results), previews, "overwrite" if overwrite else "new")
    out_dir = plan.open()
    total = len(names)
    staged: list[tuple[Path, Path]] = []

    def stage(name: str, writer) -> None:
        path = out_dir / name
        staged.append((stage_file(path, writer), path))
        if progress is not None:
            progress(len(staged), total, f"wrote {name}")

    try:
        for position, index in enumerate(views):
            channels = {name: array[position] for name, array in arrays.items()}
            stage(exr_name(index), _exr_writer(channels, view_header(scene, index)))
        if previews:
            shown = preview_channel(arrays)
            lo, hi = robust_window(arrays[shown])  # one window for all views, so they compare
            for position, index in enumerate(views):
                data = png_bytes(arrays[shown][position], lo, hi)
                stage(preview_name(index), bytes_writer(data))
        stage("geometry.json", bytes_writer(sidecar_bytes(scene, views, arrays)))
    except BaseException:
        for temp, _ in staged:
            remove_quietly(temp)
        raise
    written = []
    for k, (temp, path) in enumerate(staged):
        try:
            commit_file(temp, path, plan.mode != "new")  # a new render's folder held none: a file there is another's
        except OutputError:
            for later, _ in staged[k + 1 :]:
                remove_quietly(later)
            raise
        written.append(path)
    return written
