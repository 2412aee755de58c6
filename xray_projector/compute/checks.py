"""The one reader of scene fields: each reader declares its fields once (``FieldSet``), reads
them through ``Fields`` and ends with ``report_unused``, so a misspelt field is an error naming
it, not a silently ignored setting. Every message names the field.

The same declarations make the field tables of docs/scene-format.md
(tools/scene_format_tables.py), so the documentation cannot drift from the readers. The number
checks are also plain functions (``finite_number``, ``whole_number``) for values that are not
scene fields (function arguments, add-on settings), with the caller's error type.

Foundations module (errors and numpy only): the scene model, shapes and physics all read
their fields through it.
"""

from __future__ import annotations

import difflib
import math
import numbers
import reprlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import SceneError

# Free-text fields accepted in every object of a scene file, for the writer's notes.
NOTE_FIELDS = ("description", "comment", "note")
_NUMERIC_KINDS = "biuf"  # bool, signed, unsigned, float: what a .npy of numbers may hold


def finite_number(value, label: str, *, positive=False, minimum=None, maximum=None, unit=None,
                  error=SceneError) -> float:
    """``value`` as a finite float within the limits, else ``error`` naming ``label``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise error(f"{label} must be a number, found {shown(value)}")
    try:
        number = float(value)
    except OverflowError:  # an integer beyond the float range, such as 10**400
        raise error(f"{label} must be finite, found an integer of {len(str(abs(value)))} digits") from None
    if not math.isfinite(number):
        raise error(f"{label} must be finite, found {value!r}")
    units = f" ({unit})" if unit else ""
    if positive and number <= 0:
        raise error(f"{label} must be positive{units}, found {number:g}")
    if minimum == 0 and number < 0:
        raise error(f"{label} must not be negative{units}, found {number:g}")
    if minimum is not None and number < minimum:
        raise error(f"{label} must be at least {minimum:g}{units}, found {number:g}")
    if maximum is not None and number > maximum:
        raise error(f"{label} must be at most {maximum:g}{units}, found {number:g}")
    return number


def whole_number(value, label: str, *, minimum=None, maximum=None, error=SceneError) -> int:
    """``value`` as an int within ``minimum .. maximum``, else ``error`` naming ``label``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise error(f"{label} must be {_integer_range(minimum, maximum)}, found {shown(value)}")
    if minimum is not None and value < minimum or maximum is not None and value > maximum:
        raise error(f"{label} must be {_integer_range(minimum, maximum)}, found {shown(value)}")
    return int(value)


def _integral(value) -> bool:
    """An int, or a float with no fraction (JSON writers may write 64.0 for 64)."""
    if isinstance(value, bool):
        return False
    return isinstance(value, int) or isinstance(value, float) and value.is_integer()


def _integer_range(minimum, maximum) -> str:
    if minimum is not None and maximum is not None:
        return f"an integer from {minimum} to {maximum}"
    if minimum == 1:
        return "a positive integer"
    if minimum == 0:
        return "a non-negative integer"
    if maximum is not None:
        return f"an integer of at most {maximum}"
    return "an integer" if minimum is None else f"an integer of at least {minimum}"


