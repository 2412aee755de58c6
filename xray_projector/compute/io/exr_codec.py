"""A self-contained OpenEXR codec: single-part scanline images, in numpy and zlib.

Why it exists: inside a Blender executable the OpenEXR wheel's C calls bind to
the OpenEXR library Blender has already loaded (symbols resolved through PLT
slots, first definition wins on Linux), and writes fail or crash Blender
(docs/blender.md, "EXR files inside Blender"). This codec has no native code,
so it cannot clash with anything a host process has loaded.

It writes what ``output.write_exr`` writes through the OpenEXR package: one
part, scanline, increasing y, float32 channels, the header attributes the
package's Python binding makes from the same Python values (``ATTRIBUTE_TYPES``),
and NO, RLE, ZIPS or ZIP compression. It reads any single-part scanline file
with those compressions and UINT, HALF or FLOAT channels (tests read files
written by the OpenEXR package with it, and the package reads ours).

File layout (OpenEXR's "file layout" document): magic number, version field,
header attributes ``name\\0 type\\0 int32 size, value`` ending in ``\\0``, a
table of one uint64 file offset per chunk, then chunks ``int32 y, int32 size,
data``. A chunk holds 1 scanline (NO, RLE, ZIPS) or 16 (ZIP); a scanline holds
each channel's row in channel-name order. Before RLE or zlib the bytes are
split into even and odd halves and delta-coded (OpenEXR's "predictor"); a
chunk whose compressed form is not smaller is stored raw.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

MAGIC = 20000630
SINGLE_PART_SCANLINE = 2
LONG_NAMES = 0x400  # version flag: attribute, type or channel names longer than 31 bytes
SHORT_NAME_LIMIT = 31
COMPRESSIONS = {"NO": 0, "RLE": 1, "ZIPS": 2, "ZIP": 3}
LINES_PER_CHUNK = {0: 1, 1: 1, 2: 1, 3: 16}
PIXEL_TYPES = {0: np.dtype("<u4"), 1: np.dtype("<f2"), 2: np.dtype("<f4")}
FLOAT = 2
INCREASING_Y = 0
LINE_ORDERS = {0: "INCREASING_Y", 1: "DECREASING_Y", 2: "RANDOM_Y"}
ZIP_LEVEL = 4  # OpenEXR's default zlib level
RLE_MAX_RUN = 128  # a repeat token's count byte holds run - 1 <= 127
RLE_MAX_LITERAL = 127  # a literal token's count byte holds -length >= -127
RLE_MIN_RUN = 3  # shorter runs cost less as literals

# Fixed-size numeric attribute types: (element type, element count).
ATTRIBUTE_TYPES = {
    "int": ("<i4", 1), "float": ("<f4", 1), "double": ("<f8", 1),
    "v2i": ("<i4", 2), "v3i": ("<i4", 3), "v2f": ("<f4", 2), "v3f": ("<f4", 3), "v2d": ("<f8", 2), "v3d": ("<f8", 3),
    "m33f": ("<f4", 9), "m33d": ("<f8", 9), "m44f": ("<f4", 16), "m44d": ("<f8", 16),
    "box2i": ("<i4", 4), "box2f": ("<f4", 4),
}


class ExrFormatError(ValueError):
    """The bytes are not an EXR file this codec reads, or a value cannot be stored."""


# --------------------------------------------------------------------------- attributes


def attribute_type(key: str, value) -> str:
    """The EXR type OpenEXR's Python binding gives ``value`` (see ``ATTRIBUTE_TYPES``)."""
    if isinstance(value, bool):
        return "int"
    if isinstance(value, (int, np.integer)):
        return "int"
    if isinstance(value, (float, np.floating)):
        return "float"
    if isinstance(value, str):
        return "string"
    if isinstance(value, (list, tuple)) and value and all(isinstance(x, str) for x in value):
        return "stringvector"
    if isinstance(value, (list, tuple)):
        return "floatvector"
    array = np.asarray(value)
    kind = "i" if array.dtype.kind in "iu" else "d" if array.dtype == np.float64 else "f"
    if array.shape in ((2,), (3,)):
        return f"v{array.shape[0]}{kind}"
    if array.shape in ((3, 3), (4, 4)) and kind != "i":
        return f"m{array.shape[0]}{array.shape[0]}{kind}"
    raise ExrFormatError(f"EXR header attribute {key!r}: cannot store a value of type {type(value).__name__}")


