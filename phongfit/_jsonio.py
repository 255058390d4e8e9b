"""JSON files read whole, with every way of failing turned into one line naming the file.

`json.loads` fails in more ways than `JSONDecodeError`: an integer literal of
more than 4,300 digits raises `ValueError` (Python's limit on int-from-string
conversion), deep nesting raises `RecursionError`, bytes that are not UTF-8 raise
`UnicodeDecodeError` (and `json.loads` on bytes would quietly take UTF-16 or
UTF-32). `load_json` reads the file through `phongfit._files.read_input`
(regular files only, within the size cap of `kind`: no FIFO, device or folder)
and raises `InputFileError` (a `ValueError`) with one line that starts with the
path for each of them.
"""

import gc
import json
import math
import re

import numpy as np

from ._files import InputFileError, read_input

#: Arrays and objects may nest this deep (a scene file needs 4 levels).
MAX_DEPTH = 100
#: The longest integer literal, in digits (Python's own default limit for int(str)).
MAX_INT_DIGITS = 4300

_ONE_KIND = bytes.maketrans(b"{}", b"[]")
_NOT_STRUCTURE = bytes(b for b in range(256) if b not in b'"[]{}')
_ESCAPED_SURROGATE = re.compile(r"\\u[dD][89a-fA-F][0-9a-fA-F]{2}")


class _TooManyDigits(Exception):
    def __init__(self, digits: int):
        self.digits = digits


class _Duplicate(Exception):
    def __init__(self, key: str):
        self.key = key


def _parse_int(text: str) -> int:
    digits = len(text) - text.startswith("-")
    if digits > MAX_INT_DIGITS:
        raise _TooManyDigits(digits)
    try:
        return int(text)
    except ValueError:  # sys.set_int_max_str_digits() was set lower
        raise _TooManyDigits(digits) from None


def _object(pairs):
    d = dict(pairs)
    if len(d) != len(pairs):
        seen = set()
        for k, _ in pairs:
            if k in seen:
                raise _Duplicate(k)
            seen.add(k)
    return d


def _deeper_than(data: bytes, limit: int) -> bool:
    """Whether arrays and objects nest more than `limit` deep in valid JSON text.

    C-speed bytes operations only: drop the escaped backslashes and quotes, keep
    the quotes and brackets (`{}` read as `[]`), drop what lies between quotes
    (strings may hold brackets); then each round removes the innermost pairs, as
    many rounds as levels."""
    if data.count(b"[") + data.count(b"{") <= limit:
        return False
    data = data.replace(b"\\\\", b"").replace(b'\\"', b"")
    brackets = b"".join(data.translate(_ONE_KIND, _NOT_STRUCTURE).split(b'"')[::2])
    for _ in range(limit):
        if not brackets:
            return False
        brackets = brackets.replace(b"[]", b"")
    return bool(brackets)


def load_json(path, kind: str):
    """Read a JSON file: the value it holds (any JSON value; the caller checks the type).

    Standard JSON plus what Python's `json` also reads: `NaN`, `Infinity` and
    `-Infinity`, and numbers too large for a float, which become infinite; they
    are kept, so that the caller's validation can refuse them naming the field.
    A UTF-8 byte-order mark at the start is skipped.

    **Arguments:**

    - `path`: the file (`str` or `os.PathLike`).
    - `kind`: what the file is, a key of `phongfit._files.MAX_BYTES` (`"scene"`,
      `"text"`, ...): it sets the size cap and appears in the messages.

    **Returns:** the decoded value: dicts, lists, str, int, float, bool, None.

    **Raises:** `phongfit._files.InputFileError`, one line starting with `path`:
    not a readable regular file within the cap; not UTF-8; not valid JSON (with
    the line and column); an integer literal of more than `MAX_INT_DIGITS` digits;
    arrays and objects nested more than `MAX_DEPTH` deep; a key given twice in one
    object; a string holding a lone UTF-16 surrogate (`"\\ud800"`, which no file
    name or text can hold).
    """
    data = read_input(path, kind)
    path = str(path)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = data.count(b"\n", 0, err.start) + 1
        raise InputFileError(
            f"{path}: not valid JSON (the {kind} file is not UTF-8 text: byte {err.start + 1}, line {line})"
        ) from None
    collecting = gc.isenabled()
    gc.disable()  # a file of many small arrays would otherwise run the collector over and over
    try:
        value = json.loads(text, parse_int=_parse_int, object_pairs_hook=_object)
    except json.JSONDecodeError as err:
        raise InputFileError(f"{path}: not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})") from None
    except RecursionError:
        raise InputFileError(f"{path}: arrays and objects nested more than {MAX_DEPTH} deep") from None
    except MemoryError:
        raise InputFileError(f"{path}: out of memory while decoding the {kind} file") from None
    except _TooManyDigits as err:
        raise InputFileError(f"{path}: an integer literal of {err.digits} digits (at most {MAX_INT_DIGITS})") from None
    except _Duplicate as err:
        raise InputFileError(f"{path}: the key {json.dumps(err.key)} appears twice in one object") from None
    finally:
        if collecting:
            gc.enable()
    if _deeper_than(data, MAX_DEPTH):
        raise InputFileError(f"{path}: arrays and objects nested more than {MAX_DEPTH} deep")
    if _ESCAPED_SURROGATE.search(text):
        try:
            json.dumps(value, ensure_ascii=False).encode("utf-8")
        except UnicodeEncodeError as err:
            code = f"\\u{ord(err.object[err.start]):04x}"
            raise InputFileError(f"{path}: a string holds the lone UTF-16 surrogate {code} (not a character)") from None
    return value


def jsonable(x):
    """Plain JSON data: arrays as lists, non-finite floats as None."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray) or (hasattr(x, "__array__") and hasattr(x, "shape")):  # numpy and JAX arrays
        return jsonable(np.asarray(x).tolist())
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x