def shown(value) -> str:
    """``repr`` of a value, cut short and shallow: a message stays one readable line whatever
    the input (a 10**400, a string of a megabyte, a list nested 5000 deep)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**30:
        return f"an integer of {len(str(abs(value)))} digits"
    return _SHORT.repr(value)


def _short_repr() -> reprlib.Repr:
    short = reprlib.Repr()
    short.maxlevel, short.maxlist, short.maxdict, short.maxstring, short.maxother = 3, 6, 4, 60, 60
    return short


_SHORT = _short_repr()


def pair(value, label: str, kind=float, *, minimum=None, maximum=None) -> tuple:
    """Two numbers ``[a, b]`` (``kind`` int: two integers), each within the limits."""
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise SceneError(f"{label} must be a pair [a, b], found {shown(value)}")
    if kind is int:
        if not all(_integral(v) for v in value):
            raise SceneError(f"{label} must hold integers, found {shown(value)}")
        return tuple(whole_number(int(v), label, minimum=minimum, maximum=maximum) for v in value)
    return tuple(finite_number(v, label, minimum=minimum, maximum=maximum) for v in value)


# --------------------------------------------------------------------------- declarations


@dataclass(frozen=True)
class Field:
    """One field of a scene-file object: its name, whether it must be given (or the default
    used when it is absent), and a one-line meaning for docs/scene-format.md."""

    name: str
    doc: str
    required: bool = False
    default: object = None
    need: str = ""  # the docs' "required" column where it is conditional, e.g. "mesh: yes"

    def requirement(self) -> str:
        return self.need or ("yes" if self.required else "no")

    def meaning(self) -> str:
        if self.required or self.default is None:
            return self.doc
        return f"{self.doc}; default `{_json(self.default)}`"


def _json(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_json(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_json(k)}: {_json(v)}" for k, v in value.items()) + "}"
    return repr(value)


class FieldSet:
    """The declared fields of one kind of object (``name`` tags its table in the docs)."""

    def __init__(self, name: str, *fields: Field, extends: "FieldSet | None" = None):
        self.name = name
        own = {field.name: field for field in fields}
        self.own = tuple(own)  # the names this set adds to the one it extends
        self.fields = {**(extends.fields if extends else {}), **own}

    def __iter__(self):
        return iter(self.fields.values())

    def __getitem__(self, name: str) -> Field:
        return self.fields[name]


# --------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class DataFolder:
    """Where relative data paths (.npy, CSV) of a scene are found, and whether they may lie
    outside that folder (``load_scene(..., allow_outside_paths=True)``)."""

    base: Path
    allow_outside: bool = False

    @classmethod
    def of(cls, base) -> "DataFolder":
        """``base`` as it is if a ``DataFolder``, else a folder (default the current one) that a
        direct caller of a reader chose, so any path is allowed."""
        return base if isinstance(base, DataFolder) else cls(Path(base if base is not None else "."), True)

    def resolve(self, value, label: str) -> Path:
        if not isinstance(value, str) or not value.strip():
            raise SceneError(f"{label} must be a file name, found {shown(value)}")
        path = self.base / value
        if not self.allow_outside and not _inside(path, self.base):
            raise SceneError(
                f"{label}: {value!r} lies outside the scene's folder {self.base}; data files must be inside it "
                "(load_scene(..., allow_outside_paths=True) allows any path)"
            )
        return path


def _inside(path: Path, folder: Path) -> bool:
    try:
        return path.resolve().is_relative_to(folder.resolve())
    except (OSError, RuntimeError):  # a symlink loop, an unreadable component
        return False


class Fields:
    """The fields of one JSON object, read through its ``FieldSet``.

    Every getter takes a declared name, returns the declared default when the field is
    absent (a required field missing is an error) and remembers the name as read;
    ``report_unused`` then refuses every other key, with a "did you mean" suggestion.
    A value of ``null`` is taken as given: only a field declared without a default accepts it.
    """

    def __init__(self, data, where: str, fieldset: FieldSet, folder: DataFolder | None = None, *,
                 example: str = ""):
        if not isinstance(data, dict):
            hint = f" such as {example}" if example else ""
            raise SceneError(f"{where} must be an object{hint}, found {shown(data)}")
        self.data = data
        self.where = where
        self.fieldset = fieldset
        self.folder = folder
        self.read: set[str] = set()

    def label(self, name: str) -> str:
        return f"{self.where}: field {name!r}"

    def has(self, name: str) -> bool:
        assert name in self.fieldset.fields, f"{name!r} is not declared in {self.fieldset.name}"
        return name in self.data

    def value(self, name: str):
        """The raw value (or the declared default); a required field must be present."""
        field = self.fieldset[name]
        self.read.add(name)
        if name in self.data:
            return self.data[name]
        if field.required:
            raise SceneError(f"{self.where}: missing field {name!r}")
        return field.default

    def _unset(self, name: str, value) -> bool:
        """An optional field without a default, absent or null: its getter returns None."""
        field = self.fieldset[name]
        return value is None and not field.required and field.default is None

    def number(self, name: str, **limits) -> float | None:
        value = self.value(name)
        return None if self._unset(name, value) else finite_number(value, self.label(name), **limits)

    def integer(self, name: str, **limits) -> int | None:
        value = self.value(name)
        return None if self._unset(name, value) else whole_number(value, self.label(name), **limits)

    def flag(self, name: str) -> bool | None:
        """A JSON ``true`` or ``false`` (or the declared default)."""
        value = self.value(name)
        if self._unset(name, value):
            return None
        if not isinstance(value, bool):
            raise SceneError(f"{self.label(name)} must be true or false, found {shown(value)}")
        return value

    def string(self, name: str, choices=None) -> str | None:
        value = self.value(name)
        if self._unset(name, value):
            return None
        if choices is not None and value not in choices:
            raise SceneError(f"{self.label(name)} must be one of {', '.join(map(repr, choices))}, found {shown(value)}")
        if not isinstance(value, str):
            raise SceneError(f"{self.label(name)} must be a string, found {shown(value)}")
        return value

    def pair(self, name: str, kind=float, **limits) -> tuple | None:
        value = self.value(name)
        return None if self._unset(name, value) else pair(value, self.label(name), kind, **limits)

    def items(self, name: str, kind: type = list) -> list | dict:
        """A JSON list (or, with ``kind`` dict, an object) as it is."""
        value = self.value(name)
        if not isinstance(value, kind):
            noun = "a list" if kind is list else "an object"
            raise SceneError(f"{self.label(name)} must be {noun}, found {shown(value)}")
        return value

    def path(self, name: str) -> Path:
        """A data file named by the field, inside the scene's folder (``DataFolder``)."""
        return self.folder.resolve(self.value(name), self.label(name))

    def array(self, name: str, dtype, columns: int) -> np.ndarray:
        """An (n, columns) array given inline or as a .npy file beside the scene."""
        value = self.value(name)
        label = self.label(name)
        if isinstance(value, str):
            return rows(load_npy(self.folder.resolve(value, label), label), label, dtype, columns)
        return rows(numeric_array(value, label, f"a list of [{', '.join('xyz' if dtype is np.float64 else 'ijk')}] rows"),
                    label, dtype, columns)

    def report_unused(self) -> None:
        """Refuse every key that no getter read (notes such as "description" excepted)."""
        unknown = [key for key in self.data if key not in self.read and key not in NOTE_FIELDS]
        if unknown:
            raise SceneError(_unknown_fields_message(self.where, unknown, list(self.fieldset.fields)))