def encode_attribute_value(kind: str, value) -> bytes:
    if kind == "string":
        return value.encode("utf-8")
    if kind == "stringvector":
        return b"".join(struct.pack("<i", len(s.encode("utf-8"))) + s.encode("utf-8") for s in value)
    if kind == "floatvector":
        return np.asarray(value, dtype="<f4").tobytes()
    if kind in ("compression", "lineOrder"):
        return struct.pack("<B", value)
    if kind == "chlist":
        return _channel_list_bytes(value)
    if kind in ATTRIBUTE_TYPES:
        element, count = ATTRIBUTE_TYPES[kind]
        flat = np.asarray(value, dtype=element).reshape(-1)
        if flat.size != count:
            raise ExrFormatError(f"a {kind} attribute needs {count} numbers, found {flat.size}")
        return flat.tobytes()
    raise ExrFormatError(f"EXR attribute type {kind!r} is not supported")


def decode_attribute_value(kind: str, raw: bytes):
    """A value in the form OpenEXR's Python binding returns it (numbers, str, numpy arrays)."""
    if kind == "string":
        return raw.decode("utf-8", errors="replace")
    if kind == "stringvector":
        items, at = [], 0
        while at + 4 <= len(raw):
            (size,) = struct.unpack_from("<i", raw, at)
            items.append(raw[at + 4:at + 4 + size].decode("utf-8", errors="replace"))
            at += 4 + size
        return items
    if kind == "floatvector":
        return [float(x) for x in np.frombuffer(raw, dtype="<f4")]
    if kind in ("compression", "lineOrder"):
        return raw[0]
    if kind == "chlist":
        return _parse_channel_list(raw)
    if kind in ATTRIBUTE_TYPES:
        element, count = ATTRIBUTE_TYPES[kind]
        array = np.frombuffer(raw, dtype=element, count=count).astype(np.dtype(element).newbyteorder("="))
        if kind in ("int", "float", "double"):
            return int(array[0]) if kind == "int" else float(array[0])
        if kind.startswith("box"):
            return array[:2], array[2:]  # (min corner, max corner), as OpenEXR's binding gives it
        side = {9: 3, 16: 4}.get(count)
        return array.reshape(side, side) if kind.startswith("m") else array
    return raw  # an attribute type this codec does not interpret: its bytes


def _channel_list_bytes(names) -> bytes:
    # pixel type, pLinear + 3 reserved bytes, x and y sampling
    return b"".join(name.encode("utf-8") + b"\0" + struct.pack("<iB3xii", FLOAT, 0, 1, 1) for name in names) + b"\0"


def _parse_channel_list(raw: bytes) -> list[tuple[str, int]]:
    channels, at = [], 0
    while at < len(raw) and raw[at] != 0:
        end = raw.index(b"\0", at)
        name = raw[at:end].decode("utf-8")
        pixel_type, _, x_sampling, y_sampling = struct.unpack_from("<iB3xii", raw, end + 1)
        if (x_sampling, y_sampling) != (1, 1):
            raise ExrFormatError(f"channel {name!r} is subsampled ({x_sampling}x{y_sampling}); not supported")
        if pixel_type not in PIXEL_TYPES:
            raise ExrFormatError(f"channel {name!r} has unknown pixel type {pixel_type}")
        channels.append((name, pixel_type))
        at = end + 1 + 16
    return channels


# --------------------------------------------------------------------------- byte transforms
# Every transform works on many chunks at once, as the rows of a (chunks, bytes) array:
# per-chunk numpy calls would cost more than the data (480 chunks per 640x480 view).


