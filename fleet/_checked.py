"""Bounded JSON and described arrays: the checks under :mod:`fleet.wire`'s decoders.

A header is JSON from anyone. It is parsed only after a scan of its nesting (Python's parser
recurses once per level), and the parse itself refuses a key twice in one object, NaN and the
infinities, integers outside int64 and numbers that overflow a double. Each field is then read by
a check that names the field and its bound (:func:`number`, :func:`integer`, :func:`string`,
:func:`json_object`, :func:`json_list`). The arrays a header describes (``{"dtype", "shape",
"offset"}`` each) are checked to be little-endian integers or floats, inside the payload and not
overlapping before numpy views them (:func:`read_arrays`). Every check raises
:class:`WireError`, whose text says what is wrong; :mod:`fleet.wire` sets the limits.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

import numpy as np

INT64_LIMIT = 1 << 63  # integers in [-2**63, 2**63): what every other language's int64 holds

_DTYPE = re.compile(r"^(\|[iu]1|<[iuf][248])$")


class WireError(ValueError):
    """A message that does not follow the protocol; the text says what is wrong."""


# --- JSON ----------------------------------------------------------------------------------------


def parse_header(text: bytes, *, max_depth: int) -> dict:
    """The header's JSON object, checked for depth, duplicate keys and number ranges before use."""
    # Python's parser recurses per level: 60 KB of "[[[[" would raise RecursionError. Count the
    # nesting first (brackets inside strings do not nest), in one linear pass.
    if text.count(b"[") + text.count(b"{") > max_depth and _nesting_depth(text) > max_depth:
        raise WireError(f"header nests deeper than {max_depth} levels")
    try:
        header = json.loads(text.decode("utf-8"), parse_constant=_reject_constant, parse_int=_parse_int,
                            parse_float=_parse_float, object_pairs_hook=_unique_keys)
    except WireError:
        raise
    except (ValueError, RecursionError) as error:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise WireError(f"header is not JSON: {str(error)[:200]}") from None
    if not isinstance(header, dict):
        raise WireError("header is not a JSON object")
    return header


def _nesting_depth(text: bytes) -> int:
    """The deepest nesting of brackets outside strings in ``text``, read as JSON reads strings.

    A quote is escaped when an odd run of backslashes comes before it; the others open and close
    strings in turn; the depth is the running sum of the brackets outside them. Linear in the
    text (a regex that blanks strings restarts at every quote of an unterminated one: 64 KB of
    escaped quotes took 30 s). Wherever this reading and the parser's could differ, the text is
    not JSON there (a backslash or a control character outside a string...): the parser stops
    at that first invalid character, and up to it both read the same strings and brackets, so a
    text that passes this scan cannot make the parser nest deeper than it says. UTF-8 keeps
    every byte below 0x80 for its ASCII character, so the bytes can be read as they are.
    A header under 4 KB without a backslash (no quote escaped, so the regex cannot restart)
    takes a shorter way: :func:`_brackets_outside_plain_strings`.
    """
    if len(text) <= 4096 and b"\\" not in text:  # a request's header: a loop beats numpy's calls
        depth = deepest = 0
        for char in _brackets_outside_plain_strings(text):
            depth += 1 if char in b"[{" else -1
            deepest = max(deepest, depth)
        return deepest
    chars = np.frombuffer(text, np.uint8)
    size = chars.size
    if not size:
        return 0
    # run[i]: the length of the run of backslashes that ends at character i (0 for any other):
    # i minus the position of the last character up to i that is not a backslash.
    run = np.where(chars == ord("\\"), np.int32(-1), np.arange(size, dtype=np.int32))  # a header is under 2 GB
    np.maximum.accumulate(run, out=run)
    np.subtract(np.arange(size, dtype=np.int32), run, out=run)
    quote = chars == ord('"')
    quote[1:] &= (run[:-1] & 1) == 0  # escaped: an odd run just before it
    del run
    in_string = np.cumsum(quote, dtype=np.int32) & 1  # a bracket is never a quote: inside or out
    steps = np.zeros(size, np.int8)
    steps[(chars == ord("[")) | (chars == ord("{"))] = 1
    steps[(chars == ord("]")) | (chars == ord("}"))] = -1
    steps[in_string.astype(bool)] = 0
    del in_string
    return max(0, int(np.cumsum(steps, dtype=np.int32).max()))


_PLAIN_STRING = re.compile(rb'"[^"]*"')
_NOT_A_BRACKET = bytes(c for c in range(256) if c not in b"[]{}")


def _brackets_outside_plain_strings(text: bytes) -> bytes:
    """The brackets of ``text`` (which has no backslash) outside its strings, in order.

    Without escapes a string runs from a quote to the next one. Blanking them is linear: ``[^"]*``
    stops at the next quote, and only a last, unterminated quote scans on to the end (once: no
    quote follows it). All after that quote is inside its string.
    """
    return _PLAIN_STRING.sub(b"", text).split(b'"', 1)[0].translate(None, _NOT_A_BRACKET)