def _unknown_fields_message(where: str, unknown, known) -> str:
    """``where: unknown field 'energy_kev' (did you mean 'energy_keV'?)`` (known: ...)."""
    parts = []
    for key in map(str, unknown):
        close = difflib.get_close_matches(key, known, n=1, cutoff=0.6) or difflib.get_close_matches(
            key.lower(), [k.lower() for k in known], n=1, cutoff=0.8)
        match = next((k for k in known if close and k.lower() == close[0].lower()), None)
        parts.append(f"{shown(key)} (did you mean {match!r}?)" if match else shown(key))
    noun = "field" if len(parts) == 1 else "fields"
    return f"{where}: unknown {noun} {', '.join(parts)}; known: {', '.join(known)} (and notes: {', '.join(NOTE_FIELDS)})"


# --------------------------------------------------------------------------- arrays


def numeric_array(value, label: str, hint: str) -> np.ndarray:
    """An inline JSON array of numbers as float64 (a ragged, deep or non-numeric one is refused)."""
    try:
        return np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError, RecursionError):
        raise SceneError(f"{label} must be {hint}") from None


def load_npy(path: Path, label: str) -> np.ndarray:
    """A numeric .npy file, its header checked first: a header claiming more data than the file
    holds is refused before anything is allocated, and only numbers are accepted."""
    if path.suffix.lower() != ".npy":
        raise SceneError(f"{label}: {path.name} is not a .npy file (save arrays with numpy.save)")
    try:
        with open(path, "rb") as handle:
            shape, dtype = _npy_header(handle, label, path)
            data_bytes = path.stat().st_size - handle.tell()
            if data_bytes < math.prod(shape) * dtype.itemsize:
                raise SceneError(f"{label}: {path.name} claims shape {shape} but holds only {data_bytes} bytes of data")
            return np.load(path, allow_pickle=False)
    except OSError as exc:
        raise SceneError(f"{label}: cannot read {path}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise SceneError(f"{label}: cannot read {path} as a .npy array: {exc}") from None


def _npy_header(handle, label: str, path: Path):
    try:
        version = np.lib.format.read_magic(handle)
        read_header = {(1, 0): np.lib.format.read_array_header_1_0,
                       (2, 0): np.lib.format.read_array_header_2_0}.get(version)
        if read_header is None:
            raise ValueError(f"format version {version}")
        shape, _, dtype = read_header(handle)
    except (ValueError, SyntaxError, TypeError):
        raise SceneError(f"{label}: {path.name} is not a .npy array file") from None
    if dtype.kind not in _NUMERIC_KINDS or dtype.hasobject:
        raise SceneError(f"{label}: {path.name} holds {dtype} values, not numbers")
    return shape, dtype


def rows(array: np.ndarray, label: str, dtype, columns: int) -> np.ndarray:
    """``array`` checked as (n, columns) finite rows (integers for an integer ``dtype``)."""
    if array.ndim != 2 or array.shape[1] != columns or len(array) == 0:
        raise SceneError(f"{label} must have shape (n, {columns}) with n > 0, found {array.shape}")
    array = array.astype(np.float64) if array.dtype.kind == "b" else array
    if not np.all(np.isfinite(array)):
        bad = int(np.argwhere(~np.isfinite(array))[0][0])
        raise SceneError(f"{label}: row {bad} is not finite (NaN or infinity)")
    if np.issubdtype(dtype, np.integer):
        if not np.all(array == np.round(array)):
            raise SceneError(f"{label} must hold integers")
        if np.abs(array).max() >= 2**62:
            raise SceneError(f"{label}: indices beyond 2**62 cannot index any mesh")
        array = array.astype(np.int64)
    return array.astype(dtype)
