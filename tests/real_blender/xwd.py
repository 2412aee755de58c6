"""Reading the X screen dumps of ``xwd -root`` (32-bit TrueColor, as Xvfb's 24-bit screens give).

Used inside Blender (tests/real_blender/viewport_gui.py, numpy only) and by the host tests.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

HEADER_FIELDS = 25  # CARD32 values, most significant byte first


def read_xwd(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an xwd file, row 0 the top of the screen."""
    data = Path(path).read_bytes()
    header = struct.unpack(f">{HEADER_FIELDS}I", data[: 4 * HEADER_FIELDS])
    header_size, width, height = header[0], header[4], header[5]
    byte_order, bits_per_pixel, bytes_per_line = header[7], header[11], header[12]
    red_mask, green_mask, blue_mask, colormap_entries = header[14], header[15], header[16], header[19]
    if bits_per_pixel != 32:
        raise ValueError(f"{path}: {bits_per_pixel} bits per pixel; only 32-bit screens are read")
    start = header_size + 12 * colormap_entries
    rows = np.frombuffer(data[start:start + bytes_per_line * height], dtype="<u4" if byte_order == 0 else ">u4")
    values = rows.reshape(height, bytes_per_line // 4)[:, :width]
    channels = [(values & mask) >> _shift(mask) for mask in (red_mask, green_mask, blue_mask)]
    return np.stack(channels, axis=-1).astype(np.uint8)


def _shift(mask: int) -> int:
    return (mask & -mask).bit_length() - 1


def crop_region(screen: np.ndarray, rect: dict, screen_height: int) -> np.ndarray:
    """The pixels of a Blender region (``x``, ``y`` from the bottom left, ``width``, ``height``),
    row 0 its top."""
    top = screen_height - (rect["y"] + rect["height"])
    return screen[top:top + rect["height"], rect["x"]:rect["x"] + rect["width"]]