def _reject_constant(name: str):
    raise WireError(f"header holds {name}: numbers must be finite")


def _parse_int(text: str) -> int:
    if len(text) > 20:  # also spares int() the quadratic work of a 5000-digit literal
        raise WireError(f"integer {text[:24]}... does not fit 64 bits")
    value = int(text)
    if not -INT64_LIMIT <= value < INT64_LIMIT:
        raise WireError(f"integer {text} does not fit 64 bits")
    return value


def _parse_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise WireError(f"number {text[:40]} overflows a double")
    return value


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict:
    header = dict(pairs)
    if len(header) != len(pairs):
        seen: set[str] = set()
        twice = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise WireError(f"key {twice[:40]!r} appears twice in one object")
    return header


# --- arrays --------------------------------------------------------------------------------------


def describe_arrays(arrays: dict[str, np.ndarray]) -> tuple[dict[str, dict], bytes]:
    """``arrays`` little-endian and back to back: their header description and the payload."""
    described, payload, offset = {}, [], 0
    for name, array in arrays.items():
        array = np.ascontiguousarray(array)
        little = array.astype(array.dtype.newbyteorder("<"), copy=False)
        described[name] = {"dtype": little.dtype.str, "shape": list(little.shape), "offset": offset}
        payload.append(little.tobytes())
        offset += little.nbytes
    return described, b"".join(payload)


def read_arrays(described, payload: memoryview, *, max_arrays: int, max_dims: int,
                max_side: int) -> dict[str, np.ndarray]:
    """The arrays ``described`` (the header's ``"arrays"``) as read-only views of ``payload``."""
    if not isinstance(described, dict):
        raise WireError("header 'arrays' is not an object")
    if len(described) > max_arrays:
        raise WireError(f"{len(described)} arrays is over the {max_arrays} limit")
    arrays, spans = {}, []
    for name, spec in described.items():
        dtype, shape, offset = _array_spec(name, spec, max_dims, max_side)
        count = math.prod(shape)
        nbytes = dtype.itemsize * count
        if offset + nbytes > len(payload):
            raise WireError(f"array {name!r} needs bytes {offset}..{offset + nbytes}; the payload has {len(payload)}")
        if nbytes:
            spans.append((offset, offset + nbytes, name))
        arrays[name] = np.frombuffer(payload, dtype, count, offset).reshape(shape)
    spans.sort()
    for (_, end, first), (start, _, second) in zip(spans, spans[1:]):
        if start < end:
            raise WireError(f"arrays {first!r} and {second!r} overlap in the payload")
    return arrays


def _array_spec(name: str, spec, max_dims: int, max_side: int) -> tuple[np.dtype, tuple[int, ...], int]:
    if not isinstance(spec, dict):
        raise WireError(f"array {name[:40]!r} is badly described: not an object")
    dtype, shape, offset = spec.get("dtype"), spec.get("shape"), spec.get("offset")
    if not isinstance(dtype, str) or not _DTYPE.match(dtype):
        raise WireError(f"array {name[:40]!r}: dtype must be little-endian integers or floats "
                        f"(e.g. '<i2', '|u1', '<f4'), got {str(dtype)[:40]!r}")
    # No dimension can be longer than a message has bytes, nor can the dimensions but the zeros
    # multiply past it: an empty array of 0 x 2**20 x 2**20 x 2**20 holds no bytes, yet numpy
    # cannot make it (its size times 8 bytes overflows int64).
    if (not isinstance(shape, list) or len(shape) > max_dims
            or any(isinstance(s, bool) or not isinstance(s, int) or not 0 <= s <= max_side for s in shape)):
        raise WireError(f"array {name[:40]!r}: shape must be a list of at most {max_dims} "
                        f"integers in 0..{max_side}, got {str(shape)[:60]}")
    if math.prod(s for s in shape if s) > max_side:
        raise WireError(f"array {name[:40]!r}: shape {str(shape)[:60]} has more elements (zero dimensions "
                        f"left out) than the {max_side} a message can hold")
    if isinstance(offset, bool) or not isinstance(offset, int) or offset < 0:
        raise WireError(f"array {name[:40]!r}: offset must be a non-negative integer, got {str(offset)[:40]}")
    return np.dtype(dtype), tuple(shape), offset


# --- fields --------------------------------------------------------------------------------------
# Each reads ``obj[name]``: absent or null is ``default`` (or an error when ``required``).


def _present(obj: dict, name: str, required: bool) -> bool:
    if name in obj and obj[name] is not None:
        return True
    if required:
        raise WireError(f"field {name!r} is missing")
    return False


def number(obj: dict, name: str, *, low: float, high: float, required: bool = True, default=None,
           where: str = "") -> float | None:
    """A finite number in [low, high]; ``where`` names the object it is in, for the message."""
    if not _present(obj, name, required):
        return default
    return in_range(obj[name], f"{where}.{name}" if where else name, low=low, high=high)