def predict(rows: np.ndarray) -> np.ndarray:
    """OpenEXR's pre-compression step on each row: even bytes then odd bytes, then byte
    deltas + 128 (the row's first byte kept)."""
    reordered = np.concatenate([rows[:, 0::2], rows[:, 1::2]], axis=1)
    out = reordered.copy()
    out[:, 1:] = reordered[:, 1:] - reordered[:, :-1] + np.uint8(128)  # uint8 arithmetic wraps modulo 256
    return out


def unpredict(rows: np.ndarray) -> np.ndarray:
    """The inverse of ``predict``."""
    deltas = rows.copy()
    deltas[:, 1:] -= np.uint8(128)
    reordered = np.cumsum(deltas, axis=1, dtype=np.uint8)
    out = np.empty_like(reordered)
    half = (rows.shape[1] + 1) // 2
    out[:, 0::2] = reordered[:, :half]
    out[:, 1::2] = reordered[:, half:]
    return out


def rle_encode(rows: np.ndarray) -> list[bytes]:
    """OpenEXR's run-length code of each row: ``count - 1, byte`` for runs of 3 or more
    (at most 128), ``-length, bytes...`` for literal stretches (at most 127 bytes).

    Only the long runs are handled one by one (few: a view's background); the bytes
    between them are literal stretches, found by cutting each row at the runs' ends.
    """
    count, length = rows.shape
    data = rows.reshape(-1)
    n = data.size
    # same[i]: byte i equals byte i + 1 of its row; triple[i]: bytes i, i + 1, i + 2 are equal.
    same = np.zeros(n, dtype=bool)
    np.equal(data[1:], data[:-1], out=same[:-1])
    same[length - 1::length] = False  # no run crosses a row
    triple = same.copy()
    triple[:-1] &= same[1:]
    # A byte is in a long run when some triple window covers it; runs split where values change.
    in_run = triple.copy()
    in_run[1:] |= triple[:-1]
    in_run[2:] |= triple[:-2]
    continues = in_run & same  # the next byte belongs to the same run
    run_start = np.flatnonzero(in_run & ~np.concatenate(([False], continues[:-1])))
    run_end = np.flatnonzero(in_run & ~continues) + 1
    # Segments between consecutive cuts: the runs, and literal stretches between them.
    cuts = np.unique(np.concatenate([np.arange(0, n, length), run_start, run_end, [n]]))
    segment_start, segment_length = cuts[:-1], np.diff(cuts)
    segment_run = np.isin(segment_start, run_start, assume_unique=True)
    # Each segment becomes tokens of at most 128 (run) or 127 (literal) bytes.
    limit = np.where(segment_run, RLE_MAX_RUN, RLE_MAX_LITERAL)
    pieces = -(-segment_length // limit)
    token_segment = np.repeat(np.arange(len(segment_start)), pieces)
    within = np.arange(len(token_segment)) - (np.cumsum(pieces) - pieces)[token_segment]
    token_start = segment_start[token_segment] + within * limit[token_segment]
    token_length = np.minimum(limit[token_segment],
                              segment_start[token_segment] + segment_length[token_segment] - token_start)
    token_repeat = segment_run[token_segment]
    token_size = np.where(token_repeat, 2, 1 + token_length)
    position = np.cumsum(token_size) - token_size
    out = np.empty(int(token_size.sum()), dtype=np.uint8)
    out[position] = np.where(token_repeat, token_length - 1, -token_length).astype(np.int64) & 0xFF
    run_value = position[token_repeat] + 1
    out[run_value] = data[token_start[token_repeat]]
    literal_out = np.ones(len(out), dtype=bool)
    literal_out[position] = False
    literal_out[run_value] = False
    out[literal_out] = data[~in_run]
    sizes = np.bincount(token_start // length, weights=token_size, minlength=count).astype(np.int64)
    ends = np.cumsum(sizes)
    packed = out.tobytes()
    return [packed[e - s:e] for s, e in zip(sizes, ends)]


def rle_decode(streams: list[bytes], length: int) -> np.ndarray:
    """(streams, length) bytes: the inverse of ``rle_encode`` for each RLE stream (any valid
    OpenEXR RLE)."""
    raw = np.frombuffer(b"".join(streams), dtype=np.uint8)
    counts = raw.view(np.int8)
    ends = np.cumsum([len(stream) for stream in streams])
    # Each token's header says where the next one is: all streams are walked at once, one
    # token per stream and step.
    at = ends - [len(stream) for stream in streams]
    heads = []
    walking = at < ends
    while walking.any():
        current = at[walking]
        heads.append(current)
        count = counts[current].astype(np.int64)
        at[walking] = current + np.where(count < 0, 1 - count, 2)
        walking = at < ends
    if np.any(at != ends):
        raise ExrFormatError("RLE data ends inside a token")
    heads = np.sort(np.concatenate(heads)) if heads else np.zeros(0, dtype=np.int64)
    count = counts[heads].astype(np.int64)
    literal = count < 0
    token_length = np.where(literal, -count, count + 1)
    per_stream = np.bincount(np.searchsorted(ends, heads, side="right"), weights=token_length,
                             minlength=len(streams))
    if np.any(per_stream != length):
        raise ExrFormatError(f"RLE data decodes to {int(per_stream[per_stream != length][0])} bytes, not {length}")
    # Runs: their byte repeated; literal stretches: the stream's bytes that are neither a
    # header nor a run's byte, in order.
    value = raw[np.minimum(heads + 1, len(raw) - 1)]
    out = np.repeat(value, token_length)
    from_stream = np.ones(len(raw), dtype=bool)
    from_stream[heads] = False
    from_stream[heads[~literal] + 1] = False
    out[np.repeat(literal, token_length)] = raw[from_stream]
    return out.reshape(len(streams), length)


def compress_chunks(rows: np.ndarray, compression: int) -> list[bytes]:
    """The stored form of each row (one chunk's raw bytes): raw where packing does not shrink it."""
    raw = [row.tobytes() for row in rows]
    if compression == 0:
        return raw
    predicted = predict(rows)
    if compression == 1:
        packed = rle_encode(predicted)
    else:
        packed = [zlib.compress(row.tobytes(), ZIP_LEVEL) for row in predicted]
    return [p if len(p) < len(r) else r for p, r in zip(packed, raw)]


def decompress_chunks(stored: list[bytes], compression: int, length: int) -> np.ndarray:
    """(chunks, length) raw bytes of chunks stored by ``compress_chunks``."""
    rows = np.empty((len(stored), length), dtype=np.uint8)
    packed = [k for k, data in enumerate(stored) if compression != 0 and len(data) != length]
    for k in sorted(set(range(len(stored))) - set(packed)):
        if len(stored[k]) != length:
            raise ExrFormatError(f"a chunk holds {len(stored[k])} bytes, not {length}")
        rows[k] = np.frombuffer(stored[k], dtype=np.uint8)
    if not packed:
        return rows
    if compression == 1:
        predicted = rle_decode([stored[k] for k in packed], length)
    else:
        predicted = np.empty((len(packed), length), dtype=np.uint8)
        for i, k in enumerate(packed):
            try:
                data = zlib.decompress(stored[k])
            except zlib.error as exc:
                raise ExrFormatError(f"corrupt ZIP chunk: {exc}") from None
            if len(data) != length:
                raise ExrFormatError(f"a ZIP chunk decodes to {len(data)} bytes, not {length}")
            predicted[i] = np.frombuffer(data, dtype=np.uint8)
    rows[packed] = unpredict(predicted)
    return rows


# --------------------------------------------------------------------------- files


def encode(channels: dict, attributes: dict, compression: str = "RLE") -> bytes:
    """The bytes of an EXR file of float32 ``channels`` (name -> (H, W)) with ``attributes``
    (name -> Python value, typed by ``attribute_type``)."""
    if compression not in COMPRESSIONS:
        raise ExrFormatError(f"compression {compression!r} is not one of {', '.join(COMPRESSIONS)}")
    if not channels:
        raise ExrFormatError("an EXR file needs at least one channel")
    names = sorted(channels)
    planes = [np.ascontiguousarray(channels[name], dtype="<f4") for name in names]
    height, width = planes[0].shape
    method = COMPRESSIONS[compression]
    window = (0, 0, width - 1, height - 1)
    header = {
        "channels": ("chlist", names),
        "compression": ("compression", method),
        "dataWindow": ("box2i", window),
        "displayWindow": ("box2i", window),
        "lineOrder": ("lineOrder", INCREASING_Y),
        "pixelAspectRatio": ("float", 1.0),
        "screenWindowCenter": ("v2f", (0.0, 0.0)),
        "screenWindowWidth": ("float", 1.0),
    }
    for key, value in attributes.items():
        if key not in header:
            header[key] = (attribute_type(key, value), value)
    long_names = any(len(n.encode()) > SHORT_NAME_LIMIT for n in list(header) + names)
    parts = [struct.pack("<ii", MAGIC, SINGLE_PART_SCANLINE | (LONG_NAMES if long_names else 0))]
    for key, (kind, value) in header.items():
        body = encode_attribute_value(kind, value)
        parts.append(key.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(body)) + body)
    parts.append(b"\0")
    # Scanlines interleaved channel by channel, (H, channels, W); chunks of equal length
    # are packed together, the last (shorter) ZIP chunk on its own.
    scanlines = np.stack(planes, axis=1).reshape(height, -1).view(np.uint8)
    lines = LINES_PER_CHUNK[method]
    full = height // lines * lines
    stored = []
    for block in (scanlines[:full], scanlines[full:]):
        if len(block):
            stored += compress_chunks(block.reshape(-1, lines * scanlines.shape[1]) if len(block) == full
                                      else block.reshape(1, -1), method)
    chunks = [struct.pack("<ii", k * lines, len(data)) + data for k, data in enumerate(stored)]
    head = b"".join(parts)
    offsets = len(head) + 8 * len(chunks) + np.cumsum([0] + [len(c) for c in chunks[:-1]])
    return head + np.asarray(offsets, dtype="<u8").tobytes() + b"".join(chunks)


def read_header(data: bytes) -> tuple[dict, int]:
    """({name: (type, value)}, position after the header) of an EXR file's bytes."""
    if len(data) < 8:
        raise ExrFormatError("too short for an EXR file")
    magic, version = struct.unpack_from("<ii", data, 0)
    if magic != MAGIC:
        raise ExrFormatError("not an EXR file (wrong magic number)")
    if version & 0xFF != 2 or version & ~(0xFF | LONG_NAMES):
        raise ExrFormatError(f"only single-part scanline EXR files are supported (version field {version:#x})")
    header, at = {}, 8
    try:
        while data[at] != 0:
            name_end = data.index(b"\0", at)
            type_end = data.index(b"\0", name_end + 1)
            (size,) = struct.unpack_from("<i", data, type_end + 1)
            start = type_end + 5
            if size < 0 or start + size > len(data):
                raise ExrFormatError("an attribute runs past the end of the file")
            kind = data[name_end + 1:type_end].decode()
            header[data[at:name_end].decode()] = (kind, decode_attribute_value(kind, data[start:start + size]))
            at = start + size
    except (IndexError, ValueError, struct.error) as exc:
        if isinstance(exc, ExrFormatError):
            raise
        raise ExrFormatError("the header is cut short or malformed") from None
    for required in ("channels", "compression", "dataWindow"):
        if required not in header:
            raise ExrFormatError(f"the header has no {required!r} attribute")
    return header, at + 1


def chunk_offsets(data: bytes, header: dict, at: int) -> np.ndarray:
    """The offset table, checked: every chunk starts inside the file, after the table."""
    (x0, y0), (x1, y1) = header["dataWindow"][1]
    compression = header["compression"][1]
    if compression not in LINES_PER_CHUNK:
        raise ExrFormatError(f"compression {compression} is not supported (NO, RLE, ZIPS, ZIP are)")
    count = -(-(y1 - y0 + 1) // LINES_PER_CHUNK[compression])
    if at + 8 * count > len(data):
        raise ExrFormatError("the chunk offset table is cut short")
    offsets = np.frombuffer(data, dtype="<u8", count=count, offset=at).astype(np.int64)
    if count and (offsets.min() < at + 8 * count or offsets.max() + 8 > len(data)):
        raise ExrFormatError("a chunk offset points outside the file (incomplete file?)")
    return offsets


def chunk_leaders(data: bytes, offsets: np.ndarray) -> np.ndarray:
    """(chunks, 2) int64: each chunk's ``y`` and data size, read at ``offsets`` (checked by
    ``chunk_offsets`` to leave room for them) all at once."""
    raw = np.frombuffer(data, dtype=np.uint8)
    leader_bytes = raw[offsets[:, None] + np.arange(8)]  # offsets need not be aligned
    return leader_bytes.view("<i4").astype(np.int64)


def check_chunks(data: bytes) -> None:
    """Check that ``data`` is a whole EXR file: header, offset table, and every chunk's
    leader and size inside the file (what a write cut short by a full disk fails)."""
    header, at = read_header(data)
    (x0, y0), (x1, y1) = header["dataWindow"][1]
    offsets = chunk_offsets(data, header, at)  # refuses a compression it does not know
    lines = LINES_PER_CHUNK[header["compression"][1]]
    leaders = chunk_leaders(data, offsets)
    y, size = leaders[:, 0], leaders[:, 1]
    bad = (y != y0 + lines * np.arange(len(offsets))) | (size < 0) | (offsets + 8 + size > len(data))
    if bad.any():
        k = int(np.argmax(bad))
        raise ExrFormatError(f"chunk {k} at byte {offsets[k]} is malformed or cut short")


def decode(data: bytes) -> tuple[dict, dict]:
    """({channel: (H, W) array}, {attribute: value}) of an EXR file's bytes."""
    header, at = read_header(data)
    offsets = chunk_offsets(data, header, at)
    (x0, y0), (x1, y1) = header["dataWindow"][1]
    width, height = x1 - x0 + 1, y1 - y0 + 1
    channels = header["channels"][1]
    compression = header["compression"][1]
    lines = LINES_PER_CHUNK[compression]
    row_dtype = np.dtype([(name, PIXEL_TYPES[kind], (width,)) for name, kind in channels])
    stored: dict[int, list] = {}  # chunk line count -> [(first line, stored bytes)]
    for offset in offsets:
        y, size = struct.unpack_from("<ii", data, offset)
        first = y - y0
        if not 0 <= first < height or size < 0 or offset + 8 + size > len(data):
            raise ExrFormatError(f"chunk at byte {offset} is malformed or cut short")
        stored.setdefault(min(lines, height - first), []).append((first, data[offset + 8:offset + 8 + size]))
    rows = np.empty(height, dtype=row_dtype)
    covered = 0
    for count, chunks in stored.items():
        raw = decompress_chunks([c for _, c in chunks], compression, count * row_dtype.itemsize)
        for (first, _), chunk in zip(chunks, raw):
            rows[first:first + count] = chunk.view(row_dtype)
        covered += count * len(chunks)
    if covered != height:
        raise ExrFormatError(f"the chunks hold {covered} scanlines, not {height}")
    images = {name: np.ascontiguousarray(rows[name]).astype(PIXEL_TYPES[kind].newbyteorder("=")) for name, kind in channels}
    attributes = {key: value for key, (_, value) in header.items()}
    return images, attributes
