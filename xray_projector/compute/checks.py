"""Field checks shared by every reader of scene fields: each message names the field.

Leaf module (errors only): the scene model, shapes and physics all read their fields
through these.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .errors import SceneError


def require(data: dict, key: str, where: str, kind: type):
    if key not in data:
        raise SceneError(f"{where}: missing field {key!r}")
    value = data[key]
    if not isinstance(value, kind):
        raise SceneError(f"{where}: field {key!r} must be a {kind.__name__}, found {type(value).__name__}")
    return value


def finite_number(value, label: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SceneError(f"{label} must be a number, found {value!r}")
    if not math.isfinite(value):
        raise SceneError(f"{label} must be finite, found {value!r}")
    return float(value)


def pair(value, label: str, kind=float) -> tuple:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise SceneError(f"{label} must be a pair [a, b], found {value!r}")
    numbers = tuple(finite_number(v, label) for v in value)
    if kind is int:
        if not all(n == int(n) for n in numbers):
            raise SceneError(f"{label} must hold integers, found {value!r}")
        numbers = tuple(int(n) for n in numbers)
    return numbers


def read_array(value, label: str, base: Path, dtype, columns: int) -> np.ndarray:
    """An (n, columns) array given inline or as a path to a .npy file beside the scene."""
    if isinstance(value, str):
        path = base / value
        try:
            array = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise SceneError(f"{label}: cannot read {path}: {exc}") from None
    else:
        try:
            array = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise SceneError(f"{label} must be a list of [{', '.join('xyz'[:columns] if columns == 3 else 'ijk')}] rows") from None
    if array.ndim != 2 or array.shape[1] != columns or len(array) == 0:
        raise SceneError(f"{label} must have shape (n, {columns}) with n > 0, found {array.shape}")
    if not np.all(np.isfinite(array)):
        bad = int(np.argwhere(~np.isfinite(array))[0][0])
        raise SceneError(f"{label}: row {bad} is not finite (NaN or infinity)")
    if np.issubdtype(dtype, np.integer):
        if not np.all(array == np.round(array)):
            raise SceneError(f"{label} must hold integers")
        array = array.astype(np.int64)
    return array.astype(dtype)