def in_range(value, label: str, *, low: float, high: float) -> float:
    """``value``, a finite number (not a bool) in [low, high], as a float; ``label`` names the field."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise WireError(f"field {label!r} must be a number, got {type(value).__name__}")
    if not low <= value <= high:  # also False for NaN
        raise WireError(f"field {label!r} must be in [{low:g}, {high:g}], got {float(value):g}")
    return float(value)


def integer(obj: dict, name: str, *, low: int = 0, high: int = INT64_LIMIT - 1, required: bool = True,
            default=None) -> int | None:
    """An integer (not a bool, not a float) in low..high."""
    if not _present(obj, name, required):
        return default
    value = obj[name]
    if isinstance(value, bool) or not isinstance(value, int):
        raise WireError(f"field {name!r} must be an integer, got {type(value).__name__}")
    if not low <= value <= high:
        raise WireError(f"field {name!r} must be in {low}..{high}, got {value}")
    return value


def string(obj: dict, name: str, *, max_chars: int, required: bool = True, default=None) -> str | None:
    """A string of at most ``max_chars`` characters."""
    if not _present(obj, name, required):
        return default
    value = obj[name]
    if not isinstance(value, str):
        raise WireError(f"field {name!r} must be a string, got {type(value).__name__}")
    if len(value) > max_chars:
        raise WireError(f"field {name!r} is {len(value)} characters, over {max_chars}")
    return value


def json_object(obj: dict, name: str, *, required: bool = True) -> dict | None:
    """A JSON object; its fields are the caller's to check."""
    if not _present(obj, name, required):
        return None
    if not isinstance(obj[name], dict):
        raise WireError(f"field {name!r} must be an object, got {type(obj[name]).__name__}")
    return obj[name]


def json_list(obj: dict, name: str, *, max_items: int, required: bool = True) -> list | None:
    """A JSON list of at most ``max_items`` items; the items are the caller's to check."""
    if not _present(obj, name, required):
        return None
    value = obj[name]
    if not isinstance(value, list):
        raise WireError(f"field {name!r} must be a list, got {type(value).__name__}")
    if len(value) > max_items:
        raise WireError(f"field {name!r} holds {len(value)} items, over {max_items}")
    return value


def numbers(obj: dict, name: str, *, max_items: int, max_abs: float, where: str = "") -> list | float | None:
    """A number, or a list of at most ``max_items`` numbers, each within ``max_abs``; None when absent."""
    if not _present(obj, name, required=False):
        return None
    value = obj[name]
    values = value if isinstance(value, list) else [value]
    if len(values) > max_items or any(isinstance(v, bool) or not isinstance(v, (int, float)) or not abs(v) <= max_abs
                                      for v in values):
        label = f"{where}.{name}" if where else name
        raise WireError(f"field {label[:60]!r} must be at most {max_items} numbers within {max_abs:g}, "
                        f"got {str(value)[:80]}")
    return value


def symmetric_psd(obj: dict, name: str, *, size: int, max_abs: float) -> np.ndarray | None:
    """``size`` x ``size`` numbers, row-major: a symmetric positive semi-definite matrix with
    no entry over ``max_abs``, as a float64 array; None when absent."""
    values = json_list(obj, name, max_items=size * size, required=False)
    if values is None:
        return None
    if len(values) != size * size or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in values):
        raise WireError(f"field {name!r} must hold {size * size} numbers, got {str(values)[:80]}")
    return psd_matrix(np.array(values, np.float64).reshape(size, size), name, max_abs=max_abs)


def psd_matrix(matrix: np.ndarray, name: str, *, max_abs: float) -> np.ndarray:
    """``matrix`` (square, float64), once it is finite, symmetric and positive semi-definite with
    no entry over ``max_abs``; ``name`` names the field."""
    scale = float(np.abs(matrix).max())
    if not scale < max_abs:
        raise WireError(f"field {name!r} holds {scale:g}, over {max_abs:g}")
    if not np.allclose(matrix, matrix.T, rtol=1e-6, atol=1e-12):
        raise WireError(f"field {name!r} is not symmetric")
    if float(np.linalg.eigvalsh(matrix).min()) < -1e-9 * max(scale, 1e-12):
        raise WireError(f"field {name!r} is not positive semi-definite")
    return matrix


def typed_array(arrays: dict[str, np.ndarray], name: str, dtype: str, *, ndim: int | None = None,
                shape: tuple[int, ...] | None = None, required: bool = True) -> np.ndarray | None:
    """``arrays[name]`` of ``dtype`` (with ``ndim`` dimensions, or of ``shape``); None when absent."""
    array = arrays.get(name)
    if array is None:
        if required:
            raise WireError(f"array {name!r} is missing")
        return None
    if array.dtype != np.dtype(dtype) or ndim not in (None, array.ndim) or shape not in (None, array.shape):
        wanted = (f"{ndim}-D " if ndim else "") + dtype + (f" of shape {shape}" if shape else "")
        raise WireError(f"array {name!r} must be {wanted}, got {array.dtype.str} {array.shape}")
    return array
